"""The end-to-end demo: every pipeline stage that exists so far, for both papers' benchmarks.

Stages (each cached under a content hash of its config and inputs, so a re-run skips finished
stages and a killed run resumes at the stage it stopped in):

1. ``collect`` — the papers' random-action data (uniform initial states, uniform actions);
2. ``gt`` — the ground-truth discounted value function on an (x, y, θ) grid;
3. ``hj`` — the cross-check of the undiscounted solution against hj_reachability (if installed);
4. ``wm`` — a world model (RSSM) trained on the random-action data, evaluated on held-out
   episodes (anysafe experiment; the latent-cbf world model needs the nominal-policy data).

The report folder gets ``report.md``, ``metrics.json`` (stage metrics under ``latent_cbf`` and
``anysafe``) and PNG figures. Work products (stores, value grids) go under ``work``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latentshield import __version__

STAGE_FILE = "stage.json"

# The benchmark of each paper's experiment, as used by the demo.
EXPERIMENTS = {"latent-cbf": "dubins-gap", "anysafe": "dubins-anysafe"}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo's stages. Presets: `DemoConfig.tiny()` (tests), `DemoConfig.quick()`."""

    preset: str
    episodes: int
    max_steps: int
    image_size: int
    grid: int
    gamma: float
    wm_preset: str = "quick"
    wm_steps: int | None = None
    workers: int = 2
    seed: int = 0
    hj_check: bool = True

    def __post_init__(self) -> None:
        for name in ("episodes", "max_steps", "image_size", "grid", "workers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DemoConfig.{name} must be a positive integer, got {value!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"DemoConfig.gamma must be in (0, 1], got {self.gamma!r}")

    @classmethod
    def tiny(cls) -> DemoConfig:
        return cls("tiny", episodes=24, max_steps=30, image_size=16, grid=21, gamma=0.9999,
                   wm_preset="tiny", workers=1, hj_check=False)

    @classmethod
    def quick(cls) -> DemoConfig:
        return cls("quick", episodes=4000, max_steps=100, image_size=64, grid=61, gamma=0.9999)

    @classmethod
    def preset_named(cls, name: str) -> DemoConfig:
        presets = {"tiny": cls.tiny, "quick": cls.quick}
        if name not in presets:
            raise ValueError(f"unknown demo preset {name!r}; valid presets are {sorted(presets)}")
        return presets[name]()


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def cached_stage(folder: Path, key: dict[str, Any], run: Callable[[Path], dict[str, Any]]
                 ) -> tuple[dict[str, Any], bool]:
    """Run `run(folder)` unless `folder` already holds a finished stage with the same `key`.

    Returns (metrics, skipped). The stage record is written last, so a killed stage re-runs.
    """
    record_path = folder / STAGE_FILE
    digest = _digest(key)
    if record_path.is_file():
        try:
            record = json.loads(record_path.read_text())
        except json.JSONDecodeError:
            record = {}
        if record.get("digest") == digest:
            return record["metrics"], True
    folder.mkdir(parents=True, exist_ok=True)
    record_path.unlink(missing_ok=True)
    start = time.perf_counter()
    metrics = run(folder)
    metrics = {**metrics, "stage_seconds": time.perf_counter() - start}
    record = {"digest": digest, "key": key, "metrics": metrics, "version": __version__}
    tmp = record_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True))
    tmp.replace(record_path)
    return metrics, False


def _collect_stage(env: str, cfg: DemoConfig, progress) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import collect

        summary = collect(env, "random", episodes=cfg.episodes, out=folder / "store",
                          max_steps=cfg.max_steps, seed=cfg.seed, workers=cfg.workers,
                          env_overrides={"image_size": cfg.image_size}, overwrite=True,
                          progress=progress)
        return {k: summary[k] for k in ("episodes", "steps", "seconds") if k in summary}

    return run


def _gt_stage(env: str, cfg: DemoConfig, gamma: float) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield import benchmarks
        from latentshield.groundtruth import solve

        vf = solve(benchmarks.spec(env), n=cfg.grid, gamma=gamma)
        vf.save(folder)
        return vf.metrics()

    return run


def _hj_stage(cfg: DemoConfig) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield import benchmarks
        from latentshield.groundtruth import hj_brt, solve, unsafe_iou

        spec = benchmarks.spec("dubins-anysafe")
        vf = solve(spec, n=cfg.grid, gamma=1.0)
        v_hj, seconds = hj_brt(spec, vf.grid, horizon=2.0, return_seconds=True)
        iou = unsafe_iou(vf.V, v_hj, vf.grid, box=1.0)
        return {"iou": float(iou), "hj_seconds": float(seconds), "grid": cfg.grid}

    return run


def _wm_stage(cfg: DemoConfig, store: Path) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import EpisodeStore
        from latentshield.worldmodels.evaluate import evaluate_world_model
        from latentshield.worldmodels.registry import load_world_model
        from latentshield.worldmodels.rssm import RSSMConfig
        from latentshield.worldmodels.train import DataSplit, train_world_model

        overrides: dict[str, Any] = {"image_size": cfg.image_size, "seed": cfg.seed}
        if cfg.wm_steps is not None:
            overrides["steps"] = cfg.wm_steps
        wm_cfg = RSSMConfig.preset_named(cfg.wm_preset, **overrides)
        run_dir = folder / "run"
        if run_dir.exists():
            import shutil

            shutil.rmtree(run_dir)
        start = time.perf_counter()
        train_world_model(store, run_dir, wm_cfg)
        train_seconds = time.perf_counter() - start
        data = EpisodeStore.open(store)
        split = DataSplit.of(len(data), wm_cfg.holdout_fraction)
        small = cfg.wm_preset == "tiny"
        metrics = evaluate_world_model(
            load_world_model(run_dir), data, train_episodes=split.train,
            heldout_episodes=split.heldout, context=3 if small else 5,
            horizons=(1, 4) if small else (1, 8, 16), n_windows=8 if small else 64,
            probe_windows=32 if small else 256, probe_length=8 if small else 16,
            seed=cfg.seed, figure=folder / "open_loop.png")
        (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
        return {**metrics, "train_seconds": train_seconds, "steps": wm_cfg.steps,
                "preset": wm_cfg.preset}

    return run


def run_demo(out: str | Path, work: str | Path, cfg: DemoConfig,
             experiments: tuple[str, ...] = ("latent-cbf", "anysafe"),
             progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Run the demo's stages for `experiments` and write the report into `out`.

    `progress(stage_label, done, total)` is called as episodes are collected.
    Returns the report's metrics dict (also written to ``out/metrics.json``).
    """
    from latentshield import benchmarks
    from latentshield.data import EpisodeStore
    from latentshield.eval.plots import plot_frames, plot_value_slices
    from latentshield.groundtruth import load

    unknown = sorted(set(experiments) - set(EXPERIMENTS))
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; valid: {sorted(EXPERIMENTS)}")
    out, work = Path(out), Path(work)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"preset": cfg.preset, "config": dataclasses.asdict(cfg),
                              "version": __version__}
    stage_rows: list[tuple[str, str, float, bool]] = []
    for exp in experiments:
        env = EXPERIMENTS[exp]
        spec = benchmarks.spec(env, image_size=cfg.image_size)
        key_base = {"env": env, "spec": spec.to_dict(), "version": __version__}
        metrics: dict[str, Any] = {"env": env}

        done = [0]

        def tick(n: int, exp=exp, done=done) -> None:
            done[0] += n
            if progress is not None:
                progress(f"{exp}: collect", done[0], cfg.episodes)

        collect_key = {**key_base, "stage": "collect", "episodes": cfg.episodes,
                       "max_steps": cfg.max_steps, "seed": cfg.seed}
        m, skipped = cached_stage(work / exp / "collect", collect_key,
                                  _collect_stage(env, cfg, tick))
        metrics["collect"] = m
        stage_rows.append((exp, "collect", m["stage_seconds"], skipped))

        gt_key = {**key_base, "stage": "gt", "grid": cfg.grid, "gamma": cfg.gamma}
        m, skipped = cached_stage(work / exp / "gt", gt_key, _gt_stage(env, cfg, cfg.gamma))
        metrics["gt"] = m
        stage_rows.append((exp, "gt", m["stage_seconds"], skipped))

        if exp == "anysafe" and cfg.hj_check:
            try:
                import hj_reachability  # noqa: F401
            except ImportError:
                metrics["hj"] = {"skipped": "hj_reachability not installed"}
            else:
                hj_key = {**key_base, "stage": "hj", "grid": cfg.grid}
                m, skipped = cached_stage(work / exp / "hj", hj_key, _hj_stage(cfg))
                metrics["hj"] = m
                stage_rows.append((exp, "hj", m["stage_seconds"], skipped))

        if exp == "anysafe":
            wm_key = {**collect_key, "stage": "wm", "wm_preset": cfg.wm_preset,
                      "wm_steps": cfg.wm_steps}
            store = work / exp / "collect" / "store"
            m, skipped = cached_stage(work / exp / "wm", wm_key, _wm_stage(cfg, store))
            metrics["wm"] = m
            stage_rows.append((exp, "wm", m["stage_seconds"], skipped))
            import shutil

            shutil.copyfile(work / exp / "wm" / "open_loop.png", out / f"{exp}_wm_open_loop.png")

        # figures
        with EpisodeStore.open(work / exp / "collect" / "store") as store:
            longest = int(np.argmax(store.lengths))
            frames = store.episode(longest, keys=["image"])["image"]
        step = max(1, len(frames) // 16)
        plot_frames(frames[::step][:16], out / f"{exp}_frames.png",
                    title=f"{env}: a random-action episode ({len(frames)} frames)")
        vf = load(work / exp / "gt")
        plot_value_slices(
            vf.grid.x.numpy(), vf.grid.y.numpy(), vf.grid.theta.numpy(), vf.V.cpu().numpy(),
            out / f"{exp}_gt_value.png",
            circles=[(c.cx, c.cy, c.r) for c in spec.failure_circles],
            title=f"ground-truth V, {env}, γ = {cfg.gamma}",
        )
        report[exp.replace("-", "_")] = metrics

    report["stages"] = [
        {"experiment": e, "stage": s, "seconds": sec, "cached": c} for e, s, sec, c in stage_rows
    ]
    (out / "metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    (out / "report.md").write_text(_markdown(report, experiments))
    return report


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    return str(value)


def _markdown(report: dict[str, Any], experiments: tuple[str, ...]) -> str:
    lines = [
        "# latentshield demo report",
        "",
        f"Preset `{report['preset']}`, latentshield {report['version']}, "
        f"seed {report['config']['seed']}. Stages that exist so far: data collection, ground "
        "truth and its cross-check against hj_reachability, the world model.",
        "",
        "## Stage times",
        "",
        "| experiment | stage | seconds | cached |",
        "|---|---|---|---|",
    ]
    for row in report["stages"]:
        lines.append(f"| {row['experiment']} | {row['stage']} | {row['seconds']:.1f} | "
                     f"{'yes' if row['cached'] else 'no'} |")
    for exp in experiments:
        m = report[exp.replace("-", "_")]
        lines += ["", f"## {exp} ({m['env']})", ""]
        c, g = m["collect"], m["gt"]
        lines.append(f"- Random-action data: {c['episodes']} episodes, {c['steps']} steps.")
        lines.append(
            f"- Ground truth at {g['nx']}×{g['ny']}×{g['n_theta']}, γ = {_fmt(g['gamma'])}: "
            f"{g['iterations']} sweeps, residual {_fmt(g['residual'])}, "
            f"{_fmt(g['solve_seconds'])} s; unsafe fraction {_fmt(g['unsafe_fraction'])}."
        )
        if "hj" in m:
            h = m["hj"]
            if "iou" in h:
                lines.append(f"- Unsafe-set IoU against hj_reachability (|x|, |y| ≤ 1): "
                             f"{h['iou']:.4f} (hj solve {h['hj_seconds']:.1f} s).")
            else:
                lines.append(f"- hj_reachability cross-check skipped: {h['skipped']}.")
        if "wm" in m:
            w = m["wm"]
            r2 = ", ".join(f"{k} {v:.3f}" for k, v in w["probe_r2"].items())
            ol = ", ".join(f"{k}: {v:.4f}" for k, v in w["open_loop_mse"].items())
            lines.append(f"- World model ({w['preset']} preset, {w['steps']} steps, "
                         f"{w['train_seconds'] / 60:.1f} min): held-out reconstruction MSE "
                         f"{w['recon_mse']:.4f}; open-loop MSE by horizon {ol}; "
                         f"state-probe R² {r2}.")
            lines += ["", f"![open loop]({exp}_wm_open_loop.png)"]
        lines += ["", f"![frames]({exp}_frames.png)", "", f"![ground truth]({exp}_gt_value.png)"]
    lines.append("")
    return "\n".join(lines)
