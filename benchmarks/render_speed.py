"""Frames per second of `render_batch` at 64² and 128², printed as one JSON object.

Usage: python benchmarks/render_speed.py [--threads 1] [--batch 256] [--env dubins-gap]
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    parser.add_argument("--batch", type=int, default=256, help="states per call (default 256)")
    parser.add_argument("--env", default="dubins-gap", help="benchmark name (default dubins-gap)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    # Thread limits must be set before numpy / torch load their thread pools.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
        os.environ[var] = str(args.threads)

    import time

    import numpy as np
    import torch

    import latentshield.benchmarks as benchmarks
    from latentshield.benchmarks.dubins.render import render_batch

    torch.set_num_threads(args.threads)
    spec = benchmarks.spec(args.env)
    rng = np.random.default_rng(args.seed)
    lo, hi = spec.bounds
    n = args.batch
    states = np.stack(
        [rng.uniform(lo, hi, n), rng.uniform(lo, hi, n), rng.uniform(-np.pi, np.pi, n)], axis=-1
    )
    goal_x = spec.goal_x if spec.goal_x is not None else 0.5 * (lo + hi)
    goals = np.stack([np.full(n, goal_x), rng.uniform(*spec.goal_y_range, n)], axis=-1)

    fps: dict[str, float] = {}
    for size in args.sizes:
        for _ in range(3):  # warm-up, fills the static-layer cache
            render_batch(spec, states, goals, size)
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            render_batch(spec, states, goals, size)
            times.append(time.perf_counter() - start)
        fps[str(size)] = round(n / float(np.median(times)), 1)

    result = {
        "benchmark": "render",
        "threads": args.threads,
        "batch": n,
        "repeats": args.repeats,
        "fps": fps,
        "env": args.env,
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
