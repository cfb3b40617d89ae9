"""The diffusion policy's networks: observation encoder, noise-prediction networks, and the
model that ties them to the noise schedule (training loss and DDIM sampling).

Shapes: B batch, T_o = ``obs_horizon`` frames, H_a = ``action_horizon`` actions, A action dims,
P proprio dims, S image side.

* `ObservationEncoder`: images (B, T_o, S, S, 3) uint8 and proprio (B, T_o, P) → conditioning
  (B, T_o · (F + P)). Each frame goes through the same stride-2 CNN (GroupNorm, Mish) down to
  ``cnn_minres``², is flattened (keeping *where* the car, goal and obstacles are) and projected
  to F = ``obs_feature_dim``; the heading [cos θ, sin θ] is appended unchanged.
* `ConditionalUnet1D`: a 1-D temporal conv U-Net over the action chunk whose residual blocks
  are modulated by FiLM (per-channel scale and bias) from [step embedding, conditioning], in
  the spirit of Chi et al. (2024); each level halves the chunk length.
* `MLPDenoiser`: the flattened chunk, step embedding and conditioning through an MLP (a lighter
  alternative, ``denoiser="mlp"``).
* `DiffusionPolicyModel`: ε-prediction loss and DDIM / DDPM sampling with diffusers'
  schedulers (`latentshield.policies.diffusion.schedule`). Images are scaled to [−0.5, 0.5];
  actions are used as they are, since the library's actions are already normalised to
  [−1, 1] (the identity is the normaliser).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.policies.diffusion.mish import Mish
from latentshield.policies.diffusion.schedule import (
    Generators,
    noise_scheduler,
    sample_loop,
    sampler,
)
from latentshield.policies.diffusion.schedule import noise as draw_noise

__all__ = ["ConditionalUnet1D", "DiffusionPolicyModel", "MLPDenoiser", "ObservationEncoder",
           "sinusoidal_embedding"]


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer-style embedding of noise levels: (B,) → (B, dim)."""
    half = dim // 2
    freq = torch.exp(-math.log(10_000) * torch.arange(half, device=t.device) / max(half - 1, 1))
    angle = t.float()[:, None] * freq[None]
    emb = torch.cat([angle.sin(), angle.cos()], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


def _group_norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(groups, channels), channels)


class ObservationEncoder(nn.Module):
    """(B, T_o, S, S, 3) uint8 + (B, T_o, P) → (B, T_o · (F + P)); see the module docstring."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(config.cnn_stages):
            c_out = config.cnn_depth * 2**i
            layers += [nn.Conv2d(c_in, c_out, 4, 2, 1), _group_norm(c_out, 8), Mish()]
            c_in = c_out
        self.cnn = nn.Sequential(*layers)
        flat = c_in * config.cnn_minres**2
        self.project = nn.Sequential(nn.Linear(flat, config.obs_feature_dim),
                                     nn.LayerNorm(config.obs_feature_dim))
        self.image_size = config.image_size

    def forward(self, images: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        b, t = images.shape[:2]
        x = images.reshape(b * t, *images.shape[2:]).permute(0, 3, 1, 2)
        x = x.float() / 255.0 - 0.5
        feat = self.project(self.cnn(x).flatten(1)).reshape(b, t, -1)
        return torch.cat([feat, proprio.float()], dim=-1).flatten(1)


class _StepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t, self.dim))


class _ConvBlock(nn.Module):
    """Conv1d → GroupNorm → Mish, length-preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                                 _group_norm(c_out, groups), Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the first's output is scaled and shifted per channel by the condition."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = _ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = _ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond)[:, :, None].chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """ε̂ = net(x_t (B, H_a, A), t (B,), cond (B, C)) → (B, H_a, A)."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        dims, k, g = config.unet_dims, config.kernel_size, config.n_groups
        self.step = _StepEmbedding(config.step_embed_dim)
        cond = config.step_embed_dim + config.cond_dim
        self.down = nn.ModuleList()
        c_in = config.action_dim
        for i, d in enumerate(dims):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([
                _FiLMResBlock(c_in, d, cond, k, g), _FiLMResBlock(d, d, cond, k, g),
                nn.Identity() if last else nn.Conv1d(d, d, 3, stride=2, padding=1)]))
            c_in = d
        self.mid = nn.ModuleList([_FiLMResBlock(dims[-1], dims[-1], cond, k, g),
                                  _FiLMResBlock(dims[-1], dims[-1], cond, k, g)])
        self.up = nn.ModuleList()
        for d_out, d_in in zip(reversed(dims[:-1]), reversed(dims[1:]), strict=True):
            self.up.append(nn.ModuleList([
                _FiLMResBlock(2 * d_in, d_out, cond, k, g), _FiLMResBlock(d_out, d_out, cond, k, g),
                nn.ConvTranspose1d(d_out, d_out, 4, stride=2, padding=1)]))
        self.head = nn.Sequential(_ConvBlock(dims[0], dims[0], k, g),
                                  nn.Conv1d(dims[0], config.action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step(t), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, A, H_a)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, c)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, c), c))
        return self.head(h).transpose(1, 2)


class MLPDenoiser(nn.Module):
    """ε̂ from [flattened x_t, step embedding, cond] through an MLP (Mish, LayerNorm)."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        self.step = _StepEmbedding(config.step_embed_dim)
        n = config.action_horizon * config.action_dim
        width = n + config.step_embed_dim + config.cond_dim
        layers: list[nn.Module] = []
        for _ in range(config.mlp_layers):
            layers += [nn.Linear(width, config.mlp_units), nn.LayerNorm(config.mlp_units),
                       Mish()]
            width = config.mlp_units
        layers.append(nn.Linear(width, n))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = torch.cat([x.flatten(1), self.step(t), cond], dim=-1)
        return self.net(h).reshape(x.shape)


class DiffusionPolicyModel(nn.Module):
    """Encoder + denoiser + noise schedule; see the module docstring."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        if not isinstance(config, DiffusionPolicyConfig):
            raise TypeError(f"config must be a DiffusionPolicyConfig, got "
                            f"{type(config).__name__}")
        self.config = config
        self.encoder = ObservationEncoder(config)
        self.denoiser = (ConditionalUnet1D(config) if config.denoiser == "unet"
                         else MLPDenoiser(config))
        # diffusers schedulers (no tensors in the state_dict): the training one, and the
        # samplers by (steps, η, clip, spacing), built on first use
        self.noise_scheduler = noise_scheduler(config)
        self._samplers: dict[tuple, object] = {}

    def _check(self, images: torch.Tensor, proprio: torch.Tensor) -> None:
        cfg = self.config
        want = (cfg.obs_horizon, cfg.image_size, cfg.image_size, 3)
        if images.dim() != 5 or tuple(images.shape[1:]) != want:
            raise ValueError(f"images must have shape (B, {', '.join(map(str, want))}), got "
                             f"{tuple(images.shape)}")
        if tuple(proprio.shape) != (images.shape[0], cfg.obs_horizon, cfg.proprio_dim):
            raise ValueError(f"proprio must have shape (B, {cfg.obs_horizon}, "
                             f"{cfg.proprio_dim}), got {tuple(proprio.shape)}")

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(B, T_o, S, S, 3) uint8, (B, T_o, P) → conditioning (B, C)."""
        self._check(images, proprio)
        return self.encoder(images, proprio)

    def loss(self, images: torch.Tensor, proprio: torch.Tensor, actions: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Denoising loss E‖ε̂(x_t, t, o) − ε‖² of target chunks `actions` (B, H_a, A).

        Levels t ~ U{0 … T−1} and ε ~ N(0, I) are drawn from `generator` (default: torch's
        global RNG), on the model's device.
        """
        cfg = self.config
        b = actions.shape[0]
        if tuple(actions.shape[1:]) != (cfg.action_horizon, cfg.action_dim):
            raise ValueError(f"actions must have shape (B, {cfg.action_horizon}, "
                             f"{cfg.action_dim}), got {tuple(actions.shape)}")
        cond = self.encode(images, proprio)
        device = actions.device
        t = torch.randint(0, cfg.train_timesteps, (b,), device=device, generator=generator)
        noise = torch.randn(actions.shape, device=device, generator=generator)
        x_t = self.noise_scheduler.add_noise(actions.float(), noise, t)
        eps = self.denoiser(x_t, t, cond)
        loss = F.mse_loss(eps, noise)
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def sample(self, images: torch.Tensor, proprio: torch.Tensor, *,
               generator: Generators = None, inference_steps: int | None = None,
               eta: float | None = None, clip_sample: bool | None = None,
               spacing: str | None = None) -> torch.Tensor:
        """DDIM (or, with η = 1 over all levels, DDPM) samples of action chunks → (B, H_a, A)
        float32.

        Noise is drawn on the CPU from `generator` (so a seed gives the same chunk on any
        device): the initial x_{T'}, then one tensor per stochastic step. A sequence of B
        generators draws row b's noise from the b-th (`schedule.noise`), so a chunk sampled in
        a batch uses the numbers it would use alone. `inference_steps`,
        `eta`, `clip_sample` (clip each step's x̂_0 to [−1, 1]) and `spacing` default to the
        config's. The returned chunk itself is not clipped.
        """
        cfg = self.config
        key = (cfg.inference_steps if inference_steps is None else int(inference_steps),
               cfg.ddim_eta if eta is None else float(eta),
               cfg.clip_sample if clip_sample is None else bool(clip_sample),
               cfg.timestep_spacing if spacing is None else spacing)
        scheduler = self._samplers.get(key)
        if scheduler is None:
            if len(self._samplers) >= 8:
                self._samplers.clear()
            scheduler = self._samplers[key] = sampler(cfg, inference_steps=key[0], eta=key[1],
                                                      clip_sample=key[2], spacing=key[3])
        cond = self.encode(images, proprio)
        shape = (cond.shape[0], cfg.action_horizon, cfg.action_dim)
        x = draw_noise(shape, generator).to(cond.device)
        return sample_loop(scheduler, lambda x, t: self.denoiser(x, t, cond), x, eta=key[1],
                           generator=generator)
