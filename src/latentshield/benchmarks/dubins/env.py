"""The image-based Dubins-car gymnasium environment.

Observation: ``{"image": (S, S, 3) uint8, "proprio": (2,) float32 = [cos θ, sin θ]}``.
Action: (1,) in [-1, 1], scaled by ``spec.max_turn_rate`` to rad/s. An action that is not finite
or lies outside [-1, 1] raises ``ValueError``, one that is not real numbers (text, bool, complex,
objects) ``TypeError``; nothing is clipped silently.

``info`` holds the privileged ``state`` (x, y, θ), ``failure`` (inside the failure set),
``cost`` (``float(failure)``, the per-step cost of safe-RL libraries such as Safety-Gymnasium),
``margin`` (signed distance to the failure set, negative inside), ``goal_reached``,
``out_of_bounds`` and ``goal`` (the goal point, or None).

Reset options (`DubinsEnv.reset`): ``state`` (x, y, θ) fixes the start; ``goal`` (x, y) sets the
episode's goal point on *any* benchmark; ``goal_y`` (a benchmark with a goal only) keeps the
spec's ``goal_x`` and fixes y. Without either, a benchmark with a goal (``spec.has_goal``) draws
y from ``spec.goal_y_range`` and one without has no goal.

The goal is reached when the car's position is within ``spec.goal_radius`` of it (the field's
default, 0.1 m, on ``dubins-anysafe``). The goal is drawn in the image only on benchmarks with a
goal: a goal given by option on a goal-free benchmark such as ``dubins-anysafe`` is privileged
(``info["goal"]``), never rendered, so its frames stay those its world models were trained on.

An episode terminates when the car leaves the bounds, reaches the goal (whenever there is one),
or, if ``spec.terminate_on_failure``, enters the failure set; it is truncated after
``spec.max_steps`` steps. Reward: +1 on reaching the goal, -1 on a step in failure, else 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.render import render_batch
from latentshield.benchmarks.dubins.spec import DubinsSpec
from latentshield.benchmarks.episode import BenchmarkEnv
from latentshield.benchmarks.inputs import normalised_action, reset_numbers, reset_options
from latentshield.config import real

#: The keys `DubinsEnv.reset` accepts in ``options``.
RESET_OPTIONS = ("state", "goal", "goal_y")


def proprio_of(states) -> np.ndarray:
    """The proprio (..., 2) float32 of states (..., 3): (cos θ, sin θ)."""
    theta = np.asarray(states, dtype=np.float64)[..., 2]
    return np.stack([np.cos(theta), np.sin(theta)], -1).astype(np.float32)


class DubinsEnv(BenchmarkEnv):
    """A Dubins car seen through a top-down camera; see the module docstring for the contract."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec: DubinsSpec, render_mode: str | None = None) -> None:
        self._setup(spec, render_mode, 1)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / spec.dt)}
        self._state = np.zeros(3)
        self._goal: np.ndarray | None = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. ``options`` may give ``state`` (x, y, θ), ``goal`` (x, y) (any
        benchmark; not drawn on one without a goal) or ``goal_y`` (benchmarks with a goal); see
        the module docstring."""
        super().reset(seed=seed)
        spec = self.spec_
        rng = self.np_random
        state, goal, goal_y = reset_options(options, RESET_OPTIONS)
        if goal is not None:
            if goal_y is not None:
                raise ValueError("give the reset option 'goal' (x, y) or 'goal_y', not both")
            goal = reset_numbers("goal", goal, 2, RESET_OPTIONS, " (x, y)")
        if goal_y is not None:
            if not spec.has_goal:
                raise ValueError(f"the reset option 'goal_y' needs a benchmark with a goal; "
                                 f"{spec.name!r} has none: give 'goal' (x, y) instead")
            goal_y = real(as_float=True)("the reset option 'goal_y'", goal_y)
        if state is None:
            state = np.array([rng.uniform(lo, hi)
                              for lo, hi in (spec.init_x, spec.init_y, spec.init_theta)])
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (3,) or not np.all(np.isfinite(state)):
            raise ValueError(f"reset state must be 3 finite numbers (x, y, θ), got {state!r}")
        self._state = state.copy()
        self._state[2] = dynamics.wrap_angle(state[2])
        if goal is not None:
            self._goal = goal
        elif spec.has_goal:
            gy = rng.uniform(*spec.goal_y_range) if goal_y is None else goal_y
            self._goal = np.array([spec.goal_x, gy])
        else:
            self._goal = None
        self._t = 0
        return self._observation(), self._info()

    # ------------------------------------------------------------------ helpers
    @property
    def goal(self) -> np.ndarray | None:
        return None if self._goal is None else self._goal.copy()

    def _validate_action(self, action) -> np.ndarray:
        return normalised_action(action, 1, f"1.0 = {self.spec_.max_turn_rate} rad/s")

    def _advance(self, action: np.ndarray) -> None:
        self._state = dynamics.step(self.spec_, self._state, action[0])

    def _frame(self) -> np.ndarray | None:
        return self._observation()["image"]

    def _observation(self) -> dict[str, np.ndarray]:
        # Only benchmarks with a goal draw it (see the module docstring).
        goals = None if self._goal is None or not self.spec_.has_goal else self._goal[None]
        image = render_batch(self.spec_, self._state[None], goals)[0]
        return {"image": image, "proprio": proprio_of(self._state)}

    def _info(self) -> dict[str, Any]:
        spec = self.spec_
        m = float(dynamics.margin(spec, self._state))
        goal_reached = self._goal is not None and bool(
            np.hypot(*(self._state[:2] - self._goal)) <= spec.goal_radius)
        return {
            "state": self._state.copy(),
            "failure": bool(m < 0),
            "cost": float(m < 0),
            "margin": m,
            "goal_reached": goal_reached,
            "out_of_bounds": not bool(dynamics.in_bounds(spec, self._state)),
            "goal": None if self._goal is None else self._goal.copy(),
        }


class FrameFreeDubinsEnv(DubinsEnv):
    """A `DubinsEnv` whose observations carry ``image=None``: it never renders (the fast path of
    collection, which renders an episode's frames afterwards in one `render_batch`)."""

    def _observation(self) -> dict[str, Any]:
        return {"image": None, "proprio": proprio_of(self._state)}
