"""How a benchmark env's step ends: gymnasium's reward, ``terminated`` and ``truncated`` from
the step's ``info``, the same rule for every benchmark (`benchmarks.base`: an episode
terminates where the robot left the workspace or reached the goal, or, with the spec's
``terminate_on_failure``, failed; it is truncated at the spec's ``max_steps``), and
`BenchmarkEnv`, the gymnasium ``step`` and ``render`` every benchmark env shares."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["BenchmarkEnv", "step_outcome"]


def step_outcome(info: Mapping[str, Any], steps: int, spec: Any) -> tuple[float, bool, bool]:
    """(reward, terminated, truncated) after `steps` steps of an episode of `spec`, from the
    step's ``info`` ("out_of_bounds", "goal_reached", "failure"). The reward is +1 on reaching
    the goal and −1 in failure."""
    terminated = bool(info["out_of_bounds"] or info["goal_reached"]
                      or (spec.terminate_on_failure and info["failure"]))
    truncated = (not terminated) and steps >= spec.max_steps
    reward = float(info["goal_reached"]) - float(info["failure"])
    return reward, terminated, truncated


class BenchmarkEnv(gym.Env):
    """What every benchmark env shares: gymnasium's ``step`` and ``render``, and `state`.

    `step` checks the action (``_validate_action``), moves the privileged state by it
    (``_advance``), counts the step in ``_t`` and ends it by `step_outcome` on ``_info()``,
    returning ``_observation()`` with it; `render` is ``_frame()`` in ``"rgb_array"`` mode, None
    otherwise; `state` is a copy of the privileged state ``_state``. A subclass sets ``spec_``,
    ``render_mode``, ``_t`` and the spaces with `_setup`, holds ``_state`` and defines those
    hooks.
    """

    def _setup(self, spec: Any, render_mode: str | None, action_dim: int) -> None:
        """Hold `spec` and `render_mode` (None or ``"rgb_array"``, else a `ValueError`), start
        ``_t`` at 0 and build the spaces: image (S, S, 3) uint8, S the spec's ``image_size``;
        proprio (2,) and action (`action_dim`,) in [-1, 1], float32."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.spec_, self.render_mode = spec, render_mode
        s = spec.image_size
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (s, s, 3), np.uint8),
            "proprio": spaces.Box(-1.0, 1.0, (2,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self._t = 0

    @property
    def state(self) -> np.ndarray:
        """The privileged state (the benchmark's, as its ``info["state"]``), a copy."""
        return self._state.copy()

    def step(self, action):
        self._advance(self._validate_action(action))
        self._t += 1
        info = self._info()
        reward, terminated, truncated = step_outcome(info, self._t, self.spec_)
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._frame()
