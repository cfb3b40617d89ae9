"""Typed configuration of the RSSM world model and its training schedule, with presets.

Presets are functions: `RSSMConfig.paper()` (latent-cbf-paper Table 4 / anysafe-paper Table IV
sizes, for a GPU), `RSSMConfig.quick()` (64² images, smaller widths, trains on 2 CPU cores in
about 20 minutes), `RSSMConfig.tiny()` (tests, seconds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from latentshield.config import (
    FLAG,
    NON_NEGATIVE_INT,
    NON_NEGATIVE_REAL,
    POSITIVE_INT,
    POSITIVE_REAL,
    Config,
    checked,
    doublings,
    integer,
    probability,
    real,
    text,
    tuple_of,
)

BACKEND = "rssm"


@dataclass(frozen=True)
class RSSMConfig(Config):
    """Every knob of the RSSM and of its training. Unknown keys and bad values are errors."""

    LABEL = "world-model"

    preset: str = checked("custom", text())
    # data interface
    image_size: int = checked(64, POSITIVE_INT)
    proprio_dim: int = checked(2, POSITIVE_INT)
    action_dim: int = checked(1, POSITIVE_INT)
    # networks
    cnn_depth: int = checked(32, POSITIVE_INT)
    cnn_kernel: int = checked(4, integer(4, 4, what="4 (stride 2, padding 1: the only one)"))
    cnn_minres: int = checked(4, POSITIVE_INT)
    mlp_units: int = checked(512, POSITIVE_INT)
    mlp_layers: int = checked(5, NON_NEGATIVE_INT)
    hidden: int = checked(512, POSITIVE_INT)
    deter: int = checked(512, POSITIVE_INT)
    stoch: int = checked(32, POSITIVE_INT)
    min_std: float = checked(0.1, POSITIVE_REAL)
    # loss: KL balancing with free nats (DreamerV3)
    kl_dyn: float = checked(0.5, NON_NEGATIVE_REAL)
    kl_rep: float = checked(0.1, NON_NEGATIVE_REAL)
    free_nats: float = checked(1.0, NON_NEGATIVE_REAL)
    image_scale: float = checked(1.0, POSITIVE_REAL)
    proprio_scale: float = checked(1.0, POSITIVE_REAL)
    sample_latent: bool = checked(True, FLAG)
    #: optional auxiliary target: a store array recorded in training data only (e.g. the
    #: simulator's privileged "state"), decoded from the features with a squared-error loss ×
    #: `aux_scale`; never an input, so a trained model needs it neither to observe nor to
    #: imagine. `aux_angle_dims` of it are angles, predicted as (cos, sin). "" / 0: none.
    aux_key: str = checked("", text())
    aux_dim: int = checked(0, NON_NEGATIVE_INT)
    aux_angle_dims: tuple[int, ...] = checked((), tuple_of(NON_NEGATIVE_INT, distinct=True))
    aux_scale: float = checked(1.0, POSITIVE_REAL)
    # optimisation
    lr: float = checked(1e-4, POSITIVE_REAL)
    adam_eps: float = checked(1e-8, POSITIVE_REAL)
    grad_clip: float = checked(1000.0, POSITIVE_REAL)
    batch_size: int = checked(32, POSITIVE_INT)
    seq_len: int = checked(16, POSITIVE_INT)
    steps: int = checked(40_000, POSITIVE_INT)
    #: autoencoder pre-training of the image encoder/decoder on single frames before the RSSM's
    #: own steps (`rssm/pretrain.py`; 0: none), its batch of independent frames and its lr
    ae_pretrain_steps: int = checked(0, NON_NEGATIVE_INT)
    ae_pretrain_batch: int = checked(32, POSITIVE_INT)
    ae_pretrain_lr: float = checked(1e-3, POSITIVE_REAL)
    #: gradient weight of pre-training pixels that differ from the data's median frame
    ae_pretrain_fg_weight: float = checked(1.0, real(1.0))
    # bookkeeping
    checkpoint_every: int = checked(1000, POSITIVE_INT)
    log_every: int = checked(50, POSITIVE_INT)
    keep_checkpoints: int = checked(2, POSITIVE_INT)
    holdout_fraction: float = checked(0.1, probability(low_open=True, high_open=True))
    seed: int = checked(0, NON_NEGATIVE_INT)
    # speed switches
    channels_last: bool = checked(False, FLAG)
    compile: bool = checked(False, FLAG)
    amp: bool = checked(False, FLAG)  # bfloat16 autocast: CUDA, or CPUs with AMX / AVX512-BF16
    fused_adam: bool = checked(True, FLAG)

    def _cross_check(self) -> None:
        if bool(self.aux_key) != (self.aux_dim > 0):
            raise ValueError(f"RSSMConfig.aux_key and aux_dim go together (a store key and its "
                             f"width >= 1, or '' and 0), got {self.aux_key!r}, {self.aux_dim!r}")
        if any(d >= self.aux_dim for d in self.aux_angle_dims):
            raise ValueError(f"RSSMConfig.aux_angle_dims must be distinct indices below aux_dim "
                             f"= {self.aux_dim}, got {self.aux_angle_dims!r}")
        doublings("RSSMConfig.image_size", self.image_size, self.cnn_minres, "cnn_minres")

    @property
    def cnn_stages(self) -> int:
        return doublings("image_size", self.image_size, self.cnn_minres, "cnn_minres")

    @property
    def feature_dim(self) -> int:
        return self.deter + self.stoch

    @property
    def total_steps(self) -> int:
        """Optimiser steps of a whole run: autoencoder pre-training plus the RSSM's steps."""
        return self.ae_pretrain_steps + self.steps

    @property
    def aux_target_dim(self) -> int:
        """Width of the auxiliary head's output: aux_dim plus one per angle (cos and sin)."""
        return self.aux_dim + len(self.aux_angle_dims)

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
