"""Sampled-CBF filter latency vs number of action samples (latent-cbf-paper Table 3), as JSON.

A thin wrapper around `latentshield.filters.bench.bench_filter` (also ``latentshield
bench-filter``): paper-sized untrained networks (3×512 critic and actor on 544-d features, 7-D
actions), model-free rows through the plain critic and through the split critic
(`latentshield.filters.split.SplitCritic`, first layer's feature part computed once per call),
model-based rows through an RSSM-like prior step in chunks of --chunk samples; float32 and/or
bfloat16. See that module for what is timed.

Usage: python benchmarks/filter_speed.py [--device cpu|cuda] [--threads 1]
       [--samples 10 30 50 3800 7600] [--precision float32|bfloat16|both] [--repeats 15]
       [--kinds model_free model_based] [--band 0.02] [--compile]
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    parser.add_argument("--samples", type=int, nargs="+", default=[10, 30, 50, 3800, 7600])
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--precision", default="both", choices=["float32", "bfloat16", "both"])
    parser.add_argument("--kinds", nargs="+", default=["model_free", "model_based"],
                        choices=["model_free", "model_based"])
    parser.add_argument("--repeats", type=int, default=15, help="timed calls per cell")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--chunk", type=int, default=1024, help="model-based chunk size")
    parser.add_argument("--band", type=float, default=0.02,
                        help="float32 re-check band of the bf16 split critic (0: none)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the bf16 split critic")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import torch

    from latentshield.filters.bench import bench_filter

    torch.set_num_threads(args.threads)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    result = bench_filter(args.samples, args.action_dim, device, args.precision, args.repeats,
                          warmup=args.warmup, chunk_size=args.chunk, kinds=args.kinds,
                          seed=args.seed, band=args.band, compile=args.compile)
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
