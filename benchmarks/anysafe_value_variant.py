"""The anysafe chain's value-cond and closed-loop stages under other quick-demo settings, on
the finished upstream stages of a demo work folder, as JSON.

The upstream stages (collect, gt, hj, wm, proj, calibrate) of SRC are hard-linked into DST and
its value-cond stage is copied (reused where --overrides leave its key as it was); the demo's
own Pipeline then runs the rest of the anysafe chain there with `DemoConfig.quick(**overrides)`
(value-fixed is skipped), so its stage keys and numbers are the ones `latentshield demo` would
get with those settings. Prints the value's grid metrics and safe rate and the closed loop per
radius.

    python benchmarks/anysafe_value_variant.py --src runs/a28/work --dst runs/a28h/work \\
        --overrides '{"value_cond": {"updates": 12000, "hindsight": 0.5}}'
    python benchmarks/anysafe_value_variant.py --src runs/a28/work --dst runs/a28c/work \\
        --overrides '{"closed_loop_commit": 0.05}'
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

UPSTREAM = ("collect", "gt", "hj", "wm", "proj", "calibrate")
KEEP = ("kept_rate", "kept_ci95", "goal_rate", "kept_goal_rate", "mean_min_distance",
        "intervention_rate", "override_mean", "out_of_bounds_rate")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, required=True, help="a demo work folder (WORK)")
    ap.add_argument("--dst", type=Path, required=True, help="the work folder to create")
    ap.add_argument("--overrides", default="{}",
                    help="DemoConfig.quick fields as JSON, e.g. '{\"closed_loop_commit\": 0.05}'")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from latentshield.demo import DemoConfig
    from latentshield.demo.experiments import run_experiment
    from latentshield.demo.pipeline import Pipeline

    (args.dst / "anysafe").mkdir(parents=True, exist_ok=True)
    for stage in UPSTREAM:
        src, dst = args.src / "anysafe" / stage, args.dst / "anysafe" / stage
        if src.is_dir() and not dst.exists():
            subprocess.run(["cp", "-al", str(src), str(dst)], check=True)
    # a copy, not links: a stage whose key changed writes into its folder
    src, dst = args.src / "anysafe" / "value-cond", args.dst / "anysafe" / "value-cond"
    if src.is_dir() and not dst.exists():
        subprocess.run(["cp", "-r", str(src), str(dst)], check=True)
    cfg = DemoConfig.quick(**json.loads(args.overrides))
    t0 = time.perf_counter()
    p = Pipeline(args.dst, "anysafe", cfg, [], None, skip_stages=("value-fixed",))
    run_experiment(p)
    v, loop = p.metrics["value-cond"], p.metrics["closed-loop"]
    cached = {stage: c for _, stage, _, c in p.rows}
    print(json.dumps({
        "overrides": json.loads(args.overrides), "seconds": time.perf_counter() - t0,
        "grid": {k: v["grid"][k] for k in ("f1", "fpr", "recall", "precision")},
        "safe_rate": v["safe_rate"], "cached": cached,
        "closed_loop": {r: {k: row["filter"][k] for k in KEEP}
                        for r, row in loop["rows"].items()}}, indent=1))


if __name__ == "__main__":
    main()
