"""Typed configuration of the diffusion nominal policy and its training schedule, with presets.

Presets are functions: `DiffusionPolicyConfig.paper()` (latent-cbf-paper Table 5: action chunk
16, image chunk 2, batch 100, AdamW at 1e-4 with a cosine schedule, 500k iterations; 128² images
as in §9.2; Chi et al.'s U-Net widths, for a GPU), `DiffusionPolicyConfig.quick()` (64² images,
a small U-Net, trains on one CPU core in about 20 minutes), `DiffusionPolicyConfig.tiny()`
(tests, seconds).

Horizons (in env steps): the policy sees the last ``obs_horizon`` observations
(o_{t−1}, o_t) and predicts the ``action_horizon`` actions a_t … a_{t+H−1}; when it drives an env
itself it executes the first ``n_action_steps`` of them before sampling a new chunk (receding
horizon, Chi et al. 2024). Filters receive the whole chunk (H, A) instead.

Diffusion (diffusers' schedulers, `latentshield.policies.diffusion.schedule`):
``train_timesteps`` noise levels with a ``beta_schedule`` ("squaredcos": Nichol & Dhariwal's
cosine schedule, Chi et al.'s choice; "linear": Ho et al.'s β from 1e-4 to 0.02, rescaled to the
number of steps). Sampling is DDIM over ``inference_steps`` evenly spaced noise levels
(``timestep_spacing``; inference_steps must divide train_timesteps) with stochasticity
``ddim_eta`` in [0, 1] (0: deterministic given the initial noise; 1 with ``inference_steps ==
train_timesteps``: ancestral DDPM sampling, diffusers' `DDPMScheduler`).
With ``clip_sample`` (Chi et al.'s setting) every step clips its estimate of the clean chunk x̂_0
to [−1, 1], the range of the library's actions: without it, the first step from pure noise at
ᾱ_{T−1} ≈ 2e-7 (cosine schedule) amplifies the network's error by 1/√ᾱ and 10-step DDIM
samples are garbage.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from latentshield.config import (
    FLAG,
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    Config,
    checked,
    doublings,
    one_of,
    real,
    text,
    tuple_of,
)

DENOISERS = ("unet", "mlp")
#: which episodes of the store train the policy: every one, or those that reached the goal
DEMONSTRATIONS = ("all", "successful")
BETA_SCHEDULES = ("squaredcos", "linear")
SPACINGS = ("trailing", "leading")
_POSITIVE_FLOAT = real(0.0, low_open=True, as_float=True)
_NON_NEGATIVE_FLOAT = real(0.0, as_float=True)
_BELOW_ONE = real(0.0, 1.0, high_open=True, as_float=True)
_UNIT = real(0.0, 1.0, as_float=True)


@dataclass(frozen=True)
class DiffusionPolicyConfig(Config):
    """Every knob of the diffusion policy and of its training. Unknown keys and bad values are
    errors naming the field."""

    LABEL = "diffusion-policy"
    ADDED_LATER = {"demonstrations": "all"}  # runs before it trained on all

    preset: str = checked("custom", text())
    # data interface
    #: "successful": only the store's episodes whose termination is ``goal_reached`` (a
    #: scripted demonstrator's timed-out episodes teach the policy to dither; docs/pusht.md)
    demonstrations: str = checked("all", one_of(*DEMONSTRATIONS))
    image_size: int = checked(64, POSITIVE_INT)
    proprio_dim: int = checked(2, POSITIVE_INT)
    action_dim: int = checked(1, POSITIVE_INT)
    # horizons (env steps)
    obs_horizon: int = checked(2, POSITIVE_INT)
    action_horizon: int = checked(16, POSITIVE_INT)
    n_action_steps: int = checked(8, POSITIVE_INT)
    # observation encoder: stride-2 convs (depth d, 2d, 4d, … down to cnn_minres²) → linear
    cnn_depth: int = checked(16, POSITIVE_INT)
    cnn_minres: int = checked(4, POSITIVE_INT)
    obs_feature_dim: int = checked(64, POSITIVE_INT)
    # noise-prediction network
    denoiser: str = checked("unet", one_of(*DENOISERS))
    unet_dims: tuple[int, ...] = checked((64, 128, 256), tuple_of(POSITIVE_INT, min_len=1))
    kernel_size: int = checked(5, POSITIVE_INT)
    n_groups: int = checked(8, POSITIVE_INT)
    step_embed_dim: int = checked(64, POSITIVE_INT)
    mlp_units: int = checked(512, POSITIVE_INT)
    mlp_layers: int = checked(3, POSITIVE_INT)
    # diffusion
    train_timesteps: int = checked(100, POSITIVE_INT)
    beta_schedule: str = checked("squaredcos", one_of(*BETA_SCHEDULES))
    inference_steps: int = checked(10, POSITIVE_INT)
    ddim_eta: float = checked(0.0, _UNIT)
    clip_sample: bool = checked(True, FLAG)
    timestep_spacing: str = checked("trailing", one_of(*SPACINGS))
    # optimisation
    lr: float = checked(1e-4, _POSITIVE_FLOAT)
    weight_decay: float = checked(1e-6, _NON_NEGATIVE_FLOAT)
    adam_betas: tuple[float, float] = checked((0.95, 0.999), tuple_of(_BELOW_ONE, length=2))
    warmup_steps: int = checked(500, NON_NEGATIVE_INT)
    grad_clip: float = checked(1.0, _POSITIVE_FLOAT)
    batch_size: int = checked(64, POSITIVE_INT)
    steps: int = checked(10_000, POSITIVE_INT)
    #: 0 disables the EMA
    ema_decay: float = checked(0.999, _BELOW_ONE)
    random_shift: int = checked(0, NON_NEGATIVE_INT)
    # bookkeeping
    checkpoint_every: int = checked(1000, POSITIVE_INT)
    log_every: int = checked(50, POSITIVE_INT)
    keep_optimizer_checkpoints: int = checked(2, POSITIVE_INT)
    seed: int = checked(0, NON_NEGATIVE_INT)

    def _cross_check(self) -> None:
        unet, levels = self.denoiser == "unet", len(self.unet_dims) - 1
        for bad, problem in (
            (unet and any(d % self.n_groups for d in self.unet_dims),
             f"unet_dims {self.unet_dims} must all be divisible by n_groups ({self.n_groups})"),
            (self.kernel_size % 2 == 0, f"kernel_size must be odd, got {self.kernel_size}"),
            (unet and self.action_horizon % 2**levels,
             f"action_horizon {self.action_horizon} must be divisible by 2^(len(unet_dims) − 1) "
             f"= {2**levels} (the U-Net halves it per level)"),
            (self.n_action_steps > self.action_horizon, f"n_action_steps ({self.n_action_steps})"
             f" cannot exceed action_horizon ({self.action_horizon})"),
            (self.inference_steps > self.train_timesteps, f"inference_steps "
             f"({self.inference_steps}) cannot exceed train_timesteps ({self.train_timesteps})"),
            (self.train_timesteps % self.inference_steps, f"inference_steps "
             f"({self.inference_steps}) must divide train_timesteps ({self.train_timesteps}): "
             "diffusers' DDIM steps evenly, from t to t − train_timesteps // inference_steps"),
        ):
            if bad:
                raise ValueError(f"DiffusionPolicyConfig.{problem}")
        doublings("DiffusionPolicyConfig.image_size", self.image_size, self.cnn_minres,
                  "cnn_minres")
        if not self.random_shift < self.image_size // 2:
            raise ValueError(f"DiffusionPolicyConfig.random_shift must be in [0, image_size/2),"
                             f" got {self.random_shift}")

    # ---------------------------------------------------------------- derived
    @property
    def cnn_stages(self) -> int:
        """Stride-2 conv stages from image_size down to cnn_minres."""
        return doublings("image_size", self.image_size, self.cnn_minres, "cnn_minres")

    @property
    def cond_dim(self) -> int:
        """Width of the observation conditioning vector: obs_horizon × (image feature + P)."""
        return self.obs_horizon * (self.obs_feature_dim + self.proprio_dim)

    # ---------------------------------------------------------------- presets
    @classmethod
    def paper(cls, **overrides: Any) -> DiffusionPolicyConfig:
        """Table 5 (action chunk 16, image chunk 2, batch 100, AdamW 1e-4 cosine, 500k steps),
        128² images (§9.2), Chi et al.'s U-Net widths and DDPM sampling over all 100 levels."""
        return cls(preset="paper", image_size=128, cnn_depth=32, obs_feature_dim=256,
                   unet_dims=(256, 512, 1024), step_embed_dim=256, n_groups=8,
                   train_timesteps=100, inference_steps=100, ddim_eta=1.0, lr=1e-4,
                   batch_size=100, steps=500_000, warmup_steps=500, ema_decay=0.9999,
                   random_shift=8, checkpoint_every=25_000).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any) -> DiffusionPolicyConfig:
        """64² images, a small U-Net and a schedule that trains in about 20 minutes on one CPU
        core; DDIM with 10 steps at inference."""
        return cls(preset="quick", image_size=64, cnn_depth=16, obs_feature_dim=64,
                   unet_dims=(32, 64, 128), step_embed_dim=32, n_groups=8,
                   train_timesteps=100, inference_steps=10, ddim_eta=0.0, lr=1e-3,
                   batch_size=64, steps=6000, warmup_steps=200, ema_decay=0.995,
                   random_shift=2, checkpoint_every=500).replace(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> DiffusionPolicyConfig:
        """For tests: 16² images, a two-level U-Net and a few steps."""
        return cls(preset="tiny", image_size=16, cnn_depth=4, obs_feature_dim=8,
                   unet_dims=(8, 16), step_embed_dim=8, n_groups=4, mlp_units=32,
                   mlp_layers=2, train_timesteps=20, inference_steps=4, lr=1e-3, batch_size=8,
                   steps=6, warmup_steps=0, ema_decay=0.5, checkpoint_every=3,
                   log_every=2).replace(**overrides)
