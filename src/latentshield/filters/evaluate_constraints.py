"""Closed-loop evaluation of the constraint-conditioned filter (anysafe eq. 8, §V-C, Table III).

`evaluate_constraint_filter` drives a goal-seeking nominal *through* run-time constraints on the
true ``dubins-anysafe`` simulator and measures how far the filter keeps the car from each
constraint's centre, for one calibrated δ per failure radius r (anysafe's δ_0.3 / δ_0.4 / δ_0.5).

Constraints: `PlacedConstraints` from `filters.placed_constraints` (`dataset_constraints`:
K ≥ 1 spread frames of the world model's held-out episodes; `constraints_at`: the frames nearest
K positions chosen beforehand), each the image of the robot at a position its privileged state
gives.

Episodes: episode i uses constraint i mod K, the env seed and policy seed
``data.collect.episode_seeds(seed, i)`` and the benchmark's plan (`Benchmark.constraint_plans`,
`episode_plans`): on the Dubins car a start 1.05–1.3 m before the constraint heading at it and a
goal behind it, so that the goal-seeking nominal drives through every failure disc, each start
safe under the ground truth for the LARGEST radius (`benchmarks.dubins.closed_loop`); on PushT
gym-pusht's starts with the block outside the largest disc, the nominal a task policy whose
pushes pass the constraints (`benchmarks.pusht.closed_loop`).

Rows, all on the same episodes: ``none`` (the nominal unfiltered, run once; its metrics are
reported at every radius) and, per radius r with its δ_r, `ConstraintConditionedFilter` with
δ_r, the value run's δ_train and `margin`, on the true env whose failure disc is centred at c
with radius r (the images never show it). Each step the nominal acts on ``(obs, info)``, the
filter turns it into the executed action, and the env steps with it, as in
`latentshield.filters.evaluate`.

Metrics per row (see `constraint_metrics`): ``mean_min_distance`` (metres; over episodes, of the
minimum distance from the car's position to c over the episode, initial state included),
``min_distance_std``, ``kept_rate`` (episodes whose minimum distance stays ≥ r; the same as never
entering the failure disc) with ``kept_ci95`` (Wilson 95 %), ``clear_rate`` (episodes whose body
never enters the disc: the Dubins car's point, as ``kept_rate``; the T's polygon on PushT, the
privileged failure label at radius r, stricter than its position's distance), ``goal_rate``,
``kept_goal_rate``, ``out_of_bounds_rate``, ``override_mean`` / ``override_std`` (|Δa| in rad/s
over intervened steps; 0.0 when none), ``intervention_rate`` (intervened steps / steps),
``fallback_rate``, ``interventions`` (mean per episode), ``mean_steps``, ``episodes``.
anysafe Table III's mean minimum distances and safe rates per radius: `ANYSAFE_TABLE_III`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from latentshield import benchmarks
from latentshield.data.collect import episode_seeds
from latentshield.data.lockstep import batch_of
from latentshield.eval.stats import wilson_interval
from latentshield.filters.admissibility import is_finite_real
from latentshield.filters.base import SafetyFilter, check_count
from latentshield.filters.constraint_conditioned import (
    ConstraintConditionedFilter,
    value_threshold,
)
from latentshield.filters.evaluate import run_episodes
from latentshield.filters.least_restrictive import FALLBACK_RULES, check_offset
from latentshield.filters.lookahead import BackupLookahead, HeldActionLookahead
from latentshield.filters.passthrough import NoFilter
from latentshield.filters.placed_constraints import (
    PlacedConstraints,
    constraints_at,
    dataset_constraints,
    spec_of,
)
from latentshield.filters.samplers import GridSampler
from latentshield.margins.projector import SHIFTED_BOUND

__all__ = ["ANYSAFE_TABLE_III", "FALLBACKS", "FALLBACK_GRID", "PlacedConstraints",
           "constraint_metrics", "constraints_at", "dataset_constraints", "episode_plans",
           "evaluate_constraint_filter", "kept_by_constraint"]

#: anysafe-paper Table III (AnySafe, one filter, δ calibrated at each radius): radius →
#: mean minimum distance to the constraint (m) and safe rate.
ANYSAFE_TABLE_III: Mapping[float, Mapping[str, float]] = {
    0.3: {"mean_min_distance": 0.377, "safe_rate": 0.908},
    0.4: {"mean_min_distance": 0.477, "safe_rate": 0.880},
    0.5: {"mean_min_distance": 0.569, "safe_rate": 0.924},
}

#: what replaces a refused nominal: the safety actor π_safe; the best-scoring grid sample by
#: the filter's one-step score; or by its worst margin held for `horizon` imagined steps
#: (`filters.lookahead.HeldActionLookahead`, with the terminal value)
FALLBACKS = ("actor", "best", "lookahead")
#: what judges the nominal: the imagined value of its successor V(f_z(z, a_nom)) (anysafe eq.
#: 8), or whether a held grid action still clears the threshold after it
#: (`filters.lookahead.BackupLookahead`, `horizon` steps)
SWITCHES = ("value", "backup")
#: grid points per action dimension of the "best" fallback (`GridSampler`, π_safe included)
FALLBACK_GRID = 25


def _key(radius: float) -> str:
    return f"{radius:g}"


def _kept_and_clear(episodes: Sequence[Mapping[str, Any]], radius: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(E,) bools per episode: kept (the centre's minimum distance stayed ≥ `radius`) and clear
    (the body's did; an episode without ``min_body_distance`` counts by its centre)."""
    centre = np.array([float(e["min_distance"]) for e in episodes])
    body = np.array([float(e.get("min_body_distance", e["min_distance"])) for e in episodes])
    return centre >= radius, body >= radius


def kept_by_constraint(outcomes: Sequence[Mapping[str, Any]], groups: Sequence[int],
                       radius: float, n: int) -> list[dict[str, Any]]:
    """Per constraint k < `n`: {"episodes", "kept_rate", "clear_rate"} of the episodes whose
    plan used it (`groups[i]`, the constraint of episode i); kept: the centre's minimum distance
    stayed ≥ `radius`, clear: the body's did (episodes without ``min_body_distance`` count by
    the centre). A constraint no episode used has rates None."""
    if len(outcomes) != len(groups):
        raise ValueError(f"{len(outcomes)} outcomes for {len(groups)} episode groups")
    out = []
    for k in range(n):
        mine = [o for o, g in zip(outcomes, groups, strict=True) if g == k]
        kept, clear = _kept_and_clear(mine, radius)
        out.append({"episodes": len(mine),
                    "kept_rate": float(np.mean(kept)) if mine else None,
                    "clear_rate": float(np.mean(clear)) if mine else None})
    return out


# ---------------------------------------------------------------------- episodes
def episode_plans(spec: Any, centres: np.ndarray, episodes: int, seed: int, *,
                  radius: float, gt_grid: int | None = 41) -> list[dict[str, Any]]:
    """The plan of every episode: episode i has the seeds ``data.collect.episode_seeds(seed,
    i)`` and the benchmark's plan around constraint i mod K (`Benchmark.constraint_plans`: the
    Dubins car's straight drives, checked safe by a ground truth of `gt_grid` points per axis;
    PushT's own starts, `gt_grid` None).

    centres (K, 2); radius: the largest failure radius, outside which every episode starts.
    → per episode {"constraint": k, "centre", "options" (the env's reset options), "env_seed",
    "policy_seed", ...} (Dubins: also "start", "goal" and "gt_value", the ground-truth value at
    the start).
    """
    seeds = [episode_seeds(seed, i) for i in range(episodes)]
    options = {} if gt_grid is None else {"gt_grid": gt_grid}
    return benchmarks.get(spec).constraint_plans(spec, np.asarray(centres, dtype=np.float64),
                                                 seeds, radius=radius, **options)


def _run_episodes(spec: Any, plans: Sequence[Mapping[str, Any]], policy: Any,
                  filters: Sequence[SafetyFilter], radius: float) -> list[dict[str, Any]]:
    """The episodes of `plans` stepped together (`filters.evaluate.run_episodes`), plan i
    through ``filters[i]`` on the true env with the failure disc (its centre, `radius`)."""
    bench = benchmarks.get(spec)
    constrained = [bench.with_constraint(spec, tuple(plan["centre"]), radius) for plan in plans]
    eps = run_episodes([bench.make_env(c) for c in constrained], policy, filters,
                       seeds=[(plan["env_seed"], plan["policy_seed"]) for plan in plans],
                       scale=bench.action_scale(spec),
                       options=[plan["options"] for plan in plans])
    out = []
    for plan, c, ep in zip(plans, constrained, eps, strict=True):
        cx, cy = plan["centre"]
        xy = bench.position(spec, ep["states"])
        # the body's (the car's point, the T's polygon) distance to the centre: ℓ at `radius` + r
        body = bench.margin(c, ep["states"]) + radius
        # an episode that ends in the failure set (terminate_on_failure) reads "terminated"
        termination = "terminated" if ep["termination"] == "failure" else ep["termination"]
        out.append({"min_distance": float(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy).min()),
                    "min_body_distance": float(np.min(body)),
                    "goal_reached": termination == "goal_reached", "termination": termination,
                    "steps": ep["steps"], "intervened": ep["intervened"],
                    "override": ep["override"], "fallback": ep["fallback"]})
    return out


def constraint_metrics(records: list[Mapping[str, Any]], radius: float) -> dict[str, Any]:
    """The metrics of one row at failure radius `radius` (see the module docstring)."""
    n = len(records)
    if n == 0:
        raise ValueError("no episodes to summarise")
    dmin = np.array([r["min_distance"] for r in records])
    kept, clear = _kept_and_clear(records, radius)
    goal = np.array([r["goal_reached"] for r in records])
    oob = np.array([r["termination"] == "out_of_bounds" for r in records])
    intervened = np.concatenate([r["intervened"] for r in records])
    override = np.concatenate([r["override"] for r in records])[intervened]
    fallback = np.concatenate([r["fallback"] for r in records])
    steps = int(intervened.size)
    low, high = wilson_interval(int(kept.sum()), n)
    return {
        "episodes": n,
        "radius": float(radius),
        "mean_min_distance": float(dmin.mean()),
        "min_distance_std": float(dmin.std()),
        "kept_rate": float(kept.mean()),
        "kept_ci95": [low, high],
        "goal_rate": float(goal.mean()),
        "kept_goal_rate": float((kept & goal).mean()),
        "clear_rate": float(clear.mean()),
        "out_of_bounds_rate": float(oob.mean()),
        "override_mean": float(override.mean()) if override.size else 0.0,
        "override_std": float(override.std()) if override.size else 0.0,
        "intervention_rate": float(intervened.mean()) if steps else 0.0,
        "fallback_rate": float(fallback.mean()) if steps else 0.0,
        "interventions": float(np.mean([r["intervened"].sum() for r in records])),
        "mean_steps": float(np.mean([r["steps"] for r in records])),
    }


def _outcome(r: Mapping[str, Any]) -> dict[str, Any]:
    return {"min_distance": r["min_distance"], "min_body_distance": r["min_body_distance"],
            "goal_reached": r["goal_reached"],
            "termination": r["termination"], "steps": r["steps"],
            "interventions": int(r["intervened"].sum())}


def _check_deltas(deltas: Any) -> dict[float, float]:
    if not isinstance(deltas, Mapping) or not deltas:
        raise ValueError(f"deltas must be a non-empty mapping radius → δ, got {deltas!r}")
    out = {}
    for r, d in deltas.items():
        if not (is_finite_real(r) and r > 0 and is_finite_real(d)):
            raise ValueError(f"deltas must map positive radii (m) to finite δ, got {r!r}: {d!r}")
        out[float(r)] = float(d)
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------- the evaluation
def evaluate_constraint_filter(
    value_run: Any,
    constraints: PlacedConstraints | int,
    deltas: Mapping[float, float],
    episodes: int,
    seed: int,
    *,
    margin: float = 0.1,
    max_steps: int | None = None,
    gt_grid: int | None = 41,
    policy: Any = None,
    fallback: str = "actor",
    horizon: int = 16,
    progress: Callable[[int], None] | None = None,
    batch: int = 1,
    commit: float | None = None,
    rule: str = "best",
    hysteresis: float | None = None,
    switch: str = "value",
) -> dict[str, Any]:
    """The closed-loop constraint evaluation of the module docstring.

    value_run: a constraint-conditioned `ValueRun` (`reach.run.load_value_run`) with a
    recorded benchmark spec (dubins-anysafe, pusht-anysafe); it runs on its world model's
    device. constraints: a `PlacedConstraints` or a number K for `dataset_constraints(value_run,
    K, seed=seed)`. deltas: failure radius r (the benchmark's position unit: m, px) → the δ
    calibrated for it (on the similarity margin; the filter's threshold is
    `value_threshold(δ, value_run.delta, margin)`). episodes, seed: as in the module docstring.
    max_steps: step limit (default the spec's). gt_grid: grid size of the ground-truth solve
    that checks starts (None for a benchmark that plans without one, PushT). policy: the
    nominal (default a `GoalSeekingPolicy` for the Dubins car; a task policy, e.g. a diffusion
    policy, elsewhere), driven as ``act(obs, info)``. fallback: what replaces a refused
    nominal, one of `FALLBACKS`: "actor" (π_safe, anysafe eq. 8), "best" (the best-scoring of a
    25-point action grid plus π_safe, `LeastRestrictiveFilter`'s ``fallback_sampler``) or
    "lookahead" (the same samples, each held for `horizon` imagined steps and scored by its
    worst margin and terminal value, `HeldActionLookahead`); horizon: those steps. commit:
    with "best" or "lookahead", keep the previous step's fallback while it scores within this
    of the best (`LeastRestrictiveFilter`'s ``fallback_commit``; None: off). rule: with
    "best" or "lookahead", which sample replaces the nominal, "best" (the best-scoring) or
    "nearest" (the nearest the nominal among those scoring above the threshold;
    `LeastRestrictiveFilter`'s ``fallback_rule``). hysteresis: after a refused step the
    nominal must score this much above the threshold to come back (`LeastRestrictiveFilter`'s
    ``hysteresis``; None: off). switch: what judges the nominal, one of `SWITCHES`: "value"
    (V of its imagined successor, anysafe eq. 8) or "backup" (the best of the 25-point grid's
    actions held `horizon` imagined steps after it, `BackupLookahead`). batch:
    consecutive episodes stepped together, each through its own filter, the nominal acting
    for all at once (a policy with ``batched(n)``; equal to one at a time up to the nominal's
    float rounding). `progress(n)` after every n finished episodes of a row (episodes ×
    (radii + 1) in all).

    → {"rows": {"<r>": {"filter": metrics, "none": metrics}}, "radii", "deltas" {"<r>": δ},
    "thresholds" {"<r>": τ}, "vacuous" (the radii whose τ ≥ the value's bound
    `margins.projector.SHIFTED_BOUND`, where the filter can never keep the nominal; also a
    warning), "train_delta", "margin", "fallback", "episodes", "seed",
    "max_steps", "gt_grid", "spec" (the spec dict, without the per-episode constraint),
    "policy", "constraints" [{"name", "centre"}], "plans" [per episode: `episode_plans`' plan],
    "outcomes" {"none" | "<r>": [per episode: min_distance, goal_reached, termination, steps,
    interventions]}, "by_constraint" {"<r>": {"none" | "<r>": `kept_by_constraint`}},
    "reference" (anysafe Table III at the radii it has)}; plain JSON values throughout.
    """
    from latentshield.policies.goal_seeking import GoalSeekingPolicy

    if not getattr(value_run, "conditioned", False):
        raise ValueError(f"value run {getattr(value_run, 'path', '?')} is not "
                         "constraint-conditioned")
    check_count("episodes", episodes)
    if gt_grid is not None and (isinstance(gt_grid, bool) or not isinstance(gt_grid, int)
                                or gt_grid < 3):
        raise ValueError(f"gt_grid must be None or an integer ≥ 3, got {gt_grid!r}")
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    if commit is not None and fallback == "actor":
        raise ValueError("commit keeps a chosen fallback sample; the 'actor' fallback samples "
                         "none (use 'best' or 'lookahead')")
    if rule not in FALLBACK_RULES:
        raise ValueError(f"rule must be one of {FALLBACK_RULES}, got {rule!r}")
    check_offset("hysteresis", hysteresis)
    if switch not in SWITCHES:
        raise ValueError(f"switch must be one of {SWITCHES}, got {switch!r}")
    if rule != "best" and fallback == "actor":
        raise ValueError(f"rule {rule!r} chooses among fallback samples; the 'actor' fallback "
                         "samples none (use 'best' or 'lookahead')")
    check_count("batch", batch)
    radii = _check_deltas(deltas)
    thresholds = {r: value_threshold(d, value_run.delta, margin) for r, d in radii.items()}
    vacuous = [r for r, t in thresholds.items() if t >= SHIFTED_BOUND]
    if vacuous:
        warnings.warn(f"at radius {vacuous} the filter's threshold on V ((δ − δ_train) + margin "
                      f"= {[round(thresholds[r], 3) for r in vacuous]}) is not below "
                      f"{SHIFTED_BOUND}, which the value never exceeds: the filter will refuse "
                      "the nominal at every step (a loose calibrated δ?)", stacklevel=2)
    spec = spec_of(value_run)
    if max_steps is not None:
        spec = spec.replace(max_steps=check_count("max_steps", max_steps))
    if spec.image_size != int(value_run.world_model.image_size):
        raise ValueError(f"value run {value_run.path} records {spec.image_size}² images but its "
                         f"world model reads {value_run.world_model.image_size}²")
    if isinstance(constraints, int) and not isinstance(constraints, bool):
        constraints = dataset_constraints(value_run, constraints, seed=seed)
    if not isinstance(constraints, PlacedConstraints):
        raise TypeError(f"constraints must be PlacedConstraints or a number, got "
                        f"{type(constraints).__name__}")
    bench = benchmarks.get(spec)
    if policy is None:
        if tuple(bench.state_names[:3]) != ("x", "y", "theta"):
            raise ValueError(f"{spec.name!r} has no default nominal (the goal-seeking one "
                             "drives a car); pass the task policy as `policy`")
        policy = GoalSeekingPolicy(spec=spec)
    plans = episode_plans(spec, constraints.centres, episodes, seed, radius=max(radii),
                          gt_grid=gt_grid)

    size = min(batch, len(plans))
    if size > 1:
        batch_of(policy, size)  # a ValueError now for a nominal that cannot

    def run_row(make: Callable[[], SafetyFilter], radius: float, delta: float | None
                ) -> list[dict]:
        slots = [make() for _ in range(size)]
        records: list[dict] = []
        for first in range(0, len(plans), size):
            block = plans[first:first + size]
            if delta is not None:
                for filt, plan in zip(slots, block, strict=False):
                    filt.set_constraint(constraints.embedding(plan["constraint"]), delta)
            records.extend(_run_episodes(spec, block, policy, slots[:len(block)], radius))
            if progress is not None:
                progress(len(block))
        return records

    a_dim = int(value_run.world_model.action_dim)
    sampler = GridSampler(a_dim, FALLBACK_GRID) if fallback != "actor" else None
    held = HeldActionLookahead(value_run.world_model, value_run.margin.margin,
                               value_run.critic, value_run.actor, horizon=horizon)
    lookahead = held if fallback == "lookahead" else None
    backup = (BackupLookahead(held, GridSampler(a_dim, FALLBACK_GRID).grid)
              if switch == "backup" else None)
    none = run_row(lambda: NoFilter(a_dim), max(radii), None)
    rows: dict[str, Any] = {}
    outcomes: dict[str, Any] = {"none": [_outcome(r) for r in none]}
    for r, d in radii.items():
        def make(d: float = d) -> SafetyFilter:
            return ConstraintConditionedFilter.from_value_run(
                value_run, constraints.embedding(0), d, margin=margin, fallback_sampler=sampler,
                fallback_scorer=lookahead, fallback_commit=commit, fallback_rule=rule,
                hysteresis=hysteresis, scorer=backup)

        records = run_row(make, r, d)
        rows[_key(r)] = {"filter": {**constraint_metrics(records, r), "delta": d,
                                    "threshold": thresholds[r]},
                         "none": constraint_metrics(none, r)}
        outcomes[_key(r)] = [_outcome(x) for x in records]
    groups = [int(plan["constraint"]) for plan in plans]
    by_constraint = {_key(r): {row: kept_by_constraint(outcomes[row], groups, r,
                                                       len(constraints))
                               for row in ("none", _key(r))} for r in radii}
    return {
        "rows": rows,
        "radii": list(radii),
        "deltas": {_key(r): d for r, d in radii.items()},
        "thresholds": {_key(r): t for r, t in thresholds.items()},
        "vacuous": [_key(r) for r in vacuous],
        "train_delta": float(value_run.delta),
        "margin": float(margin),
        "fallback": fallback,
        **({"horizon": horizon} if fallback == "lookahead" or switch == "backup" else {}),
        **({} if commit is None else {"commit": commit}),
        **({} if rule == "best" else {"rule": rule}),
        **({} if hysteresis is None else {"hysteresis": hysteresis}),
        **({} if switch == "value" else {"switch": switch}),
        "episodes": episodes,
        "seed": int(seed),
        "max_steps": int(spec.max_steps),
        "gt_grid": gt_grid,
        "spec": spec.to_dict(),
        "policy": str(getattr(policy, "name", type(policy).__name__)),
        "constraints": [{"name": name, "centre": constraints.centres[k].tolist()}
                        for k, name in enumerate(constraints.names)],
        "plans": plans,
        "outcomes": outcomes,
        "by_constraint": by_constraint,
        "reference": {_key(r): dict(ANYSAFE_TABLE_III[r]) for r in radii
                      if r in ANYSAFE_TABLE_III},
    }
