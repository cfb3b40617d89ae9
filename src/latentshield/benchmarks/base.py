"""The one interface the rest of the library uses to talk to a benchmark.

Shapes: N states, D state dims, A action dims, S image side, P proprio dims.

A benchmark is a family of tasks over one simulator (the Dubins car: ``dubins-gap``,
``dubins-gap-workspace`` and ``dubins-anysafe`` share one `Benchmark`). Its **spec** is a
frozen, JSON-serialisable object that fixes one task: dynamics, time step, bounds, failure set,
goal and rendering; every method takes the spec it works on, so a caller holding a spec read
from a run record (``spec.to_dict()``) needs nothing else.

The vocabulary:

* a **state** is the privileged simulator state, float64 (..., D); its components are
  ``state_names``. The library never reads a state's components by position except through
  this interface (`position`, `states_at`).
* an **action** is normalised to [-1, 1]; ``action_scale(spec)`` (in ``action_units``) is what
  1.0 means physically.
* the **margin** ℓ(s) is the true signed distance to the failure set, negative in failure; a
  state *fails* where ℓ(s) < 0 (`failed`).
* an episode **terminates** where `in_bounds` is False (the robot left the workspace) or the goal
  is reached (`reached`); a spec without a goal has ``default_goal(spec) is None``.
* an **observation** is ``{"image": uint8 (S, S, 3), "proprio": float32 (P,)}``, what the
  environment returns; `render` and `proprio` build it from states, batched.

Two capabilities are optional: a privileged **demonstrator** (a policy that reads the true state
from ``info``) and a **ground-truth solver** of the reach-avoid value. A benchmark without them
raises `NotImplementedError` naming what is missing. `latentshield.benchmarks.get` returns the
`Benchmark` of a registered name; `latentshield.benchmarks.spec_from_dict` reads a recorded spec.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np


@runtime_checkable
class Benchmark(Protocol):
    """A family of tasks over one simulator, as the library's pipeline needs it."""

    #: names of the state's components, e.g. ("x", "y", "theta"), in order: D = len.
    state_names: tuple[str, ...]
    #: the indices of the state's components that are angles (they wrap at ±π).
    angle_dims: tuple[int, ...]
    #: names of the action's components and the physical unit of ``action_scale``.
    action_names: tuple[str, ...]
    action_units: str

    # ------------------------------------------------------------------ specs and envs
    def spec_from_dict(self, data: Mapping[str, Any]) -> Any:
        """The spec recorded by ``spec.to_dict()``; a dict of another format is a ValueError."""

    def make_env(self, spec: Any, *, render_mode: str | None = None,
                 frames: bool = True) -> gym.Env:
        """A fresh gymnasium env of `spec`. With ``frames=False`` its observations carry
        ``image=None`` (nothing is drawn, for fast collection; frames come from `render`)."""

    # ------------------------------------------------------------------ observations
    def render(self, spec: Any, states: np.ndarray, goals: np.ndarray | None = None,
               size: int | None = None) -> np.ndarray:
        """Images (N, S, S, 3) uint8 of states (N, D), as the env draws them; `goals` (N, 2)
        or None; `size` S defaults to the spec's image size."""

    def proprio(self, spec: Any, states: np.ndarray) -> np.ndarray:
        """The proprio (..., P) float32 the env observes at states (..., D)."""

    # ------------------------------------------------------------------ true dynamics
    def step(self, spec: Any, states: Any, actions: Any) -> Any:
        """The next states (..., D) from states (..., D) under normalised actions (..., A) (or
        (...,) for A = 1); numpy float64 or torch, as given."""

    def margin(self, spec: Any, states: Any) -> Any:
        """The true margin ℓ(s) (...,) of states (..., D): negative in failure."""

    def in_bounds(self, spec: Any, states: Any) -> Any:
        """(...,) bool: False where an episode ends because the robot left the workspace."""

    def default_goal(self, spec: Any) -> np.ndarray | None:
        """The goal (2,) drawn when no episode fixes one (the middle of the goal range), or None
        for a benchmark without a goal."""

    def reached(self, spec: Any, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(N,) bool: whether states (N, D) reach `goal` (2,)."""

    # ------------------------------------------------------------------ geometry
    def workspace(self, spec: Any) -> tuple[float, float]:
        """The square [lo, hi]² the robot's position stays in (metres)."""

    def position(self, spec: Any, states: np.ndarray) -> np.ndarray:
        """The planar position (..., 2) of the robot in states (..., D)."""

    def states_at(self, spec: Any, positions: np.ndarray,
                  heading: float | np.ndarray = 0.0) -> np.ndarray:
        """States (N, D) float64 with the robot at positions (N, 2) and its other components set
        from `heading` (rad; one for all, or (N,) one each), e.g. a slice of the state space for
        a value map."""

    def history(self, spec: Any, states: np.ndarray, length: int) -> np.ndarray:
        """(N, K, D): for states (N, D), K = `length` states one step apart under zero action
        leading into each state (the last is the state itself): the frames a world model sees
        before it is asked about a state it never visited."""

    def similarity_unit(self, spec: Any) -> float:
        """The length, in the units of `position`, that counts as 1 in the failure projector's
        similarity target max(1 − ‖Δp‖²/√2, −1) and its nominal δ (anysafe-paper §V-A, whose
        Dubins arena is 3 m wide and whose unit is the metre)."""

    def ood_start(self, spec: Any) -> dict[str, Any]:
        """Spec overrides under which episodes start anywhere in the state space rather than in
        the task's start box: the out-of-distribution starts of checkpoint rollouts
        (latent-cbf-paper §9.2) and of ``--ood`` evaluations."""

    def probe_targets(self, spec: Any, states: np.ndarray) -> dict[str, np.ndarray]:
        """What a world model's state probe regresses from its features, by name, each
        (...,) from states (..., D): the state's components, angles as cos and sin
        (continuous where the angle wraps). `worldmodels.evaluate` reports R² per name."""

    def action_scale(self, spec: Any) -> float:
        """What the normalised action 1.0 is, in ``action_units``."""

    def with_constraint(self, spec: Any, centre: tuple[float, float], radius: float) -> Any:
        """`spec` with its run-time constraint (a failure disc, not drawn) at `centre` (metres)
        of `radius`: the task a constraint-conditioned filter is evaluated on."""

    def constraint_radius(self, spec: Any) -> float:
        """The radius of the spec's run-time constraint disc (metres)."""

    def constraint_centre(self, spec: Any) -> tuple[float, float] | None:
        """The centre (metres) of the spec's run-time constraint disc, or None where the spec
        has none."""

    def failure_discs(self, spec: Any) -> tuple[tuple[float, float, float], ...]:
        """The discs (cx, cy, r) (metres) whose interiors make up the failure set, e.g. to draw
        it or to condition a similarity margin on each; () where the failure set holds none."""

    def constraint_plans(self, spec: Any, centres: np.ndarray, seeds: Any, *, radius: float,
                         **options: Any) -> list[dict[str, Any]]:
        """The episodes of a run-time constraint's closed loop (`filters.evaluate_constraints`):
        one per (env seed, policy seed) of `seeds`, episode i around constraint i mod K of
        `centres` (K, 2), its start outside the disc of `radius` (the largest evaluated) and
        placed so that the benchmark's nominal drives towards the constraint. Each plan holds
        at least ``constraint`` (k), ``centre``, ``options`` (the env's reset options),
        ``env_seed`` and ``policy_seed``; `options` are the benchmark's own (e.g. a
        ground-truth grid size)."""

    def draw_workspace(self, ax: Any, spec: Any) -> None:
        """Draw the workspace, failure set and goal region into matplotlib axes `ax`."""

    def draw_goal(self, ax: Any, spec: Any, goal: np.ndarray) -> None:
        """Draw one episode's goal (2,) into `ax`."""

    # ------------------------------------------------------------------ optional
    def demonstrator(self, spec: Any, **options: Any) -> Any:
        """A privileged policy (``needs_info = True``) that completes the task while staying
        safe; NotImplementedError where the benchmark has none."""

    def solve(self, spec: Any, **options: Any) -> Any:
        """The ground-truth reach-avoid value of `spec` (a value function with ``query(states)``);
        NotImplementedError where the benchmark has no solver."""

    def solve_hj(self, spec: Any, **options: Any) -> Any:
        """The continuous-time backward reachable tube of hj_reachability, a check of `solve`
        (the optional dependency ``latentshield[gt]``); NotImplementedError where there is
        none."""


def raw_probe_targets(states: Any) -> dict[str, Any]:
    """Probe targets of a state nothing is known about: its components, ``state_0`` …"""
    return {f"state_{i}": states[..., i] for i in range(states.shape[-1])}


def failed(benchmark: Benchmark, spec: Any, states: Any) -> Any:
    """(...,) bool: the states in the failure set, ℓ(s) < 0."""
    return benchmark.margin(spec, states) < 0


def missing(name: str, what: str) -> NotImplementedError:
    """The error of a benchmark `name` asked for an optional capability it lacks."""
    return NotImplementedError(
        f"benchmark {name!r} provides no {what}; register it with a Benchmark that implements "
        f"it: benchmarks.register(name, spec_fn=..., env_cls=..., benchmark=...)")


__all__ = ["Benchmark", "failed", "missing", "raw_probe_targets"]
