"""`ValueConfig`: sizes and schedule of reachability learning in imagination (presets)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from latentshield.config import (
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    Config,
    checked,
    like,
    probability,
    real,
    text,
)
from latentshield.reach.ddpg import Bootstrap, DDPGConfig
from latentshield.reach.targets import GammaSchedule


@dataclass(frozen=True)
class ValueConfig(Config):
    """Reachability learning over a frozen world model (latent-cbf-paper Table 7 defaults).

    Each iteration resets `num_envs` imagined episodes of `horizon` steps from real data windows
    of `context` frames, drives each with the nominal policy (probability `mix`) or the exploring
    actor, stores the transitions, then does `updates_per_iter` DDPG updates whose bootstrap
    action a′ follows `bootstrap` (default ``"actor"``, see `latentshield.reach.ddpg`). γ follows
    `GammaSchedule(final=gamma, warmup=gamma_warmup, start=gamma_start, anneal=gamma_anneal)`.
    The learner's fields are declared as `DDPGConfig` declares them, with its defaults (latent-cbf
    Table 7) except ``exploration_std``.
    """

    LABEL = "value"

    preset: str = checked("custom", text())
    updates: int = checked(12_000, POSITIVE_INT)
    num_envs: int = checked(128, POSITIVE_INT)
    horizon: int = checked(8, POSITIVE_INT)
    context: int = checked(4, POSITIVE_INT)
    updates_per_iter: int = checked(64, POSITIVE_INT)
    warmup_transitions: int = checked(8192, NON_NEGATIVE_INT)
    mix: float = checked(0.5, probability())
    gamma: float = checked(0.9999, real(0.0, 1.0, high_open=True))
    gamma_warmup: int = checked(1000, NON_NEGATIVE_INT)
    gamma_start: float = checked(0.9, probability())  # the schedule starts at min(it, gamma)
    gamma_anneal: int = checked(6000, NON_NEGATIVE_INT)
    hidden: tuple[int, ...] = like(DDPGConfig, "hidden")
    critic_lr: float = like(DDPGConfig, "critic_lr")
    actor_lr: float = like(DDPGConfig, "actor_lr")
    tau: float = like(DDPGConfig, "tau")
    batch_size: int = like(DDPGConfig, "batch_size")
    replay_size: int = like(DDPGConfig, "replay_size")
    exploration_std: float = like(DDPGConfig, "exploration_std", 0.3)
    bootstrap: Bootstrap = like(DDPGConfig, "bootstrap")
    checkpoint_every: int = checked(2000, POSITIVE_INT)
    log_every: int = checked(100, POSITIVE_INT)
    seed: int = checked(0, NON_NEGATIVE_INT)
    #: conditioned runs only: the share of imagined episodes whose constraint is a later frame
    #: (1 to `hindsight_steps` steps on) of the data episode their start comes from instead of
    #: a random dataset frame (`reach.constraints.ConstraintSampler`); 0: anysafe eq. 7 as written
    hindsight: float = checked(0.0, probability())
    hindsight_steps: int = checked(32, POSITIVE_INT)

    ADDED_LATER = {"hindsight": 0.0, "hindsight_steps": 32}

    def ddpg(self) -> DDPGConfig:
        return DDPGConfig(hidden=self.hidden, critic_lr=self.critic_lr, actor_lr=self.actor_lr,
                          tau=self.tau, batch_size=self.batch_size, replay_size=self.replay_size,
                          exploration_std=self.exploration_std, bootstrap=self.bootstrap)

    def gamma_schedule(self) -> GammaSchedule:
        return GammaSchedule(final=self.gamma, warmup=self.gamma_warmup,
                             start=min(self.gamma_start, self.gamma), anneal=self.gamma_anneal)

    @classmethod
    def tiny(cls, **overrides: Any) -> ValueConfig:
        return cls(preset="tiny", updates=40, num_envs=16, horizon=4, context=2,
                   updates_per_iter=8, warmup_transitions=64, gamma_warmup=10, gamma_anneal=20,
                   hidden=(32, 32), batch_size=32, replay_size=2048, checkpoint_every=20,
                   log_every=10).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any) -> ValueConfig:
        """6k updates of 3 × 256 networks with a 500-update warm-up and a 3k-update γ anneal
        (a few minutes on 2 CPU cores)."""
        return cls(preset="quick", updates=6000, gamma_warmup=500, gamma_anneal=3000,
                   hidden=(256, 256, 256)).replace(**overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> ValueConfig:
        return cls(preset="paper", updates=200_000, num_envs=512, updates_per_iter=128,
                   gamma_warmup=10_000, gamma_anneal=100_000,
                   checkpoint_every=10_000).replace(**overrides)


__all__ = ["ValueConfig"]
