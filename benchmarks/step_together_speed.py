"""Latent filter calls of lockstep episodes, alone vs with `filters.latent.step_together`
(one batched posterior step); prints one JSON object (ms per filter call, median of repeats).

Quick-size, untrained parts: the quick RSSM (64² images), 3 × 256 critic and actor, the
default sampled CBF; N filters, each called once per step after the shared step.

    python benchmarks/step_together_speed.py --filters 50 --steps 6 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from latentshield.filters.latent import step_together
from latentshield.filters.sampled_cbf import SampledCBFFilter
from latentshield.reach.ddpg import Actor, Critic
from latentshield.worldmodels.rssm import RSSMConfig, RSSMWorldModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--filters", type=int, default=50)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.manual_seed(0)
    wm = RSSMWorldModel(RSSMConfig.quick()).eval()
    f = wm.features(wm.initial(1)).shape[-1]
    critic, actor = Critic(f, 1, hidden=(256,) * 3).eval(), Actor(f, 1, hidden=(256,) * 3).eval()
    rng = np.random.default_rng(0)
    obs = [{"image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "proprio": rng.standard_normal(2).astype(np.float32)} for _ in range(args.filters)]
    nominal = np.zeros(1, np.float32)
    times: dict[str, list[float]] = {"alone": [], "together": []}
    for _ in range(args.repeats):
        for mode in times:
            filters = [SampledCBFFilter(wm, critic, actor, eps=0.1, alpha=0.7) for _ in obs]
            for filt, o in zip(filters, obs, strict=True):
                filt.reset(o)
                filt(o, nominal)
            t0 = time.perf_counter()
            for _ in range(args.steps):
                if mode == "together":
                    step_together(filters, obs)
                for filt, o in zip(filters, obs, strict=True):
                    filt(o, nominal)
            times[mode].append((time.perf_counter() - t0) / args.steps / len(filters) * 1e3)
    out = {k: round(statistics.median(v), 3) for k, v in times.items()}
    print(json.dumps({"threads": torch.get_num_threads(), "filters": args.filters,
                      "ms_per_call": out, "speedup": round(out["alone"] / out["together"], 2)},
                     indent=1))


if __name__ == "__main__":
    main()
