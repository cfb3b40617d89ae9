"""The safety-filter interface and the small protocols that plug learned parts into it.

Shapes: B batch, N action samples, A action dims, F feature dims, C constraint dims, H chunk
length. Actions are normalised to [-1, 1]^A.

A `SafetyFilter` sits between a nominal policy and the robot::

    filt.reset(obs_0)                         # at the start of an episode
    action, info = filt(obs_t, nominal_t)     # every control step; nominal (A,) or chunk (H, A)

`__call__` always returns a finite float32 numpy action of shape (A,) inside [-1, 1] and a
`FilterInfo`. Its contract, shared by every filter:

* The nominal is validated first: it must be real-valued (not bool or text), have shape (A,)
  or (H, A) with H ≥ 1, be finite and lie inside [-1, 1]; otherwise `FilterInputError` (a
  `ValueError`; also a `TypeError` for a wrong type) naming ``nominal``. Nothing is clipped
  silently.
* Then the observation, here and at `reset` (`SafetyFilter.check_obs`, the contract of
  `latentshield.filters.observation`): ``obs['image']`` uint8 (S, S, 3) (other integer dtypes
  only with every value in [0, 255]; float and bool images are refused), ``obs['proprio']``
  finite (P,); otherwise `FilterInputError` naming the key. No decision is made, and no state
  changes, on an invalid input.
* For an action chunk (H, A) the filter judges and returns only its *first* action (the one
  executed now); the caller re-plans or re-queries for the next step, and ``info.chunk_length``
  records H. Filtering the whole chunk would need the chunk's future observations.
* The safety policy's action is clipped to [-1, 1] where it is computed (``info.clipped`` says
  when this happened); a non-finite action from the actor raises `RuntimeError`. Samplers must
  return finite actions in [-1, 1] (`ValueError` otherwise). The executed action is clipped once
  more as a last guard and is asserted finite.
* A critic value that is not finite counts as unsafe: it never passes a threshold.

The learned parts are duck-typed protocols, so the reachability stage's networks plug in as they
are as long as they offer these methods (inputs and outputs on the world model's device):

* `Critic.q(features (B, F), actions (B, A), constraint (B, C) | None) -> (B,)`
* `Actor.action(features (B, F), constraint (B, C) | None) -> (B, A)`
* `ActionSampler(nominal (A,), safe (A,)) -> samples (N, A)`
* `ActionScorer(state, features (1, F), actions (N, A), safe (A,), constraint (1, C) | None)
  -> (scores (N,), V(z) ())`: how an action is judged (model-free Q(z, a) or model-based
  V(f_z(z, a)), see `latentshield.filters.scoring`).
"""

from __future__ import annotations

import dataclasses
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch

from latentshield.filters.observation import (
    FilterInputError,
    FilterInputTypeError,
    check_observation,
    tensor_to_numpy,
)
from latentshield.worldmodels.base import LatentState


# ---------------------------------------------------------------------- protocols
@runtime_checkable
class Critic(Protocol):
    """A safety critic Q(f, a[, c]) over world-model features."""

    def q(self, features: torch.Tensor, actions: torch.Tensor,
          constraint: torch.Tensor | None = None) -> torch.Tensor:
        """features (B, F), actions (B, A), constraint (B, C) or None → values (B,)."""


@runtime_checkable
class Actor(Protocol):
    """A safety policy π(f[, c]) over world-model features."""

    def action(self, features: torch.Tensor,
               constraint: torch.Tensor | None = None) -> torch.Tensor:
        """features (B, F), constraint (B, C) or None → actions (B, A) in [-1, 1]."""


class ActionSampler(Protocol):
    """Candidate actions for a sampled filter."""

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        """nominal (A,), safe (A,) → samples (N, A), finite and inside [-1, 1]."""


class ActionScorer(Protocol):
    """How a filter judges candidate actions at the current latent state."""

    def __call__(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
                 safe: torch.Tensor, constraint: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """state (1,), features (1, F), actions (N, A), safe (A,), constraint (1, C) or None →
        (scores (N,), V(z) = Q(z, safe) ()), both float32 and computed at the same precision."""


# ---------------------------------------------------------------------- checks
def check_count(name: str, value: Any, low: int = 1) -> int:
    """`value` when it is an int (not a bool) ≥ `low`, else `ValueError` "<name> must be a
    positive integer" (low 1), "a non-negative integer" (low 0) or "an integer ≥ <low>"."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        what = {0: "a non-negative integer", 1: "a positive integer"}.get(low)
        raise ValueError(f"{name} must be {what or f'an integer ≥ {low}'}, got {value!r}")
    return value


def expand_rows(t: torch.Tensor | None, n: int) -> torch.Tensor | None:
    """A (1, …) tensor viewed as n rows (n, …), without a copy; None stays None."""
    return None if t is None else t.expand(n, *t.shape[1:])


def checked_q(critic: Critic, features: torch.Tensor, actions: torch.Tensor,
              constraint: torch.Tensor | None) -> torch.Tensor:
    """`critic.q` with its output checked to be a (B,) tensor; returned as float32."""
    out = critic.q(features, actions, constraint)
    b = actions.shape[0]
    if not isinstance(out, torch.Tensor) or out.shape != (b,):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise RuntimeError(f"critic.q must return a tensor of shape ({b},), got {shape}")
    return out.float()


def checked_action(actor: Actor, features: torch.Tensor, constraint: torch.Tensor | None,
                   action_dim: int) -> tuple[torch.Tensor, bool]:
    """`actor.action` checked to be finite with shape (B, A), clipped to [-1, 1].

    Returns (actions (B, A) float32, whether clipping changed anything).
    """
    out = actor.action(features, constraint)
    b = features.shape[0]
    if not isinstance(out, torch.Tensor) or out.shape != (b, action_dim):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise RuntimeError(
            f"actor.action must return a tensor of shape ({b}, {action_dim}), got {shape}")
    out = out.float()
    if not bool(torch.isfinite(out).all()):
        raise RuntimeError(f"the safety actor returned a non-finite action {out.tolist()[:4]}")
    clipped = out.clamp(-1.0, 1.0)
    return clipped, not torch.equal(clipped, out)


# ---------------------------------------------------------------------- info
@dataclass(frozen=True)
class FilterInfo:
    """What one filter call decided. Values are the filter's own scores (see each filter).

    filter: the filter's kind name. action / nominal: the executed action and the nominal action
    it replaced (the first action of a chunk), (A,) each. intervened: the executed action differs
    from the nominal. override: ‖action − nominal‖₂ (the papers' |Δa|). value: score of the
    executed action. nominal_value: score of the nominal. safe_value: V(z) = Q(z, π_safe(z)).
    threshold: the score an action had to reach (LR: ε; CBF: ε + α(V − ε); anysafe: δ + margin,
    strictly). n_feasible: samples that passed (sampled filters, else None); n_samples: actions
    scored as candidates. fallback: the safety policy's action was executed because the nominal
    (or every sample) failed. clipped: the safety policy's action was clipped into [-1, 1].
    chunk_length: H when the nominal was a chunk (H, A), else None. latency_ms: wall time of the
    whole call, posterior update included.
    """

    filter: str
    action: tuple[float, ...]
    nominal: tuple[float, ...]
    intervened: bool
    override: float
    value: float | None
    nominal_value: float | None
    safe_value: float | None
    threshold: float | None
    n_feasible: int | None
    n_samples: int
    fallback: bool
    clipped: bool
    chunk_length: int | None
    latency_ms: float

    def as_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists)."""
        return {**dataclasses.asdict(self), "action": list(self.action),
                "nominal": list(self.nominal)}


@dataclass(frozen=True)
class Decision:
    """A filter's choice before the shared guard: the action (A,) and what it knows about it
    (the `FilterInfo` fields of the same names)."""

    action: torch.Tensor
    value: float | None = None
    nominal_value: float | None = None
    safe_value: float | None = None
    threshold: float | None = None
    n_feasible: int | None = None
    n_samples: int = 0
    fallback: bool = False
    clipped: bool = False


# ---------------------------------------------------------------------- the interface
class SafetyFilter(ABC):
    """Base class of every filter: validation, chunk handling, timing and the final guard.

    Subclasses implement `_reset(obs)` and `_decide(obs, nominal (A,)) -> Decision`, both given
    the observation validated by `check_obs`; `_commit` is told the action actually executed
    (after the guard). A subclass that overrides `reset` itself should call `check_obs` first.
    """

    #: kind name reported in `FilterInfo.filter`.
    kind: ClassVar[str] = "filter"
    #: whether observations must carry the simulator's state under "state" (oracle filters)
    needs_state: bool = False

    @property
    @abstractmethod
    def action_dim(self) -> int:
        """Action size A."""

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    @property
    def image_size(self) -> int | None:
        """Image side S the observations must have (None: any (·, ·, 3) image)."""
        return None

    @property
    def proprio_dim(self) -> int | None:
        """Proprio size P the observations must have (None: any vector)."""
        return None

    def check_obs(self, obs: Any) -> dict[str, np.ndarray]:
        """The observation validated against this filter's image size and proprio size
        (`latentshield.filters.observation.check_observation`): numpy, image uint8 (S, S, 3),
        proprio float32 (P,); `FilterInputError` naming the key otherwise."""
        return check_observation(obs, image_size=self.image_size, proprio_dim=self.proprio_dim)

    def reset(self, obs: Mapping[str, Any]) -> None:
        """Start an episode at observation `obs` (``{"image": (S, S, 3) uint8, "proprio":
        (P,)}``), validated first."""
        self._reset(self.check_obs(obs))

    def _reset(self, obs: dict[str, np.ndarray]) -> None:  # noqa: B027 - optional hook
        """Start an episode at the validated observation."""

    @abstractmethod
    def _decide(self, obs: dict[str, np.ndarray], nominal: torch.Tensor) -> Decision:
        """Choose the action for the validated `obs` given the validated nominal (A,) on
        `self.device`."""

    def _commit(self, action: torch.Tensor) -> None:  # noqa: B027 - optional hook
        """Called with the executed action (A,) once the call has succeeded."""

    def __call__(self, obs: Mapping[str, Any], nominal: Any) -> tuple[np.ndarray, FilterInfo]:
        """Filter one step: obs of one time step, nominal (A,) or chunk (H, A) →
        (executed action (A,) float32 in [-1, 1], FilterInfo)."""
        start = time.perf_counter()
        first, chunk_length = validate_nominal(nominal, self.action_dim)
        checked = self.check_obs(obs)
        with torch.inference_mode():
            nominal_t = torch.as_tensor(first, dtype=torch.float32, device=self.device)
            decision = self._decide(checked, nominal_t)
            action = decision.action.detach().reshape(-1).float()
            if action.shape != (self.action_dim,) or not bool(torch.isfinite(action).all()):
                raise RuntimeError(
                    f"{type(self).__name__} produced an invalid action {action.tolist()}")
            action = action.clamp(-1.0, 1.0)  # last guard; decisions are already in range
            self._commit(action)
            action_np = action.cpu().numpy().astype(np.float32)
        nominal_np = first.astype(np.float32)
        latency_ms = (time.perf_counter() - start) * 1e3
        return action_np, FilterInfo(
            filter=self.kind,
            action=tuple(float(x) for x in action_np),
            nominal=tuple(float(x) for x in nominal_np),
            intervened=not np.array_equal(action_np, nominal_np),
            override=float(np.linalg.norm(action_np.astype(np.float64) - nominal_np)),
            **{f.name: getattr(decision, f.name) for f in dataclasses.fields(Decision)[1:]},
            chunk_length=chunk_length,
            latency_ms=latency_ms,
        )


def validate_nominal(nominal: Any, action_dim: int) -> tuple[np.ndarray, int | None]:
    """Check a nominal action (A,) or chunk (H, A); return (its first action (A,) float64, H or
    None). Raises `FilterInputError` (a `ValueError`) naming the nominal when its shape,
    finiteness or range is wrong, `FilterInputTypeError` (also a `TypeError`) when it is not
    real-valued numbers (bool, text, objects)."""
    nominal = tensor_to_numpy(nominal)
    if isinstance(nominal, str | bytes):
        raise FilterInputTypeError(f"nominal action must be numeric, got {nominal!r}")
    try:
        raw = np.asarray(nominal)
    except (TypeError, ValueError):
        raise FilterInputTypeError(
            f"nominal action must be numeric, got {type(nominal).__name__}") from None
    if raw.dtype.kind not in "iuf":  # bool, complex, text and objects are refused
        raise FilterInputTypeError(
            f"nominal action must be real-valued numbers, got dtype {raw.dtype}")
    a = raw.astype(np.float64)
    if a.ndim == 1 and a.shape == (action_dim,):
        first, chunk_length = a, None
    elif a.ndim == 2 and a.shape[0] >= 1 and a.shape[1] == action_dim:
        first, chunk_length = a[0], int(a.shape[0])
    else:
        raise FilterInputError(
            f"nominal action must have shape ({action_dim},) or a chunk (H, {action_dim}), "
            f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FilterInputError(f"nominal action must be finite, got {a.tolist()}")
    if np.any(np.abs(a) > 1.0):
        raise FilterInputError(
            f"nominal action {a.tolist()} lies outside [-1, 1]; actions are normalised and "
            "are not clipped")
    return first.copy(), chunk_length
