"""A batched environment in a world model's imagination, for reachability learning.

`reset()` starts N imagined episodes on the data manifold: it draws N windows of `context` real
observations from an episode store, runs the world model's posterior over them and starts from
the last posterior state. `step(actions (N, A))` takes one prior (imagined) step and returns the
next features and their margins. Episodes end after `horizon` steps (8 in latent-cbf-paper, 16
in anysafe-paper); `done` is True on the last step.

Margins are any callable ``margin(features (N, F), constraint (N, C) | None) → (N,)``; the
constraint of each episode (anysafe eq. 7) is given at reset.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from latentshield.config import POSITIVE_INT
from latentshield.data import EpisodeStore, WindowSampler
from latentshield.worldmodels.base import LatentState, index_state

MarginFn = Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]
#: a constraint chosen from the start windows (see `ImaginationEnv.reset`)
ConstraintFn = Callable[[dict[str, np.ndarray]], torch.Tensor]


@dataclass(frozen=True)
class ImaginedStep:
    """What `ImaginationEnv.step` returns, each with leading dimension N."""

    features: torch.Tensor  # (N, F) of the new state
    margin: torch.Tensor  # (N,) margin of the new state
    done: torch.Tensor  # (N,) bool: the episode's last step


class ImaginationEnv:
    """N parallel imagined episodes of length `horizon` over `world_model`."""

    def __init__(self, world_model, margin: MarginFn, store: EpisodeStore, *, num_envs: int,
                 horizon: int, context: int = 4, episodes: np.ndarray | None = None,
                 seed: int = 0) -> None:
        num_envs, horizon, context = (POSITIVE_INT(name, value) for name, value in (
            ("num_envs", num_envs), ("horizon", horizon), ("context", context)))
        self.wm, self.margin_fn = world_model, margin
        self.num_envs, self.horizon, self.context = num_envs, horizon, context
        keys = ("image", "proprio", "action", "is_first")
        if "state" in store.keys:
            keys = (*keys, "state")
        self._sampler = WindowSampler(store, num_envs, context, seed=seed, keys=keys,
                                      episodes=episodes)
        #: the real data window (numpy arrays (N, context, ...)) of the last `reset`
        self.last_window: dict[str, np.ndarray] | None = None
        self._state: LatentState | None = None
        self._constraint: torch.Tensor | None = None
        self._t = 0

    def get_state(self) -> dict:
        """The reset sampler's RNG state (JSON), for exact resume."""
        return self._sampler.get_state()

    def set_state(self, state: dict) -> None:
        self._sampler.set_state(state)

    @property
    def features(self) -> torch.Tensor:
        """Features (N, F) of the current states."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self.wm.features(self._state)

    @property
    def constraint(self) -> torch.Tensor | None:
        """The constraint (N, C) of the current episodes (None: unconditioned)."""
        return self._constraint

    @torch.no_grad()
    def reset(self, constraint: torch.Tensor | ConstraintFn | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """Start N episodes; returns (features (N, F), margins (N,)) of the start states.

        `constraint` (N, C) conditions the margin for the whole episode (None: unconditioned);
        a callable gets the drawn start windows (numpy, with ``episode`` and ``offset``) and
        returns it, before the starts are encoded.
        """
        dev = self.wm.device
        w = self._sampler.sample()
        self.last_window = w
        if callable(constraint):
            constraint = constraint(w)
        obs = {k: torch.from_numpy(w[k]).to(dev) for k in ("image", "proprio")}
        post = self.wm.observe(obs, torch.from_numpy(w["action"]).to(dev),
                               torch.from_numpy(w["is_first"]).to(dev))
        self._state = index_state(post, (slice(None), -1))
        if constraint is not None and constraint.shape[0] != self.num_envs:
            raise ValueError(f"constraint must have {self.num_envs} rows, got "
                             f"{tuple(constraint.shape)}")
        self._constraint = None if constraint is None else constraint.to(dev)
        self._t = 0
        feats = self.wm.features(self._state)
        return feats, self.margin_fn(feats, self._constraint)

    @torch.no_grad()
    def step(self, actions: torch.Tensor) -> ImaginedStep:
        """One imagined step under `actions` (N, A) in [-1, 1]."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        if self._t >= self.horizon:
            raise RuntimeError(f"the episodes ended after {self.horizon} steps; call reset()")
        if actions.shape != (self.num_envs, self.wm.action_dim):
            raise ValueError(f"actions must be {(self.num_envs, self.wm.action_dim)}, got "
                             f"{tuple(actions.shape)}")
        if not torch.isfinite(actions).all() or actions.abs().max() > 1:
            raise ValueError("actions must be finite and in [-1, 1]")
        self._state = self.wm.imagine(self._state, actions.to(self.wm.device))
        self._t += 1
        feats = self.wm.features(self._state)
        done = torch.full((self.num_envs,), self._t >= self.horizon, dtype=torch.bool,
                          device=feats.device)
        return ImaginedStep(feats, self.margin_fn(feats, self._constraint), done)
