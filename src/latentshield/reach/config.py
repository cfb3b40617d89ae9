"""`ValueConfig`: sizes and schedule of reachability learning in imagination (presets)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from latentshield.reach.ddpg import BOOTSTRAP_MODES, Bootstrap, DDPGConfig
from latentshield.reach.targets import GammaSchedule


def _check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"ValueConfig.{name} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class ValueConfig:
    """Reachability learning over a frozen world model (latent-cbf-paper Table 7 defaults).

    Each iteration resets `num_envs` imagined episodes of `horizon` steps from real data windows
    of `context` frames, drives each with the nominal policy (probability `mix`) or the exploring
    actor, stores the transitions, then does `updates_per_iter` DDPG updates whose bootstrap
    action a′ follows `bootstrap` (default ``"actor"``, see `latentshield.reach.ddpg`). γ follows
    `GammaSchedule(final=gamma, warmup=gamma_warmup, start=gamma_start, anneal=gamma_anneal)`.
    """

    preset: str = "custom"
    updates: int = 12_000
    num_envs: int = 128
    horizon: int = 8
    context: int = 4
    updates_per_iter: int = 64
    warmup_transitions: int = 8192
    mix: float = 0.5
    gamma: float = 0.9999
    gamma_warmup: int = 1000
    gamma_start: float = 0.9
    gamma_anneal: int = 6000
    # the learner's fields default to `DDPGConfig`'s (latent-cbf Table 7), except exploration
    hidden: tuple[int, ...] = DDPGConfig.hidden
    critic_lr: float = DDPGConfig.critic_lr
    actor_lr: float = DDPGConfig.actor_lr
    tau: float = DDPGConfig.tau
    batch_size: int = DDPGConfig.batch_size
    replay_size: int = DDPGConfig.replay_size
    exploration_std: float = 0.3
    # a′ of the avoid target: "paper" (eq. 7: π̄(z′) for safety-policy transitions, the stored
    # next nominal action for nominal ones), "stored" or "actor" (see `latentshield.reach.ddpg`)
    bootstrap: Bootstrap = DDPGConfig.bootstrap
    checkpoint_every: int = 2000
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("updates", "num_envs", "horizon", "context", "updates_per_iter",
                     "checkpoint_every", "log_every", "batch_size", "replay_size"):
            _check_positive_int(name, getattr(self, name))
        for name in ("warmup_transitions", "gamma_warmup", "gamma_anneal", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"ValueConfig.{name} must be a non-negative integer, got "
                                 f"{value!r}")
        if not isinstance(self.mix, int | float) or not 0 <= self.mix <= 1:
            raise ValueError(f"ValueConfig.mix must be in [0, 1], got {self.mix!r}")
        if self.bootstrap not in BOOTSTRAP_MODES:
            raise ValueError(f"ValueConfig.bootstrap must be one of {list(BOOTSTRAP_MODES)}, got "
                             f"{self.bootstrap!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        self.ddpg()  # validates the learner's fields
        self.gamma_schedule()  # validates the schedule's fields

    def ddpg(self) -> DDPGConfig:
        return DDPGConfig(hidden=self.hidden, critic_lr=self.critic_lr, actor_lr=self.actor_lr,
                          tau=self.tau, batch_size=self.batch_size, replay_size=self.replay_size,
                          exploration_std=self.exploration_std, bootstrap=self.bootstrap)

    def gamma_schedule(self) -> GammaSchedule:
        return GammaSchedule(final=self.gamma, warmup=self.gamma_warmup,
                             start=min(self.gamma_start, self.gamma), anneal=self.gamma_anneal)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ValueConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown ValueConfig fields {unknown}")
        return cls(**data)

    def replace(self, **changes: Any) -> ValueConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def tiny(cls, **overrides: Any) -> ValueConfig:
        base = dict(preset="tiny", updates=40, num_envs=16, horizon=4, context=2,
                    updates_per_iter=8, warmup_transitions=64, gamma_warmup=10,
                    gamma_anneal=20, hidden=(32, 32), batch_size=32, replay_size=2048,
                    checkpoint_every=20, log_every=10)
        return cls(**{**base, **overrides})

    @classmethod
    def quick(cls, **overrides: Any) -> ValueConfig:
        """6k updates of 3 × 256 networks with a 500-update warm-up and a 3k-update γ anneal:
        about 3 minutes on 2 CPU cores (grid F1 0.960 on the anysafe acceptance run, against
        0.965 for 12k updates of the paper's 3 × 512 in 10 minutes)."""
        base = dict(preset="quick", updates=6000, gamma_warmup=500, gamma_anneal=3000,
                    hidden=(256, 256, 256))
        return cls(**{**base, **overrides})

    @classmethod
    def paper(cls, **overrides: Any) -> ValueConfig:
        base = dict(preset="paper", updates=200_000, num_envs=512, updates_per_iter=128,
                    gamma_warmup=10_000, gamma_anneal=100_000, checkpoint_every=10_000)
        return cls(**{**base, **overrides})

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> ValueConfig:
        presets = {"tiny": cls.tiny, "quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown value preset {name!r}; valid presets are "
                             f"{sorted(presets)}")
        return presets[name](**overrides)


__all__ = ["ValueConfig"]
