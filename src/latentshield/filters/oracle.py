"""Oracle filters: the library's filter classes, scored with the ground truth at the true state.

An oracle row answers "what would this filter scheme do with an exact value function?", so a
latent filter can be measured against the bound of its own scheme. It runs the *same* classes
(`LeastRestrictiveFilter`, `SampledCBFFilter`), sampler and α as the latent rows, but swaps the
world model, critic and safety actor for their ground-truth counterparts:

* `TrueStateModel` — a `WorldModel` whose latent state *is* the simulator's state s (D =
  ``len(bench.state_names)``, (x, y, θ) on the Dubins car): it reads ``obs["state"]`` (the
  evaluation adds ``info["state"]`` to the observation of a filter whose ``needs_state`` is
  true) and imagines with the benchmark's own dynamics f (`Benchmark.step`);
* `GroundTruthCritic` — with V the grid value function of `latentshield.groundtruth.solve`
  (same γ, dt and integrator as the benchmark), read by multilinear interpolation, θ periodic::

      Q(s, a) = (1 − γ)·ℓ(s) + γ·min{ℓ(s), V(f(s, a))}

  which is the discounted avoid backup the critic learns (latent-cbf-paper eq. 4);
* `GroundTruthActor` — π_safe(s) = argmax over an even grid of actions of Q(s, a) (one action
  dimension).

Everything goes through the spec's `Benchmark` (``benchmarks.get(spec)``). ℓ is the benchmark's
signed distance (`Benchmark.margin`) in **metres**, so an oracle row's ε is in
metres too, while a learned margin lies in [−1, 1]: the two ε are comparable only through the
margin's scale (on dubins-gap the GP margin is ≈ 0.15 in the 0.3 m gap, where ℓ = 0.15 m).
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.filters.base import check_count
from latentshield.worldmodels.base import LatentState

__all__ = ["GroundTruthActor", "GroundTruthCritic", "TrueStateModel", "check_oracle_spec",
           "oracle_filters", "oracle_rows", "solve_oracle"]

#: spec fields the ground-truth value depends on (the rest — image size, step limit, start box,
#: goal — only change the episodes); a field a spec lacks reads as None
DYNAMICS_FIELDS = ("integrator", "dt", "speed", "max_turn_rate", "bounds", "obstacles",
                   "constraint", "constraint_radius")


def check_oracle_spec(value_spec: dict[str, Any], spec: Any) -> None:
    """`ValueError` unless the ground truth was solved for `spec`'s dynamics and failure set.

    `value_spec` is the solved spec's dict (`ValueFunction.spec`), read by the registry
    (`benchmarks.spec_from_dict`)."""
    solved = benchmarks.spec_from_dict(value_spec)
    diff = [f for f in (*DYNAMICS_FIELDS, "fail_outside_bounds")
            if getattr(solved, f, None) != getattr(spec, f, None)]
    if solved.name != spec.name or diff:
        raise ValueError(f"the ground truth was solved for {solved.name!r} and differs from the "
                         f"evaluated {spec.name!r} in {diff or ['name']}; solve it for the "
                         "same dynamics (`latentshield gt`)")


class TrueStateModel:
    """A `WorldModel` over the true state: latent {"state": (B, D)}, features = the state.

    D (`feature_dim`), A (`action_dim`) and P (`proprio_dim`) are the benchmark's: the lengths
    of its ``state_names`` and ``action_names`` and of its proprio.
    """

    #: the evaluation must put the simulator's state into the observation under "state"
    needs_state = True

    def __init__(self, spec: Any, device: str | torch.device = "cpu") -> None:
        self.spec = spec
        self.benchmark = benchmarks.get(spec)
        self.feature_dim = len(self.benchmark.state_names)
        self.action_dim = len(self.benchmark.action_names)
        self.proprio_dim = int(self.benchmark.proprio(
            spec, np.zeros((1, self.feature_dim))).shape[-1])
        self.image_size = None  # it reads the state, not the image: any image size will do
        self._device = torch.device(device)

    @property
    def device(self) -> torch.device:
        return self._device

    def initial(self, batch_size: int) -> LatentState:
        return {"state": torch.zeros(batch_size, self.feature_dim, device=self._device)}

    def _state_of(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if "state" not in obs:
            raise ValueError("an oracle filter needs the simulator's state: give obs['state'] "
                             f"{self.benchmark.state_names}, e.g. from info['state']")
        s = torch.as_tensor(obs["state"], device=self._device).float()
        if s.shape[-1:] != (self.feature_dim,) or not bool(torch.isfinite(s).all()):
            raise ValueError(f"obs['state'] must be finite (..., {self.feature_dim}), got "
                             f"{tuple(s.shape)}")
        return s

    def observe(self, obs: dict[str, torch.Tensor], prev_actions: torch.Tensor,
                is_first: torch.Tensor, state: LatentState | None = None) -> LatentState:
        return {"state": self._state_of(obs)}

    def step(self, state: LatentState, prev_action: torch.Tensor, obs: dict[str, torch.Tensor],
             is_first: torch.Tensor | None = None) -> LatentState:
        return {"state": self._state_of(obs)}

    def imagine(self, state: LatentState, action: torch.Tensor) -> LatentState:
        s = state["state"].double()
        nxt = self.benchmark.step(self.spec, s, _actions(action, s, self.action_dim))
        return {"state": nxt.to(state["state"].dtype)}

    def features(self, state: LatentState) -> torch.Tensor:
        return state["state"]


def _actions(actions: torch.Tensor, states: torch.Tensor, action_dim: int) -> torch.Tensor:
    """`actions` in float64 as `Benchmark.step` takes them for `states` (..., D): (...,) for
    one action dimension, else (..., A)."""
    lead = states.shape[:-1]
    a = actions.double()
    return a.reshape(lead) if action_dim == 1 else a.reshape(*lead, action_dim)


class GroundTruthCritic:
    """Q(s, a) = (1 − γ)·ℓ(s) + γ·min{ℓ(s), V(f(s, a))} from a grid `ValueFunction`."""

    constraint_dim = 0

    def __init__(self, value_function: Any, spec: Any) -> None:
        check_oracle_spec(value_function.spec, spec)
        self.value_function = value_function
        self.spec = spec
        self.benchmark = benchmarks.get(spec)
        self.action_dim = len(self.benchmark.action_names)
        self.gamma = float(value_function.gamma)

    def q(self, features: torch.Tensor, actions: torch.Tensor,
          constraint: torch.Tensor | None = None) -> torch.Tensor:
        if constraint is not None:
            raise ValueError("the ground-truth critic takes no constraint")
        s = features.double()
        a = _actions(actions, s, self.action_dim)
        ell = self.benchmark.margin(self.spec, s)
        v_next = self.value_function.query(self.benchmark.step(self.spec, s, a)).double()
        q = (1.0 - self.gamma) * ell + self.gamma * torch.minimum(ell, v_next)
        return q.to(features.dtype)


class GroundTruthActor:
    """π_safe(s): the action of an even grid over [−1, 1] with the largest ground-truth Q."""

    def __init__(self, critic: GroundTruthCritic, n_actions: int = 41) -> None:
        check_count("n_actions", n_actions, 2)
        self.critic = critic
        self.grid = torch.linspace(-1.0, 1.0, n_actions)

    def action(self, features: torch.Tensor, constraint: torch.Tensor | None = None
               ) -> torch.Tensor:
        b, k = features.shape[0], self.grid.numel()
        grid = self.grid.to(features.device, features.dtype)
        q = self.critic.q(features.repeat_interleave(k, 0), grid.repeat(b)[:, None])
        best = q.reshape(b, k).argmax(-1)  # ties: the lowest action
        return grid[best][:, None]


def oracle_filters(value_function: Any, spec: Any, names: Sequence[str], *,
                   alphas: Sequence[float] = (0.7, 0.85, 0.95), eps: float = 0.05,
                   sampler: Any = None, device: str | torch.device = "cpu",
                   n_actions: int = 41) -> dict[str, Any]:
    """Oracle rows ``oracle_<row>`` for `names` ⊆ {"lr", "cbf", "cbf_mb"} (`standard_filters`'
    rows, built on the ground truth): the same classes, sampler and α; ε in metres."""
    from latentshield.filters.evaluate import standard_filters

    unknown = [n for n in names if n not in ("lr", "cbf", "cbf_mb")]
    if unknown or not names:
        raise ValueError(f"oracle rows exist for lr, cbf and cbf_mb, got {list(names)}")
    critic = GroundTruthCritic(value_function, spec)
    # what `standard_filters` reads from a value run, for the ground truth
    truth = SimpleNamespace(path="ground truth", constraint=None, critic=critic,
                            world_model=TrueStateModel(spec, device),
                            actor=GroundTruthActor(critic, n_actions))
    rows = standard_filters(truth, names, alphas=alphas, eps=eps, sampler=sampler)
    return {f"oracle_{k}": v for k, v in rows.items()}


def solve_oracle(spec: Any, *, gamma: float, grid: int = 61,
                 device: str | torch.device = "cpu") -> Any:
    """The ground truth an oracle row reads: `groundtruth.solve(spec, n=grid, gamma)` (the value
    run's γ; dt and integrator are the spec's)."""
    from latentshield.groundtruth import solve

    return solve(spec, n=grid, gamma=gamma, device=device)


def oracle_rows(value_function: Any, spec: Any, names: Sequence[str], *,
                alphas: Sequence[float] = (0.7, 0.85, 0.95), eps_values: Sequence[float] = (0.05,),
                sampler: Any = None, device: str | torch.device = "cpu") -> dict[str, Any]:
    """`oracle_filters` at every ε of `eps_values` (metres): rows ``oracle_<row>_eps<ε>``
    (`filters.table.oracle_row`), in the order ε, then `names`, then α."""
    from latentshield.filters.table import oracle_row

    out: dict[str, Any] = {}
    for eps in eps_values:
        rows = oracle_filters(value_function, spec, names, alphas=alphas, eps=float(eps),
                              sampler=sampler, device=device)
        out.update({oracle_row(k.removeprefix("oracle_"), eps): v for k, v in rows.items()})
    return out
