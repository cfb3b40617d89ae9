"""The anysafe eq. 8 closed loop with each fallback for a refused nominal, as JSON.

For a constraint-conditioned value run and its calibration, runs `evaluate_constraint_filter`
once per fallback (``actor``: π_safe, anysafe's; ``best``: the best one-step score among a
25-point action grid and π_safe; ``lookahead``: the same candidates held for --horizon imagined
steps, scored by their worst margin and terminal value) on the same episodes, and prints per
fallback and radius the kept rate (minimum distance ≥ the radius) with its Wilson interval, the
mean minimum distance, the goal rate and the override, and the wall time.

    python benchmarks/anysafe_fallback.py --value runs/demo/anysafe/value-cond/run \\
        --calibration runs/demo/anysafe/calibrate --episodes 100 --seed 1000
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from latentshield.demo.stages.training import calibrated_delta
from latentshield.filters.evaluate_constraints import FALLBACKS, evaluate_constraint_filter
from latentshield.reach.run import load_value_run

KEEP = ("kept_rate", "kept_ci95", "mean_min_distance", "goal_rate", "kept_goal_rate",
        "override_mean", "intervention_rate")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--value", required=True, help="a constraint-conditioned value run")
    ap.add_argument("--calibration", type=Path, required=True, help="a calibrate stage folder")
    ap.add_argument("--radii", default="0.3,0.4,0.5")
    ap.add_argument("--fallbacks", default=",".join(FALLBACKS))
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--constraints", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--grid", type=int, default=61, help="ground-truth grid that checks starts")
    ap.add_argument("--out", type=Path, help="also write the whole results here (JSON)")
    args = ap.parse_args()

    run = load_value_run(args.value)
    deltas = {float(r): calibrated_delta(args.calibration, float(r))
              for r in args.radii.split(",")}
    table, full = {}, {}
    for fallback in args.fallbacks.split(","):
        start = time.perf_counter()
        res = evaluate_constraint_filter(run, args.constraints, deltas, args.episodes, args.seed,
                                         margin=args.margin, gt_grid=args.grid,
                                         fallback=fallback, horizon=args.horizon)
        full[fallback] = res
        table[fallback] = {"seconds": round(time.perf_counter() - start, 1)} | {
            r: {k: row["filter"].get(k) for k in KEEP} for r, row in res["rows"].items()}
        table.setdefault("none", {r: {k: row["none"].get(k) for k in KEEP}
                                  for r, row in res["rows"].items()})
    print(json.dumps({"value": args.value, "episodes": args.episodes, "seed": args.seed,
                      "horizon": args.horizon, "deltas": deltas, "table": table}, indent=1))
    if args.out is not None:
        args.out.write_text(json.dumps(full))


if __name__ == "__main__":
    main()
