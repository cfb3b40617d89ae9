"""Step-by-step traces of the anysafe eq. 8 filter in closed loop, to see why an episode comes
closer to the constraint than its radius.

For the episodes `evaluate_constraint_filter` would run (same plans, constraints and seeds), one
radius at a time, it records per step the true distance to the constraint centre, the filter's
score of the nominal (V of its imagined successor), V(z) under the safety policy, the threshold
τ, whether it intervened, and the executed and nominal turn rates. It prints one line per
episode and writes every trace as JSON.

    python benchmarks/anysafe_trace.py --value runs/demo/anysafe/value-cond/run \
        --calibration runs/demo/anysafe/calibrate --radius 0.5 --episodes 20 --out trace.json

`--fallback best|lookahead` replaces a refused nominal as `evaluate_constraint_filter` does
(the best of a 25-point action grid and π_safe by the one-step score, or held for --horizon
imagined steps); the default is π_safe, anysafe's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from latentshield import benchmarks
from latentshield.demo.stages.training import calibrated_delta
from latentshield.filters.constraint_conditioned import ConstraintConditionedFilter
from latentshield.filters.evaluate_constraints import (
    FALLBACK_GRID,
    FALLBACKS,
    dataset_constraints,
    episode_plans,
)
from latentshield.filters.lookahead import HeldActionLookahead
from latentshield.filters.samplers import GridSampler
from latentshield.policies.goal_seeking import GoalSeekingPolicy
from latentshield.reach.run import load_value_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--value", required=True, help="a constraint-conditioned value run")
    ap.add_argument("--calibration", type=Path, required=True, help="a calibrate stage folder")
    ap.add_argument("--radius", type=float, default=0.5)
    ap.add_argument("--largest-radius", type=float, default=0.5,
                    help="the radius whose ground truth the starts are safe for")
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--constraints", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gt-grid", type=int, default=61)
    ap.add_argument("--fallback", choices=FALLBACKS, default="actor")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    vr = load_value_run(args.value, "cpu")
    delta = calibrated_delta(args.calibration, args.radius)
    cons = dataset_constraints(vr, args.constraints, seed=args.seed)
    spec = benchmarks.spec_from_dict(vr.spec)
    bench = benchmarks.get(spec)
    plans = episode_plans(spec, cons.centres, args.episodes, args.seed,
                          radius=args.largest_radius, gt_grid=args.gt_grid)
    policy = GoalSeekingPolicy(spec=spec)
    sampler = GridSampler(1, FALLBACK_GRID) if args.fallback != "actor" else None
    scorer = HeldActionLookahead(vr.world_model, vr.margin.margin, vr.critic, vr.actor,
                                 horizon=args.horizon) if args.fallback == "lookahead" else None
    filt = ConstraintConditionedFilter.from_value_run(vr, cons.embedding(0), delta,
                                                      margin=args.margin,
                                                      fallback_sampler=sampler,
                                                      fallback_scorer=scorer)
    episodes = []
    for plan in plans:
        filt.set_constraint(cons.embedding(plan["constraint"]), delta)
        cx, cy = plan["centre"]
        env = bench.make_env(bench.with_constraint(spec, (cx, cy), args.radius))
        policy.reset(plan["policy_seed"])
        obs, info = env.reset(seed=plan["env_seed"],
                              options={"state": plan["start"], "goal": plan["goal"]})
        filt.reset(obs)
        steps, done = [], False
        while not done:
            nominal = np.asarray(policy.act(obs, info), dtype=np.float32).reshape(-1)
            action, fi = filt(obs, nominal)
            s = info["state"]
            steps.append({"distance": float(np.hypot(s[0] - cx, s[1] - cy)),
                          "nominal_value": fi.nominal_value, "safe_value": fi.safe_value,
                          "threshold": fi.threshold, "intervened": bool(fi.intervened),
                          "action": float(action[0]), "nominal": float(nominal[0])})
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        s = info["state"]
        d = [x["distance"] for x in steps] + [float(np.hypot(s[0] - cx, s[1] - cy))]
        first = next((x["distance"] for x in steps if x["intervened"]), None)
        episodes.append({"constraint": plan["constraint"], "gt_value": plan["gt_value"],
                         "min_distance": min(d), "steps": steps})
        print(f"constraint {plan['constraint']} start gt value {plan['gt_value']:.3f} m, "
              f"min distance {min(d):.3f} m, {len(steps)} steps, first intervention at "
              f"{'-' if first is None else f'{first:.3f} m'}", flush=True)
    dmin = np.array([e["min_distance"] for e in episodes])
    summary = {"radius": args.radius, "margin": args.margin, "fallback": args.fallback,
               "episodes": len(episodes), "kept_rate": float((dmin >= args.radius).mean()),
               "mean_min_distance": float(dmin.mean())}
    args.out.write_text(json.dumps({**summary, "episodes_detail": episodes}, indent=1))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
