"""Collection speed (steps/s) and the projected time of the papers' 4000-episode random-action
collection, for 1 and 2 workers, printed as one JSON object.

Usage: python benchmarks/collect_speed.py [--episodes 300] [--env dubins-anysafe] [--size 64]
       [--max-steps 100] [--workers 1 2] [--target 4000]

Each configuration collects `--episodes` episodes into a temporary store. The projection for
`--target` episodes is fixed + (seconds − fixed) · target / episodes, where `fixed` (process
start-up, store creation) is the time of a collection of one episode per worker. A reference run
with ``fast=False`` (rendering inside every env step) is included for workers = 1.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--env", default="dubins-anysafe")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--target", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from latentshield.data.collect import collect

    configs = [(w, None) for w in args.workers]
    if 1 in args.workers:
        configs.append((1, False))
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (workers, fast) in enumerate(configs):
            common = {"max_steps": args.max_steps, "seed": args.seed, "workers": workers,
                      "env_overrides": {"image_size": args.size}, "fast": fast}
            t0 = time.perf_counter()
            collect(args.env, "random", episodes=workers, out=Path(tmp, f"fixed{i}"), **common)
            fixed = time.perf_counter() - t0
            out = Path(tmp, f"run{i}")
            s = collect(args.env, "random", episodes=args.episodes, out=out, **common)
            per_episode = max(s["seconds"] - fixed, 1e-9) / s["episodes"]
            size = _dir_bytes(out)
            runs.append({
                "workers": workers,
                "fast": s["fast"],
                "episodes": s["episodes"],
                "steps": s["steps"],
                "mean_episode_rows": s["total_steps"] / s["episodes"],
                "seconds": round(s["seconds"], 3),
                "fixed_seconds": round(fixed, 3),
                "steps_per_second": round(s["steps"] / s["seconds"], 1),
                "steady_steps_per_second": round(s["steps"] / s["episodes"] / per_episode, 1),
                f"projected_seconds_{args.target}_episodes": round(
                    fixed + per_episode * args.target, 1),
                "store_bytes_per_row": round(size / s["total_steps"], 1),
                "terminations": s["terminations"],
            })
    print(json.dumps({
        "benchmark": "collect_speed",
        "env": args.env,
        "policy": "random",
        "image_size": args.size,
        "max_steps": args.max_steps,
        "target_episodes": args.target,
        "cpu_count": os.cpu_count(),
        "runs": runs,
    }, indent=2))


if __name__ == "__main__":
    main()
