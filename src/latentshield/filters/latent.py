"""`LatentFilter`: the base of every filter that decides in a world model's latent space.

It owns the run-time posterior. Time is aligned as in the episode store (o_t comes with a_{t-1}):

* ``reset(o_0)`` encodes the first observation: ``z_0 = step(initial(1), 0, o_0, is_first=True)``.
* The first ``__call__`` after a reset must be given that same o_0 (the observation the nominal
  policy acted on; a different one raises `ValueError`); it decides at z_0 without stepping.
* Every later ``__call__(o_t, ·)`` first updates ``z_t = step(z_{t-1}, a_{t-1}, o_t)`` with the
  action a_{t-1} this filter executed last, then decides. One call is one control step. The
  posterior only advances when a call succeeds, so a call that raised can be retried.

Each decision then reads f = features(z) (1, F), computes the safety action π_safe(f[, c])
(clipped to [-1, 1]; non-finite raises) and hands both to the subclass's `_choose`.

The filter runs on the world model's device; critic and actor must live there too and should be
in eval mode. Every call runs under `torch.inference_mode`. An optional constraint embedding
c (C,) conditions critic and actor (anysafe); it is passed to them as (B, C). Its size is checked
where it enters (construction, `set_constraint`) against the ``constraint_dim`` the critic and
actor declare (0: they take none; a conditioned pair needs one); a mismatch is a
`FilterInputError` naming both sizes.

`step_together(filters, observations)` updates the posteriors of several filters that share one
world model (the episodes of a closed-loop evaluation stepped in lockstep) in one batched
world-model step; each filter's next call with that same observation then uses its row instead
of stepping alone, so it decides as it would alone up to the float rounding of a batched
network evaluation.

Observations are checked by `SafetyFilter.check_obs` (images uint8 (S, S, 3) in [0, 255], S
the world model's ``image_size``; proprio finite (P,) with the world model's ``proprio_dim``;
`latentshield.filters.observation`) at `reset` and at every call, before the posterior moves.
"""

from __future__ import annotations

import dataclasses
from abc import abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from latentshield.filters.base import (
    ActionSampler,
    ActionScorer,
    Actor,
    Critic,
    Decision,
    SafetyFilter,
    checked_action,
)
from latentshield.filters.observation import (
    FilterInputError,
    FilterInputTypeError,
    check_real_array,
)
from latentshield.worldmodels.base import LatentState, WorldModel, index_state


class LatentFilter(SafetyFilter):
    """A filter backed by a world model posterior, a critic and a safety actor."""

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *,
                 scorer: ActionScorer, constraint: Any = None) -> None:
        for name, obj, cls in (("world_model", world_model, WorldModel),
                               ("critic", critic, Critic), ("actor", actor, Actor)):
            if not isinstance(obj, cls):
                raise TypeError(f"{name} must satisfy the {cls.__name__} protocol, "
                                f"got {type(obj).__name__}")
        if not callable(scorer):
            raise TypeError(f"scorer must be callable, got {type(scorer).__name__}")
        self.world_model = world_model
        self.critic = critic
        self.actor = actor
        self.scorer = scorer
        self._constraint = self._as_constraint(constraint)
        self._state: LatentState | None = None
        self._pending: LatentState | None = None
        self._reset_obs: dict[str, torch.Tensor] | None = None
        self._prev_action: torch.Tensor | None = None
        #: (observation tensors, next posterior) from `step_together`, for the next call
        self._primed: tuple[dict[str, torch.Tensor], LatentState] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def action_dim(self) -> int:
        return int(self.world_model.action_dim)

    @property
    def device(self) -> torch.device:
        return torch.device(self.world_model.device)

    @property
    def image_size(self) -> int | None:
        """The world model's image side S (None when it declares none)."""
        size = getattr(self.world_model, "image_size", None)
        return None if size is None else int(size)

    @property
    def proprio_dim(self) -> int | None:
        """The world model's proprio size P."""
        dim = getattr(self.world_model, "proprio_dim", None)
        return None if dim is None else int(dim)

    @property
    def needs_state(self) -> bool:
        """Whether observations must carry the simulator's state under ``"state"`` (only for
        a world model over the true state, e.g. `filters.oracle.TrueStateModel`)."""
        return bool(getattr(self.world_model, "needs_state", False))

    @property
    def state(self) -> LatentState | None:
        """The current posterior (leading shape (1,)), or None before `reset`."""
        return None if self._state is None else dict(self._state)

    @property
    def constraint(self) -> torch.Tensor | None:
        """The constraint embedding (C,), or None."""
        return None if self._constraint is None else self._constraint[0].clone()

    def set_constraint(self, constraint: Any) -> None:
        """Condition on a new constraint embedding (C,), or None for none."""
        self._constraint = self._as_constraint(constraint)

    # ------------------------------------------------------------------ episode
    def _reset(self, obs: dict[str, np.ndarray]) -> None:
        batch = self._batch_obs(obs)
        wm = self.world_model
        with torch.inference_mode():
            prev = torch.zeros(1, self.action_dim, device=self.device)
            first = torch.ones(1, dtype=torch.bool, device=self.device)
            self._state = wm.step(wm.initial(1), prev, batch, first)
        self._reset_obs = batch
        self._prev_action = None
        self._primed = None

    def _advance(self, obs: dict[str, np.ndarray]) -> LatentState:
        if self._state is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(obs) before filtering")
        batch = self._batch_obs(obs)
        if self._prev_action is None:  # first call of the episode: z_0 is already encoded
            assert self._reset_obs is not None
            if not _same_obs(batch, self._reset_obs):
                raise ValueError(
                    "the first call after reset(obs) must be given the same observation as "
                    "reset (each call is one control step; o_t comes with a_{t-1})")
            self._pending = self._state
            return self._state
        primed, self._primed = self._primed, None
        if primed is not None and _same_obs(primed[0], batch):
            self._pending = primed[1]
            return self._pending
        not_first = torch.zeros(1, dtype=torch.bool, device=self.device)
        self._pending = self.world_model.step(self._state, self._prev_action, batch, not_first)
        return self._pending

    def _steps_next(self) -> bool:
        """Whether the next call steps the posterior (not the first call of an episode)."""
        return self._state is not None and self._prev_action is not None

    def _commit(self, action: torch.Tensor) -> None:
        # Only a call that succeeds advances the posterior: after an exception the filter is as
        # it was before the call, and the same step can be retried.
        assert self._pending is not None
        self._state, self._pending = self._pending, None
        self._prev_action = action.reshape(1, -1).clone()
        self._reset_obs = None

    # ------------------------------------------------------------------ deciding
    def _decide(self, obs: dict[str, np.ndarray], nominal: torch.Tensor) -> Decision:
        state = self._advance(obs)
        features = self.world_model.features(state)
        if features.ndim != 2 or features.shape[0] != 1:
            raise RuntimeError(f"world_model.features must return (1, F) for one state, got "
                               f"{tuple(features.shape)}")
        safe, clipped = checked_action(self.actor, features, self._constraint, self.action_dim)
        decision = self._choose(state, features, nominal, safe[0])
        if clipped:
            decision = dataclasses.replace(decision, clipped=True)
        return decision

    @abstractmethod
    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        """state (1,), features (1, F), nominal (A,), safe (A,) → Decision."""

    def _score(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
               safe: torch.Tensor, scorer: ActionScorer | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """`scorer` (default the filter's) on `actions`, its output shapes checked."""
        scores, v = (scorer or self.scorer)(state, features, actions, safe, self._constraint)
        if scores.shape != (actions.shape[0],) or v.shape != ():
            raise RuntimeError(f"scorer must return scores ({actions.shape[0]},) and a scalar "
                               f"value, got {tuple(scores.shape)} and {tuple(v.shape)}")
        return scores.float(), v.float()

    def _samples(self, sampler: ActionSampler, nominal: torch.Tensor,
                 safe: torch.Tensor) -> torch.Tensor:
        """``sampler(nominal, safe)`` checked: (N ≥ 1, A) finite actions in [-1, 1], float32 on
        the filter's device."""
        samples = sampler(nominal, safe)
        name = type(sampler).__name__
        if not isinstance(samples, torch.Tensor) or samples.ndim != 2 \
                or samples.shape[0] < 1 or samples.shape[1] != self.action_dim:
            shape = tuple(samples.shape) if isinstance(samples, torch.Tensor) else type(samples)
            raise ValueError(f"sampler {name} must return samples (N, {self.action_dim}) with "
                             f"N ≥ 1, got {shape}")
        samples = samples.to(device=self.device, dtype=torch.float32)
        if not bool((torch.isfinite(samples) & (samples.abs() <= 1.0)).all()):
            raise ValueError(f"sampler {name} returned actions that are not finite or lie "
                             "outside [-1, 1]")
        return samples

    # ------------------------------------------------------------------ helpers
    def _batch_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """One observation validated by `check_obs` (image uint8, proprio float32) → tensors
        with a leading batch dim of 1 on the device (copies: the caller may reuse its arrays)."""
        return {key: torch.from_numpy(np.array(value, order="C")).to(self.device).unsqueeze(0)
                for key, value in obs.items()}

    def _expected_constraint_dim(self) -> tuple[int | None, str]:
        """The constraint size C the critic and actor declare (``constraint_dim``; 0: they
        take none) and who declares it, for messages; (None, "") when neither says."""
        declared = {name: getattr(net, "constraint_dim", None)
                    for name, net in (("critic", self.critic), ("actor", self.actor))}
        dims = {name: dim for name, dim in declared.items()
                if isinstance(dim, int) and not isinstance(dim, bool) and dim >= 0}
        if len(set(dims.values())) > 1:
            raise ValueError(f"the critic and the actor expect different constraint sizes: "
                             f"critic C={dims['critic']}, actor C={dims['actor']}")
        if not dims:
            return None, ""
        return next(iter(dims.values())), \
            "critic and actor expect" if len(dims) == 2 else f"{next(iter(dims))} expects"

    def _as_constraint(self, constraint: Any) -> torch.Tensor | None:
        """The constraint embedding z_c (C,) as (1, C) on the device, checked against the size
        the critic and actor declare (``constraint_dim``), or None."""
        expected, who = self._expected_constraint_dim()
        if constraint is None:
            if expected:
                raise FilterInputError(f"the {who} a constraint embedding of size "
                                       f"C={expected}, got none")
            return None
        c = check_real_array(constraint, "constraint")
        if c.ndim == 3 and c.shape[-1] == 3:
            raise FilterInputTypeError(
                f"constraint has the shape of an image {c.shape}; a filter takes the constraint "
                "embedding z_c (C,): encode the image (uint8 (S, S, 3)) first, e.g. with "
                "latentshield.margins.ConstraintLibrary.register")
        if c.ndim != 1 or c.size == 0:
            raise FilterInputError(f"constraint must be a finite embedding of shape (C,), got "
                                   f"shape {c.shape}")
        if expected is not None and c.shape[0] != expected:
            raise FilterInputError(
                f"the constraint embedding has C={c.shape[0]} values but the {who} "
                f"C={expected}" + (" (no constraint)" if expected == 0 else ""))
        return torch.from_numpy(np.array(c, np.float32)).to(self.device).unsqueeze(0)


def _same_obs(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def step_together(filters: Sequence[Any], observations: Sequence[Mapping[str, Any]]) -> int:
    """Prepare the next call of every `LatentFilter` in `filters` (with ``observations[i]``,
    the observation its next call will get) by one batched world-model step per world model
    they share, instead of one step per filter inside each call. Filters that are not latent,
    or whose next call does not step (the first of an episode), are left alone, as is a world
    model only one filter uses. An observation is validated here as its call validates it; a
    call given another observation steps alone. → the number of filters prepared."""
    if len(filters) != len(observations):
        raise ValueError(f"give one observation per filter, got {len(observations)} for "
                         f"{len(filters)} filters")
    groups: dict[int, list[tuple[LatentFilter, dict[str, torch.Tensor]]]] = {}
    for filt, obs in zip(filters, observations, strict=True):
        if isinstance(filt, LatentFilter) and filt._steps_next():
            batch = filt._batch_obs(filt.check_obs(obs))
            groups.setdefault(id(filt.world_model), []).append((filt, batch))
    prepared = 0
    for members in groups.values():
        if len(members) < 2:
            continue
        head = members[0][0]
        keys = list(members[0][1])
        if any(list(b) != keys for _, b in members):
            continue  # observations with different keys cannot share one batch
        states = [f._state for f, _ in members]
        with torch.inference_mode():
            state = {k: torch.cat([s[k] for s in states]) for k in states[0]}
            prev = torch.cat([f._prev_action for f, _ in members])
            obs = {k: torch.cat([b[k] for _, b in members]) for k in keys}
            first = torch.zeros(len(members), dtype=torch.bool, device=head.device)
            nxt = head.world_model.step(state, prev, obs, first)
        for i, (filt, batch) in enumerate(members):
            filt._primed = (batch, index_state(nxt, slice(i, i + 1)))
        prepared += len(members)
    return prepared
