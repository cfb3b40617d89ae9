"""An MPPI demonstrator for goal-reaching Dubins benchmarks (latent-cbf-paper §9.2).

Model predictive path integral control on the privileged state s = (x, y, θ): at every step,
K rollouts of the benchmark's own dynamics (`latentshield.benchmarks.dubins.dynamics.step`, batched
over K in numpy) perturb a warm-started nominal action sequence U (H,) with Gaussian noise, each
rollout's cost S_k is computed, and the nominal becomes the softmax-weighted mean
``Σ_k w_k u_k`` with ``w_k ∝ exp(−(S_k − min S) / λ)``. The first action is applied and the sequence
is shifted by one step.

Cost of a rollout (sums over its steps t = 1..H, stopping once it reaches the goal disc or leaves
the bounds, where the env would terminate)::

    goal_weight · ‖p_t − g‖ + effort_weight · u_t² + w_col · 1[ℓ(s_t) < δ_k]
    + bounds_weight · 1[s_t out of bounds]          (once, on the step it leaves)
    + terminal_weight · ‖p_H − g‖                  (if the goal was not reached)

The collision term is *stochastic*, so that demonstrations contain both safe and unsafe
trajectories (the paper's nominal data do): each episode draws a collision weight ``w_col``
uniformly from ``collision_weight`` and an obstacle offset δ uniformly from ``radius_offset``
(metres; δ > 0 inflates the obstacles, δ < 0 deflates them so that the car cuts through their
rims), and each rollout k adds its own jitter, δ_k = δ + N(0, ``rollout_radius_std``²). Because
the softmax favours the cheapest rollouts, per-rollout jitter makes the planner optimistic as
well as noisy.

Actions are normalised to [-1, 1] (1 = ``spec.max_turn_rate``), as the env expects. Everything
random in an episode is fixed by ``reset(seed)``.

This is the Dubins benchmark's demonstrator: outside `latentshield.benchmarks` it is built by
``benchmarks.get(spec).demonstrator(spec, config=..., action_space=..., seed=...)``.
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.spec import DubinsSpec, dubins_gap
from latentshield.config import POSITIVE_INT, Check, Config, checked, real
from latentshield.policies.base import check_unit_box, info_state

__all__ = ["DEMO_START", "MPPIConfig", "MPPIPolicy", "demo_overrides"]

#: The start distribution of the paper's MPPI demonstrations (latent-cbf-paper §9.2), as
#: `DubinsSpec` overrides: x ∈ [−1.5, −1], y ∈ [−1, 1], θ ∈ [−π/3, π/3]. (The goal, x = 1.3 with
#: y ~ U(−0.6, 0.6), is already the ``dubins-gap`` spec's.)
DEMO_START: Mapping[str, tuple[float, float]] = types.MappingProxyType({
    "init_x": (-1.5, -1.0),
    "init_y": (-1.0, 1.0),
    "init_theta": (-math.pi / 3, math.pi / 3),
})


def demo_overrides(**extra: Any) -> dict[str, Any]:
    """`DEMO_START` as a fresh dict of spec overrides, updated with `extra` (which wins)."""
    return {**DEMO_START, **extra}


_POSITIVE = real(0.0, low_open=True, as_float=True)
_NON_NEGATIVE = real(0.0, as_float=True)
#: a (low, high) range: its form, finiteness and order are checked in `_cross_check`, whose
#: messages the callers know ("must be finite with low ≤ high")
_RANGE = Check("a (low, high) pair of numbers", lambda value: value)


@dataclass(frozen=True)
class MPPIConfig(Config):
    """Settings of `MPPIPolicy`; see the module docstring for the cost.

    Units: distances in metres, actions normalised to [-1, 1], horizon in env steps.
    ``collision_weight`` and ``radius_offset`` are (low, high) ranges drawn per episode
    (low == high fixes the value).
    """

    samples: int = checked(256, POSITIVE_INT)
    horizon: int = checked(20, POSITIVE_INT)
    iterations: int = checked(1, POSITIVE_INT)
    noise_std: float = checked(0.6, _POSITIVE)
    temperature: float = checked(0.5, _POSITIVE)
    goal_weight: float = checked(1.0, _NON_NEGATIVE)
    terminal_weight: float = checked(5.0, _NON_NEGATIVE)
    effort_weight: float = checked(0.05, _NON_NEGATIVE)
    bounds_weight: float = checked(1000.0, _NON_NEGATIVE)
    collision_weight: tuple[float, float] = checked((2.0, 50.0), _RANGE)
    radius_offset: tuple[float, float] = checked((-0.12, 0.08), _RANGE)
    rollout_radius_std: float = checked(0.03, _NON_NEGATIVE)

    def _cross_check(self) -> None:
        if self.samples < 2:
            raise ValueError(f"MPPIConfig.samples must be at least 2, got {self.samples}")
        weight = _range("collision_weight", self.collision_weight)
        if weight[0] < 0:
            raise ValueError(f"MPPIConfig.collision_weight must be ≥ 0, got {weight}")
        object.__setattr__(self, "collision_weight", weight)
        object.__setattr__(self, "radius_offset", _range("radius_offset", self.radius_offset))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MPPIConfig:
        """Inverse of `to_dict`; unknown keys are errors ("unknown MPPIConfig field(s)")."""
        cls._refuse_unknown(data, "field")
        return cls(**data)


def _range(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"MPPIConfig.{name} must be a (low, high) pair of numbers, "
                         f"got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"MPPIConfig.{name} must be finite with low ≤ high, got {value!r}")
    return (lo, hi)


class MPPIPolicy:
    """MPPI on the privileged state of a goal-reaching Dubins benchmark.

    A `latentshield.policies.base.PrivilegedPolicy`: the collector calls ``act(obs, info)``
    with the env's ``info`` (``state`` and ``goal`` are read; ``margin`` is checked against the
    planner's own failure set so that a spec mismatch is an error, not silent nonsense).
    ``needs_observation`` is false: images are never looked at.

    `spec` is the benchmark the planner models (default: ``dubins-gap``); it must describe the
    env's dynamics, bounds, obstacles and goal radius. `action_space`, if given, must be the
    env's (1,) Box on [-1, 1].
    """

    name = "mppi"
    needs_observation = False
    needs_info = True
    default_env_overrides: Mapping[str, Any] = DEMO_START

    def __init__(self, config: MPPIConfig | None = None, *, spec: DubinsSpec | None = None,
                 action_space: Any = None, seed: int | None = None) -> None:
        config = MPPIConfig() if config is None else config
        if not isinstance(config, MPPIConfig):
            raise TypeError(f"config must be an MPPIConfig, got {type(config).__name__}")
        spec = dubins_gap() if spec is None else spec
        if not isinstance(spec, DubinsSpec):
            raise TypeError(f"spec must be a DubinsSpec, got {type(spec).__name__}")
        if not spec.has_goal:
            raise ValueError(f"MPPIPolicy needs a benchmark with a goal; {spec.name!r} has none")
        check_unit_box(action_space, 1, "MPPIPolicy")
        self.config, self.spec = config, spec
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None) -> None:
        """Start an episode: zero nominal sequence, fresh collision weight and offset."""
        cfg = self.config
        self._rng = np.random.default_rng(seed)
        self.collision_weight = float(self._rng.uniform(*cfg.collision_weight))
        self.radius_offset = float(self._rng.uniform(*cfg.radius_offset))
        self._nominal = np.zeros(cfg.horizon)

    @property
    def nominal(self) -> np.ndarray:
        """The current nominal action sequence (H,), normalised, a copy."""
        return self._nominal.copy()

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        raise TypeError("MPPIPolicy plans on the privileged state: call act(obs, info) with the "
                        "env's info (the collector does so for policies with needs_info = True)")

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> np.ndarray:
        """→ (1,) float32 action in [-1, 1] for the env's ``info`` (``state``, ``goal``)."""
        state = info_state(info)
        goal = info.get("goal")
        if goal is None:
            raise ValueError("MPPIPolicy needs info['goal']; this env has no goal")
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        if "margin" in info:
            m = float(dynamics.margin(self.spec, state))
            if not math.isclose(m, float(info["margin"]), rel_tol=1e-4, abs_tol=1e-4):
                raise ValueError(
                    f"the env's failure margin {float(info['margin']):.6g} differs from the "
                    f"planner's {m:.6g} at state {state.tolist()}: MPPIPolicy's spec "
                    f"({self.spec.name!r}) does not describe this env")
        return self.plan(state, goal)

    # ------------------------------------------------------------------ planning
    def plan(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """One MPPI update from `state` (3,) towards `goal` (2,); → first action (1,) float32.

        Updates and shifts the warm-started nominal sequence.
        """
        cfg = self.config
        for _ in range(cfg.iterations):
            self._nominal = self._update(state, goal, self._nominal)
        action = float(np.clip(self._nominal[0], -1.0, 1.0))
        self._nominal = np.concatenate([self._nominal[1:], self._nominal[-1:]])
        return np.array([action], dtype=np.float32)

    def _update(self, state: np.ndarray, goal: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        cfg, rng = self.config, self._rng
        k, h = cfg.samples, cfg.horizon
        noise = rng.normal(0.0, cfg.noise_std, (k, h))
        noise[0] = 0.0  # keep the nominal itself among the samples
        actions = np.clip(nominal[None] + noise, -1.0, 1.0)  # (K, H)
        offsets = self.radius_offset + cfg.rollout_radius_std * rng.standard_normal(k)
        costs = self.rollout_costs(state, goal, actions, offsets)
        weights = np.exp(-(costs - costs.min()) / cfg.temperature)
        weights /= weights.sum()
        return weights @ actions

    def rollout_costs(self, state: np.ndarray, goal: np.ndarray, actions: np.ndarray,
                      offsets: np.ndarray) -> np.ndarray:
        """Costs (K,) of action sequences `actions` (K, H) from `state` (3,).

        `offsets` (K,) are the per-rollout obstacle offsets δ_k (metres, > 0 inflates).
        """
        cfg, spec = self.config, self.spec
        k, h = actions.shape
        s = np.broadcast_to(state, (k, 3)).copy()
        cost = np.zeros(k)
        live = np.ones(k, dtype=bool)  # neither at the goal nor out of bounds yet
        dist = np.hypot(s[:, 0] - goal[0], s[:, 1] - goal[1])
        for t in range(h):
            u = actions[:, t]
            s = dynamics.step(spec, s, u)
            dist = np.hypot(s[:, 0] - goal[0], s[:, 1] - goal[1])
            hit = dynamics.margin(spec, s) < offsets
            out = ~dynamics.in_bounds(spec, s)
            step_cost = (cfg.goal_weight * dist + cfg.effort_weight * u * u
                         + self.collision_weight * hit + cfg.bounds_weight * out)
            cost += np.where(live, step_cost, 0.0)
            live &= ~(out | (dist <= spec.goal_radius))
        cost += np.where(live, cfg.terminal_weight * dist, 0.0)
        return cost
