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

Diffusion: ``train_timesteps`` noise levels with a ``beta_schedule`` ("squaredcos": Nichol &
Dhariwal's cosine schedule, Chi et al.'s choice; "linear": Ho et al.'s β from 1e-4 to 0.02,
rescaled to the number of steps). Sampling is DDIM over ``inference_steps`` evenly spaced noise
levels (``timestep_spacing``) with stochasticity ``ddim_eta`` (0: deterministic given the
initial noise; 1 with ``inference_steps == train_timesteps``: exactly ancestral DDPM sampling).
With ``clip_sample`` (Chi et al.'s setting) every step clips its estimate of the clean chunk x̂_0
to [−1, 1], the range of the library's actions: without it, the first step from pure noise at
ᾱ_{T−1} ≈ 2e-7 (cosine schedule) amplifies the network's error by 1/√ᾱ and 10-step DDIM
samples are garbage (measured: chunk MSE 0.85 against the demonstrations vs 0.06 with it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

DENOISERS = ("unet", "mlp")
BETA_SCHEDULES = ("squaredcos", "linear")
SPACINGS = ("trailing", "leading")


@dataclass(frozen=True)
class DiffusionPolicyConfig:
    """Every knob of the diffusion policy and of its training. Unknown keys and bad values are
    errors naming the field."""

    preset: str = "custom"
    # data interface
    image_size: int = 64
    proprio_dim: int = 2
    action_dim: int = 1
    # horizons (env steps)
    obs_horizon: int = 2
    action_horizon: int = 16
    n_action_steps: int = 8
    # observation encoder: stride-2 convs (depth d, 2d, 4d, … down to cnn_minres²) → linear
    cnn_depth: int = 16
    cnn_minres: int = 4
    obs_feature_dim: int = 64
    # noise-prediction network
    denoiser: str = "unet"
    unet_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    mlp_units: int = 512
    mlp_layers: int = 3
    # diffusion
    train_timesteps: int = 100
    beta_schedule: str = "squaredcos"
    inference_steps: int = 10
    ddim_eta: float = 0.0
    clip_sample: bool = True
    timestep_spacing: str = "trailing"
    # optimisation
    lr: float = 1e-4
    weight_decay: float = 1e-6
    adam_betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    grad_clip: float = 1.0
    batch_size: int = 64
    steps: int = 10_000
    ema_decay: float = 0.999
    random_shift: int = 0
    # bookkeeping
    checkpoint_every: int = 1000
    log_every: int = 50
    keep_optimizer_checkpoints: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("image_size", "proprio_dim", "action_dim", "obs_horizon", "action_horizon",
                    "n_action_steps", "cnn_depth", "cnn_minres", "obs_feature_dim",
                    "kernel_size", "n_groups", "step_embed_dim", "mlp_units", "mlp_layers",
                    "train_timesteps", "inference_steps", "batch_size", "steps",
                    "checkpoint_every", "log_every", "keep_optimizer_checkpoints")
        for name in positive:
            _check_int(name, getattr(self, name), low=1)
        for name in ("warmup_steps", "random_shift", "seed"):
            _check_int(name, getattr(self, name), low=0)
        if not isinstance(self.preset, str):
            raise ValueError(f"DiffusionPolicyConfig.preset must be a string, got "
                             f"{self.preset!r}")
        if self.denoiser not in DENOISERS:
            raise ValueError(f"DiffusionPolicyConfig.denoiser must be one of {DENOISERS}, got "
                             f"{self.denoiser!r}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"DiffusionPolicyConfig.beta_schedule must be one of "
                             f"{BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(f"DiffusionPolicyConfig.timestep_spacing must be one of {SPACINGS}, "
                             f"got {self.timestep_spacing!r}")
        if not isinstance(self.clip_sample, bool):
            raise ValueError(f"DiffusionPolicyConfig.clip_sample must be a bool, got "
                             f"{self.clip_sample!r}")
        dims = self.unet_dims
        if isinstance(dims, list):
            dims = tuple(dims)
        if (not isinstance(dims, tuple) or not dims
                or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in dims)):
            raise ValueError(f"DiffusionPolicyConfig.unet_dims must be a non-empty tuple of "
                             f"positive integers, got {self.unet_dims!r}")
        object.__setattr__(self, "unet_dims", dims)
        bad_groups = [d for d in dims if d % self.n_groups]
        if self.denoiser == "unet" and bad_groups:
            raise ValueError(f"DiffusionPolicyConfig.unet_dims {dims} must all be divisible by "
                             f"n_groups ({self.n_groups})")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"DiffusionPolicyConfig.kernel_size must be odd, got "
                             f"{self.kernel_size}")
        if self.denoiser == "unet" and self.action_horizon % 2 ** (len(dims) - 1):
            raise ValueError(
                f"DiffusionPolicyConfig.action_horizon {self.action_horizon} must be divisible "
                f"by 2^(len(unet_dims) − 1) = {2 ** (len(dims) - 1)} (the U-Net halves it per "
                "level)")
        if self.n_action_steps > self.action_horizon:
            raise ValueError(f"DiffusionPolicyConfig.n_action_steps ({self.n_action_steps}) "
                             f"cannot exceed action_horizon ({self.action_horizon})")
        if self.inference_steps > self.train_timesteps:
            raise ValueError(f"DiffusionPolicyConfig.inference_steps ({self.inference_steps}) "
                             f"cannot exceed train_timesteps ({self.train_timesteps})")
        ratio = self.image_size / self.cnn_minres
        stages = round(math.log2(ratio)) if ratio >= 1 else -1
        if stages < 1 or self.cnn_minres * 2**stages != self.image_size:
            raise ValueError(f"DiffusionPolicyConfig.image_size {self.image_size} must be "
                             f"cnn_minres ({self.cnn_minres}) times a power of two (e.g. 16, "
                             "32, 64, 128)")
        if not 0 <= self.random_shift < self.image_size // 2:
            raise ValueError(f"DiffusionPolicyConfig.random_shift must be in [0, image_size/2),"
                             f" got {self.random_shift}")
        for name in ("lr", "grad_clip"):
            _check_float(name, getattr(self, name), positive=True)
        for name in ("weight_decay", "ddim_eta", "ema_decay"):
            _check_float(name, getattr(self, name), positive=False)
        if not self.ema_decay < 1:
            raise ValueError(f"DiffusionPolicyConfig.ema_decay must be in [0, 1) (0 disables "
                             f"the EMA), got {self.ema_decay}")
        try:
            b1, b2 = (float(b) for b in self.adam_betas)
        except (TypeError, ValueError):
            raise ValueError(f"DiffusionPolicyConfig.adam_betas must be two numbers, got "
                             f"{self.adam_betas!r}") from None
        if not (0 <= b1 < 1 and 0 <= b2 < 1):
            raise ValueError(f"DiffusionPolicyConfig.adam_betas must lie in [0, 1), got "
                             f"{self.adam_betas!r}")
        object.__setattr__(self, "adam_betas", (b1, b2))
        for name in ("lr", "grad_clip", "weight_decay", "ddim_eta", "ema_decay"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # ---------------------------------------------------------------- derived
    @property
    def cnn_stages(self) -> int:
        """Stride-2 conv stages from image_size down to cnn_minres."""
        return round(math.log2(self.image_size / self.cnn_minres))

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

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> DiffusionPolicyConfig:
        """`paper`, `quick` or `tiny` by name, with fields overridden."""
        presets = {"paper": cls.paper, "quick": cls.quick, "tiny": cls.tiny}
        if name not in presets:
            raise ValueError(f"unknown diffusion-policy preset {name!r}; valid: "
                             f"{sorted(presets)}")
        return presets[name](**overrides)

    # ---------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DiffusionPolicyConfig:
        """Inverse of `to_dict`; unknown keys are errors."""
        _check_keys(data)
        data = dict(data)
        for key in ("unet_dims", "adam_betas"):
            if isinstance(data.get(key), list):
                data[key] = tuple(data[key])
        return cls(**data)

    def replace(self, **overrides: Any) -> DiffusionPolicyConfig:
        """A copy with some fields changed; an unknown field is an error naming it."""
        _check_keys(overrides)
        return dataclasses.replace(self, **overrides)


def _check_keys(data: Any) -> None:
    names = {f.name for f in dataclasses.fields(DiffusionPolicyConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown DiffusionPolicyConfig field(s) {unknown}; valid fields are "
                         f"{sorted(names)}")


def _check_int(name: str, value: Any, *, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        what = "a positive integer" if low == 1 else f"an integer ≥ {low}"
        raise ValueError(f"DiffusionPolicyConfig.{name} must be {what}, got {value!r}")


def _check_float(name: str, value: Any, *, positive: bool) -> None:
    ok = (not isinstance(value, bool) and isinstance(value, int | float)
          and math.isfinite(value) and (value > 0 if positive else value >= 0))
    if not ok:
        what = "positive" if positive else "non-negative"
        raise ValueError(f"DiffusionPolicyConfig.{name} must be a {what} finite number, got "
                         f"{value!r}")
