"""A goal-seeking nominal controller: proportional control of the heading towards the goal.

A `latentshield.policies.base.PrivilegedPolicy` for the Dubins benchmarks. From the env's
``info`` it reads the state s = (x, y, θ) and the goal g = (g_x, g_y) of the same step, and turns
towards the goal's bearing β = atan2(g_y − y, g_x − x) in proportion to the heading error::

    a = clip(k · wrap(β − θ) / ω_max, −1, 1)

with k the gain (rad/s of turn rate per radian of heading error), wrap to [−π, π) and ω_max the
benchmark's action scale (``benchmarks.get(spec).action_scale(spec)``, the Dubins
``max_turn_rate`` in rad/s), so that a is the env's normalised action (1 = ω_max). It is
deterministic: ``reset(seed)`` does nothing, and it never looks at images.

It drives straight at the goal, through whatever lies on the way: on ``dubins-anysafe`` (no goal
of its own, give one with ``env.reset(options={"goal": (x, y)})``) it is the nominal policy that a
constraint-conditioned safety filter has to steer around the run-time constraint
(`latentshield.filters.evaluate_constraints`).
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from latentshield.config import real
from latentshield.policies.base import check_unit_box, info_state

__all__ = ["GoalSeekingPolicy", "goal_seeking_action"]

#: ``max_turn_rate`` of ``dubins-anysafe`` (rad/s), the default scale of the normalised action.
ANYSAFE_MAX_TURN_RATE = 1.25


def goal_seeking_action(state, goal, *, gain: float, max_turn_rate: float) -> np.ndarray:
    """clip(k · wrap(β − θ) / ω_max, −1, 1): state (..., 3), goal (..., 2) → action (...,).

    β = atan2(g_y − y, g_x − x) is the goal's bearing from the car; see the module docstring.
    """
    s = np.asarray(state, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    bearing = np.arctan2(g[..., 1] - s[..., 1], g[..., 0] - s[..., 0])
    error = (bearing - s[..., 2] + math.pi) % (2 * math.pi) - math.pi  # wrap to [-π, π)
    return np.clip(gain * error / max_turn_rate, -1.0, 1.0)


_positive = real(0.0, low_open=True, as_float=True)


class GoalSeekingPolicy:
    """Proportional heading control towards ``info["goal"]`` (see the module docstring).

    gain: k, rad/s of turn rate per radian of heading error (default 2: full turn from a
    0.625 rad error on ``dubins-anysafe``). `spec`: the benchmark, for its action scale ω_max
    (`Benchmark.action_scale`; default: `max_turn_rate`, itself defaulting to dubins-anysafe's
    1.25 rad/s); give one or the other, not both. `action_space`, if given, must be the env's
    (1,) Box on [-1, 1].
    """

    name = "goal_seeking"
    needs_observation = False
    needs_info = True
    default_env_overrides: Mapping[str, Any] = types.MappingProxyType({})

    def __init__(self, gain: float = 2.0, *, spec: Any = None,
                 max_turn_rate: float | None = None, action_space: Any = None,
                 seed: int | None = None) -> None:
        if spec is not None and max_turn_rate is not None:
            raise ValueError("give spec or max_turn_rate, not both")
        if spec is not None:
            from latentshield import benchmarks

            max_turn_rate = benchmarks.get(spec).action_scale(spec)
        self.gain = _positive("gain", gain)
        self.max_turn_rate = _positive(
            "max_turn_rate", ANYSAFE_MAX_TURN_RATE if max_turn_rate is None else max_turn_rate)
        check_unit_box(action_space, 1, "GoalSeekingPolicy")
        self.reset(seed)

    def reset(self, seed: int | None) -> None:
        """Start an episode (nothing is random)."""

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        raise TypeError("GoalSeekingPolicy steers on the privileged state and goal: call "
                        "act(obs, info) with the env's info (collectors and evaluations do so "
                        "for policies with needs_info = True)")

    def batched(self, n: int) -> _GoalSeekingBatch:
        """`n` episodes of this policy stepped together (`latentshield.data.lockstep`); each
        slot's action is exactly the one `act` gives it alone."""
        return _GoalSeekingBatch(self, n)

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> np.ndarray:
        """→ (1,) float32 action in [-1, 1] from ``info["state"]`` and ``info["goal"]``."""
        state = info_state(info)
        goal = info.get("goal")
        if goal is None:
            raise ValueError("GoalSeekingPolicy needs a goal in info['goal']; on a benchmark "
                             "without one give it at reset: env.reset(options={'goal': (x, y)})")
        goal = np.asarray(goal, dtype=np.float64).reshape(-1)
        if goal.shape != (2,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"info['goal'] must be 2 finite numbers, got {info['goal']!r}")
        a = goal_seeking_action(state, goal, gain=self.gain, max_turn_rate=self.max_turn_rate)
        return np.asarray(a, dtype=np.float32).reshape(1)


class _GoalSeekingBatch:
    """A `latentshield.data.lockstep.BatchPolicy` of `n` goal-seeking episodes (nothing is
    random or batched: each slot's action is `GoalSeekingPolicy.act` of its info)."""

    def __init__(self, policy: GoalSeekingPolicy, n: int) -> None:
        self.policy, self.n, self.name = policy, int(n), policy.name

    def reset(self, seeds: Sequence[int]) -> None:
        if len(seeds) != self.n:
            raise ValueError(f"a batch of {self.n} episodes takes {self.n} seeds, got "
                             f"{len(seeds)}")

    def act(self, obs: Sequence[Mapping[str, Any]], slots: Sequence[int],
            infos: Sequence[Mapping[str, Any]] | None = None) -> np.ndarray:
        if infos is None or len(infos) != len(slots):
            raise ValueError("GoalSeekingPolicy steers on the env's info: give one info per "
                             "slot")
        return np.stack([self.policy.act(o, i) for o, i in zip(obs, infos, strict=True)])
