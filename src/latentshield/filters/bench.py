"""Sampled-CBF filter latency against the number of action samples (latent-cbf-paper Table 3).

`bench_filter` times whole `SampledCBFFilter` calls (posterior stub, safety action, scoring, the
CBF test and the nearest-feasible choice) with paper-sized, untrained networks — speed does not
depend on the weights:

* critic Q and safety actor: `latentshield.reach.ddpg.Critic` / `Actor`, [512, 512, 512] with
  LayerNorm and ReLU, on 544-d features (RSSM deter 512 + stoch 32) and A-D actions;
* ``model_free``: scores Q(z, a_i) for all samples in one critic call (`QScorer`), either through
  the plain critic (``critic="plain"``) or through `SplitCritic`, which computes the feature part
  of the first layer once per call (``critic="split"``, built by `fast_cbf_filter`);
* ``model_based``: imagines z'_i = f(z, a_i) with an RSSM-like prior step (GRU deter 512,
  stoch 32) and scores Q(z'_i, π(z'_i)) (`ImaginedValueScorer`) in chunks of `chunk_size`
  samples, so that 7,600 samples fit in memory.

The posterior update inside each call is a cheap stub (no image encoder), so the numbers time
the filter itself. A sample count divisible by 19 uses the paper's Table 10 sampler (19 rows;
7,600 = 19 × 400) when A ≥ 6; other counts use a fixed random set that starts with the nominal
and the safe action. ``bfloat16`` runs the plain critic and the model-based scorer under
`torch.autocast(bfloat16)`; the split rows run `ScreenedCBFFilter` (bfloat16 scores, float32
decisions within `band` of the threshold; rows report ``refined_mean``), so the executed action
is the float32 filter's. ``band=0`` times pure bfloat16 decisions.

Times are wall-clock milliseconds per filter call (CUDA calls are synchronised by reading the
action back to the host, which every filter call does).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from latentshield.filters.base import SafetyFilter
from latentshield.filters.sampled_cbf import ModelBasedCBFFilter, SampledCBFFilter
from latentshield.filters.samplers import InterpolationSampler
from latentshield.filters.scoring import QScorer
from latentshield.filters.split import fast_cbf_filter
from latentshield.reach.ddpg import Actor, Critic

__all__ = ["KINDS", "PRECISIONS", "BenchWorldModel", "FixedSampler", "bench_filter",
           "bench_networks", "n_cells", "sampler_for"]

KINDS = ("model_free", "model_based")
CRITICS = ("plain", "split")
PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}
PAPER_HIDDEN = (512, 512, 512)
PROPRIO_DIM = 7


class BenchWorldModel(nn.Module):
    """An RSSM-like prior step for timing; `step` is a cheap stub standing in for the posterior.

    Features are cat([deter (D,), stoch (S,)]) of size D + S; ``imagine`` is one GRU prior step
    (Linear(S + A → H), GRUCell(H → D), Linear(D → H), Linear(H → 2S) whose mean is the next
    stochastic state through tanh). ``step`` maps ``obs["proprio"]`` (B, 7) to a state by one
    linear layer, so that different observations give different latent states.
    """

    def __init__(self, action_dim: int, *, deter: int = 512, stoch: int = 32,
                 hidden: int = 512, image_size: int = 64) -> None:
        super().__init__()
        self.deter, self.stoch = deter, stoch
        self.feature_dim = deter + stoch
        self.action_dim = action_dim
        self.image_size = image_size
        self.proprio_dim = PROPRIO_DIM
        self.img_in = nn.Linear(stoch + action_dim, hidden)
        self.gru = nn.GRUCell(hidden, deter)
        self.img_out = nn.Linear(deter, hidden)
        self.prior = nn.Linear(hidden, 2 * stoch)
        self.post = nn.Linear(PROPRIO_DIM, deter + stoch)

    @property
    def device(self) -> torch.device:
        return self.prior.weight.device

    def initial(self, batch_size: int) -> dict[str, torch.Tensor]:
        return {"deter": torch.zeros(batch_size, self.deter, device=self.device),
                "stoch": torch.zeros(batch_size, self.stoch, device=self.device)}

    def observe(self, obs, prev_actions, is_first, state=None):
        raise NotImplementedError("BenchWorldModel only supports step / imagine")

    def step(self, state, prev_action, obs, is_first=None) -> dict[str, torch.Tensor]:
        h = torch.tanh(self.post(obs["proprio"].float()))
        return {"deter": h[:, :self.deter], "stoch": h[:, self.deter:]}

    def imagine(self, state, action) -> dict[str, torch.Tensor]:
        x = nn.functional.silu(self.img_in(torch.cat([state["stoch"], action], -1)))
        deter = self.gru(x, state["deter"])
        h = nn.functional.silu(self.img_out(deter))
        mean, _ = self.prior(h).chunk(2, -1)
        return {"deter": deter, "stoch": torch.tanh(mean)}

    def features(self, state) -> torch.Tensor:
        return torch.cat([state["deter"], state["stoch"]], -1)


class FixedSampler:
    """The nominal, the safe action and n − 2 fixed uniform samples in [-1, 1]^A: (n, A)."""

    def __init__(self, n: int, action_dim: int, *, seed: int = 0,
                 device: str | torch.device = "cpu") -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        g = torch.Generator().manual_seed(seed)
        self.rest = (torch.rand(max(n - 2, 0), action_dim, generator=g) * 2 - 1).to(device)
        self.n = n

    @property
    def n_samples(self) -> int:
        return self.n

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        return torch.cat([nominal[None], safe[None], self.rest.to(nominal.device)])[: self.n]


def sampler_for(n: int, action_dim: int, *, seed: int = 0,
                device: str | torch.device = "cpu") -> tuple[Callable, str]:
    """(sampler of n samples, its name): Table 10 ("table10") for n % 19 == 0 and A ≥ 6, else
    `FixedSampler` ("fixed-random")."""
    if n % 19 == 0 and action_dim >= 6:
        return InterpolationSampler.table10(n // 19, action_dim=action_dim), "table10"
    return FixedSampler(n, action_dim, seed=seed, device=device), "fixed-random"


def bench_networks(action_dim: int, *, feature_dim: int = 544,
                   hidden: Sequence[int] = PAPER_HIDDEN, seed: int = 0,
                   device: str | torch.device = "cpu"
                   ) -> tuple[BenchWorldModel, Critic, Actor]:
    """Untrained (world model, critic, actor) in eval mode on `device`.

    feature_dim = deter + stoch with stoch = min(32, feature_dim // 2); the world model's GRU
    input width is hidden[0].
    """
    hidden = tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be positive widths, got {hidden!r}")
    if not isinstance(feature_dim, int) or feature_dim < 2:
        raise ValueError(f"feature_dim must be an integer ≥ 2, got {feature_dim!r}")
    torch.manual_seed(seed)
    stoch = min(32, feature_dim // 2)
    wm = BenchWorldModel(action_dim, deter=feature_dim - stoch, stoch=stoch, hidden=hidden[0])
    critic = Critic(feature_dim, action_dim, 0, hidden)
    actor = Actor(feature_dim, action_dim, 0, hidden)
    return tuple(m.to(device).eval() for m in (wm, critic, actor))  # type: ignore[return-value]


def _make_filter(kind: str, critic_kind: str, precision: str, wm: BenchWorldModel,
                 critic: Critic, actor: Actor, sampler: Callable, chunk_size: int,
                 band: float, compile: bool) -> SafetyFilter:
    common: dict[str, Any] = {"eps": 0.05, "alpha": 0.9, "sampler": sampler}
    dtype = PRECISIONS[precision]
    if kind == "model_free":
        if critic_kind == "split":
            return fast_cbf_filter(wm, critic, actor, precision=precision, band=band,
                                   compile=compile, **common)
        return SampledCBFFilter(wm, critic, actor, scorer=QScorer(critic, autocast=dtype),
                                **common)
    return ModelBasedCBFFilter(wm, critic, actor, chunk_size=chunk_size, autocast=dtype,
                               **common)


def bench_filter(samples: Sequence[int], action_dim: int = 7,
                 device: str | torch.device = "cpu", precision: str = "both",
                 repeats: int = 15, *, warmup: int = 3, chunk_size: int = 1024,
                 kinds: Sequence[str] = KINDS, critics: Sequence[str] = CRITICS,
                 feature_dim: int = 544, hidden: Sequence[int] = PAPER_HIDDEN, seed: int = 0,
                 band: float = 0.02, compile: bool = False,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Time sampled-CBF filter calls; → a JSON-ready dict with one row per cell.

    samples: sample counts N; precision: "float32", "bfloat16" or "both"; repeats: timed calls
    per cell after `warmup` untimed ones; kinds ⊆ {"model_free", "model_based"}; critics ⊆
    {"plain", "split"} (model-free rows only; model-based rows use the plain critic, whose
    imagined features are not shared); band: `ScreenedCBFFilter`'s float32 re-check band for
    the reduced-precision split rows (0: pure bfloat16 decisions); compile: `torch.compile`
    the bfloat16 split critic (it compiles in the untimed warm-up calls); feature_dim /
    hidden: network sizes (tests use tiny ones). `progress(1)` after each cell.

    Rows: kind, critic, samples, precision, sampler, median_ms, p95_ms (wall milliseconds per
    filter call), and peak_cuda_mb on CUDA. The dict also records device, device_name, threads
    (torch intra-op threads), torch version, sizes and settings.
    """
    device = torch.device(device)
    if precision != "both" and precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {[*PRECISIONS, 'both']}, got {precision!r}")
    precisions = list(PRECISIONS) if precision == "both" else [precision]
    for name, values, valid in (("kinds", kinds, KINDS), ("critics", critics, CRITICS)):
        if set(values) - set(valid) or not values:
            raise ValueError(f"{name} must be a non-empty subset of {list(valid)}, got "
                             f"{list(values)}")
    samples = [int(n) for n in samples]
    if not samples or min(samples) < 1:
        raise ValueError(f"samples must be positive integers, got {samples}")
    if not isinstance(repeats, int) or repeats < 1 or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"repeats must be ≥ 1 and warmup ≥ 0, got {repeats!r}, {warmup!r}")
    if not isinstance(action_dim, int) or action_dim < 1:
        raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}")
    wm, critic, actor = bench_networks(action_dim, feature_dim=feature_dim, hidden=hidden,
                                       seed=seed, device=device)
    rng = np.random.default_rng(seed)
    obs = {"image": np.zeros((wm.image_size, wm.image_size, 3), np.uint8),
           "proprio": rng.uniform(-1, 1, PROPRIO_DIM).astype(np.float32)}
    nominal = rng.uniform(-1, 1, action_dim).astype(np.float32)

    rows: list[dict[str, Any]] = []
    sampler_names: dict[str, str] = {}
    cells = [(k, c) for k in kinds for c in (critics if k == "model_free" else ("plain",))]
    for kind, critic_kind in cells:
        for prec in precisions:
            for n in samples:
                sampler, sampler_names[str(n)] = sampler_for(n, action_dim, seed=seed,
                                                             device=device)
                filt = _make_filter(kind, critic_kind, prec, wm, critic, actor, sampler,
                                    chunk_size, band, compile)
                filt.reset(obs)
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)
                info = None
                for _ in range(warmup):
                    _, info = filt(obs, nominal)
                times, refined = [], []
                for _ in range(repeats):
                    start = time.perf_counter()
                    _, info = filt(obs, nominal)
                    times.append((time.perf_counter() - start) * 1e3)
                    refined.append(getattr(filt, "last_refined", 0))
                assert info is not None and info.n_samples == n
                row: dict[str, Any] = {
                    "kind": kind, "critic": critic_kind, "samples": n, "precision": prec,
                    "sampler": sampler_names[str(n)],
                    "median_ms": round(float(np.median(times)), 4),
                    "p95_ms": round(float(np.percentile(times, 95)), 4),
                }
                if kind == "model_free" and critic_kind == "split" and prec != "float32":
                    row.update(band=band, compiled=compile, refined_mean=float(np.mean(refined)))
                if device.type == "cuda":
                    row["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20,
                                                1)
                rows.append(row)
                if progress is not None:
                    progress(1)
    return {
        "benchmark": "filter_speed",
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "precision": precision,
        "precisions": precisions,
        "feature_dim": int(wm.feature_dim),
        "action_dim": action_dim,
        "critic": f"MLP {list(int(h) for h in hidden)} LayerNorm ReLU (reach.ddpg.Critic)",
        "chunk_size": chunk_size,
        "band": band,
        "compile": compile,
        "repeats": repeats,
        "warmup": warmup,
        "samplers": sampler_names,
        "rows": rows,
    }


def n_cells(n_samples: int, precision: str = "both", kinds: Sequence[str] = KINDS,
            critics: Sequence[str] = CRITICS) -> int:
    """How many rows (timed cells) `bench_filter` produces: its `progress` total."""
    per_kind = sum(len(critics) if k == "model_free" else 1 for k in kinds)
    return per_kind * (len(PRECISIONS) if precision == "both" else 1) * n_samples
