"""Typed configuration of the RSSM world model and its training schedule, with presets.

Presets are functions: `RSSMConfig.paper()` (latent-cbf-paper Table 4 / anysafe-paper Table IV
sizes, for a GPU), `RSSMConfig.quick()` (64² images, smaller widths, trains on 2 CPU cores in
about 20 minutes), `RSSMConfig.tiny()` (tests, seconds).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

BACKEND = "rssm"


@dataclass(frozen=True)
class RSSMConfig:
    """Every knob of the RSSM and of its training. Unknown keys and bad values are errors."""

    preset: str = "custom"
    # data interface
    image_size: int = 64
    proprio_dim: int = 2
    action_dim: int = 1
    # networks
    cnn_depth: int = 32
    cnn_kernel: int = 4
    cnn_minres: int = 4
    mlp_units: int = 512
    mlp_layers: int = 5
    hidden: int = 512
    deter: int = 512
    stoch: int = 32
    min_std: float = 0.1
    # loss: KL balancing with free nats (DreamerV3)
    kl_dyn: float = 0.5
    kl_rep: float = 0.1
    free_nats: float = 1.0
    image_scale: float = 1.0
    proprio_scale: float = 1.0
    sample_latent: bool = True
    #: optional auxiliary target: a store array recorded in training data only (e.g. the
    #: simulator's privileged "state"), decoded from the features with a squared-error loss ×
    #: `aux_scale`; never an input, so a trained model needs it neither to observe nor to
    #: imagine. `aux_angle_dims` of it are angles, predicted as (cos, sin). "" / 0: none.
    aux_key: str = ""
    aux_dim: int = 0
    aux_angle_dims: tuple[int, ...] = ()
    aux_scale: float = 1.0
    # optimisation
    lr: float = 1e-4
    adam_eps: float = 1e-8
    grad_clip: float = 1000.0
    batch_size: int = 32
    seq_len: int = 16
    steps: int = 40_000
    #: autoencoder pre-training of the image encoder/decoder on single frames before the RSSM's
    #: own steps (`rssm/pretrain.py`; 0: none), its batch of independent frames and its lr
    ae_pretrain_steps: int = 0
    ae_pretrain_batch: int = 32
    ae_pretrain_lr: float = 1e-3
    #: gradient weight of pre-training pixels that differ from the data's median frame
    ae_pretrain_fg_weight: float = 1.0
    # bookkeeping
    checkpoint_every: int = 1000
    log_every: int = 50
    keep_checkpoints: int = 2
    holdout_fraction: float = 0.1
    seed: int = 0
    # speed switches
    channels_last: bool = False
    compile: bool = False
    amp: bool = False  # bfloat16 autocast: CUDA, or CPUs with AMX / AVX512-BF16
    fused_adam: bool = True

    def __post_init__(self) -> None:
        positive_ints = ("image_size", "proprio_dim", "action_dim", "cnn_depth", "cnn_kernel",
                         "cnn_minres", "mlp_units", "hidden", "deter", "stoch", "batch_size",
                         "seq_len", "steps", "checkpoint_every", "log_every", "keep_checkpoints",
                         "ae_pretrain_batch")
        for name in positive_ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RSSMConfig.{name} must be a positive integer, got {value!r}")
        if not isinstance(self.mlp_layers, int) or self.mlp_layers < 0:
            raise ValueError(f"RSSMConfig.mlp_layers must be >= 0, got {self.mlp_layers!r}")
        if (isinstance(self.ae_pretrain_steps, bool) or not isinstance(self.ae_pretrain_steps, int)
                or self.ae_pretrain_steps < 0):
            raise ValueError(f"RSSMConfig.ae_pretrain_steps must be an integer >= 0, got "
                             f"{self.ae_pretrain_steps!r}")
        object.__setattr__(self, "aux_angle_dims", tuple(self.aux_angle_dims))
        if (isinstance(self.aux_dim, bool) or not isinstance(self.aux_dim, int)
                or self.aux_dim < 0 or bool(self.aux_key) != (self.aux_dim > 0)):
            raise ValueError(f"RSSMConfig.aux_key and aux_dim go together (a store key and its "
                             f"width >= 1, or '' and 0), got {self.aux_key!r}, {self.aux_dim!r}")
        if not all(isinstance(d, int) and 0 <= d < self.aux_dim for d in self.aux_angle_dims) \
                or len(set(self.aux_angle_dims)) != len(self.aux_angle_dims):
            raise ValueError(f"RSSMConfig.aux_angle_dims must be distinct indices below aux_dim "
                             f"= {self.aux_dim}, got {self.aux_angle_dims!r}")
        if not self.aux_scale > 0:
            raise ValueError(f"RSSMConfig.aux_scale must be positive, got {self.aux_scale!r}")
        if not self.ae_pretrain_fg_weight >= 1:
            raise ValueError(f"RSSMConfig.ae_pretrain_fg_weight must be >= 1, got "
                             f"{self.ae_pretrain_fg_weight!r}")
        for name in ("min_std", "lr", "adam_eps", "grad_clip", "image_scale", "proprio_scale",
                     "ae_pretrain_lr"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"RSSMConfig.{name} must be a positive number, got {value!r}")
        for name in ("kl_dyn", "kl_rep", "free_nats"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"RSSMConfig.{name} must be a non-negative number, got {value!r}")
        ratio = self.image_size / self.cnn_minres
        stages = round(math.log2(ratio)) if ratio >= 1 else -1
        if stages < 1 or self.cnn_minres * 2**stages != self.image_size:
            raise ValueError(
                f"RSSMConfig.image_size {self.image_size} must be cnn_minres "
                f"({self.cnn_minres}) times a power of two (e.g. 16, 32, 64, 128)"
            )
        if self.cnn_kernel != 4:
            raise ValueError("RSSMConfig.cnn_kernel: only kernel 4 (stride 2, padding 1) is "
                             f"supported, got {self.cnn_kernel}")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"RSSMConfig.holdout_fraction must be in (0, 1), got "
                             f"{self.holdout_fraction!r}")

    @property
    def cnn_stages(self) -> int:
        return round(math.log2(self.image_size / self.cnn_minres))

    @property
    def feature_dim(self) -> int:
        return self.deter + self.stoch

    @property
    def total_steps(self) -> int:
        """Optimiser steps of a whole run: autoencoder pre-training plus the RSSM's steps."""
        return self.ae_pretrain_steps + self.steps

    # ---------------------------------------------------------------- presets
    @classmethod
    def paper(cls, **overrides: Any) -> RSSMConfig:
        """The seeds' sizes: 128², depth 32, deter 512, batch 32 × 16, 40k steps."""
        return cls(preset="paper", image_size=128, cnn_depth=32, mlp_units=512, mlp_layers=5,
                   hidden=512, deter=512, stoch=32, batch_size=32, seq_len=16, steps=40_000,
                   checkpoint_every=2000).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any) -> RSSMConfig:
        """64², smaller widths and a schedule that trains in about 20 minutes on one CPU core.

        Departures from the paper schedule, for the CPU budget: lr 1e-3 (not 1e-4); 8 × 8
        windows, because on these scenes the number of updates, not the frames per update,
        decides when the small car is found; and 3,000 steps of autoencoder pre-training on
        single frames (foreground pixels weighted ×10) before 6,000 RSSM steps. Without the
        pre-training the quick RSSM can stay on the "no car" reconstruction plateau for good
        (`rssm/pretrain.py`).
        """
        return cls(preset="quick", image_size=64, cnn_depth=16, mlp_units=128, mlp_layers=2,
                   hidden=256, deter=256, stoch=32, batch_size=8, seq_len=8, steps=6000,
                   ae_pretrain_steps=3000, ae_pretrain_fg_weight=10.0,
                   lr=1e-3, checkpoint_every=500).replace(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> RSSMConfig:
        """For tests: 16² images and a few steps."""
        return cls(preset="tiny", image_size=16, cnn_depth=4, mlp_units=16, mlp_layers=1,
                   hidden=32, deter=32, stoch=8, batch_size=4, seq_len=8, steps=6,
                   checkpoint_every=3, log_every=2).replace(**overrides)

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> RSSMConfig:
        presets = {"paper": cls.paper, "quick": cls.quick, "tiny": cls.tiny}
        if name not in presets:
            raise ValueError(f"unknown world-model preset {name!r}; valid: {sorted(presets)}")
        return presets[name](**overrides)

    # ---------------------------------------------------------------- JSON
    @property
    def aux_target_dim(self) -> int:
        """Width of the auxiliary head's output: aux_dim plus one per angle (cos and sin)."""
        return self.aux_dim + len(self.aux_angle_dims)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RSSMConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown RSSMConfig key(s) {unknown}")
        return cls(**data)

    def replace(self, **overrides: Any) -> RSSMConfig:
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown RSSMConfig field(s) {unknown}")
        return dataclasses.replace(self, **overrides)
