"""Episodes that drive the Dubins car through a run-time constraint (anysafe eq. 8 in closed loop).

`constraint_plans` gives every episode of `filters.evaluate_constraints` its start and goal.
For episode i with constraint centre c and a generator seeded with its env seed: a direction
φ, a lateral offset o ~ U(−0.1, 0.1) m, a start distance d_s ~ U(1.05, 1.3) m and a goal
distance d_g ~ U(0.7, 0.9) m; with u = (cos φ, sin φ) and n ⊥ u,

    start = (c − d_s u + o n, θ = φ),    goal = c + d_g u + o n,

so the straight line start → goal passes |o| ≤ 0.1 m from c and a goal-seeking nominal drives
through every failure disc (r ≥ 0.3). A draw is kept when start and goal lie at least 0.1 m
inside the arena and the start is safe under the ground truth for the largest radius
(`groundtruth.solve` of the spec with the constraint c of that radius, undiscounted, one solve
per constraint) has value > 0 at the start. Draws are made in batches until one is kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from latentshield.benchmarks.dubins.groundtruth import solve
from latentshield.benchmarks.dubins.spec import DubinsSpec

__all__ = ["GOAL_DISTANCE", "INSET", "LATERAL", "START_DISTANCE", "constraint_plans"]

# Episode geometry (metres), see the module docstring.
LATERAL = 0.1
START_DISTANCE = (1.05, 1.3)
GOAL_DISTANCE = (0.7, 0.9)
INSET = 0.1
_BATCH = 256
_MAX_BATCHES = 64


def constraint_plans(bench: Any, spec: DubinsSpec, centres: np.ndarray,
                     seeds: Sequence[tuple[int, int]],
                     *, radius: float, gt_grid: int = 41) -> list[dict[str, Any]]:
    """(`bench`: the benchmark, which calls this.) One plan per (env seed, policy seed) of
    `seeds`: episode i uses constraint i mod K of
    `centres` (K, 2). → {"constraint": k, "centre", "start" (x, y, θ), "goal" (x, y),
    "options" (the env's reset options: start state and goal), "env_seed", "policy_seed",
    "gt_value" (the ground-truth value at the start, metres)}."""
    lo, hi = bench.workspace(spec)
    gts: dict[int, Any] = {}
    plans = []
    for i, (env_seed, policy_seed) in enumerate(seeds):
        k = i % centres.shape[0]
        c = centres[k]
        if k not in gts:
            gts[k] = solve(bench.with_constraint(spec, c, radius), n=gt_grid, gamma=1.0)
        rng = np.random.default_rng(env_seed)
        for _ in range(_MAX_BATCHES):
            phi = rng.uniform(-math.pi, math.pi, _BATCH)
            off = rng.uniform(-LATERAL, LATERAL, _BATCH)
            d_s = rng.uniform(*START_DISTANCE, _BATCH)
            d_g = rng.uniform(*GOAL_DISTANCE, _BATCH)
            u = np.stack([np.cos(phi), np.sin(phi)], -1)
            nrm = np.stack([-u[:, 1], u[:, 0]], -1)
            start = c - d_s[:, None] * u + off[:, None] * nrm
            goal = c + d_g[:, None] * u + off[:, None] * nrm
            ok = np.all((start >= lo + INSET) & (start <= hi - INSET)
                        & (goal >= lo + INSET) & (goal <= hi - INSET), axis=1)
            states = np.concatenate([start, phi[:, None]], -1)
            value = gts[k].query(torch.from_numpy(states).float()).numpy()
            ok &= value > 0
            if ok.any():
                j = int(np.argmax(ok))
                break
        else:
            raise ValueError(f"no start and goal fit around the constraint at {c.tolist()} "
                             f"(radius {radius}); place constraints farther from the edge")
        plans.append({"constraint": k, "centre": c.tolist(), "start": states[j].tolist(),
                      "goal": goal[j].tolist(),
                      "options": {"state": states[j].tolist(), "goal": goal[j].tolist()},
                      "env_seed": env_seed, "policy_seed": policy_seed,
                      "gt_value": float(value[j])})
    return plans
