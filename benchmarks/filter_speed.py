"""Sampled-CBF filter latency vs number of action samples (latent-cbf-paper Table 3), as JSON.

Model-free scores Q(z, a) for every sample in one call of a [512, 512, 512] SiLU MLP critic on
544-d features and 7-D actions. Model-based imagines z' = f(z, a) for every sample with an
RSSM-like prior step (deter 512 GRU, stoch 32, features 544), then scores Q(z', π(z')) with a
[512, 512, 512] actor, in chunks of --chunk samples. Weights are random: speed does not depend on
them. The posterior update inside each call is a cheap stub (no image encoder), so the numbers
time the filter itself. 7,600 = 19 × 400 samples use the paper's Table 10 sampler; other counts
use a fixed random set that includes the nominal and the safe action. `_bf16` kinds run the
networks under torch.autocast(bfloat16). `_split` kinds use the same critic function computed
with its first layer split: the filter hands the critic features as a stride-0 expanded view, so
the critic computes W_f·f once and only W_a·a per sample (a critic-side optimisation).

Usage: python benchmarks/filter_speed.py [--device cpu|cuda] [--threads 1]
       [--samples 10 30 50 3800 7600] [--repeats 15] [--kinds model_free model_based ...]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

KINDS = ("model_free", "model_free_bf16", "model_free_split", "model_free_split_bf16",
         "model_based", "model_based_bf16")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    parser.add_argument("--samples", type=int, nargs="+", default=[10, 30, 50, 3800, 7600])
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--repeats", type=int, default=15, help="timed calls per cell")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--chunk", type=int, default=1024, help="model-based chunk size")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import time

    import numpy as np
    import torch
    from torch import nn

    from latentshield.filters import (
        InterpolationSampler,
        ModelBasedCBFFilter,
        QScorer,
        SampledCBFFilter,
    )

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    A, DETER, STOCH, P = 7, 512, 32, 7
    F = DETER + STOCH

    def mlp(n_in: int, n_out: int) -> nn.Sequential:
        return nn.Sequential(nn.Linear(n_in, 512), nn.SiLU(), nn.Linear(512, 512), nn.SiLU(),
                             nn.Linear(512, 512), nn.SiLU(), nn.Linear(512, n_out))

    class Critic(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = mlp(F + A, 1)

        def q(self, features, actions, constraint=None):
            return self.net(torch.cat([features, actions], -1))[:, 0]

    class SplitCritic(Critic):
        """Same function; the feature half of layer 1 is computed once for expanded features."""

        def q(self, features, actions, constraint=None):
            if features.shape[0] == 1 or features.stride(0) != 0:
                return super().q(features, actions)
            first = self.net[0]
            w_f, w_a = first.weight[:, :F], first.weight[:, F:]
            h = nn.functional.linear(actions, w_a, first.bias + features[:1] @ w_f.T)
            for layer in list(self.net)[1:]:
                h = layer(h)
            return h[:, 0]

    class Actor(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = mlp(F, A)

        def action(self, features, constraint=None):
            return torch.tanh(self.net(features))

    class BenchWorldModel(nn.Module):
        """RSSM-like prior step; `step` is a cheap stub standing in for the posterior."""

        feature_dim, action_dim, image_size, proprio_dim = F, A, 64, P

        def __init__(self) -> None:
            super().__init__()
            self.img_in = nn.Linear(STOCH + A, 512)
            self.gru = nn.GRUCell(512, DETER)
            self.img_out = nn.Linear(DETER, 512)
            self.prior = nn.Linear(512, 2 * STOCH)
            self.post = nn.Linear(P, F)

        @property
        def device(self) -> torch.device:
            return self.prior.weight.device

        def initial(self, batch_size):
            return {"deter": torch.zeros(batch_size, DETER, device=self.device),
                    "stoch": torch.zeros(batch_size, STOCH, device=self.device)}

        def observe(self, obs, prev_actions, is_first, state=None):
            raise NotImplementedError

        def step(self, state, prev_action, obs, is_first=None):
            h = torch.tanh(self.post(obs["proprio"]))
            return {"deter": h[:, :DETER], "stoch": h[:, DETER:]}

        def imagine(self, state, action):
            x = torch.nn.functional.silu(self.img_in(torch.cat([state["stoch"], action], -1)))
            deter = self.gru(x, state["deter"])
            h = torch.nn.functional.silu(self.img_out(deter))
            mean, _ = self.prior(h).chunk(2, -1)
            return {"deter": deter, "stoch": torch.tanh(mean)}

        def features(self, state):
            return torch.cat([state["deter"], state["stoch"]], -1)

    class FixedSampler:
        """The nominal, the safe action and n − 2 fixed uniform samples."""

        def __init__(self, n: int) -> None:
            g = torch.Generator().manual_seed(args.seed)
            self.rest = (torch.rand(max(n - 2, 0), A, generator=g) * 2 - 1).to(device)
            self.n = n

        def __call__(self, nominal, safe):
            return torch.cat([nominal[None], safe[None], self.rest])[: self.n]

    wm = BenchWorldModel().to(device).eval()
    critic = Critic().to(device).eval()
    split_critic = SplitCritic().to(device).eval()
    split_critic.load_state_dict(critic.state_dict())
    actor = Actor().to(device).eval()
    rng = np.random.default_rng(args.seed)
    obs = {"image": np.zeros((64, 64, 3), np.uint8),
           "proprio": rng.uniform(-1, 1, P).astype(np.float32)}
    nominal = rng.uniform(-1, 1, A).astype(np.float32)

    def make(kind: str, n: int):
        sampler = InterpolationSampler.table10(n // 19) if n % 19 == 0 else FixedSampler(n)
        dtype = torch.bfloat16 if kind.endswith("_bf16") else None
        common = {"eps": 0.05, "alpha": 0.9, "sampler": sampler}
        if kind.startswith("model_free"):
            q = split_critic if "_split" in kind else critic
            return SampledCBFFilter(wm, q, actor, scorer=QScorer(q, autocast=dtype), **common)
        return ModelBasedCBFFilter(wm, critic, actor, chunk_size=args.chunk, autocast=dtype,
                                   **common)

    ms: dict[str, dict[str, dict[str, float]]] = {}
    peak: dict[str, dict[str, float]] = {}
    for kind in args.kinds:
        ms[kind], peak[kind] = {}, {}
        for n in args.samples:
            filt = make(kind, n)
            filt.reset(obs)
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            for _ in range(args.warmup):
                _, info = filt(obs, nominal)
            assert info.n_samples == n
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                filt(obs, nominal)
                times.append((time.perf_counter() - start) * 1e3)
            ms[kind][str(n)] = {"median": round(float(np.median(times)), 3),
                                "p90": round(float(np.percentile(times, 90)), 3)}
            if device.type == "cuda":
                peak[kind][str(n)] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)

    result = {
        "benchmark": "filter_speed",
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda"
        else "cpu",
        "threads": args.threads,
        "torch": torch.__version__,
        "feature_dim": F,
        "action_dim": A,
        "critic": "MLP [512, 512, 512] SiLU",
        "chunk_size": args.chunk,
        "repeats": args.repeats,
        "samplers": {str(n): "table10" if n % 19 == 0 else "fixed-random" for n in args.samples},
        "ms_per_call": ms,
    }
    if device.type == "cuda":
        result["peak_cuda_mem_mb"] = peak
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
