"""The diffusion policy's noise schedule and samplers: diffusers' `DDPMScheduler` and
`DDIMScheduler`, configured from a `DiffusionPolicyConfig`.

Notation (Ho et al. 2020; Song et al. 2021): noise levels t = 0 … T−1, β_t the variance added at
step t, ᾱ_t = ∏_{s ≤ t} (1 − β_s). The forward process (`DDPMScheduler.add_noise`) is

    x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · ε,     ε ~ N(0, I)

and the network predicts ε (``prediction_type="epsilon"``). One DDIM step from level t to
t' < t (t' = −1 means "clean", ᾱ_{−1} = 1) with x̂_0 = (x_t − √(1−ᾱ_t) ε̂) / √ᾱ_t is

    σ = η · √((1 − ᾱ_t') / (1 − ᾱ_t)) · √(1 − ᾱ_t / ᾱ_t')
    x_t' = √ᾱ_t' · x̂_0 + √(1 − ᾱ_t' − σ²) · ε̂ + σ · z,     z ~ N(0, I);

with η = 1 it is the DDPM posterior step (σ² = β̃_t, ``variance_type="fixed_small"``). With
``clip_sample`` x̂_0 is clipped to [−1, 1] and ε̂ recomputed from it
(``use_clipped_model_output``), Chi et al.'s setting.

Schedules: ``"squaredcos"`` is diffusers' ``"squaredcos_cap_v2"`` (Nichol & Dhariwal 2021:
ᾱ(t) = f(t)/f(0), f(t) = cos²(((t/T) + 0.008)/1.008 · π/2), β_t = min(1 − ᾱ(t+1)/ᾱ(t), 0.999));
``"linear"`` is β evenly spaced from 1e-4 to 0.02, both scaled by 1000/T (Ho et al.'s range for
any step count). diffusers keeps β and ᾱ in float32.

`sampler` picks the sampler of a sampling run: `DDPMScheduler` for ancestral sampling over all
T levels (η = 1, ``inference_steps == train_timesteps``: the paper preset), `DDIMScheduler`
otherwise. The visited levels come from the scheduler's ``timestep_spacing``: ``"trailing"``
(T−1, T−1−k, …, k = T / inference_steps) or ``"leading"`` (…, 2k, k, 0); the config requires
inference_steps to divide T, since diffusers' DDIM steps from t to t − ⌊T/n⌋.

diffusers is imported when a schedule is first built (it loads torch's compiler stack), so
importing the policy's modules stays cheap.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeAlias

import torch

from latentshield.policies.diffusion.config import DiffusionPolicyConfig

if TYPE_CHECKING:
    from diffusers import DDIMScheduler, DDPMScheduler

__all__ = ["Generators", "noise", "noise_scheduler", "sample_loop", "sampler",
           "scheduler_kwargs"]

#: Where sampling noise comes from: one CPU generator for the whole batch, one per batch row
#: (row b's noise then depends on its own generator only, so a chunk sampled in a batch uses
#: the numbers it would use sampled alone), or None (torch's global generator).
Generators: TypeAlias = "torch.Generator | Sequence[torch.Generator] | None"


def noise(shape: tuple[int, ...], generator: Generators, dtype: torch.dtype = torch.float32
          ) -> torch.Tensor:
    """Standard normal noise of `shape` (B, …) on the CPU from `generator` (`Generators`): a
    sequence draws row b from its b-th generator (its length must be B)."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, dtype=dtype)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"give one generator per batch row: {shape[0]} rows, {len(gens)} "
                         "generators")
    return torch.stack([torch.randn(shape[1:], generator=g, dtype=dtype) for g in gens])

_SCHEDULES = {"squaredcos": "squaredcos_cap_v2", "linear": "linear"}


def scheduler_kwargs(config: DiffusionPolicyConfig, *, clip_sample: bool | None = None,
                     spacing: str | None = None) -> dict[str, Any]:
    """The diffusers scheduler arguments (shared by DDPM and DDIM) of `config`'s schedule;
    `clip_sample` and `spacing` default to the config's."""
    if config.beta_schedule not in _SCHEDULES:
        raise ValueError(f"unknown beta schedule {config.beta_schedule!r}; valid: "
                         f"{sorted(_SCHEDULES)}")
    scale = 1000 / config.train_timesteps
    return {"num_train_timesteps": config.train_timesteps,
            "beta_schedule": _SCHEDULES[config.beta_schedule],
            "beta_start": 1e-4 * scale, "beta_end": 0.02 * scale,
            "clip_sample": config.clip_sample if clip_sample is None else bool(clip_sample),
            "clip_sample_range": 1.0, "prediction_type": "epsilon",
            "timestep_spacing": config.timestep_spacing if spacing is None else spacing}


def noise_scheduler(config: DiffusionPolicyConfig) -> DDPMScheduler:
    """The training schedule: a `DDPMScheduler` (``add_noise`` is the forward process)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(variance_type="fixed_small", **scheduler_kwargs(config))


def sampler(config: DiffusionPolicyConfig, *, inference_steps: int, eta: float,
            clip_sample: bool, spacing: str) -> DDPMScheduler | DDIMScheduler:
    """A scheduler ready to sample (its ``timesteps`` set): `DDPMScheduler` when η = 1 and all
    levels are visited, `DDIMScheduler` otherwise."""
    from diffusers import DDIMScheduler, DDPMScheduler

    # the run-time overrides go through the config's own checks (range, divisibility)
    config.replace(inference_steps=inference_steps, ddim_eta=eta, clip_sample=clip_sample,
                   timestep_spacing=spacing)
    kwargs = scheduler_kwargs(config, clip_sample=clip_sample, spacing=spacing)
    if eta == 1.0 and inference_steps == config.train_timesteps:
        scheduler = DDPMScheduler(variance_type="fixed_small", **kwargs)
    else:
        scheduler = DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **kwargs)
    scheduler.set_timesteps(inference_steps)
    return scheduler


def sample_loop(scheduler: DDPMScheduler | DDIMScheduler, denoise, x: torch.Tensor, *,
                eta: float, generator: Generators) -> torch.Tensor:
    """Run the reverse process from x = x_{T'} (B, …): ``denoise(x, t (B,) long) → ε̂``.

    The noise z of each stochastic step is drawn on the CPU from `generator` (`Generators`)
    after the network's evaluation, one tensor of x's shape per step that has σ > 0 (none for
    the last step to the clean level, none at all for η = 0), so a seed gives the same samples
    on any device.
    """
    from diffusers import DDPMScheduler

    b, device = x.shape[0], x.device
    levels = [int(t) for t in scheduler.timesteps]
    clip = bool(scheduler.config.clip_sample)
    for i, t in enumerate(levels):
        eps = denoise(x, torch.full((b,), t, device=device, dtype=torch.long))
        if isinstance(scheduler, DDPMScheduler):  # draws z from `generator` when t > 0
            # (diffusers draws a list of generators' noise row by row, as `noise` does)
            gen = generator if generator is None or isinstance(generator, torch.Generator) \
                else list(generator)
            x = scheduler.step(eps, t, x, generator=gen, return_dict=False)[0]
            continue
        z = None
        if eta > 0:  # σ = 0 on the last step: pass zeros rather than draw
            z = (noise(tuple(x.shape), generator, x.dtype).to(device)
                 if i + 1 < len(levels) else torch.zeros_like(x))
        x = scheduler.step(eps, t, x, eta=eta, use_clipped_model_output=clip,
                           variance_noise=z, return_dict=False)[0]
    return x
