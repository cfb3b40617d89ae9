"""DDPG for the discounted avoid problem over world-model features (latent-cbf-paper Table 7).

A deterministic actor π(f[, c]) → [-1, 1]^A and a single critic Q(f, a[, c]), each an MLP of
[512, 512, 512] with LayerNorm and ReLU, with Polyak-averaged target networks. The critic
regresses the avoid target y = (1 − γ)ℓ + γ·min{ℓ, Q̄(f′, a′)} (`targets.avoid_target`); the
actor maximises Q(f, π(f)).

Bootstrap action a′ (`bootstrap_actions`, by the replay rows' ``nominal`` flag):

* ``"actor"`` (default): the target actor's π̄(f′[, c]) for every transition (standard DDPG),
  nominal-driven ones included. The critic then learns Q(z, a) = "take a, then π_safe", the
  quantity the filters read (latent-cbf eq. 5 takes Q(z, a) ≈ V(f_z(z, a))); nominal mixing
  still puts the nominal's states and actions into the replay. With ``"paper"`` the CBF keeps
  the task less often, because Q of the nominal's actions becomes the value of *continuing
  with the nominal*, which the CBF then compares with π_safe's value
  (docs/safe-and-successful.md).
* ``"paper"``: latent-cbf-paper eq. 7 and §5. Safety-policy (exploring-actor)
  transitions bootstrap with the target actor's a′ = π̄(f′[, c]), not the noisy action the
  exploring actor stored; nominal-driven transitions bootstrap with the stored next nominal
  action, so the critic also evaluates the nominal policy's actions (§5: a and a′ from the same
  policy).
* ``"stored"``: the stored next action for every transition (for safety transitions that is the
  exploring actor's noisy action at f′).

The `Critic.q` and `Actor.action` methods match the protocols of `latentshield.filters`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from latentshield.config import (
    NON_NEGATIVE_REAL,
    POSITIVE_INT,
    Config,
    checked,
    one_of,
    probability,
    tuple_of,
)
from latentshield.reach.targets import avoid_target


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """(Linear → LayerNorm → ReLU) per hidden width, then a Linear to `out_dim`."""
    widths = (in_dim, *hidden)
    layers = [m for d, h in zip(widths[:-1], widths[1:], strict=True)
              for m in (nn.Linear(d, h), nn.LayerNorm(h), nn.ReLU())]
    return nn.Sequential(*layers, nn.Linear(widths[-1], out_dim))


def _cat(features: torch.Tensor, constraint: torch.Tensor | None, expect: int) -> torch.Tensor:
    if expect == 0:
        if constraint is not None:
            raise ValueError("this network takes no constraint")
        return features
    if constraint is None:
        raise ValueError(f"this network needs a constraint (B, {expect})")
    if constraint.shape[0] == 1 and features.shape[0] > 1:
        constraint = constraint.expand(features.shape[0], -1)
    return torch.cat([features, constraint], -1)


class Critic(nn.Module):
    """Q(f, a[, c]) → (B,)."""

    def __init__(self, feature_dim: int, action_dim: int, constraint_dim: int = 0,
                 hidden: tuple[int, ...] = (512, 512, 512)) -> None:
        super().__init__()
        self.constraint_dim = constraint_dim
        self.net = mlp(feature_dim + constraint_dim + action_dim, hidden, 1)

    def q(self, features: torch.Tensor, actions: torch.Tensor,
          constraint: torch.Tensor | None = None) -> torch.Tensor:
        x = _cat(features, constraint, self.constraint_dim)
        return self.net(torch.cat([x, actions], -1)).squeeze(-1)


class Actor(nn.Module):
    """π(f[, c]) → (B, A) in [-1, 1] (tanh)."""

    def __init__(self, feature_dim: int, action_dim: int, constraint_dim: int = 0,
                 hidden: tuple[int, ...] = (512, 512, 512)) -> None:
        super().__init__()
        self.constraint_dim = constraint_dim
        self.net = mlp(feature_dim + constraint_dim, hidden, action_dim)

    def action(self, features: torch.Tensor, constraint: torch.Tensor | None = None
               ) -> torch.Tensor:
        return torch.tanh(self.net(_cat(features, constraint, self.constraint_dim)))


@torch.no_grad()
def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target ← (1 − τ)·target + τ·online, parameter by parameter."""
    if not 0 < tau <= 1:
        raise ValueError(f"tau must be in (0, 1], got {tau}")
    for pt, po in zip(target.parameters(), online.parameters(), strict=True):
        pt.lerp_(po, tau)


Bootstrap = Literal["paper", "stored", "actor"]
BOOTSTRAP_MODES: tuple[str, ...] = ("paper", "stored", "actor")


def bootstrap_actions(mode: str, next_action: torch.Tensor, nominal: torch.Tensor | None,
                      actor_action: torch.Tensor | None) -> torch.Tensor:
    """The bootstrap action a′ (B, A) of the avoid target for each replay row.

    `next_action` (B, A) is the stored next action, `nominal` (B,) bool flags the rows driven
    by the nominal policy and `actor_action` (B, A) is the target actor's π̄(f′[, c]).
    ``"paper"`` (latent-cbf-paper eq. 7, §5): the stored action where `nominal`, else
    `actor_action`; ``"stored"``: `next_action`; ``"actor"``: `actor_action`. Inputs a mode
    does not use may be None.
    """
    if mode not in BOOTSTRAP_MODES:
        raise ValueError(f"unknown bootstrap mode {mode!r}; valid modes are "
                         f"{list(BOOTSTRAP_MODES)}")
    if mode == "stored":
        return next_action
    if actor_action is None:
        raise ValueError(f"bootstrap={mode!r} needs the target actor's actions")
    if mode == "actor":
        return actor_action
    if nominal is None:
        raise ValueError("bootstrap='paper' needs the per-row 'nominal' flag (B,) bool of the "
                         "replay rows")
    if nominal.dtype != torch.bool or tuple(nominal.shape) != (next_action.shape[0],):
        raise ValueError(f"nominal must be a ({next_action.shape[0]},) bool tensor, got "
                         f"{tuple(nominal.shape)} {nominal.dtype}")
    return torch.where(nominal[:, None], next_action, actor_action)


@dataclass(frozen=True)
class DDPGConfig(Config):
    """latent-cbf-paper Table 7 defaults."""

    PRESETS = ()

    hidden: tuple[int, ...] = checked((512, 512, 512), tuple_of(POSITIVE_INT))
    critic_lr: float = checked(3e-4, NON_NEGATIVE_REAL)
    actor_lr: float = checked(1e-4, NON_NEGATIVE_REAL)
    tau: float = checked(0.005, probability(low_open=True))
    batch_size: int = checked(512, POSITIVE_INT)
    replay_size: int = checked(100_000, POSITIVE_INT)
    exploration_std: float = checked(0.1, NON_NEGATIVE_REAL)
    # a′ of the avoid target (see the module docstring): "paper" (eq. 7), "stored" or "actor"
    bootstrap: Bootstrap = checked("actor", one_of(*BOOTSTRAP_MODES))


class DDPG(nn.Module):
    """Actor, critic, their targets and optimisers; `update` does one DDPG step."""

    def __init__(self, feature_dim: int, action_dim: int, constraint_dim: int = 0,
                 config: DDPGConfig | None = None) -> None:
        super().__init__()
        self.config = config or DDPGConfig()
        h = self.config.hidden
        self.actor = Actor(feature_dim, action_dim, constraint_dim, h)
        self.critic = Critic(feature_dim, action_dim, constraint_dim, h)
        self.actor_target = Actor(feature_dim, action_dim, constraint_dim, h)
        self.critic_target = Critic(feature_dim, action_dim, constraint_dim, h)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=self.config.critic_lr)

    @torch.no_grad()
    def explore(self, features: torch.Tensor, constraint: torch.Tensor | None = None, *,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """π(f) plus Gaussian exploration noise, clipped to [-1, 1]."""
        a = self.actor.action(features, constraint)
        noise = torch.randn(a.shape, generator=generator, device="cpu").to(a.device)
        return (a + self.config.exploration_std * noise).clamp(-1.0, 1.0)

    @torch.no_grad()
    def target(self, batch: dict[str, torch.Tensor], gamma: float) -> torch.Tensor:
        """The avoid target y (B,) = (1 − γ)ℓ + γ·min{ℓ, Q̄(f′, a′[, c])} of `batch`, with a′
        from `bootstrap_actions` under ``config.bootstrap`` (latent-cbf-paper eq. 7)."""
        c = batch.get("constraint")
        mode = self.config.bootstrap
        actor_action = (self.actor_target.action(batch["next_features"], c)
                        if mode != "stored" else None)
        a_next = bootstrap_actions(mode, batch["next_action"], batch.get("nominal"),
                                   actor_action)
        q_next = self.critic_target.q(batch["next_features"], a_next, c)
        return avoid_target(batch["margin"], q_next, gamma, batch["done"])

    def update(self, batch: dict[str, torch.Tensor], gamma: float, *,
               update_actor: bool = True) -> dict[str, float]:
        """One critic step on the avoid target (`target`), then (optionally) one actor step,
        then Polyak.

        `batch` has features, action, margin, next_features, next_action, done, nominal (the
        flag ``bootstrap="paper"`` reads) and, for a conditioned learner, constraint (see
        `ReplayBuffer`).
        """
        c = batch.get("constraint")
        y = self.target(batch, gamma)
        q = self.critic.q(batch["features"], batch["action"], c)
        critic_loss = (q - y).square().mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        out = {"value/critic_loss": float(critic_loss.detach()),
               "value/q_mean": float(q.detach().mean()), "value/target_mean": float(y.mean())}
        if update_actor:
            # the critic is frozen for the actor's step: the actor's gradient is the same, and
            # the critic's own gradient of this loss, which the next critic step would discard,
            # is not computed
            self.critic.requires_grad_(False)
            try:
                actor_loss = -self.critic.q(batch["features"],
                                            self.actor.action(batch["features"], c), c).mean()
                self.actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
            finally:
                self.critic.requires_grad_(True)
            self.actor_opt.step()
            out["value/actor_loss"] = float(actor_loss.detach())
        polyak(self.critic_target, self.critic, self.config.tau)
        polyak(self.actor_target, self.actor, self.config.tau)
        return out
