"""diffusers' schedulers and EMA in the diffusion policy reproduce the hand-written ones they
replaced (issue 17, point 4).

The reference math below is the library's former `schedule.py` (float64 schedule, DDIM update
as formulas) and its EMA (``lerp`` towards the weights with decay min(d, (1+k)/(10+k))). The
differences that remain are float32 rounding: diffusers keeps β and ᾱ in float32, and for the
cosine schedule ᾱ_{T−1} (where β is capped at 0.999, so 1 − β = 0.001 loses digits) is off by
1.3e-5 relative; every other level by < 1e-6.
"""

from __future__ import annotations

import math

import pytest
import torch

from latentshield.policies.diffusion import DiffusionPolicyConfig, DiffusionPolicyModel
from latentshield.policies.diffusion.schedule import noise_scheduler, sample_loop, sampler
from latentshield.policies.diffusion.train import TrainState

PRESETS = ("tiny", "quick", "paper")


# ---------------------------------------------------------------------- reference math
def ref_betas(schedule: str, timesteps: int) -> torch.Tensor:
    if schedule == "squaredcos":
        def f(t: float) -> float:
            return math.cos((t / timesteps + 0.008) / 1.008 * math.pi / 2) ** 2

        return torch.tensor([min(1 - f(t + 1) / f(t), 0.999) for t in range(timesteps)],
                            dtype=torch.float64)
    scale = 1000 / timesteps
    return torch.linspace(1e-4 * scale, 0.02 * scale, timesteps, dtype=torch.float64)


def ref_abar(cfg: DiffusionPolicyConfig) -> torch.Tensor:
    return torch.cumprod(1 - ref_betas(cfg.beta_schedule, cfg.train_timesteps), dim=0)


def ref_levels(T: int, n: int, spacing: str) -> list[int]:
    stride = T / n
    if spacing == "trailing":
        return [int(round(T - i * stride)) - 1 for i in range(n)]
    return [int(i * stride) for i in reversed(range(n))]


def ref_ddim_step(x, eps, at, ap, eta, noise, clip):
    x0 = (x - math.sqrt(1 - at) * eps) / math.sqrt(at)
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
        eps = (x - math.sqrt(at) * x0) / math.sqrt(1 - at)
    sigma = 0.0
    if eta > 0 and ap < 1:
        sigma = eta * math.sqrt((1 - ap) / (1 - at)) * math.sqrt(max(0.0, 1 - at / ap))
    out = math.sqrt(ap) * x0 + math.sqrt(max(0.0, 1 - ap - sigma**2)) * eps
    return out + sigma * noise if sigma > 0 else out


def ref_sample(cfg, net, shape, gen, *, steps, eta, clip, spacing):
    """The former `DiffusionPolicyModel.sample` loop, around a noise-prediction `net`."""
    abar = ref_abar(cfg).tolist()
    levels = ref_levels(cfg.train_timesteps, steps, spacing)
    x = torch.randn(shape, generator=gen)
    for i, t in enumerate(levels):
        prev = abar[levels[i + 1]] if i + 1 < len(levels) else 1.0
        eps = net(x, torch.full((shape[0],), t, dtype=torch.long))
        noise = torch.randn(shape, generator=gen) if eta > 0 and prev < 1 else None
        x = ref_ddim_step(x, eps, abar[t], prev, eta, noise, clip)
    return x


def toy_net(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """A fixed, smooth stand-in for the noise-prediction network."""
    s = (t.float() / 100).reshape(-1, *([1] * (x.dim() - 1)))
    return 0.8 * torch.tanh(x + 0.3 * s) + 0.2 * torch.sin(3 * x) - 0.1 * s


def preset(name: str, **overrides) -> DiffusionPolicyConfig:
    return DiffusionPolicyConfig.preset_named(name).replace(**overrides)


# ---------------------------------------------------------------------- schedule
@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize("schedule", ["squaredcos", "linear"])
def test_alphas_cumprod_match_the_reference(name, schedule):
    cfg = preset(name, beta_schedule=schedule)
    if schedule == "linear" and cfg.train_timesteps < 100:
        cfg = cfg.replace(train_timesteps=100)  # linear needs β_end = 0.02 · 1000/T < 1
    got = noise_scheduler(cfg).alphas_cumprod.double()
    want = ref_abar(cfg)
    rel = ((got - want) / want).abs()
    assert rel[:-1].max() < 1e-6  # float32 rounding
    assert rel[-1] < 2e-5  # the capped β_{T−1} = 0.999: 1 − β in float32
    # by hand: cosine ᾱ_0 = f(1)/f(0), f(t) = cos²((t/T + s)/(1 + s) · π/2)
    if schedule == "squaredcos":
        T = cfg.train_timesteps
        f = [math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2 for t in (0, 1)]
        assert got[0].item() == pytest.approx(f[1] / f[0], rel=1e-6)
    else:  # β from 1e-4 · 1000/T to 0.02 · 1000/T
        betas = noise_scheduler(cfg).betas
        assert betas[0].item() == pytest.approx(1e-3) and betas[-1].item() == pytest.approx(0.2)


@pytest.mark.parametrize("name", PRESETS)
def test_add_noise_is_the_forward_process(name):
    cfg = preset(name)
    abar = ref_abar(cfg)
    gen = torch.Generator().manual_seed(0)
    t = torch.arange(cfg.train_timesteps)
    x0 = torch.rand(len(t), cfg.action_horizon, cfg.action_dim, generator=gen) * 2 - 1
    eps = torch.randn(x0.shape, generator=gen)
    a = abar[t].reshape(-1, 1, 1)
    want = a.sqrt() * x0.double() + (1 - a).sqrt() * eps.double()
    got = noise_scheduler(cfg).add_noise(x0, eps, t)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=0, atol=2e-5)


@pytest.mark.parametrize("spacing", ["trailing", "leading"])
def test_the_visited_levels(spacing):
    cfg = DiffusionPolicyConfig.quick(timestep_spacing=spacing)
    for n, eta in ((10, 0.0), (100, 1.0), (20, 1.0), (4, 0.5), (1, 0.0)):
        s = sampler(cfg, inference_steps=n, eta=eta, clip_sample=True, spacing=spacing)
        assert s.timesteps.tolist() == ref_levels(100, n, spacing)
    assert ref_levels(100, 10, "trailing") == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert ref_levels(100, 10, "leading") == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    full = sampler(cfg, inference_steps=100, eta=1.0, clip_sample=True, spacing=spacing)
    assert type(full).__name__ == "DDPMScheduler"
    assert type(sampler(cfg, inference_steps=10, eta=1.0, clip_sample=True,
                        spacing=spacing)).__name__ == "DDIMScheduler"
    with pytest.raises(ValueError, match="must divide train_timesteps"):
        sampler(cfg, inference_steps=30, eta=0.0, clip_sample=True, spacing=spacing)
    with pytest.raises(ValueError, match="ddim_eta"):
        sampler(cfg, inference_steps=10, eta=1.5, clip_sample=True, spacing=spacing)


# ---------------------------------------------------------------------- sampling
CASES = [  # (preset, overrides of its sampling settings)
    ("tiny", {}), ("quick", {}), ("paper", {}),  # DDIM 4/20, DDIM 10/100 η=0, DDPM 100/100
    ("quick", {"eta": 0.5}), ("quick", {"eta": 1.0}), ("quick", {"spacing": "leading"}),
    ("quick", {"eta": 1.0, "spacing": "leading", "steps": 20}),
    ("paper", {"spacing": "leading"}), ("tiny", {"eta": 1.0, "steps": 20}),
    ("quick", {"clip": False}), ("paper", {"clip": False}),
]


@pytest.mark.parametrize(("name", "over"), CASES)
def test_reverse_process_matches_the_reference(name, over):
    """Same initial noise, same per-step noise (one generator stream), same toy network:
    the same chunks, and the generator ends in the same state (the same draws)."""
    cfg = preset(name)
    kw = {"steps": cfg.inference_steps, "eta": cfg.ddim_eta, "clip": cfg.clip_sample,
          "spacing": cfg.timestep_spacing} | over
    shape = (3, cfg.action_horizon, cfg.action_dim)
    g_ref, g_new = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    want = ref_sample(cfg, toy_net, shape, g_ref, **kw)
    s = sampler(cfg, inference_steps=kw["steps"], eta=kw["eta"], clip_sample=kw["clip"],
                spacing=kw["spacing"])
    got = sample_loop(s, toy_net, torch.randn(shape, generator=g_new), eta=kw["eta"],
                      generator=g_new)
    assert torch.equal(g_ref.get_state(), g_new.get_state())
    if kw["clip"]:
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    else:  # unclipped x̂_0 ≈ x / √ᾱ_{T−1} (~2000) carries ᾱ's float32 error: relative
        scale = want.abs().max().item()
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4 * scale)


def test_model_sample_matches_the_reference_loop():
    torch.manual_seed(0)
    cfg = DiffusionPolicyConfig.tiny()
    model = DiffusionPolicyModel(cfg).eval()
    images = torch.randint(0, 256, (2, 2, 16, 16, 3), dtype=torch.uint8)
    proprio = torch.rand(2, 2, 2)
    cond = model.encode(images, proprio)
    for steps, eta in ((4, 0.0), (20, 1.0), (5, 0.5)):
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            want = ref_sample(cfg, lambda x, t: model.denoiser(x, t, cond), (2, 16, 1), gen,
                              steps=steps, eta=eta, clip=True, spacing="trailing")
        got = model.sample(images, proprio, generator=torch.Generator().manual_seed(1),
                           inference_steps=steps, eta=eta)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


def test_loss_uses_the_forward_process():
    torch.manual_seed(0)
    cfg = DiffusionPolicyConfig.tiny()
    model = DiffusionPolicyModel(cfg)
    images = torch.randint(0, 256, (4, 2, 16, 16, 3), dtype=torch.uint8)
    proprio, actions = torch.rand(4, 2, 2), torch.rand(4, 16, 1) * 2 - 1
    loss, _ = model.loss(images, proprio, actions, generator=torch.Generator().manual_seed(3))
    gen = torch.Generator().manual_seed(3)
    t = torch.randint(0, cfg.train_timesteps, (4,), generator=gen)
    noise = torch.randn(actions.shape, generator=gen)
    a = ref_abar(cfg).float()[t].reshape(-1, 1, 1)
    x_t = a.sqrt() * actions + (1 - a).sqrt() * noise
    want = torch.nn.functional.mse_loss(model.denoiser(x_t, t, model.encode(images, proprio)),
                                        noise)
    assert loss.item() == pytest.approx(want.item(), rel=1e-5)


# ---------------------------------------------------------------------- EMA
def test_ema_matches_the_former_warmup_and_update():
    cfg = DiffusionPolicyConfig.tiny(ema_decay=0.9)
    torch.manual_seed(0)
    state = TrainState(cfg)
    ref = [p.detach().clone() for p in state.ema.parameters()]
    gen = torch.Generator().manual_seed(0)
    for k in range(1, 31):
        with torch.no_grad():
            for p in state.model.parameters():
                p.add_(torch.randn(p.shape, generator=gen) * 0.1)
        state.update_ema(k)
        decay = min(0.9, (1 + k) / (10 + k))
        assert state.ema_tracker.cur_decay_value == decay
        for e, p in zip(ref, state.model.parameters(), strict=True):
            e.lerp_(p.detach(), 1 - decay)
    for e, got in zip(ref, state.ema.parameters(), strict=True):
        torch.testing.assert_close(got, e, rtol=0, atol=1e-6)
    assert state.policy_model() is state.ema
    # the shadow parameters are the ema module's, also after .to()
    state = state.to(torch.float32)
    assert all(s is p for s, p in zip(state.ema_tracker.shadow_params, state.ema.parameters(),
                                      strict=True))
    assert state.ema_state()["optimization_step"] == 30
    state.load_ema_state(None, 7)  # a checkpoint written before the EMA's state was kept
    assert state.ema_tracker.optimization_step == 7
    with pytest.raises(RuntimeError, match="EMA out of step"):
        state.update_ema(3)
    plain = TrainState(cfg.replace(ema_decay=0.0))
    assert plain.ema is None and plain.policy_model() is plain.model
    plain.update_ema(1)
    assert plain.ema_state() is None
