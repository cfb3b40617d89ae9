"""A multi-step look-ahead scorer: each candidate action held for H imagined steps, scored by
the worst margin along the way.

For candidate a_i the world model imagines z_1 = f_z(z, a_i), …, z_H = f_z(z_{H−1}, a_i) and

    s_i = min_{h = 1..H} ℓ(z_h; c)                       (terminal_value=False)
    s_i = min( min_{h = 1..H} ℓ(z_h; c),  V(z_H; c) )    (terminal_value=True),

with ℓ the value run's margin and V(z) = Q(z, π_safe(z)) its learned value: the H-step
reach-avoid backup of the open-loop sequence (a_i, …, a_i), bootstrapped with V. A one-step
score V(f_z(z, a)) leans entirely on the learned value near the constraint, where it is least
accurate; holding an action for H steps asks the world model which way there is room, e.g.
which side to turn to (docs/safe-and-successful.md). Margin and value are in the units the
value was trained in, so both terms compare directly (for a δ_train-shifted similarity margin
both carry the same shift).

As the fallback scorer of `LeastRestrictiveFilter` (``fallback_scorer``), it chooses among the
``fallback_sampler``'s samples which replaces a refused nominal. All N candidates are imagined
in one batch per step: N · H imagined transitions per call.

`BackupLookahead` scores the nominal itself by whether a backup is left after it: one imagined
step with the candidate, then the best of K backup actions, each held for H steps,

    s(a) = max_k min( ℓ(z_1; c), s_k(z_1) ),   z_1 = f_z(z, a),   s_k as above from z_1,

so a switching filter with it as its scorer keeps the nominal only while some held action
still clears the threshold after it (the backup-set idea of gatekeeper filters: the fallback the
filter would take next step has been checked before the nominal is let through). N · K · H + N
imagined transitions per call.
"""

from __future__ import annotations

import torch

from latentshield.filters.base import Actor, Critic, checked_action, checked_q, expand_rows
from latentshield.worldmodels.base import LatentState, WorldModel

__all__ = ["BackupLookahead", "HeldActionLookahead"]


class HeldActionLookahead:
    """scores (N,) = the worst margin (and terminal value) of each action held `horizon` steps.

    margin: ``margin(features (B, F), constraint (B, C) | None) -> (B,)`` (a `Margin`'s
    `margin`, e.g. `ValueRun.margin.margin`); critic and actor give the terminal V and the
    returned V(z) = Q(z, π_safe(z)).
    """

    model_based = True

    def __init__(self, world_model: WorldModel, margin, critic: Critic, actor: Actor, *,
                 horizon: int = 16, terminal_value: bool = True) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if not callable(margin):
            raise TypeError(f"margin must be callable, got {type(margin).__name__}")
        self.world_model = world_model
        self.margin = margin
        self.critic = critic
        self.actor = actor
        self.horizon = horizon
        self.terminal_value = bool(terminal_value)

    def __call__(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
                 safe: torch.Tensor, constraint: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """state (1,), features (1, F), actions (N, A), safe (A,), constraint (1, C) | None →
        (scores (N,), Q(z, safe) ())."""
        n = actions.shape[0]
        z = {k: expand_rows(v, n) for k, v in state.items()}
        worst = self.held(z, actions, expand_rows(constraint, n), self.horizon)
        return worst, checked_q(self.critic, features, safe[None], constraint)[0]

    def held(self, z: LatentState, actions: torch.Tensor, c: torch.Tensor | None,
             steps: int) -> torch.Tensor:
        """The worst margin (and terminal value) of each of the batch's actions (B, A) held
        `steps` steps from its state z (B,) → (B,)."""
        wm = self.world_model
        n = actions.shape[0]
        worst = torch.full((n,), torch.inf, device=actions.device)
        for _ in range(steps):
            z = wm.imagine(z, actions)
            f = wm.features(z)
            m = self.margin(f, c).float()
            if m.shape != (n,):
                raise RuntimeError(f"margin must return ({n},), got {tuple(m.shape)}")
            worst = torch.minimum(worst, m)
        if self.terminal_value:
            a_end, _ = checked_action(self.actor, f, c, actions.shape[-1])
            worst = torch.minimum(worst, checked_q(self.critic, f, a_end, c))
        return worst


class BackupLookahead:
    """scores (N,) = the best backup left after each action (module docstring).

    held: the `HeldActionLookahead` that scores the backups from the candidate's successor
    (its horizon, margin and terminal value); backups: (K, A) actions in [-1, 1], e.g. a
    grid over the action box.
    """

    model_based = True

    def __init__(self, held: HeldActionLookahead, backups: torch.Tensor) -> None:
        if not isinstance(held, HeldActionLookahead):
            raise TypeError(f"held must be a HeldActionLookahead, got {type(held).__name__}")
        if not isinstance(backups, torch.Tensor) or backups.ndim != 2 or backups.shape[0] < 1 \
                or not bool((torch.isfinite(backups) & (backups.abs() <= 1)).all()):
            raise ValueError("backups must be a (K ≥ 1, A) tensor of finite actions in [-1, 1]")
        self.held = held
        self.backups = backups.float()

    def __call__(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
                 safe: torch.Tensor, constraint: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """state (1,), features (1, F), actions (N, A), safe (A,), constraint (1, C) | None →
        (scores (N,), Q(z, safe) ())."""
        la = self.held
        n, k = actions.shape[0], self.backups.shape[0]
        if self.backups.shape[1] != actions.shape[1]:
            raise ValueError(f"backups have {self.backups.shape[1]} action dims, the candidates "
                             f"{actions.shape[1]}")
        z1 = la.world_model.imagine({key: expand_rows(v, n) for key, v in state.items()}, actions)
        first = la.margin(la.world_model.features(z1), expand_rows(constraint, n)).float()
        zk = {key: v.repeat_interleave(k, dim=0) for key, v in z1.items()}  # (N·K,) a-major
        backups = self.backups.to(actions.device).repeat(n, 1)
        best = la.held(zk, backups, expand_rows(constraint, n * k), la.horizon).reshape(n, k)
        scores = torch.minimum(first, best.max(dim=1).values)
        return scores, checked_q(la.critic, features, safe[None], constraint)[0]
