"""Episodes that push the T past a run-time constraint (anysafe eq. 8 in closed loop, PushT).

`constraint_plans` gives every episode of `filters.evaluate_constraints` its start. Episode i
uses constraint k = i mod K at centre c. Its start is gym-pusht's start distribution (the
spec's ``init_*`` boxes), drawn by the env itself from the episode's env seed with the
constraint disc (c, `radius`) in place, so the T starts outside it; a start whose block
position lies within `radius` + `clearance` of c is drawn again (the env's generator goes on),
since the evaluation measures the block position's distance to c. The nominal (a task policy,
e.g. the diffusion policy of the keep-out demonstrations) then pushes the T to the goal; the
constraints are placed where such pushes pass, so the unfiltered nominal enters some of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from latentshield.benchmarks.pusht.spec import PushTSpec

__all__ = ["MAX_DRAWS", "constraint_plans"]

#: starts drawn per episode before giving up
MAX_DRAWS = 1000


def constraint_plans(bench: Any, spec: PushTSpec, centres: np.ndarray,
                     seeds: Sequence[tuple[int, int]],
                     *, radius: float, clearance: float = 0.0) -> list[dict[str, Any]]:
    """(`bench`: the benchmark, which calls this.) One plan per (env seed, policy seed) of
    `seeds` (see the module docstring): → {"constraint":
    k, "centre", "start" (the state (5,)), "options" (reset options: the start state and the
    constraint), "env_seed", "policy_seed", "draws" (starts drawn)}. `spec` must have a
    run-time constraint (``pusht-anysafe``)."""
    if spec.constraint is None:
        raise ValueError(f"{spec.name!r} has no run-time constraint to plan episodes around; "
                         "use a spec with one (pusht-anysafe)")
    plans = []
    for i, (env_seed, policy_seed) in enumerate(seeds):
        k = i % centres.shape[0]
        c = np.asarray(centres[k], dtype=np.float64)
        env = bench.make_env(bench.with_constraint(spec, c, radius), frames=False)
        try:
            for draw in range(MAX_DRAWS):
                _, info = env.reset(seed=env_seed if draw == 0 else None)
                start = np.asarray(info["state"], dtype=np.float64)
                if np.hypot(*(bench.position(spec, start) - c)) >= radius + clearance:
                    break
            else:
                raise ValueError(f"no start of {spec.name!r} keeps the block {radius} px from "
                                 f"the constraint at {c.tolist()} in {MAX_DRAWS} draws")
        finally:
            env.close()
        plans.append({"constraint": k, "centre": c.tolist(), "start": start.tolist(),
                      "options": {"state": start.tolist(), "constraint": c.tolist()},
                      "env_seed": int(env_seed), "policy_seed": int(policy_seed),
                      "draws": draw + 1})
    return plans
