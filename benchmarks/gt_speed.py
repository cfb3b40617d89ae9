"""Speed of the ground-truth grid solver; prints one JSON object.

For each benchmark, grid size n (n³ nodes) and discount γ it reports the solve time (stencils
plus sweeps), the number of sweeps and the last residual; then, when jax and hj_reachability are
installed, the IoU of our undiscounted unsafe set with hj_reachability's converged tube inside
|x|, |y| ≤ 1 on dubins-anysafe (centre constraint) and hj's solve time (jit included).

    python benchmarks/gt_speed.py                       # the full table
    python benchmarks/gt_speed.py --sizes 61 --gammas 1 --gap-sizes '' --no-hj
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch

from latentshield.benchmarks import spec
from latentshield.groundtruth import hj_brt, solve, unsafe_iou


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=_ints, default=[61, 101],
                        help="grid sizes n for dubins-anysafe (comma-separated)")
    parser.add_argument("--gap-sizes", type=_ints, default=[61],
                        help="grid sizes n for dubins-gap (comma-separated, '' for none)")
    parser.add_argument("--gammas", type=_floats, default=[1.0, 0.99, 0.999, 0.9999])
    parser.add_argument("--n-actions", type=int, default=3)
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument("--max-iters", type=int, default=10_000)
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-hj", action="store_true", help="skip the hj_reachability check")
    parser.add_argument("--hj-n", type=int, default=61)
    parser.add_argument("--hj-horizon", type=float, default=2.0)
    parser.add_argument("--hj-accuracy", default="high")
    args = parser.parse_args(argv)
    dtype = getattr(torch, args.dtype)

    out: dict = {
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version()},
        "settings": {"n_actions": args.n_actions, "tol": args.tol, "max_iters": args.max_iters,
                     "dtype": args.dtype, "device": args.device},
        "solves": [],
    }
    runs = [("dubins-anysafe", n) for n in args.sizes] + [("dubins-gap", n)
                                                          for n in args.gap_sizes]
    for name, n in runs:
        for gamma in args.gammas:
            vf = solve(spec(name), n=n, gamma=gamma, n_actions=args.n_actions, tol=args.tol,
                       max_iters=args.max_iters, device=args.device, dtype=dtype)
            m = vf.metrics()
            out["solves"].append({
                "benchmark": name, "n": n, "gamma": gamma,
                "solve_seconds": round(m["solve_seconds"], 3), "iterations": m["iterations"],
                "residual": m["residual"], "converged": m["converged"],
                "unsafe_fraction": round(m["unsafe_fraction"], 5),
            })

    if not args.no_hj:
        try:
            import hj_reachability  # noqa: F401
        except ImportError:
            out["hj"] = {"skipped": "hj_reachability is not installed"}
        else:
            anysafe = spec("dubins-anysafe")
            start = time.perf_counter()
            ours = solve(anysafe, n=args.hj_n, gamma=1.0, n_actions=args.n_actions,
                         tol=args.tol, max_iters=args.max_iters, dtype=dtype)
            ours_seconds = time.perf_counter() - start
            tube, hj_seconds = hj_brt(anysafe, ours.grid, args.hj_horizon,
                                      accuracy=args.hj_accuracy, return_seconds=True)
            out["hj"] = {
                "n": args.hj_n, "horizon": args.hj_horizon, "accuracy": args.hj_accuracy,
                "hj_seconds": round(hj_seconds, 3), "ours_seconds": round(ours_seconds, 3),
                "iou_box_1": round(unsafe_iou(ours.V, tube, ours.grid, box=1.0), 5),
                "iou_whole_grid": round(unsafe_iou(ours.V, tube, ours.grid, box=1.5), 5),
            }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
