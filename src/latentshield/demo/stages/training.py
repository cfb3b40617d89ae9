"""The stages that train: world model, margins and projector (and its calibration), values
and the diffusion policy; the library configs they train with."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from latentshield.demo.cache import fresh, train_resumable
from latentshield.demo.config import DemoConfig
from latentshield.demo.figures import calibration_figure
from latentshield.serialize import jsonable as _jsonable


def _last_log(path: Path, prefix: str) -> dict[str, float]:
    """The last logged values of keys starting with `prefix` in a run's ``log.jsonl``."""
    out: dict[str, float] = {}
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        out.update({k: v for k, v in row.items() if k.startswith(prefix)})
    return out


def _store_sizes(store: Path) -> dict[str, int]:
    """The proprio and action sizes and the image side of the episodes in `store`."""
    from latentshield.data import EpisodeStore

    with EpisodeStore.open(store) as data:
        return {"proprio_dim": data.shape("proprio")[0], "action_dim": data.shape("action")[0],
                "image_size": data.image_size}


def _store_benchmark(store: Path) -> Any:
    """The `Benchmark` whose spec the episodes in `store` were recorded with."""
    from latentshield import benchmarks
    from latentshield.data import EpisodeStore

    with EpisodeStore.open(store) as data:
        return benchmarks.get(benchmarks.spec_from_dict(data.spec))


def _state_aux(store: Path) -> dict[str, Any]:
    """The `RSSMConfig` fields that decode the privileged state of `store`'s benchmark."""
    bench = _store_benchmark(store)
    return {"aux_key": "state", "aux_dim": len(bench.state_names),
            "aux_angle_dims": bench.angle_dims}


def wm_amp(cfg: DemoConfig) -> bool:
    """`DemoConfig.wm_amp`, with None resolved for the demo's device (bfloat16 where native)."""
    if cfg.wm_amp is not None:
        return cfg.wm_amp
    from latentshield.precision import native_bfloat16

    return native_bfloat16(cfg.device)


def wm_config(cfg: DemoConfig, store: Path):
    from latentshield.worldmodels.rssm import RSSMConfig

    overrides: dict[str, Any] = {**cfg.wm, **_store_sizes(store), "image_size": cfg.image_size,
                                 "seed": cfg.seed}
    if wm_amp(cfg):
        overrides["amp"] = True
    if cfg.wm_aux_state:  # the simulator's state, a training-only target
        overrides |= _state_aux(store)
    return RSSMConfig.preset_named(cfg.wm_preset, **overrides)


def wm_eval_settings(cfg: DemoConfig) -> dict[str, Any]:
    """`evaluate_world_model`'s window sizes as the wm stage uses them (smaller for tiny;
    `DemoConfig.wm_probe_windows` over the preset's probe windows)."""
    if cfg.wm_preset == "tiny":
        out = {"context": 3, "horizons": (1, 4), "n_windows": 8, "probe_windows": 32,
               "probe_length": 8}
    else:
        out = {"context": 5, "horizons": (1, 8, 16), "n_windows": 64, "probe_windows": 256,
               "probe_length": 16}
    if cfg.wm_probe_windows is not None:
        out["probe_windows"] = cfg.wm_probe_windows
    return out


def wm_stage_key(cfg: DemoConfig, wm_cfg: Any) -> dict[str, Any]:
    """The wm stage's cache key: the world model's config, and the probe's windows where
    `DemoConfig.wm_probe_windows` sets them (so that older keys stay valid)."""
    key: dict[str, Any] = {"config": wm_cfg.to_dict()}
    if cfg.wm_probe_windows is not None:
        key["probe_windows"] = cfg.wm_probe_windows
    return key


def wm_stage(cfg: DemoConfig, store: Path, progress: Callable[[int], None]
             ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import EpisodeStore
        from latentshield.worldmodels.evaluate import evaluate_world_model
        from latentshield.worldmodels.registry import load_world_model
        from latentshield.worldmodels.train import DataSplit, train_world_model

        wm_cfg = wm_config(cfg, store)
        run_dir = folder / "run"
        start = time.perf_counter()
        train_resumable(folder, run_dir, lambda resume: train_world_model(
            store, run_dir, wm_cfg, resume=resume, device=cfg.device, progress=progress))
        train_seconds = time.perf_counter() - start
        data = EpisodeStore.open(store)
        split = DataSplit.of(len(data), wm_cfg.holdout_fraction)
        metrics = evaluate_world_model(
            load_world_model(run_dir, cfg.device), data, train_episodes=split.train,
            heldout_episodes=split.heldout, seed=cfg.seed, figure=folder / "open_loop.png",
            **wm_eval_settings(cfg))
        (run_dir / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2,
                                                         sort_keys=True))
        return {**metrics, "train_seconds": train_seconds, "steps": wm_cfg.steps,
                "ae_pretrain_steps": wm_cfg.ae_pretrain_steps, "aux_key": wm_cfg.aux_key,
                "preset": wm_cfg.preset, "holdout_fraction": wm_cfg.holdout_fraction}

    return run


def margin_config(cfg: DemoConfig, kind: str):
    from latentshield.margins.config import config_for

    return config_for(kind, cfg.margin_preset, **{**cfg.margin, "seed": cfg.seed})


def margin_stage(cfg: DemoConfig, kind: str, wm_run: Path, progress: Callable[[int], None],
                 eval_data: Path | None = None, label_spec: Any = None
                 ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.margins.train import train_margin

        config = margin_config(cfg, kind)
        run_dir = fresh(folder / "run")
        metrics = train_margin(wm_run, run_dir, config, eval_data=eval_data, device=cfg.device,
                               label_spec=label_spec, progress=progress)
        return {**metrics, "steps": config.steps}

    return run


def calibrate_stage(cfg: DemoConfig, wm_run: Path, proj_run: Path, *, unit: str = "m",
                    paper: bool = True) -> Callable[[Path], dict[str, Any]]:
    """Conformal calibration of the projector at every `cfg.calib_radii`; its figure gives the
    radii in `unit` and, with `paper`, anysafe Table III's columns beside ours."""
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import EpisodeStore
        from latentshield.margins.calibrate import calibrate_projector
        from latentshield.margins.run import load_margin
        from latentshield.margins.train import eval_episodes, world_model_store
        from latentshield.provenance import run_digest
        from latentshield.worldmodels.registry import load_world_model

        margin = load_margin(proj_run, cfg.device, world_model_run=wm_run)
        wm = load_world_model(wm_run, cfg.device)
        path, holdout = world_model_store(wm_run)
        rows = []
        with EpisodeStore.open(path) as store:
            episodes, which = eval_episodes(path, path, len(store), holdout)
            for radius in cfg.calib_radii:
                try:
                    r = calibrate_projector(wm, margin, store, episodes, alpha=cfg.calib_alpha,
                                            radius=radius, frames=cfg.calib_frames,
                                            splits=cfg.calib_splits,
                                            confidence=cfg.calib_confidence, seed=cfg.seed)
                except ValueError as err:  # too few positive pairs for α at this size
                    r = {"radius": radius, "alpha": cfg.calib_alpha, "error": str(err)}
                rows.append(r)
        result = {"alpha": cfg.calib_alpha, "episodes": which, "n_episodes": int(episodes.size),
                  "rows": rows, "projector_digest": run_digest(proj_run),
                  "world_model_digest": run_digest(wm_run)}
        (folder / "calibration.json").write_text(json.dumps(_jsonable(result), indent=2))
        calibration_figure(rows, folder / "calibration.png", cfg.calib_alpha, unit=unit,
                           paper=paper)
        return result

    return run


def calibrated_delta(calibration: Path, radius: float) -> float | None:
    """The conformal δ the calibrate stage found at `radius` (the benchmark's constraint
    radius), or None (then train_value uses the nominal δ) when that row failed or is absent."""
    path = calibration / "calibration.json"
    if not path.is_file():
        return None
    for row in json.loads(path.read_text()).get("rows", []):
        if abs(float(row.get("radius", -1)) - radius) < 1e-9 and "delta" in row:
            return float(row["delta"])
    return None


def value_config(cfg: DemoConfig, seed: int | None = None, conditioned: bool = False):
    from latentshield.reach.config import ValueConfig

    return ValueConfig.preset_named(cfg.value_preset, **{
        **cfg.value, **(cfg.value_cond if conditioned else {}),
        "seed": cfg.seed if seed is None else seed})


def value_stage(cfg: DemoConfig, wm_run: Path, margin_run: Path,
                progress: Callable[[int], None], *, conditioned: bool = False,
                fixed_constraint: Sequence[float] | None = None, policy_run: Path | None = None,
                calibration: Path | None = None, seed: int | None = None, evaluate: bool = True,
                exclude: Sequence[Sequence[float]] | None = None, exclude_radius: float = 0.0
                ) -> Callable[[Path], dict[str, Any]]:
    """A value run (`reach.train.train_value`), evaluated against the ground truth as
    ``latentshield eval-value`` does (`reach.evaluate.evaluate_run`) at the demo's sizes unless
    not `evaluate` (a benchmark without one: the last logged training scalars instead).
    `exclude`, `exclude_radius`: constraint positions a conditioned run must not train near
    (`train_value`'s ``exclude_constraints``)."""
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.reach.evaluate import evaluate_run
        from latentshield.reach.nominal import load_nominal
        from latentshield.reach.train import train_value

        config = value_config(cfg, seed, conditioned=conditioned)
        delta = None if calibration is None else calibrated_delta(calibration, 0.5)
        nominal_name = str(policy_run) if policy_run is not None else "none"
        nominal = load_nominal(nominal_name, device=cfg.device, seed=cfg.seed)
        run_dir = folder / "run"
        train_resumable(folder, run_dir, lambda resume: train_value(
            wm_run, margin_run, run_dir, config, nominal=nominal, nominal_name=nominal_name,
            conditioned=conditioned, fixed_constraint=fixed_constraint, device=cfg.device,
            margin_delta=delta, resume=resume, progress=progress,
            exclude_constraints=exclude, exclude_radius=exclude_radius))
        metrics = (evaluate_run(run_dir, device=cfg.device, n=cfg.eval_grid,
                                headings=cfg.eval_headings, n_constraints=cfg.eval_constraints,
                                n_starts=cfg.eval_starts, gt_grid=cfg.eval_gt_grid, seed=cfg.seed)
                   if evaluate else {"last_log": _last_log(run_dir / "log.jsonl", "value/")})
        return {**metrics, "updates": config.updates, "preset": config.preset,
                "mix": config.mix if nominal is not None else 0.0}

    return run


def policy_config(cfg: DemoConfig, store: Path):
    from latentshield.policies.diffusion import DiffusionPolicyConfig

    return DiffusionPolicyConfig.preset_named(cfg.policy_preset, **{
        **cfg.policy, **_store_sizes(store), "seed": cfg.seed})


def policy_stage(cfg: DemoConfig, demos: Path, progress: Callable[[int], None]
                 ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.policies.diffusion import train_diffusion_policy
        from latentshield.policies.diffusion.run import run_summary

        config = policy_config(cfg, demos)
        run_dir = folder / "run"
        train_resumable(folder, run_dir, lambda resume: train_diffusion_policy(
            demos, run_dir, config, device=cfg.device, resume=resume, progress=progress))
        summary = run_summary(run_dir)
        return {"steps": config.steps, "preset": config.preset,
                "checkpoints": summary["checkpoints"], "finished": summary["finished"],
                "last_log": _last_log(run_dir / "log.jsonl", "policy/")}

    return run
