"""The image-based PushT keep-out gymnasium environment, on gym-pusht's physics.

Observation: ``{"image": (S, S, 3) uint8, "proprio": (2,) float32}``, the proprio the agent's
position mapped from the table [0, 512]² to [-1, 1]² (clipped there: the agent is kinematic and
may overshoot the table's edge a little). Action: (2,) in [-1, 1]², the target position of
gym-pusht's PD-controlled agent, ``256 · (a + 1)`` px; an action that is not finite or lies
outside [-1, 1] raises ``ValueError``, one that is not real numbers ``TypeError``, as the Dubins
env does; nothing is clipped silently. One step is gym-pusht's: 0.1 s, ten physics steps.

``info`` holds the privileged ``state`` (agent x, y, block x, y, block angle in [0, 2π): gym-pusht's
state observation), ``failure`` (the T overlaps the zone or the constraint), ``cost``
(``float(failure)``), ``margin`` (signed distance between the T and the nearest failure disc,
px, negative inside: `geometry.disc_margin`), ``goal_reached`` (the spec's success,
`success.reached`), ``coverage`` (of the goal T, gym-pusht's reward quantity),
``out_of_bounds`` (the block's position off the table; the walls keep it on), ``goal`` (the goal
T's position (x, y); its angle is the spec's), ``constraint`` (the episode's constraint centre,
or None) and ``failure_discs`` (the episode's discs (cx, cy, r): the zone, then the constraint).

Reset options (`PushTSafetyEnv.reset`): ``state`` (5 numbers) places agent and block exactly,
at rest; ``goal`` (x, y) moves the goal T (drawn there); ``constraint`` (x, y) moves the
run-time constraint for the episode (a spec with a constraint only; it is never drawn).
Without ``state`` the start is uniform over the spec's ``init_*`` boxes, drawn again while the
agent overlaps the T, the T crosses a wall (gym-pusht's own starts may: its block box reaches
within 100 px of the walls, the T 121 px from its position), the T is in failure or the task is
already done.

An episode terminates on success, or on failure with ``spec.terminate_on_failure``; it is
truncated after ``spec.max_steps`` steps (gym-pusht's 300 by default). Reward: +1 on success,
-1 on a step in failure, else 0 (the Dubins env's; ``info["coverage"]`` is gym-pusht's dense
quantity).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from latentshield.benchmarks.episode import BenchmarkEnv
from latentshield.benchmarks.inputs import normalised_action, reset_numbers, reset_options
from latentshield.benchmarks.pusht import geometry, sim
from latentshield.benchmarks.pusht.render import render_batch
from latentshield.benchmarks.pusht.spec import TABLE, PushTSpec
from latentshield.benchmarks.pusht.success import coverage, in_table, reached

#: The keys `PushTSafetyEnv.reset` accepts in ``options``.
RESET_OPTIONS = ("state", "goal", "constraint")
#: The inner faces of gym-pusht's walls (segments at 5 and 506 of radius 2), px.
WALLS = (7.0, 504.0)
#: Starts drawn before a reset gives up (the spec's boxes leave no valid start).
MAX_START_DRAWS = 1000


def proprio_of(states) -> np.ndarray:
    """The proprio (..., 2) float32 of states (..., 5): the agent's position in [-1, 1]²."""
    s = np.asarray(states, dtype=np.float64)
    return np.clip(s[..., :2] / (TABLE / 2) - 1.0, -1.0, 1.0).astype(np.float32)


class PushTSafetyEnv(BenchmarkEnv):
    """PushT with a keep-out disc seen through gym-pusht's top-down camera; see the module
    docstring for the contract."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, spec: PushTSpec, render_mode: str | None = None) -> None:
        if not isinstance(spec, PushTSpec):
            raise TypeError(f"spec must be a PushTSpec, got {type(spec).__name__}")
        self._setup(spec, render_mode, 2)
        self._sim = sim.gym_pusht_env(spec.damping)  # ImportError naming the extra
        self._state = sim.read_state(self._sim)
        self._goal = np.asarray(spec.goal[:2], dtype=np.float64)
        self._constraint = spec.constraint
        self._discs = spec.failure_discs

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode; ``options`` may give ``state``, ``goal`` or ``constraint`` (see
        the module docstring)."""
        super().reset(seed=seed)
        spec = self.spec_
        state, goal, constraint = reset_options(options, RESET_OPTIONS)
        self._goal = (np.asarray(spec.goal[:2], dtype=np.float64) if goal is None
                      else reset_numbers("goal", goal, 2, RESET_OPTIONS))
        if constraint is not None:
            if spec.constraint is None:
                raise ValueError(f"the reset option 'constraint' needs a benchmark with a "
                                 f"run-time constraint; {spec.name!r} has none")
            c = reset_numbers("constraint", constraint, 2, RESET_OPTIONS)
            self._constraint = (float(c[0]), float(c[1]))
        else:
            self._constraint = spec.constraint
        self._discs = spec.replace(constraint=self._constraint).failure_discs
        state = (self._draw_start() if state is None
                 else reset_numbers("state", state, 5, RESET_OPTIONS))
        self._sim.reset(seed=0)  # a fresh space (gym-pusht's own draw is replaced below)
        sim.place(self._sim, state)
        self._state = sim.read_state(self._sim)
        self._t = 0
        return self._observation(), self._info()

    # ------------------------------------------------------------------ helpers
    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    def failure_discs(self) -> tuple[tuple[float, float, float], ...]:
        """This episode's failure discs (cx, cy, r): the zone, then the constraint."""
        return self._discs

    def _draw_start(self) -> np.ndarray:
        spec, rng = self.spec_, self.np_random
        boxes = (spec.init_agent_x, spec.init_agent_y, spec.init_block_x, spec.init_block_y,
                 spec.init_block_angle)
        discs = self.failure_discs()
        for _ in range(MAX_START_DRAWS):
            s = np.array([rng.uniform(lo, hi) for lo, hi in boxes])
            clear = geometry.t_signed_distance(s, s[:2]) > geometry.AGENT_RADIUS + 1.0
            outline = geometry.t_polygon(s)
            inside = bool(np.all((outline >= WALLS[0]) & (outline <= WALLS[1])))
            if (clear and inside and geometry.disc_margin(s, discs) >= 0
                    and not reached(spec, s[None], self._goal)[0]):
                return s
        raise ValueError(f"no valid start in {MAX_START_DRAWS} draws from the init boxes of "
                         f"{spec.name!r} (the agent overlaps the T, the T a wall, a failure "
                         "disc or the goal)")

    def _validate_action(self, action) -> np.ndarray:
        return normalised_action(action, 2, "the agent's target, 256 · (a + 1) px")

    def _advance(self, action: np.ndarray) -> None:
        self._sim.step((action + 1.0) * (TABLE / 2))
        self._state = sim.read_state(self._sim)

    def _frame(self) -> np.ndarray:
        return render_batch(self.spec_, self._state[None], self._goal[None])[0]

    def _observation(self) -> dict[str, Any]:
        return {"image": self._frame(), "proprio": proprio_of(self._state)}

    def _info(self) -> dict[str, Any]:
        s = self._state
        m = float(geometry.disc_margin(s, self.failure_discs()))
        return {
            "state": s.copy(),
            "failure": bool(m < 0),
            "cost": float(m < 0),
            "margin": m,
            "goal_reached": bool(reached(self.spec_, s[None], self._goal)[0]),
            "coverage": float(coverage(self.spec_, s[None], self._goal)[0]),
            "out_of_bounds": not bool(in_table(s)),
            "goal": self._goal.copy(),
            "constraint": self._constraint,
            "failure_discs": self.failure_discs(),
        }


class FrameFreePushTSafetyEnv(PushTSafetyEnv):
    """A `PushTSafetyEnv` whose observations carry ``image=None`` (collection's fast path,
    which draws an episode's frames afterwards with `render_batch`)."""

    def _observation(self) -> dict[str, Any]:
        return {"image": None, "proprio": proprio_of(self._state)}
