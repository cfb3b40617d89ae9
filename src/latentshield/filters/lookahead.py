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
"""

from __future__ import annotations

import torch

from latentshield.filters.base import Actor, Critic, checked_action, checked_q
from latentshield.worldmodels.base import LatentState, WorldModel

__all__ = ["HeldActionLookahead"]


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
        wm = self.world_model
        n = actions.shape[0]
        c = None if constraint is None else constraint.expand(n, *constraint.shape[1:])
        z = {k: v.expand(n, *v.shape[1:]) for k, v in state.items()}
        worst = torch.full((n,), torch.inf, device=features.device)
        for _ in range(self.horizon):
            z = wm.imagine(z, actions)
            f = wm.features(z)
            m = self.margin(f, c).float()
            if m.shape != (n,):
                raise RuntimeError(f"margin must return ({n},), got {tuple(m.shape)}")
            worst = torch.minimum(worst, m)
        if self.terminal_value:
            a_end, _ = checked_action(self.actor, f, c, actions.shape[-1])
            worst = torch.minimum(worst, checked_q(self.critic, f, a_end, c))
        v = checked_q(self.critic, features, safe[None], constraint)[0]
        return worst, v
