"""How far the world model's imagined margin drifts from the observed one along held actions,
from the anysafe closed loop's starts, as JSON.

For each of the first --episodes episode plans of the closed loop (`episode_plans`, seed 0, the
constraints `dataset_constraints` draws) and each held action, the car drives the true env for
--horizon steps; along the way the world model's prior imagines the same held action from the
first posterior (what the look-ahead fallback and the value's training see), and its posterior
filters the true frames. Both latents are scored by the value run's margin against the
constraint (ℓ_train, shifted by the calibrated boundary of --radius). Prints per action and
step the mean |observed − imagined| margin, and the distance to the constraint's centre.

    python benchmarks/anysafe_imagination.py --value runs/h30/work/anysafe/value-cond/run \\
        --calibration runs/h30/work/anysafe/calibrate --episodes 12
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.demo.stages.training import calibrated_delta
from latentshield.filters.constraint_conditioned import ConstraintConditionedFilter
from latentshield.filters.evaluate_constraints import dataset_constraints, episode_plans
from latentshield.reach.run import load_value_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--value", required=True, help="a constraint-conditioned value run")
    ap.add_argument("--calibration", type=Path, required=True, help="a calibrate stage folder")
    ap.add_argument("--radius", type=float, default=0.5)
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--actions", default="-1,0,1", help="held actions, comma-separated")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--gt-grid", type=int, default=61)
    args = ap.parse_args()
    torch.set_num_threads(1)

    vr = load_value_run(args.value, "cpu")
    delta = calibrated_delta(args.calibration, args.radius)
    shift = delta - float(vr.delta)
    cons = dataset_constraints(vr, 10, seed=0)
    spec = benchmarks.spec_from_dict(vr.spec)
    bench = benchmarks.get(spec)
    plans = episode_plans(spec, cons.centres, args.episodes, 0, radius=args.radius,
                          gt_grid=args.gt_grid)
    wm = vr.world_model
    out: dict = {"radius": args.radius, "horizon": args.horizon, "episodes": len(plans),
                 "actions": {}}
    for a in [float(x) for x in args.actions.split(",")]:
        act = np.array([a], np.float32)
        gaps = np.full((len(plans), args.horizon), np.nan)
        dist = np.full((len(plans), args.horizon), np.nan)
        for i, plan in enumerate(plans):
            cx, cy = plan["centre"]
            c = cons.embedding(int(plan["constraint"])).reshape(1, -1).float()
            # a filter that never intervenes: only its posterior is used
            filt = ConstraintConditionedFilter.from_value_run(
                vr, cons.embedding(int(plan["constraint"])), delta, margin=-10.0)
            env = bench.make_env(bench.with_constraint(spec, (cx, cy), args.radius))
            obs, info = env.reset(seed=plan["env_seed"],
                                  options={"state": plan["start"], "goal": plan["goal"]})
            filt.reset(obs)
            filt(obs, act)
            z = {k: v.clone() for k, v in filt.state.items()}
            for h in range(args.horizon):
                obs, _, terminated, truncated, info = env.step(act)
                filt(obs, act)
                with torch.no_grad():
                    z = wm.imagine(z, torch.from_numpy(act[None]))
                    imagined = float(vr.margin.margin(wm.features(z), c)[0]) - shift
                    observed = float(vr.margin.margin(wm.features(filt.state), c)[0]) - shift
                s = info["state"]
                gaps[i, h] = abs(observed - imagined)
                dist[i, h] = float(np.hypot(s[0] - cx, s[1] - cy))
                if terminated or truncated:
                    break
        out["actions"][f"{a:g}"] = {
            "mean_abs_gap": np.nanmean(gaps, axis=0).round(4).tolist(),
            "mean_distance": np.nanmean(dist, axis=0).round(4).tolist()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
