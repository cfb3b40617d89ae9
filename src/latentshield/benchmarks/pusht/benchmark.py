"""PushT with a keep-out disc as a `latentshield.benchmarks.base.Benchmark`.

State (agent x, agent y, block x, block y, block angle), px of gym-pusht's 512 × 512 table and
rad; two actions, the agent's target (x, y) normalised to [-1, 1] (1.0 = 256 px from the table's
centre); proprio the agent's position in [-1, 1]². The margin and the failure labels are exact
geometry on states (`geometry`, numpy, batched; no simulator), frames and envs need gym-pusht
(``latentshield[pusht]``, imported lazily).

What the pipeline reads as *the* position of a state (`position`, `states_at`, the plots'
paths, the constraint's distance) is the **block's**: failure and the goal are about the T, and
the agent's own position is the proprio. `states_at` puts the block at given positions and
angle with the agent resting against the middle of the bar's outer edge, where it pushes from.

Contact dynamics rule out three members: `step` (a state holds no velocities and the next state
comes from gym-pusht's solver, not a formula; step the env), `solve` and `solve_hj` (no grid
reach-avoid solver over a 5-D contact system). They raise `NotImplementedError` saying so;
`demonstrator` is the scripted pusher (`benchmarks.pusht.demonstrator`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from latentshield.benchmarks.pusht import geometry
from latentshield.benchmarks.pusht.env import FrameFreePushTSafetyEnv, PushTSafetyEnv, proprio_of
from latentshield.benchmarks.pusht.render import render_batch
from latentshield.benchmarks.pusht.spec import TABLE, PushTSpec
from latentshield.benchmarks.pusht.success import in_table, reached
from latentshield.benchmarks.spec_typed import SpecTyped

#: Colours of the drawn workspace (matplotlib names).
FAILURE_COLOR = "tab:red"
GOAL_COLOR = "tab:green"


def _no_contact_model(what: str) -> NotImplementedError:
    return NotImplementedError(
        f"the PushT benchmarks have no {what}: the block moves by contact with the agent "
        "(gym-pusht's pymunk solver), a state (agent x, y, block x, y, θ) carries no velocities, "
        "and no grid solver covers the 5-D contact system; step the env instead "
        "(benchmarks.make(name)), and use a benchmark with true dynamics (dubins-*) for "
        "ground truth, eval-value and oracle filter rows")


class PushTBenchmark(SpecTyped):
    """``pusht-keepout`` and ``pusht-anysafe``: one object for every `PushTSpec`."""

    spec_type = PushTSpec
    state_names = ("agent_x", "agent_y", "block_x", "block_y", "block_angle")
    angle_dims = (4,)
    action_names = ("target_x", "target_y")
    action_units = "px"

    # ------------------------------------------------------------------ specs and envs
    def make_env(self, spec: Any, *, render_mode: str | None = None,
                 frames: bool = True) -> PushTSafetyEnv:
        cls = PushTSafetyEnv if frames else FrameFreePushTSafetyEnv
        return cls(self._spec(spec), render_mode=render_mode)

    # ------------------------------------------------------------------ observations
    def render(self, spec: Any, states: np.ndarray, goals: np.ndarray | None = None,
               size: int | None = None) -> np.ndarray:
        return render_batch(self._spec(spec), states, goals, size=size)

    def proprio(self, spec: Any, states: np.ndarray) -> np.ndarray:
        self._spec(spec)
        return proprio_of(states)

    # ------------------------------------------------------------------ true dynamics
    def step(self, spec: Any, states: Any, actions: Any) -> Any:
        raise _no_contact_model("true dynamics on states (Benchmark.step)")

    def margin(self, spec: Any, states: Any) -> np.ndarray:
        """The signed distance (...,) between the T and the nearest failure disc, px
        (`geometry.disc_margin`: minus the T's depth into the disc where they overlap); +inf
        for a spec without one."""
        return geometry.disc_margin(states, self._spec(spec).failure_discs)

    def in_bounds(self, spec: Any, states: Any) -> np.ndarray:
        self._spec(spec)
        return in_table(states)

    def default_goal(self, spec: Any) -> np.ndarray:
        """The goal T's position (x, y) (its angle is ``spec.goal[2]``)."""
        return np.array(self._spec(spec).goal[:2], dtype=np.float64)

    def reached(self, spec: Any, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return reached(self._spec(spec), states, goal)

    # ------------------------------------------------------------------ geometry
    def workspace(self, spec: Any) -> tuple[float, float]:
        """The table, [0, 512]² px."""
        self._spec(spec)
        return (0.0, TABLE)

    def position(self, spec: Any, states: np.ndarray) -> np.ndarray:
        """The block's position (..., 2) (see the module docstring)."""
        return np.asarray(states)[..., 2:4]

    def states_at(self, spec: Any, positions: np.ndarray,
                  heading: float | np.ndarray = 0.0) -> np.ndarray:
        """States (N, 5): the block at positions (N, 2) with angle `heading`, the agent resting
        against the middle of the bar's outer edge (``AGENT_RADIUS`` px out from the block's
        position, away from the stem)."""
        xy = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        theta = np.broadcast_to(np.asarray(heading, dtype=np.float64).reshape(-1),
                                (xy.shape[0],)).copy()
        out = np.empty((xy.shape[0], 5))
        out[:, 2:4], out[:, 4] = xy, theta
        # the bar's outward normal is R(θ)(0, −1) = (sin θ, −cos θ)
        out[:, 0] = xy[:, 0] + geometry.AGENT_RADIUS * np.sin(theta)
        out[:, 1] = xy[:, 1] - geometry.AGENT_RADIUS * np.cos(theta)
        return out

    def history(self, spec: Any, states: np.ndarray, length: int) -> np.ndarray:
        """Each state repeated (N, K, 5): at rest, the agent holding its position (the action
        that targets it, `proprio`) leaves agent and block where they are."""
        states = self._history_states(states, length)
        return np.repeat(states[:, None, :], length, 1)

    def similarity_unit(self, spec: Any) -> float:
        """512 / 3 px: the table spans 3 units, as the Dubins arena spans 3 m (a smaller unit
        makes most pairs' target −1, which no set of cosines can match; docs/pusht.md)."""
        self._spec(spec)
        return TABLE / 3

    def ood_start(self, spec: Any) -> dict[str, Any]:
        """The agent anywhere on the table (20 px from its edges), the block's position over
        [70, 442]² px (the T stays clear of the walls) at any angle."""
        self._spec(spec)
        return {"init_agent_x": (20.0, TABLE - 20), "init_agent_y": (20.0, TABLE - 20),
                "init_block_x": (70.0, TABLE - 70), "init_block_y": (70.0, TABLE - 70),
                "init_block_angle": (-math.pi, math.pi)}

    def probe_targets(self, spec: Any, states: np.ndarray) -> dict[str, np.ndarray]:
        """The agent's and the block's positions (px) and the block's angle as cos, sin."""
        self._spec(spec)
        s = np.asarray(states, dtype=np.float64)
        return {"agent_x": s[..., 0], "agent_y": s[..., 1], "block_x": s[..., 2],
                "block_y": s[..., 3], "block_cos": np.cos(s[..., 4]),
                "block_sin": np.sin(s[..., 4])}

    def action_scale(self, spec: Any) -> float:
        """256 px: the agent's target moves that far from the table's centre per unit."""
        self._spec(spec)
        return TABLE / 2

    def failure_discs(self, spec: Any) -> tuple[tuple[float, float, float], ...]:
        """`PushTSpec.failure_discs`: the drawn zone, then the constraint."""
        return self._spec(spec).failure_discs

    def draw_workspace(self, ax: Any, spec: Any) -> None:
        """The table, the zone (filled) or constraint (dashed) and the goal T, y pointing down
        as in the frames."""
        import matplotlib.patches as mpatches

        spec = self._spec(spec)
        ax.add_patch(mpatches.Rectangle((0, 0), TABLE, TABLE, fill=False, lw=1.2, ec="k"))
        if spec.zone is not None:
            ax.add_patch(mpatches.Circle(spec.zone, spec.zone_radius, fc=FAILURE_COLOR,
                                         alpha=0.35, ec=FAILURE_COLOR, lw=1.0, zorder=1))
        if spec.constraint is not None:
            ax.add_patch(mpatches.Circle(spec.constraint, spec.constraint_radius, fill=False,
                                         ec=FAILURE_COLOR, ls="--", lw=1.2, zorder=1))
        self.draw_goal(ax, spec, self.default_goal(spec))
        pad = 0.05 * TABLE
        ax.set_xlim(-pad, TABLE + pad)
        ax.set_ylim(TABLE + pad, -pad)
        ax.set_aspect("equal")
        ax.set_xticks([0, TABLE / 2, TABLE])
        ax.set_yticks([0, TABLE / 2, TABLE])

    def draw_goal(self, ax: Any, spec: Any, goal: np.ndarray) -> None:
        """The goal T's outline at `goal` (2,), and the position tolerance disc under
        ``success="position"``."""
        import matplotlib.patches as mpatches

        spec = self._spec(spec)
        g = np.asarray(goal, dtype=np.float64).reshape(2)
        outline = geometry.t_polygon(np.array([0.0, 0.0, g[0], g[1], spec.goal[2]]))
        ax.add_patch(mpatches.Polygon(outline, closed=True, fill=False, ec=GOAL_COLOR, lw=1.0,
                                      alpha=0.8, zorder=2))
        if spec.success == "position":
            ax.add_patch(mpatches.Circle(g, spec.goal_tolerance, fill=False, ec=GOAL_COLOR,
                                         lw=0.8, alpha=0.6, zorder=2))

    # ------------------------------------------------------------------ optional
    def constraint_plans(self, spec: Any, centres: np.ndarray, seeds: Any, *, radius: float,
                         **options: Any) -> list[dict[str, Any]]:
        """gym-pusht's starts with the block outside the constraint
        (`benchmarks.pusht.closed_loop`; option ``clearance``, px beyond `radius`)."""
        from latentshield.benchmarks.pusht.closed_loop import constraint_plans

        return constraint_plans(self, self._spec(spec), np.asarray(centres, dtype=np.float64),
                                seeds, radius=radius, **options)

    def demonstrator(self, spec: Any, **options: Any) -> Any:
        """`PushTDemonstrator` on `spec` (options: ``config``, ``action_space``, ``seed``)."""
        from latentshield.benchmarks.pusht.demonstrator import PushTDemonstrator

        return PushTDemonstrator(spec=self._spec(spec), **options)

    def solve(self, spec: Any, **options: Any) -> Any:
        raise _no_contact_model("ground-truth reach-avoid solver (Benchmark.solve)")

    def solve_hj(self, spec: Any, **options: Any) -> Any:
        raise _no_contact_model("hj_reachability tube (Benchmark.solve_hj)")


#: The one instance the registry hands out.
PUSHT = PushTBenchmark()

__all__ = ["PUSHT", "PushTBenchmark"]
