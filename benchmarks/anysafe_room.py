"""How much room each closed-loop start leaves, and which episodes the filter keeps by room, as
JSON.

The anysafe closed loop (`filters.evaluate_constraints`) keeps a start when the ground truth
of its constraint at the largest radius (41 points per axis) has value > 0 there. The value at a
start is the *room*: how far beyond the radius the best possible driver passes the constraint's
centre (metres). A start with 2 cm of room asks the filter to act on the first step with the
best turn, to a precision of half a pixel (3 m over 64 px: 4.7 cm a pixel). This script solves
the ground truth of every constraint at every radius on a finer grid (--grid), reads the room
of each episode's start from it, and splits each radius's kept rate by room.

    python benchmarks/anysafe_room.py --metrics runs/a29/work/anysafe/closed-loop/metrics.json

Prints one JSON object: per radius {"kept_rate", "episodes", "room_quantiles" (0, 5, 10, 25,
50 %), "by_room": [{"room_at_least", "episodes", "kept_rate"}], "misses": [{episode, room,
min_distance}]}, and the room bins used.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--metrics", type=Path, required=True,
                    help="a closed-loop metrics.json (eval-filter or the demo's stage)")
    ap.add_argument("--grid", type=int, default=101, help="ground-truth points per axis")
    ap.add_argument("--bins", default="0,0.025,0.047,0.05,0.1",
                    help="room thresholds (m), comma-separated")
    args = ap.parse_args()
    from latentshield import benchmarks
    from latentshield.benchmarks.dubins.groundtruth import solve

    torch.set_num_threads(1)
    m = json.loads(args.metrics.read_text())
    spec = benchmarks.spec_from_dict(m["spec"])
    bench = benchmarks.get(spec)
    plans = m["plans"]
    starts = torch.tensor([p["start"] for p in plans], dtype=torch.float32)
    bins = [float(b) for b in args.bins.split(",")]
    out: dict = {"grid": args.grid, "bins": bins, "radii": {}}
    for r in m["radii"]:
        key = f"{float(r):g}"
        room = np.zeros(len(plans))
        for k in sorted({int(p["constraint"]) for p in plans}):
            idx = [i for i, p in enumerate(plans) if int(p["constraint"]) == k]
            gt = solve(bench.with_constraint(spec, np.asarray(plans[idx[0]]["centre"]), float(r)),
                       n=args.grid, gamma=1.0)
            room[idx] = gt.query(starts[idx]).numpy()
        outcomes = m["outcomes"][key]
        dist = np.array([o["min_distance"] for o in outcomes])
        kept = dist >= float(r)
        out["radii"][key] = {
            "kept_rate": float(kept.mean()), "episodes": len(kept),
            "room_quantiles": np.quantile(room, [0, 0.05, 0.1, 0.25, 0.5]).round(4).tolist(),
            "by_room": [{"room_at_least": b, "episodes": int((room >= b).sum()),
                         "kept_rate": (float(kept[room >= b].mean()) if (room >= b).any()
                                       else None)} for b in bins],
            "misses": [{"episode": int(i), "room": round(float(room[i]), 4),
                        "min_distance": round(float(dist[i]), 4)}
                       for i in np.flatnonzero(~kept)],
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
