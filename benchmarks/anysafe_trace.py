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
imagined steps); the default is π_safe, anysafe's. `--commit C`, `--rule nearest` and
`--hysteresis H` and `--switch backup` are `evaluate_constraint_filter`'s commit, rule,
hysteresis and switch.

Per step it also records the *room* (the ground truth's value at the true state for --radius,
solved on a --room-grid grid: how far beyond the radius the best driver can still pass the
centre; below 0 the breach can no longer be avoided) and the posterior's margin against the
calibrated boundary, ℓ_train(z_t) − (δ − δ_train) (above 0: the projector calls the current
frame outside the failure set of --radius). Each missed episode gets a "no_return" record: the
first step whose room is below 0, and the decision of the step before it, the one that drove
the car there (kept nominal or fallback, its score against τ, the posterior's margin, the
true distance and room).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.benchmarks.dubins.groundtruth import solve
from latentshield.demo.stages.training import calibrated_delta
from latentshield.filters.constraint_conditioned import ConstraintConditionedFilter
from latentshield.filters.evaluate_constraints import (
    FALLBACK_GRID,
    FALLBACKS,
    SWITCHES,
    dataset_constraints,
    episode_plans,
)
from latentshield.filters.least_restrictive import FALLBACK_RULES
from latentshield.filters.lookahead import BackupLookahead, HeldActionLookahead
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
    ap.add_argument("--commit", type=float, default=None)
    ap.add_argument("--rule", choices=FALLBACK_RULES, default="best")
    ap.add_argument("--hysteresis", type=float, default=None)
    ap.add_argument("--switch", choices=SWITCHES, default="value")
    ap.add_argument("--room-grid", type=int, default=101,
                    help="ground-truth points per axis for the room along the episode")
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
    held = HeldActionLookahead(vr.world_model, vr.margin.margin, vr.critic, vr.actor,
                               horizon=args.horizon)
    scorer = held if args.fallback == "lookahead" else None
    switch = (BackupLookahead(held, GridSampler(1, FALLBACK_GRID).grid)
              if args.switch == "backup" else None)
    filt = ConstraintConditionedFilter.from_value_run(vr, cons.embedding(0), delta,
                                                      margin=args.margin,
                                                      fallback_sampler=sampler,
                                                      fallback_scorer=scorer,
                                                      fallback_commit=args.commit,
                                                      fallback_rule=args.rule,
                                                      hysteresis=args.hysteresis,
                                                      scorer=switch)
    torch.set_num_threads(1)
    shift = delta - float(vr.delta)  # the calibrated boundary on ℓ_train
    truths: dict[int, object] = {}
    episodes = []
    for plan in plans:
        k = int(plan["constraint"])
        filt.set_constraint(cons.embedding(k), delta)
        cx, cy = plan["centre"]
        placed = bench.with_constraint(spec, (cx, cy), args.radius)
        if k not in truths:
            truths[k] = solve(placed, n=args.room_grid, gamma=1.0)
        env = bench.make_env(placed)
        policy.reset(plan["policy_seed"])
        obs, info = env.reset(seed=plan["env_seed"],
                              options={"state": plan["start"], "goal": plan["goal"]})
        filt.reset(obs)
        steps, done = [], False
        while not done:
            nominal = np.asarray(policy.act(obs, info), dtype=np.float32).reshape(-1)
            action, fi = filt(obs, nominal)
            s = info["state"]
            with torch.no_grad():
                feats = vr.world_model.features(filt.state)
                ell = float(vr.margin.margin(feats, filt.constraint.reshape(1, -1))[0])
            room = float(truths[k].query(torch.tensor(np.asarray(s, np.float32)[None, :3]))[0])
            steps.append({"distance": float(np.hypot(s[0] - cx, s[1] - cy)),
                          "room": room, "margin": ell - shift, "fallback": bool(fi.fallback),
                          "nominal_value": fi.nominal_value, "safe_value": fi.safe_value,
                          "threshold": fi.threshold, "intervened": bool(fi.intervened),
                          "action": float(action[0]), "nominal": float(nominal[0])})
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        s = info["state"]
        d = [x["distance"] for x in steps] + [float(np.hypot(s[0] - cx, s[1] - cy))]
        first = next((x["distance"] for x in steps if x["intervened"]), None)
        record = {"constraint": plan["constraint"], "gt_value": plan["gt_value"],
                  "min_distance": min(d), "steps": steps}
        if min(d) < args.radius:
            t = next((i for i, x in enumerate(steps) if x["room"] < 0), None)
            if t is not None:
                before = steps[t - 1] if t > 0 else None
                record["no_return"] = {
                    "step": t, "of": len(steps),
                    "interventions_before": sum(x["intervened"] for x in steps[:t]),
                    "by": ("start" if before is None else
                           "fallback" if before["intervened"] else "nominal"),
                    "decision": before}
        episodes.append(record)
        print(f"constraint {plan['constraint']} start gt value {plan['gt_value']:.3f} m, "
              f"min distance {min(d):.3f} m, {len(steps)} steps, first intervention at "
              f"{'-' if first is None else f'{first:.3f} m'}", flush=True)
    dmin = np.array([e["min_distance"] for e in episodes])
    summary = {"radius": args.radius, "margin": args.margin, "fallback": args.fallback,
               "episodes": len(episodes), "kept_rate": float((dmin >= args.radius).mean()),
               "mean_min_distance": float(dmin.mean()),
               "misses_by": {who: sum(1 for e in episodes if "no_return" in e
                                      and e["no_return"]["by"] == who)
                             for who in ("nominal", "fallback", "start")},
               "misses_without_no_return": sum(1 for e in episodes if e["min_distance"]
                                               < args.radius and "no_return" not in e)}
    args.out.write_text(json.dumps({**summary, "episodes_detail": episodes}, indent=1))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
