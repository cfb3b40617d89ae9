"""Where a conditioned value run's similarity margin puts each closed-loop constraint's failure
set, against the true disc, as JSON lines.

For the demo closed loop's constraints (`dataset_constraints(run, K, seed=0)`), states on a
grid × headings are rendered and encoded; a state is a learned failure where the projector's
margin with the calibrated δ at --radius (or --delta) is ≤ 0. Per constraint: IoU with the
disc of that radius around the constraint's centre, the learned set's area over the disc's,
its centroid, and the share of the disc it misses.

    python benchmarks/projector_discs.py --value runs/a28/work/anysafe/value-cond/run \\
        --calibration runs/a28/work/anysafe/calibrate --radius 0.5
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--value", type=Path, required=True)
    ap.add_argument("--calibration", type=Path, required=True, help="the calibrate folder")
    ap.add_argument("--radius", type=float, default=0.5)
    ap.add_argument("--delta", default=None,
                    help="the δ to read the margin with instead of the calibrated one at "
                         "--radius: a number, or 'train' for the value run's δ_train")
    ap.add_argument("--constraints", type=int, default=10)
    ap.add_argument("--grid", type=int, default=41)
    ap.add_argument("--headings", type=int, default=4)
    args = ap.parse_args()
    from latentshield.demo.stages.training import calibrated_delta
    from latentshield.filters.placed_constraints import dataset_constraints, spec_of
    from latentshield.margins.encode import encode_states
    from latentshield.reach.evaluate import grid_states
    from latentshield.reach.run import load_value_run

    vr = load_value_run(args.value)
    if args.delta == "train":
        delta = float(vr.delta)
    elif args.delta is not None:
        delta = float(args.delta)
    else:
        delta = calibrated_delta(args.calibration, args.radius)
    if delta is None:
        raise SystemExit(f"{args.calibration} has no calibrated δ at radius {args.radius}")
    spec = spec_of(vr)
    placed = dataset_constraints(vr, args.constraints, seed=0)
    states = grid_states(spec, args.grid, args.headings)
    with torch.no_grad():
        feats = encode_states(vr.world_model, spec, states, history=4)
    xy = states[:, :2]
    for k in range(len(placed)):
        c = placed.embedding(k)[None].expand(feats.shape[0], -1)
        with torch.no_grad():
            learned = (-vr.margin.similarity(feats, c) - delta <= 0).numpy()
        true = np.hypot(*(xy - placed.centres[k]).T) <= args.radius
        print(json.dumps({
            "constraint": k, "centre": placed.centres[k].round(3).tolist(),
            "iou": round(float((learned & true).sum() / max((learned | true).sum(), 1)), 3),
            "area_ratio": round(float(learned.sum() / max(true.sum(), 1)), 3),
            "learned_centroid": (xy[learned].mean(0).round(3).tolist() if learned.any()
                                 else None),
            "missed": round(float((true & ~learned).sum() / max(true.sum(), 1)), 3)}))


if __name__ == "__main__":
    main()
