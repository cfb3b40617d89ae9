"""`run_demo`: the experiments' stages (side by side when asked), then the report."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from latentshield import __version__
from latentshield.demo.cache import read_json
from latentshield.demo.config import DEFAULT_EXPERIMENTS, EXPERIMENTS, DemoConfig
from latentshield.demo.experiments import check_until, run_experiment
from latentshield.demo.figures import bench_figure, experiment_figures
from latentshield.demo.parallel import lanes, run_concurrently
from latentshield.demo.pipeline import Pipeline, Progress
from latentshield.demo.report import markdown
from latentshield.demo.stages.filters import BENCH_FILE
from latentshield.demo.stages.training import wm_amp
from latentshield.demo.targets import demo_targets
from latentshield.serialize import jsonable as _jsonable


def run_demo(out: str | Path, work: str | Path, cfg: DemoConfig,
             experiments: tuple[str, ...] = DEFAULT_EXPERIMENTS,
             progress: Progress = None, bench: str | Path | None = None,
             jobs: int = 1, until: str | None = None) -> dict[str, Any]:
    """Run the stages of `experiments` and write the report into `out`.

    `progress(label, done, total)` is called as stages advance (episodes, training steps).
    `bench`: a filter-latency JSON (``latentshield bench-filter`` / ``benchmarks/
    filter_speed.py``) to report instead of the latent-cbf bench stage's (e.g. one measured on a
    GPU). `jobs` > 1 runs up to that many experiment lanes at the same time, each in its own
    (spawned) process (`parallel.lanes`: the experiments' first lanes, then latent-cbf's second
    lane, which computes the further GP value seeds and the workspace variant once the first
    lane's world model and GP margin are there); before each stage a process takes an equal
    share of ``torch.get_num_threads()`` among the processes still running. The filter-latency
    stage then runs afterwards, alone, with every thread. Returns the report's metrics dict
    (also written to ``out/metrics.json``).

    `until`: a stage of every one of `experiments` (`experiments.STAGES`); each chain ends once
    that stage is done, and no report is written: → {"until", "stages", "wall_seconds"}.
    """
    unknown = sorted(set(experiments) - set(EXPERIMENTS))
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; valid: {sorted(EXPERIMENTS)}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    check_until(experiments, until)
    out, work = Path(out), Path(work)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    report: dict[str, Any] = {"preset": cfg.preset, "config": cfg.to_dict(),
                              "version": __version__, "seed": cfg.seed, "device": cfg.device,
                              "jobs": min(jobs, len(lanes(experiments))),
                              # privileged state in world-model training makes nothing image-only
                              "image_only": not cfg.wm_aux_state,
                              "wm_precision": "bfloat16" if wm_amp(cfg) else "float32"}
    concurrent: dict[tuple[str, str], tuple[float, bool]] = {}
    if jobs > 1 and len(lanes(experiments)) > 1:
        concurrent = run_concurrently(work, cfg, experiments, progress, jobs, until=until)
    rows: list[tuple[str, str, float, bool]] = []
    for exp in experiments:
        p, spec = run_experiment(Pipeline(work, exp, cfg, rows, progress, until=until))
        if until is None:
            report[exp.replace("-", "_")] = {"env": EXPERIMENTS[exp], **p.metrics}
            report.setdefault("figures", {})[exp] = experiment_figures(p, spec, out)
    # Stages the concurrent processes ran are cached above; report how those processes found them.
    rows = [(e, s, *concurrent.get((e, s), (sec, c))) for e, s, sec, c in rows]
    stages = [{"experiment": e, "stage": s, "seconds": sec, "cached": c} for e, s, sec, c in rows]
    if until is not None:
        return {"until": until, "stages": stages, "wall_seconds": time.perf_counter() - start}
    bench_path = Path(bench) if bench is not None else work / "latent-cbf" / "bench" / BENCH_FILE
    if bench_path.is_file():
        bench_data = read_json(bench_path)
        if not (isinstance(bench_data, dict) and isinstance(bench_data.get("rows"), list)):
            raise ValueError(f"{bench_path} is not a filter-latency JSON of `latentshield "
                             "bench-filter` / benchmarks/filter_speed.py (no 'rows')")
        bench_figure(bench_data, out / "filter_latency.png")
        report["filter_speed"] = {"source": str(bench_path), **bench_data}
    report["stages"] = stages
    report["targets"] = demo_targets(report.get("latent_cbf"), report.get("anysafe"),
                                     report.get("pusht"), report.get("pusht_anysafe"))
    report["wall_seconds"] = time.perf_counter() - start
    report = _jsonable(report)
    (out / "metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    (out / "report.md").write_text(markdown(report, experiments))
    return report
