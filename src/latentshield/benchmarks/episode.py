"""How a benchmark env's step ends: gymnasium's reward, ``terminated`` and ``truncated`` from
the step's ``info``, the same rule for every benchmark (`benchmarks.base`: an episode
terminates where the robot left the workspace or reached the goal, or, with the spec's
``terminate_on_failure``, failed; it is truncated at the spec's ``max_steps``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["step_outcome"]


def step_outcome(info: Mapping[str, Any], steps: int, spec: Any) -> tuple[float, bool, bool]:
    """(reward, terminated, truncated) after `steps` steps of an episode of `spec`, from the
    step's ``info`` ("out_of_bounds", "goal_reached", "failure"). The reward is +1 on reaching
    the goal and −1 in failure."""
    terminated = bool(info["out_of_bounds"] or info["goal_reached"]
                      or (spec.terminate_on_failure and info["failure"]))
    truncated = (not terminated) and steps >= spec.max_steps
    reward = float(info["goal_reached"]) - float(info["failure"])
    return reward, terminated, truncated
