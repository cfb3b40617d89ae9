"""Bellman targets of the discounted avoid problem, as pure functions, and the γ schedule.

The critic learns the fixed point of latent-cbf-paper eq. (7) / anysafe-paper eq. (10):

    Q(z, a) = (1 − γ) ℓ(z) + γ · min{ ℓ(z), Q̄(z′, a′) }

with ℓ the margin (negative in failure), z′ the imagined next state, a′ the bootstrap action
(the actor's, or the stored next action of the same policy) and Q̄ the target critic. With γ → 1
it recovers the undiscounted V = min{ℓ, max_a V(f(z, a))} (latent-cbf-paper eq. 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from latentshield.config import NON_NEGATIVE_INT, Config, checked, real

#: γ of a schedule, in [0, 1) (as `ValueConfig.gamma` declares it)
_GAMMA = real(0.0, 1.0, high_open=True)


def avoid_target(ell: torch.Tensor, q_next: torch.Tensor, gamma: float | torch.Tensor,
                 done: torch.Tensor | None = None) -> torch.Tensor:
    """y = (1 − γ)·ℓ + γ·min{ℓ, Q̄(z′, a′)}, elementwise over (B,).

    Where `done` is True (the imagined episode ended), there is no future: y = ℓ (the value of
    a terminal state is its margin, as in the undiscounted problem's last step).
    """
    if ell.shape != q_next.shape:
        raise ValueError(f"ell {tuple(ell.shape)} and q_next {tuple(q_next.shape)} must match")
    gamma_t = torch.as_tensor(gamma, dtype=ell.dtype, device=ell.device)
    if torch.any((gamma_t < 0) | (gamma_t > 1)):
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    y = (1.0 - gamma_t) * ell + gamma_t * torch.minimum(ell, q_next)
    if done is not None:
        y = torch.where(done.to(torch.bool), ell, y)
    return y


@dataclass(frozen=True)
class GammaSchedule(Config):
    """γ as a function of the update step.

    ``warmup`` steps at γ = 0 (the critic first fits ℓ), then either a fixed ``final`` γ
    (``anneal = 0``) or an anneal from ``start`` to ``final`` over ``anneal`` steps, linear in
    log(1 − γ) so that the effective horizon 1/(1 − γ) grows geometrically, then held.
    """

    final: float = checked(0.9999, _GAMMA)
    warmup: int = checked(0, NON_NEGATIVE_INT)
    start: float = checked(0.9, _GAMMA)
    anneal: int = checked(0, NON_NEGATIVE_INT)

    def _cross_check(self) -> None:
        if self.anneal and self.start > self.final:
            raise ValueError(f"GammaSchedule.start ({self.start}) must not exceed final "
                             f"({self.final})")

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return 0.0
        if self.anneal == 0:
            return self.final
        frac = min(1.0, (step - self.warmup) / self.anneal)
        log_gap = (1 - frac) * math.log(1 - self.start) + frac * math.log(1 - self.final)
        return 1.0 - math.exp(log_gap)
