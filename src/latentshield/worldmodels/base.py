"""The one interface the rest of the library uses to talk to a world model.

Shapes: B batch, T time, H×W image, P proprio dims, A action dims, F feature dims.

Observations follow the benchmarks: ``obs = {"image": uint8 (..., H, W, 3), "proprio": float
(..., P)}``. Actions are normalised to [-1, 1]. Time is aligned as in the episode store: the
observation o_t comes with a_{t-1}, the action that produced it, and ``is_first`` marks the
first observation of an episode (its a_{t-1} is ignored and the state is reset).

A latent state is a ``dict[str, Tensor]`` whose tensors share leading dimensions — (B,) for one
step, (B, T) for a sequence. Backends choose the keys (the RSSM uses ``deter``, ``stoch``,
``mean``, ``std``); callers only index, detach or move them (see `index_state`, `detach_state`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

LatentState = dict[str, torch.Tensor]
Observation = dict[str, torch.Tensor]


@runtime_checkable
class WorldModel(Protocol):
    """A latent dynamics model learned from image episodes."""

    #: feature size F of `features`.
    feature_dim: int
    #: action size A.
    action_dim: int
    #: image side S (images are (S, S, 3)) and proprio size P.
    image_size: int
    proprio_dim: int

    @property
    def device(self) -> torch.device: ...

    def initial(self, batch_size: int) -> LatentState:
        """The state before any observation, leading shape (B,)."""

    def observe(self, obs: Observation, prev_actions: torch.Tensor, is_first: torch.Tensor,
                state: LatentState | None = None) -> LatentState:
        """Posterior states over a sequence.

        obs: image (B, T, H, W, 3) uint8 and proprio (B, T, P); prev_actions (B, T, A) where
        prev_actions[:, t] = a_{t-1}; is_first (B, T) bool. `state` (B,) continues a previous
        call (default: `initial`). Returns a state with leading shape (B, T).
        """

    def step(self, state: LatentState, prev_action: torch.Tensor, obs: Observation,
             is_first: torch.Tensor | None = None) -> LatentState:
        """One filtering step at run time: state (B,), prev_action (B, A), obs of (B, ...) →
        the posterior state (B,) after seeing obs."""

    def imagine(self, state: LatentState, action: torch.Tensor) -> LatentState:
        """One prior (imagined) step: state (B,), action (B, A) → next state (B,)."""

    def features(self, state: LatentState) -> torch.Tensor:
        """Features (..., F) of a state with leading shape (...)."""


def index_state(state: LatentState, index) -> LatentState:
    """Index every tensor of a state with the same index (e.g. ``[:, -1]``)."""
    return {k: v[index] for k, v in state.items()}


def detach_state(state: LatentState) -> LatentState:
    return {k: v.detach() for k, v in state.items()}
