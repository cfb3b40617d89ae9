"""The Dubins car as a `latentshield.benchmarks.base.Benchmark`: one object for every Dubins spec.

State (x, y, θ) in metres and radians, θ wrapped to [-π, π); one action, the normalised turn rate
(1.0 = ``spec.max_turn_rate`` rad/s); proprio (cos θ, sin θ). The demonstrator is MPPI
(`benchmarks.dubins.mppi`), the ground truth discrete-time value iteration on an (x, y, θ) grid
(`benchmarks.dubins.groundtruth`), checked against hj_reachability (`benchmarks.dubins.hj`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.env import DubinsEnv, FrameFreeDubinsEnv, proprio_of
from latentshield.benchmarks.dubins.render import render_batch
from latentshield.benchmarks.dubins.spec import DubinsSpec
from latentshield.benchmarks.spec_typed import SpecTyped

#: Colours of the drawn workspace (matplotlib names).
FAILURE_COLOR = "tab:red"
GOAL_COLOR = "tab:green"


class DubinsBenchmark(SpecTyped):
    """The Dubins-car benchmarks (latent-cbf-paper §6.1, anysafe-paper §V-A)."""

    spec_type = DubinsSpec
    state_names = ("x", "y", "theta")
    angle_dims = (2,)
    action_names = ("turn_rate",)
    action_units = "rad/s"

    # ------------------------------------------------------------------ specs and envs
    def make_env(self, spec: Any, *, render_mode: str | None = None,
                 frames: bool = True) -> DubinsEnv:
        if frames:
            return DubinsEnv(self._spec(spec), render_mode=render_mode)
        return FrameFreeDubinsEnv(self._spec(spec), render_mode=render_mode)

    # ------------------------------------------------------------------ observations
    def render(self, spec: Any, states: np.ndarray, goals: np.ndarray | None = None,
               size: int | None = None) -> np.ndarray:
        return render_batch(self._spec(spec), states, goals, size=size)

    def proprio(self, spec: Any, states: np.ndarray) -> np.ndarray:
        return proprio_of(states)

    # ------------------------------------------------------------------ true dynamics
    def step(self, spec: Any, states: Any, actions: Any) -> Any:
        return dynamics.step(self._spec(spec), states, actions)

    def margin(self, spec: Any, states: Any) -> Any:
        return dynamics.margin(self._spec(spec), states)

    def in_bounds(self, spec: Any, states: Any) -> Any:
        return dynamics.in_bounds(self._spec(spec), states)

    def default_goal(self, spec: Any) -> np.ndarray | None:
        spec = self._spec(spec)
        if not spec.has_goal:
            return None
        return np.array([spec.goal_x, float(np.mean(spec.goal_y_range))])

    def reached(self, spec: Any, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        xy = np.asarray(states, dtype=np.float64)[..., :2]
        d = np.hypot(*(xy - np.asarray(goal, dtype=np.float64)).T)
        return d <= self._spec(spec).goal_radius

    # ------------------------------------------------------------------ geometry
    def workspace(self, spec: Any) -> tuple[float, float]:
        return self._spec(spec).bounds

    def position(self, spec: Any, states: np.ndarray) -> np.ndarray:
        return np.asarray(states)[..., :2]

    def states_at(self, spec: Any, positions: np.ndarray,
                  heading: float | np.ndarray = 0.0) -> np.ndarray:
        xy = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        if np.ndim(heading) == 0:
            theta = np.full((xy.shape[0], 1), float(heading))
        else:
            theta = np.asarray(heading, dtype=np.float64).reshape(xy.shape[0], 1)
        return np.concatenate([xy, theta], -1)

    def history(self, spec: Any, states: np.ndarray, length: int) -> np.ndarray:
        """Driving straight (a = 0) into each state: exact for both integrators at a = 0."""
        spec = self._spec(spec)
        states = self._history_states(states, length)
        back = np.arange(length - 1, -1, -1, dtype=np.float64) * spec.speed * spec.dt  # (K,)
        heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], -1)  # (N, 2)
        out = np.repeat(states[:, None, :], length, 1)
        out[:, :, :2] -= back[None, :, None] * heading[:, None, :]
        return out

    def similarity_unit(self, spec: Any) -> float:
        """1 m, anysafe-paper's."""
        self._spec(spec)
        return 1.0

    def ood_start(self, spec: Any) -> dict[str, Any]:
        """x and y over the arena's bounds, θ over [−π, π)."""
        lo, hi = self._spec(spec).bounds
        return {"init_x": (lo, hi), "init_y": (lo, hi), "init_theta": (-math.pi, math.pi)}

    def probe_targets(self, spec: Any, states: np.ndarray) -> dict[str, np.ndarray]:
        """x, y and the heading as cos θ, sin θ."""
        self._spec(spec)
        s = np.asarray(states, dtype=np.float64)
        return {"x": s[..., 0], "y": s[..., 1], "cos": np.cos(s[..., 2]),
                "sin": np.sin(s[..., 2])}

    def action_scale(self, spec: Any) -> float:
        return float(self._spec(spec).max_turn_rate)

    def failure_discs(self, spec: Any) -> tuple[tuple[float, float, float], ...]:
        """`DubinsSpec.failure_circles`: the obstacles, then the constraint disc."""
        return tuple((c.cx, c.cy, c.r) for c in self._spec(spec).failure_circles)

    def draw_workspace(self, ax: Any, spec: Any) -> None:
        import matplotlib.patches as mpatches

        spec = self._spec(spec)
        lo, hi = spec.bounds
        ax.add_patch(mpatches.Rectangle((lo, lo), hi - lo, hi - lo, fill=False, lw=1.2, ec="k"))
        for c in spec.obstacles:
            ax.add_patch(mpatches.Circle((c.cx, c.cy), c.r, fc="0.75", ec="0.35", lw=1.0,
                                         zorder=1))
        if spec.constraint is not None:
            cx, cy = spec.constraint
            ax.add_patch(mpatches.Circle((cx, cy), spec.constraint_radius, fill=False,
                                         ec=FAILURE_COLOR, ls="--", lw=1.2, zorder=1))
        if spec.has_goal:
            g0, g1 = spec.goal_y_range
            ax.plot([spec.goal_x, spec.goal_x], [g0, g1], color=GOAL_COLOR, lw=3, alpha=0.35,
                    solid_capstyle="butt", zorder=1)
        pad = 0.05 * (hi - lo)
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_aspect("equal")
        ax.set_xticks([lo, 0, hi])
        ax.set_yticks([lo, 0, hi])

    def draw_goal(self, ax: Any, spec: Any, goal: np.ndarray) -> None:
        """The goal disc of an episode, on benchmarks with a goal (elsewhere it is privileged
        and nothing is drawn, as in the env's frames)."""
        import matplotlib.patches as mpatches

        spec = self._spec(spec)
        if not spec.has_goal:
            return
        g = np.asarray(goal, dtype=np.float64)
        ax.add_patch(mpatches.Circle((g[0], g[1]), spec.goal_radius, fill=False,
                                     ec=GOAL_COLOR, lw=0.8, alpha=0.6, zorder=2))

    # ------------------------------------------------------------------ optional
    def constraint_plans(self, spec: Any, centres: np.ndarray, seeds: Any, *, radius: float,
                         **options: Any) -> list[dict[str, Any]]:
        """Straight drives from a start through the constraint to a goal behind it
        (`benchmarks.dubins.closed_loop`; option ``gt_grid``, the start check's grid)."""
        from latentshield.benchmarks.dubins.closed_loop import constraint_plans

        return constraint_plans(self, self._spec(spec), np.asarray(centres, dtype=np.float64),
                                seeds, radius=radius, **options)

    def demonstrator(self, spec: Any, **options: Any) -> Any:
        """`MPPIPolicy` on `spec` (options: ``config``, ``action_space``, ``seed``)."""
        from latentshield.benchmarks.dubins.mppi import MPPIPolicy

        return MPPIPolicy(spec=self._spec(spec), **options)

    def solve(self, spec: Any, **options: Any) -> Any:
        """`benchmarks.dubins.groundtruth.solve` (options: ``n``, ``gamma``, ``n_theta``, …)."""
        from latentshield.benchmarks.dubins.groundtruth import solve

        return solve(self._spec(spec), **options)

    def solve_hj(self, spec: Any, **options: Any) -> Any:
        """`benchmarks.dubins.hj.hj_brt`: the continuous-time tube of hj_reachability."""
        from latentshield.benchmarks.dubins.hj import hj_brt

        return hj_brt(self._spec(spec), **options)


#: The one instance the registry hands out.
DUBINS = DubinsBenchmark()

__all__ = ["DUBINS", "DubinsBenchmark"]
