"""Diffusion-policy speed with diffusers' schedulers and EMA vs the former hand-written math,
as JSON (issue 17, point 4).

At a preset (default quick), in one process and interleaved (old, new, old, new, …) so that a
loaded machine slows both alike:

* ``train_step``: one update on a random batch of ``batch_size`` windows: loss (forward
  process), backward, gradient clipping, AdamW, EMA. New: `TrainState` (diffusers' `EMAModel`)
  and `DiffusionPolicyModel.loss` (`DDPMScheduler.add_noise`). Old: the same networks with the
  former q_sample (x_t = √ᾱ x_0 + √(1−ᾱ) ε, ᾱ float32) and the former EMA (``lerp_`` per
  parameter).
* ``sample``: one action chunk for one observation window (``inference_steps`` network
  evaluations). New: `DiffusionPolicyModel.sample`; old: the former DDIM loop written below.
* ``sample_overhead``: the same two loops around a network that returns zeros, i.e. what the
  schedulers themselves cost per chunk.

Medians over --repeats, in milliseconds, and new/old ratios.

Usage: python benchmarks/diffusion_speed.py [--preset quick] [--threads 1] [--repeats 20]
       [--device cpu]
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import time

import torch
import torch.nn.functional as F

from latentshield.policies.diffusion import DiffusionPolicyConfig, DiffusionPolicyModel
from latentshield.policies.diffusion.train import TrainState


# ---------------------------------------------------------------------- the former math
def old_abar(cfg: DiffusionPolicyConfig) -> torch.Tensor:
    T = cfg.train_timesteps
    if cfg.beta_schedule == "squaredcos":
        def f(t: float) -> float:
            return math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = torch.tensor([min(1 - f(t + 1) / f(t), 0.999) for t in range(T)],
                             dtype=torch.float64)
    else:
        betas = torch.linspace(1e-4 * 1000 / T, 0.02 * 1000 / T, T, dtype=torch.float64)
    return torch.cumprod(1 - betas, dim=0)


def old_ddim_step(x, eps, at, ap, eta, noise, clip):
    x0 = (x - math.sqrt(1 - at) * eps) / math.sqrt(at)
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
        eps = (x - math.sqrt(at) * x0) / math.sqrt(1 - at)
    sigma = 0.0
    if eta > 0 and ap < 1:
        sigma = eta * math.sqrt((1 - ap) / (1 - at)) * math.sqrt(max(0.0, 1 - at / ap))
    out = math.sqrt(ap) * x0 + math.sqrt(max(0.0, 1 - ap - sigma**2)) * eps
    return out + sigma * noise if sigma > 0 else out


def old_sample(cfg, abar64, denoise, b, device, gen):
    steps, eta, T = cfg.inference_steps, cfg.ddim_eta, cfg.train_timesteps
    stride = T / steps
    levels = [int(round(T - i * stride)) - 1 for i in range(steps)]
    if cfg.timestep_spacing == "leading":
        levels = [int(i * stride) for i in reversed(range(steps))]
    shape = (b, cfg.action_horizon, cfg.action_dim)
    x = torch.randn(shape, generator=gen).to(device)
    abar = abar64.tolist()
    for i, t in enumerate(levels):
        prev = abar[levels[i + 1]] if i + 1 < len(levels) else 1.0
        eps = denoise(x, torch.full((b,), t, device=device, dtype=torch.long))
        noise = torch.randn(shape, generator=gen).to(device) if eta > 0 and prev < 1 else None
        x = old_ddim_step(x, eps, abar[t], prev, eta, noise, cfg.clip_sample)
    return x


# ---------------------------------------------------------------------- timing
def _ms(fn, device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick", choices=["tiny", "quick", "paper"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = DiffusionPolicyConfig.preset_named(args.preset)
    torch.manual_seed(0)

    new = TrainState(cfg).to(device)
    old_model = copy.deepcopy(new.model)
    old_ema = copy.deepcopy(new.ema) if new.ema is not None else None
    abar64 = old_abar(cfg)
    abar32 = abar64.float().to(device)
    opts = {k: torch.optim.AdamW(m.parameters(), lr=cfg.lr, betas=cfg.adam_betas,
                                 weight_decay=cfg.weight_decay)
            for k, m in (("new", new.model), ("old", old_model))}
    B, S = cfg.batch_size, cfg.image_size
    images = torch.randint(0, 256, (B, cfg.obs_horizon, S, S, 3), dtype=torch.uint8,
                           device=device)
    proprio = torch.rand(B, cfg.obs_horizon, cfg.proprio_dim, device=device)
    actions = torch.rand(B, cfg.action_horizon, cfg.action_dim, device=device) * 2 - 1
    updates = {"new": 0, "old": 0}

    def step_new() -> None:
        loss, _ = new.model.loss(images, proprio, actions)
        opts["new"].zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(new.model.parameters(), cfg.grad_clip)
        opts["new"].step()
        updates["new"] += 1
        new.update_ema(updates["new"])

    def step_old() -> None:
        cond = old_model.encode(images, proprio)
        t = torch.randint(0, cfg.train_timesteps, (B,), device=device)
        noise = torch.randn(actions.shape, device=device)
        a = abar32[t].reshape(-1, 1, 1)
        loss = F.mse_loss(old_model.denoiser(a.sqrt() * actions + (1 - a).sqrt() * noise, t,
                                             cond), noise)
        opts["old"].zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(old_model.parameters(), cfg.grad_clip)
        opts["old"].step()
        updates["old"] += 1
        if old_ema is not None:
            k = updates["old"]
            decay = min(cfg.ema_decay, (1 + k) / (10 + k))
            with torch.no_grad():
                for e, p in zip(old_ema.parameters(), old_model.parameters(), strict=True):
                    e.lerp_(p, 1 - decay)

    policy_new: DiffusionPolicyModel = new.policy_model().eval()
    policy_old: DiffusionPolicyModel = (old_ema or old_model).eval()
    im1, pr1 = images[:1], proprio[:1]
    gens = {"new": torch.Generator().manual_seed(0), "old": torch.Generator().manual_seed(0)}

    @torch.no_grad()
    def sample_new() -> None:
        policy_new.sample(im1, pr1, generator=gens["new"])

    @torch.no_grad()
    def sample_old() -> None:
        cond = policy_old.encode(im1, pr1)
        old_sample(cfg, abar64, lambda x, t: policy_old.denoiser(x, t, cond), 1, device,
                   gens["old"])

    zero = torch.zeros(1, cfg.action_horizon, cfg.action_dim, device=device)

    class Zero(torch.nn.Module):  # scheduler cost only
        def forward(self, x, t, cond):
            return zero

    null = DiffusionPolicyModel(cfg).to(device)
    null.denoiser = Zero()

    def overhead_new() -> None:
        null.sample(im1, pr1, generator=gens["new"])

    def overhead_old() -> None:
        old_sample(cfg, abar64, lambda x, t: zero, 1, device, gens["old"])

    pairs = {"train_step": (step_old, step_new), "sample": (sample_old, sample_new),
             "sample_overhead": (overhead_old, overhead_new)}
    out: dict = {"preset": args.preset, "device": str(device), "threads": args.threads,
                 "repeats": args.repeats, "batch_size": B,
                 "inference_steps": cfg.inference_steps, "unit": "ms (median)"}
    for name, (f_old, f_new) in pairs.items():
        for _ in range(args.warmup):
            f_old(), f_new()
        times: dict[str, list[float]] = {"old": [], "new": []}
        for _ in range(args.repeats):
            times["old"].append(_ms(f_old, device))
            times["new"].append(_ms(f_new, device))
        med = {k: statistics.median(v) for k, v in times.items()}
        out[name] = {"old": round(med["old"], 3), "new": round(med["new"], 3),
                     "new_over_old": round(med["new"] / med["old"], 3)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
