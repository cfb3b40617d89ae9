"""The report's figures: copied stage figures, random frames, ground truth, the calibration
table and the filter latency."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from latentshield import benchmarks
from latentshield.demo.cache import STAGE_FILE
from latentshield.demo.config import PUSHT_EXPERIMENTS
from latentshield.demo.pipeline import Pipeline
from latentshield.demo.reference import PAPER_CALIBRATION
from latentshield.demo.report import bench_series, fmt

_MARGINS = {"margin_classifier": "margin-classifier/run/margin_slices.png",
            "margin_gp": "margin-gp/run/margin_slices.png"}
_PROJECTOR = {"projector_margin": "proj/run/margin_slices.png",
              "calibration": "calibrate/calibration.png"}
#: {experiment: {figure name: path under its folder}}: the run figures its report copies (beside
#: the world model's open loop and the filters stages' figures)
_RUN_FIGURES = {"latent-cbf": {**_MARGINS, "value_nogp": "value-nogp/run/value_slices.png",
                               "value_gp": "value-gp/run/value_slices.png"},
                "anysafe": {**_PROJECTOR, "value_cond": "value-cond/run/value_slices.png",
                            "value_fixed": "value-fixed/run/value_slices.png"},
                "pusht": _MARGINS, "pusht-anysafe": _PROJECTOR}
#: the closed-loop stages whose figures (trajectories, episode GIF) the report copies
_FILTER_STAGES = {"latent-cbf": ("filters", "filters-ws"), "pusht": ("filters",)}


def _stage_figures(p: Pipeline, stages: tuple[str, ...]) -> dict[str, str]:
    """{figure name: path under the experiment's folder} of the PNGs and GIFs of the finished
    `stages`."""
    copies = {}
    for stage in stages:
        folder = p.folder(stage)
        if (folder / STAGE_FILE).is_file():
            for src in sorted([*folder.glob("*.png"), *folder.glob("*.gif")]):
                copies[f"{stage.replace('-', '_')}_{src.stem}"] = f"{stage}/{src.name}"
    return copies


def experiment_figures(p: Pipeline, spec, out: Path) -> dict[str, str]:
    from latentshield.data import EpisodeStore
    from latentshield.eval.plots import plot_frames, plot_value_slices
    from latentshield.groundtruth import load

    exp, cfg = p.exp, p.cfg
    figs: dict[str, str] = {}
    # the car moves under random actions; the T moves only when pushed: a demonstration
    source, what = ("demos", "a demonstration") if exp in PUSHT_EXPERIMENTS else (
        "collect", "a random-action episode")
    with EpisodeStore.open(p.folder(source) / "store") as store:
        longest = int(np.argmax(store.lengths))
        frames = store.episode(longest, keys=["image"])["image"]
    step = max(1, len(frames) // 16)
    figs["frames"] = plot_frames(frames[::step][:16], out / f"{exp}_frames.png",
                                 title=f"{spec.name}: {what} "
                                       f"({len(frames)} frames)").name
    if "gt" in p.metrics:  # pusht has no grid ground truth
        vf = load(p.folder("gt"))
        figs["gt_value"] = plot_value_slices(
            vf.grid.x.numpy(), vf.grid.y.numpy(), vf.grid.theta.numpy(), vf.V.cpu().numpy(),
            out / f"{exp}_gt_value.png", circles=list(benchmarks.get(spec).failure_discs(spec)),
            title=f"ground-truth V, {spec.name}, γ = {cfg.gamma}").name
    copies = {"wm_open_loop": "wm/open_loop.png",
              **_RUN_FIGURES[exp],
              **_stage_figures(p, _FILTER_STAGES.get(exp, ()))}
    for name, rel in copies.items():
        dst = out / f"{exp}_{name}{Path(rel).suffix}"
        if (p.work / exp / rel).is_file():
            shutil.copyfile(p.work / exp / rel, dst)
            figs[name] = dst.name
    return figs


def calibration_figure(rows: list[dict[str, Any]], path: Path, alpha: float, *,
                       unit: str = "m", paper: bool = True) -> Path:
    """anysafe Table III as a figure: ours (δ, pairs, recall, FPR) beside the paper's (without
    `paper`, ours alone; `unit`: the radius's)."""
    from latentshield.eval.plots import _pyplot, _save

    plt = _pyplot()
    header = [f"ε [{unit}]", "δ", "pos. pairs", "recall", "FPR"]
    header += ["paper\nmin dist.", "paper\nsafe rate"] if paper else []
    cells = []
    for r in rows:
        ref = PAPER_CALIBRATION.get(round(float(r["radius"]), 2), {})
        if "error" in r:
            ours = ["—", "—", "—", "—"]
        else:
            ours = [f"{r['delta']:.4f}", str(r["n_pairs"]), f"{r['recall']:.3f}",
                    f"{r['fpr']:.3f}"]
        tail = [fmt(ref.get("min_distance", "—")), fmt(ref.get("safe_rate", "—"))] if paper \
            else []
        cells.append([f"{r['radius']:.2f}", *ours, *tail])
    fig, ax = plt.subplots(figsize=(9, 0.8 + 0.45 * (len(cells) + 1)))
    ax.axis("off")
    table = ax.table(cellText=cells, colLabels=header, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    ax.set_title(f"calibration, α = {alpha}" + (" (anysafe Table III)" if paper else ""),
                 fontsize=10)
    return _save(plt, fig, path)


def bench_figure(bench: dict[str, Any], path: Path) -> Path:
    from latentshield.eval.plots import _pyplot, _save

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, cells in sorted(bench_series(bench).items()):
        ns = sorted(cells)
        ax.plot(ns, [cells[n] for n in ns], marker="o", label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("action samples")
    ax.set_ylabel("ms per filter call (median)")
    ax.set_title(f"sampled-CBF filter latency ({bench.get('device_name', bench.get('device'))}, "
                 f"{bench.get('threads', '?')} threads)")
    ax.legend(fontsize=7)
    return _save(plt, fig, path)
