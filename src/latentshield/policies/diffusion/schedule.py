"""DDPM noise schedules and the DDIM update, as pure functions of tensors.

Notation (Ho et al. 2020; Song et al. 2021): noise levels t = 0 … T−1, β_t the variance added at
step t, α_t = 1 − β_t, ᾱ_t = ∏_{s ≤ t} α_s. The forward process is

    x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · ε,     ε ~ N(0, I)

and the network predicts ε from (x_t, t, observation). One DDIM step from level t to level
t' < t (t' = −1 means "clean", ᾱ_{−1} = 1) with x̂_0 = (x_t − √(1−ᾱ_t) ε̂) / √ᾱ_t is

    σ = η · √((1 − ᾱ_t') / (1 − ᾱ_t)) · √(1 − ᾱ_t / ᾱ_t')
    x_t' = √ᾱ_t' · x̂_0 + √(1 − ᾱ_t' − σ²) · ε̂ + σ · z,     z ~ N(0, I).

With η = 1 and t' = t − 1 this is exactly the DDPM ancestral step (σ² = β̃_t, the posterior
variance, and the same posterior mean), so one sampler covers both. x̂_0 may be clipped to
the data's range (`ddim_step`'s ``clip``).
"""

from __future__ import annotations

import math

import torch

__all__ = ["alphas_cumprod", "betas", "ddim_step", "ddim_timesteps", "q_sample"]


def betas(schedule: str, timesteps: int) -> torch.Tensor:
    """β_t (T,) float64 of a named schedule.

    ``"squaredcos"`` (Nichol & Dhariwal 2021): ᾱ(t) = f(t)/f(0) with
    f(t) = cos²(((t/T) + s)/(1 + s) · π/2), s = 0.008, and β_t = min(1 − ᾱ(t+1)/ᾱ(t), 0.999).
    ``"linear"`` (Ho et al. 2020): β evenly spaced from 1e-4 to 0.02, both scaled by 1000/T
    so that other step counts keep the same total noise.
    """
    if isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"timesteps must be a positive integer, got {timesteps!r}")
    if schedule == "squaredcos":
        s = 0.008

        def f(t: float) -> float:
            return math.cos((t / timesteps + s) / (1 + s) * math.pi / 2) ** 2

        values = [min(1 - f(t + 1) / f(t), 0.999) for t in range(timesteps)]
        return torch.tensor(values, dtype=torch.float64)
    if schedule == "linear":
        scale = 1000 / timesteps
        return torch.linspace(1e-4 * scale, 0.02 * scale, timesteps, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}; valid: ['linear', 'squaredcos']")


def alphas_cumprod(beta: torch.Tensor) -> torch.Tensor:
    """ᾱ_t = ∏_{s ≤ t} (1 − β_s): (T,) → (T,)."""
    return torch.cumprod(1 - beta, dim=0)


def q_sample(x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor,
             abar: torch.Tensor) -> torch.Tensor:
    """Forward process: x_0 (B, …), levels t (B,) int, ε (B, …), ᾱ (T,) → x_t (B, …)."""
    a = abar.to(x0.dtype)[t].reshape(-1, *([1] * (x0.dim() - 1)))
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


def ddim_timesteps(train_timesteps: int, inference_steps: int,
                   spacing: str = "trailing") -> list[int]:
    """The levels visited at inference, descending (all of them, T−1 … 0, when the counts are
    equal). With k = T / inference_steps: ``"trailing"`` (Lin et al. 2024) visits T−1, T−1−k, …
    so that sampling starts at the level the network saw for pure noise; ``"leading"`` (DDIM's
    original spacing) visits …, 2k, k, 0 and starts below T−1."""
    if not 1 <= inference_steps <= train_timesteps:
        raise ValueError(f"inference_steps must be in [1, {train_timesteps}], got "
                         f"{inference_steps}")
    stride = train_timesteps / inference_steps
    if spacing == "trailing":
        return [int(round(train_timesteps - i * stride)) - 1 for i in range(inference_steps)]
    if spacing == "leading":
        return [int(i * stride) for i in reversed(range(inference_steps))]
    raise ValueError(f"unknown timestep spacing {spacing!r}; valid: ['leading', 'trailing']")


def ddim_step(x_t: torch.Tensor, eps: torch.Tensor, abar_t: float, abar_prev: float,
              eta: float, noise: torch.Tensor | None, clip: float | None = None
              ) -> torch.Tensor:
    """One DDIM update x_t → x_t' (any shape); see the module docstring.

    `abar_t` = ᾱ_t, `abar_prev` = ᾱ_t' (1.0 for the final, clean step); `noise` z of the same
    shape is needed when σ > 0. With `clip` c, the predicted x̂_0 is clipped to [−c, c] and ε̂
    recomputed from it, ε̂ = (x_t − √ᾱ_t x̂_0) / √(1 − ᾱ_t) (the ``clip_sample`` of Chi et al.'s
    sampler; near ᾱ_t = 0 an unclipped x̂_0 amplifies any error in ε̂ by 1/√ᾱ_t).
    """
    x0 = (x_t - math.sqrt(1 - abar_t) * eps) / math.sqrt(abar_t)
    if clip is not None:
        x0 = x0.clamp(-clip, clip)
        eps = (x_t - math.sqrt(abar_t) * x0) / math.sqrt(1 - abar_t)
    sigma = 0.0
    if eta > 0 and abar_prev < 1:
        sigma = eta * math.sqrt((1 - abar_prev) / (1 - abar_t)) * math.sqrt(
            max(0.0, 1 - abar_t / abar_prev))
    direction = math.sqrt(max(0.0, 1 - abar_prev - sigma**2))
    out = math.sqrt(abar_prev) * x0 + direction * eps
    if sigma > 0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        out = out + sigma * noise
    return out
