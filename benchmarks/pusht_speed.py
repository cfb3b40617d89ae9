"""PushT groundwork numbers, printed as one JSON object: env steps per second (wall clock and
per CPU second of this process, with frames at 64² and frame-free) and the demonstrator's
success and zone-violation rates.

Usage: python benchmarks/pusht_speed.py [--env pusht-keepout] [--episodes 50] [--steps 600]
(``--episodes 0``: speed only)

Rates are over ``--episodes`` episodes of ``--env`` with seeds 0..E-1 (env seed i, demonstrator
seed 10_000 + i), for each ``careless_fraction`` in ``--careless`` (0: always careful, 1:
always careless, 0.5: the default mix); an episode violates when any of its states is in
failure, and is a safe success when it reaches the goal without.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _rates(env, policy, episodes: int) -> dict:
    success = violation = safe_success = careless = steps = 0
    for i in range(episodes):
        obs, info = env.reset(seed=i)
        policy.reset(10_000 + i)
        careless += policy.careless
        failed = bool(info["failure"])
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs, info))
            failed |= bool(info["failure"])
            steps += 1
            done = terminated or truncated
        success += bool(info["goal_reached"])
        violation += failed
        safe_success += bool(info["goal_reached"]) and not failed
    return {"success": success / episodes, "violation": violation / episodes,
            "safe_success": safe_success / episodes, "careless_episodes": careless,
            "mean_steps": round(steps / episodes, 1)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="pusht-keepout", help="benchmark (default pusht-keepout)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per rate (default 50)")
    parser.add_argument("--steps", type=int, default=600, help="timed random steps (default 600)")
    parser.add_argument("--size", type=int, default=64, help="image side (default 64)")
    parser.add_argument("--careless", type=float, nargs="+", default=[0.0, 1.0, 0.5])
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    import time

    import numpy as np

    from latentshield import benchmarks
    from latentshield.benchmarks.pusht.demonstrator import PushTDemoConfig

    spec = benchmarks.spec(args.env, image_size=args.size)
    bench = benchmarks.get(spec)
    speed, cpu_speed = {}, {}
    for frames in (True, False):
        env = bench.make_env(spec, frames=frames)
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        start, cpu = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            if terminated or truncated:
                env.reset()
        key = "frames" if frames else "frame_free"
        speed[key] = round(args.steps / (time.perf_counter() - start), 1)
        cpu_speed[key] = round(args.steps / (time.process_time() - cpu), 1)
    env = bench.make_env(spec, frames=False)
    rates = {}
    for fraction in args.careless if args.episodes > 0 else ():
        policy = bench.demonstrator(spec, config=PushTDemoConfig(careless_fraction=fraction))
        rates[f"careless_fraction={fraction:g}"] = _rates(env, policy, args.episodes)
    json.dump({"benchmark": "pusht", "env": args.env, "image_size": args.size,
               "steps_per_second": speed, "steps_per_cpu_second": cpu_speed,
               "episodes": args.episodes, "demonstrator": rates}, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
