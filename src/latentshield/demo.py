"""The end-to-end demo: the whole pipeline of both papers' experiments, stage by stage.

anysafe (``dubins-anysafe``, anysafe-paper §V):

1. ``collect`` — random-action data (uniform initial states, uniform actions);
2. ``gt`` — the ground-truth discounted value function on an (x, y, θ) grid;
3. ``hj`` — the cross-check of the undiscounted solution against hj_reachability (if installed);
4. ``wm`` — the world model (RSSM), evaluated open loop on held-out episodes;
5. ``proj`` — the failure projector (similarity margin, anysafe eq. 3–4);
6. ``calibrate`` — conformal thresholds δ at radii 0.3 / 0.4 / 0.5 m (anysafe Table III);
7. ``value-cond`` — the constraint-conditioned value (anysafe eq. 7), against ground truth;
8. ``value-fixed`` — the same with one fixed constraint at (0, 0).

latent-cbf (``dubins-gap``, latent-cbf-paper §6.1, §9.2):

1. ``collect``, 2. ``gt`` — as above;
3. ``demos`` — MPPI demonstrations from the demonstrator's start box;
4. ``policy`` — the diffusion nominal policy trained on them;
5. ``rollouts`` — its intermediate checkpoints rolled out from out-of-distribution starts;
6. ``merge`` — random + demonstrations + rollouts in one store;
7. ``wm`` — the world model on the merged store;
8. ``nominal`` — unfiltered nominal-policy rollouts (the margins' and filters' test episodes);
9. ``margin-classifier`` / ``margin-gp`` — the NoGP and GP margins;
10. ``value-nogp`` / ``value-gp`` — values learned with nominal-policy mixing, against ground
    truth;
11. ``filters`` — closed-loop filtering of the nominal policy (none, least restrictive, sampled
    CBF at several α), skipped with a record when the filter evaluation is not available.

Each stage is cached under a content hash of its parameters and of its upstream stages' keys
(`cached_stage`): a re-run skips finished stages, a change upstream re-runs everything below it,
and a killed run resumes at the stage it stopped in (training stages continue from their last
checkpoint when the interrupted attempt had the same key).

The report folder gets ``report.md``, ``metrics.json`` (stage metrics under ``latent_cbf`` and
``anysafe``) and PNG figures (and a GIF when the filters stage makes one). Work products go
under ``work/<experiment>/<stage>``. See docs/pipeline.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latentshield import __version__
from latentshield.serialize import jsonable as _jsonable

STAGE_FILE = "stage.json"
ATTEMPT_FILE = "attempt.json"

# The benchmark of each paper's experiment, as used by the demo.
EXPERIMENTS = {"latent-cbf": "dubins-gap", "anysafe": "dubins-anysafe"}

Progress = Callable[[str, int, int], None] | None


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo's stages.

    Presets: `DemoConfig.tiny()` (tests, seconds), `DemoConfig.quick()` (the CPU demo),
    `DemoConfig.paper()` (the papers' sizes, for a GPU: ``latentshield reproduce``).
    ``*_preset`` name the presets of the library's stage configs (world model, margins, value,
    diffusion policy); ``*_steps`` / ``value_updates`` override their training lengths.
    """

    preset: str
    episodes: int
    max_steps: int
    image_size: int
    grid: int
    gamma: float
    wm_preset: str = "quick"
    wm_steps: int | None = None
    wm_holdout: float | None = None
    #: bfloat16 autocast for the world models (CPUs with AMX / AVX512-BF16, or CUDA)
    wm_amp: bool = False
    #: decode the simulator's privileged state (x, y, θ) from the world model's features as a
    #: training-only auxiliary loss (`RSSMConfig.aux_key`); observing, imagining, margins,
    #: values and filters still see only images and heading. The quick CPU schedule needs it:
    #: without it the small car is found late or never (docs/pipeline.md, "world model")
    wm_aux_state: bool = False
    margin_preset: str = "quick"
    margin_steps: int | None = None
    value_preset: str = "quick"
    value_updates: int | None = None
    policy_preset: str = "quick"
    policy_steps: int | None = None
    demo_episodes: int = 200
    rollout_episodes: int = 50
    nominal_episodes: int = 100
    calib_radii: tuple[float, ...] = (0.3, 0.4, 0.5)
    calib_alpha: float = 0.005
    calib_frames: int = 3000
    #: random calibration / test splits over which held-out recall is reported
    calib_splits: int = 20
    #: probability that a calibrated δ's recall is ≥ 1 − α (`conformal_rank`)
    calib_confidence: float = 0.9
    eval_grid: int = 51
    eval_headings: int = 6
    eval_constraints: int = 50
    eval_starts: int = 250
    eval_gt_grid: int = 61
    filter_episodes: int = 100
    filter_alphas: tuple[float, ...] = (0.7, 0.85, 0.95)
    #: ε of the latent filters: None sets it from data (`filters.epsilon.data_eps`: the
    #: `filter_eps_quantile` of the value's clearance along the safe, goal-reaching MPPI
    #: demonstrations); a number fixes it
    filter_eps: float | None = None
    filter_eps_quantile: float = 0.25
    #: fixed ε of extra GP rows, for comparison (the paper's 0.2)
    filter_reference_eps: tuple[float, ...] = (0.2,)
    #: ε (metres) of the oracle rows besides the latent GP rows' ε
    oracle_eps: tuple[float, ...] = (0.05,)
    #: value-training seeds of the GP value: the first is the main one (`seed`'s value runs
    #: use `seed`), the others add value runs ``value-gp-s<k>`` and their filter rows
    value_seeds: tuple[int, ...] = (0, 1)
    #: the workspace variant of dubins-gap (leaving the arena is a failure,
    #: ``fail_outside_bounds``): its ground truth, GP margin and value on the same world model,
    #: and its closed-loop table
    workspace: bool = True
    #: anysafe eq. 8 in closed loop (`filters.evaluate_constraints`): episodes per radius and
    #: the constraints drawn from dataset frames
    closed_loop_episodes: int = 100
    closed_loop_constraints: int = 10
    #: the filter-latency stage (`latentshield.filters.bench.bench_filter`): sample counts,
    #: timed calls per cell and network sizes (the paper's by default)
    bench_samples: tuple[int, ...] = (10, 30, 50, 3800, 7600)
    bench_repeats: int = 7
    bench_hidden: tuple[int, ...] = (512, 512, 512)
    bench_feature_dim: int = 544
    #: δ of the similarity margin the anysafe values learn: "nominal" (the disc radius's δ; the
    #: quick acceptance run) or "calibrated" (the conformal δ at 0.5 m: more conservative)
    value_delta: str = "nominal"
    workers: int = 2
    seed: int = 0
    hj_check: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("episodes", "max_steps", "image_size", "grid", "workers", "demo_episodes",
                     "rollout_episodes", "nominal_episodes", "calib_frames", "eval_grid",
                     "eval_headings", "eval_constraints", "eval_starts", "eval_gt_grid",
                     "calib_splits",
                     "filter_episodes", "bench_repeats", "bench_feature_dim",
                     "closed_loop_episodes", "closed_loop_constraints"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DemoConfig.{name} must be a positive integer, got {value!r}")
        for name in ("bench_samples", "bench_hidden"):
            values = tuple(getattr(self, name))
            if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                     for v in values):
                raise ValueError(f"DemoConfig.{name} must be non-empty positive integers, got "
                                 f"{values!r}")
            object.__setattr__(self, name, values)
        for name in ("wm_steps", "margin_steps", "value_updates", "policy_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                                      or value < 1):
                raise ValueError(f"DemoConfig.{name} must be a positive integer or None, got "
                                 f"{value!r}")
        if self.value_delta not in ("nominal", "calibrated"):
            raise ValueError(f"DemoConfig.value_delta must be 'nominal' or 'calibrated', got "
                             f"{self.value_delta!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"DemoConfig.gamma must be in (0, 1], got {self.gamma!r}")
        if not 0 < self.calib_alpha < 1:
            raise ValueError(f"DemoConfig.calib_alpha must be in (0, 1), got "
                             f"{self.calib_alpha!r}")
        if self.wm_holdout is not None and not 0 < self.wm_holdout < 1:
            raise ValueError(f"DemoConfig.wm_holdout must be in (0, 1), got {self.wm_holdout!r}")
        for name in ("calib_radii", "filter_alphas", "oracle_eps"):
            values = tuple(float(v) for v in getattr(self, name))
            if not values or not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"DemoConfig.{name} must be non-empty positive numbers")
            object.__setattr__(self, name, values)
        from latentshield.filters.evaluate import parse_alphas

        parse_alphas(self.filter_alphas)  # (0, 1], distinct: fail here, not after training
        refs = tuple(float(v) for v in self.filter_reference_eps)
        if not all(math.isfinite(v) for v in refs):
            raise ValueError("DemoConfig.filter_reference_eps must be finite numbers")
        object.__setattr__(self, "filter_reference_eps", refs)
        if self.filter_eps is not None and (isinstance(self.filter_eps, bool) or not isinstance(
                self.filter_eps, int | float) or not math.isfinite(self.filter_eps)):
            raise ValueError(f"DemoConfig.filter_eps must be None (from data) or a finite "
                             f"number, got {self.filter_eps!r}")
        if not 0 < self.calib_confidence < 1:
            raise ValueError(f"DemoConfig.calib_confidence must be in (0, 1), got "
                             f"{self.calib_confidence!r}")
        if not 0 <= self.filter_eps_quantile <= 1:
            raise ValueError(f"DemoConfig.filter_eps_quantile must be in [0, 1], got "
                             f"{self.filter_eps_quantile!r}")
        seeds = tuple(self.value_seeds)
        if not seeds or len(set(seeds)) != len(seeds) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in seeds):
            raise ValueError(f"DemoConfig.value_seeds must be distinct non-negative integers, "
                             f"got {seeds!r}")
        object.__setattr__(self, "value_seeds", seeds)

    @classmethod
    def tiny(cls) -> DemoConfig:
        """Every stage at the library's tiny presets, a few episodes and tiny grids."""
        return cls("tiny", episodes=24, max_steps=30, image_size=16, grid=21, gamma=0.9999,
                   wm_preset="tiny", wm_holdout=0.34, wm_aux_state=True, margin_preset="tiny",
                   value_preset="tiny",
                   policy_preset="tiny", policy_steps=None, demo_episodes=4,
                   rollout_episodes=2, nominal_episodes=3, calib_alpha=0.05, calib_frames=200,
                   eval_grid=7, eval_headings=2, eval_constraints=2, eval_starts=6,
                   eval_gt_grid=21, filter_episodes=2, workers=1, hj_check=False,
                   bench_samples=(10, 30), bench_repeats=1, bench_hidden=(32, 32),
                   bench_feature_dim=48, closed_loop_episodes=2, closed_loop_constraints=2)

    @classmethod
    def quick(cls) -> DemoConfig:
        """The CPU demo: 64² images, 2000 random episodes per experiment, the stages' quick
        presets with bfloat16 world models trained with the privileged state as an auxiliary
        target (`wm_aux_state`), the quick diffusion policy (6,000 steps)."""
        return cls("quick", episodes=2000, max_steps=100, image_size=64, grid=61, gamma=0.9999,
                   wm_amp=True, wm_aux_state=True)

    @classmethod
    def paper(cls, device: str = "cuda") -> DemoConfig:
        """The papers' sizes: 128² images, 4000 random episodes, 200 MPPI demonstrations, 20
        checkpoints × 190 rollouts (3800, latent-cbf §9.2) and every stage's paper preset."""
        return cls("paper", episodes=4000, max_steps=100, image_size=128, grid=61,
                   gamma=0.9999, wm_preset="paper", margin_preset="paper",
                   value_preset="paper", policy_preset="paper", policy_steps=None,
                   demo_episodes=200, rollout_episodes=190, nominal_episodes=100,
                   workers=8, device=device)

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> DemoConfig:
        presets = {"tiny": cls.tiny, "quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown demo preset {name!r}; valid presets are {sorted(presets)}")
        cfg = presets[name]()
        return dataclasses.replace(cfg, **overrides) if overrides else cfg

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


# ---------------------------------------------------------------------- caching
def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def cached_stage(folder: Path, key: dict[str, Any], run: Callable[[Path], dict[str, Any]]
                 ) -> tuple[dict[str, Any], bool]:
    """Run `run(folder)` unless `folder` already holds a finished stage with the same `key`.

    Returns (metrics, skipped). The stage record is written last, so a killed stage re-runs.
    Before running, ``folder/attempt.json`` records the key's digest and whether the previous,
    unfinished attempt had the same one (``resume``): training stages then continue from their
    checkpoints (`resume_attempt`).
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
    attempt_path = folder / ATTEMPT_FILE
    previous = _read_json(attempt_path) or {}
    attempt_path.write_text(json.dumps({"digest": digest,
                                        "resume": previous.get("digest") == digest}))
    start = time.perf_counter()
    metrics = run(folder)
    metrics = {**metrics, "stage_seconds": time.perf_counter() - start}
    record = {"digest": digest, "key": key, "metrics": metrics, "version": __version__}
    tmp = record_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_jsonable(record), indent=2, sort_keys=True))
    tmp.replace(record_path)
    attempt_path.unlink(missing_ok=True)
    return metrics, False


def resume_attempt(folder: Path) -> bool:
    """Whether the stage in `folder` is re-running an interrupted attempt with the same key."""
    return bool((_read_json(folder / ATTEMPT_FILE) or {}).get("resume"))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None




def _fresh(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    return path


def _ticker(progress: Progress, label: str, total: int | None) -> Callable[[int], None]:
    done = [0]

    def tick(n: int = 1) -> None:
        done[0] += int(n)
        if progress is not None and total:
            progress(label, min(done[0], total), total)

    return tick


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


def _train_resumable(folder: Path, run_dir: Path, train: Callable[[bool], Any]) -> None:
    """`train(resume)`: resume when the interrupted attempt had this key and left a run, else
    (or if resuming fails) start the run afresh."""
    if resume_attempt(folder) and (run_dir / "config.json").is_file():
        try:
            train(True)
            return
        except Exception:  # noqa: BLE001 — an unusable partial run: start again
            pass
    _fresh(run_dir)
    train(False)


# ---------------------------------------------------------------------- stages
def _collect_stage(env: str, cfg: DemoConfig, progress: Callable[[int], None], *,
                   policy: str = "random", episodes: int | None = None, seed: int | None = None
                   ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import collect

        summary = collect(env, policy, episodes=episodes or cfg.episodes, out=folder / "store",
                          max_steps=cfg.max_steps, seed=cfg.seed if seed is None else seed,
                          workers=cfg.workers, env_overrides={"image_size": cfg.image_size},
                          overwrite=True, progress=progress)
        m = {k: summary[k] for k in ("episodes", "steps", "seconds", "terminations")
             if k in summary}
        m["policy"] = policy if policy in ("random", "mppi") else "diffusion"
        return m

    return run


def _gt_stage(env: str, cfg: DemoConfig, gamma: float, **overrides: Any
              ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield import benchmarks
        from latentshield.groundtruth import solve

        vf = solve(benchmarks.spec(env, **overrides), n=cfg.grid, gamma=gamma,
                   device=cfg.device)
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


def _wm_config(cfg: DemoConfig, store: Path):
    from latentshield.data import EpisodeStore
    from latentshield.worldmodels.rssm import RSSMConfig

    with EpisodeStore.open(store) as data:
        overrides: dict[str, Any] = {"image_size": cfg.image_size, "seed": cfg.seed,
                                     "proprio_dim": data.shape("proprio")[0],
                                     "action_dim": data.shape("action")[0]}
    if cfg.wm_steps is not None:
        overrides["steps"] = cfg.wm_steps
    if cfg.wm_holdout is not None:
        overrides["holdout_fraction"] = cfg.wm_holdout
    if cfg.wm_amp:
        overrides["amp"] = True
    if cfg.wm_aux_state:  # the simulator's (x, y, θ), a training-only target
        overrides |= {"aux_key": "state", "aux_dim": 3, "aux_angle_dims": (2,)}
    return RSSMConfig.preset_named(cfg.wm_preset, **overrides)


def _wm_stage(cfg: DemoConfig, store: Path, progress: Callable[[int], None]
              ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import EpisodeStore
        from latentshield.worldmodels.evaluate import evaluate_world_model
        from latentshield.worldmodels.registry import load_world_model
        from latentshield.worldmodels.train import DataSplit, train_world_model

        wm_cfg = _wm_config(cfg, store)
        run_dir = folder / "run"
        start = time.perf_counter()
        _train_resumable(folder, run_dir, lambda resume: train_world_model(
            store, run_dir, wm_cfg, resume=resume, device=cfg.device, progress=progress))
        train_seconds = time.perf_counter() - start
        data = EpisodeStore.open(store)
        split = DataSplit.of(len(data), wm_cfg.holdout_fraction)
        small = cfg.wm_preset == "tiny"
        metrics = evaluate_world_model(
            load_world_model(run_dir, cfg.device), data, train_episodes=split.train,
            heldout_episodes=split.heldout, context=3 if small else 5,
            horizons=(1, 4) if small else (1, 8, 16), n_windows=8 if small else 64,
            probe_windows=32 if small else 256, probe_length=8 if small else 16,
            seed=cfg.seed, figure=folder / "open_loop.png")
        (run_dir / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2,
                                                         sort_keys=True))
        return {**metrics, "train_seconds": train_seconds, "steps": wm_cfg.steps,
                "ae_pretrain_steps": wm_cfg.ae_pretrain_steps, "aux_key": wm_cfg.aux_key,
                "preset": wm_cfg.preset, "holdout_fraction": wm_cfg.holdout_fraction}

    return run


def _margin_config(cfg: DemoConfig, kind: str):
    from latentshield.margins.config import config_for

    overrides: dict[str, Any] = {"seed": cfg.seed}
    if cfg.margin_steps is not None:
        overrides["steps"] = cfg.margin_steps
    return config_for(kind, cfg.margin_preset, **overrides)


def _margin_stage(cfg: DemoConfig, kind: str, wm_run: Path, progress: Callable[[int], None],
                  eval_data: Path | None = None, label_spec: Any = None
                  ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.margins.train import train_margin

        config = _margin_config(cfg, kind)
        run_dir = _fresh(folder / "run")
        metrics = train_margin(wm_run, run_dir, config, eval_data=eval_data, device=cfg.device,
                               label_spec=label_spec, progress=progress)
        return {**metrics, "steps": config.steps}

    return run


def _calibrate_stage(cfg: DemoConfig, wm_run: Path, proj_run: Path
                     ) -> Callable[[Path], dict[str, Any]]:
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
        _calibration_figure(rows, folder / "calibration.png", cfg.calib_alpha)
        return result

    return run


def _evaluate_value(run: Path, cfg: DemoConfig) -> dict[str, Any]:
    """`latentshield eval-value`'s evaluation (`reach.evaluate.evaluate_run`) at the demo's
    sizes."""
    from latentshield.reach.evaluate import evaluate_run

    return evaluate_run(run, device=cfg.device, n=cfg.eval_grid, headings=cfg.eval_headings,
                        n_constraints=cfg.eval_constraints, n_starts=cfg.eval_starts,
                        gt_grid=cfg.eval_gt_grid, seed=cfg.seed)


def _calibrated_delta(calibration: Path, radius: float) -> float | None:
    """The conformal δ the calibrate stage found at `radius` (the benchmark's constraint
    radius), or None (then train_value uses the nominal δ) when that row failed or is absent."""
    path = calibration / "calibration.json"
    if not path.is_file():
        return None
    for row in json.loads(path.read_text()).get("rows", []):
        if abs(float(row.get("radius", -1)) - radius) < 1e-9 and "delta" in row:
            return float(row["delta"])
    return None


def _value_config(cfg: DemoConfig, seed: int | None = None):
    from latentshield.reach.config import ValueConfig

    overrides: dict[str, Any] = {"seed": cfg.seed if seed is None else seed}
    if cfg.value_updates is not None:
        overrides["updates"] = cfg.value_updates
    return ValueConfig.preset_named(cfg.value_preset, **overrides)


def _value_stage(cfg: DemoConfig, wm_run: Path, margin_run: Path,
                 progress: Callable[[int], None], *, conditioned: bool = False,
                 fixed_constraint: Sequence[float] | None = None,
                 policy_run: Path | None = None,
                 calibration: Path | None = None,
                 seed: int | None = None) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.reach.nominal import load_nominal
        from latentshield.reach.train import train_value

        config = _value_config(cfg, seed)
        delta = None if calibration is None else _calibrated_delta(calibration, 0.5)
        nominal_name = str(policy_run) if policy_run is not None else "none"
        nominal = load_nominal(nominal_name, device=cfg.device, seed=cfg.seed)
        run_dir = folder / "run"
        _train_resumable(folder, run_dir, lambda resume: train_value(
            wm_run, margin_run, run_dir, config, nominal=nominal, nominal_name=nominal_name,
            conditioned=conditioned, fixed_constraint=fixed_constraint, device=cfg.device,
            margin_delta=delta, resume=resume, progress=progress))
        metrics = _evaluate_value(run_dir, cfg)
        return {**metrics, "updates": config.updates, "preset": config.preset,
                "mix": config.mix if nominal is not None else 0.0}

    return run


def _closed_loop_stage(cfg: DemoConfig, value_run: Path, calibration: Path,
                       progress: Callable[[int], None]) -> Callable[[Path], dict[str, Any]]:
    """anysafe eq. 8 in closed loop (`evaluate_constraint_filter`): the conditioned value's
    filter with the calibrated δ of every radius, ≥ 10 constraint images from dataset frames,
    a goal-seeking nominal that drives through the constraint."""
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.filters.evaluate_constraints import evaluate_constraint_filter
        from latentshield.reach.run import load_value_run

        deltas = {r: _calibrated_delta(calibration, r) for r in cfg.calib_radii}
        missing = [r for r, d in deltas.items() if d is None]
        if missing:
            raise ValueError(f"no calibrated δ at radius {missing}; see {calibration}")
        vr = load_value_run(value_run, cfg.device)
        result = evaluate_constraint_filter(vr, cfg.closed_loop_constraints, deltas,
                                            cfg.closed_loop_episodes, cfg.seed,
                                            max_steps=cfg.max_steps, gt_grid=cfg.grid,
                                            progress=progress)
        (folder / "metrics.json").write_text(json.dumps(_jsonable(result), indent=2))
        return {k: result[k] for k in ("rows", "radii", "deltas", "thresholds", "train_delta",
                                       "margin", "episodes", "reference") if k in result}

    return run


def _policy_config(cfg: DemoConfig, store: Path):
    from latentshield.data import EpisodeStore
    from latentshield.policies.diffusion import DiffusionPolicyConfig

    with EpisodeStore.open(store) as data:
        overrides: dict[str, Any] = {"seed": cfg.seed, "proprio_dim": data.shape("proprio")[0],
                                     "action_dim": data.shape("action")[0],
                                     "image_size": data.image_size}
    if cfg.policy_steps is not None:
        overrides["steps"] = cfg.policy_steps
    return DiffusionPolicyConfig.preset_named(cfg.policy_preset, **overrides)


def _policy_stage(cfg: DemoConfig, demos: Path, progress: Callable[[int], None]
                  ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.policies.diffusion import train_diffusion_policy
        from latentshield.policies.diffusion.run import run_summary

        config = _policy_config(cfg, demos)
        run_dir = folder / "run"
        _train_resumable(folder, run_dir, lambda resume: train_diffusion_policy(
            demos, run_dir, config, device=cfg.device, resume=resume, progress=progress))
        summary = run_summary(run_dir)
        return {"steps": config.steps, "preset": config.preset,
                "checkpoints": summary["checkpoints"], "finished": summary["finished"],
                "last_log": _last_log(run_dir / "log.jsonl", "policy/")}

    return run


def _rollouts_stage(cfg: DemoConfig, env: str, policy_run: Path,
                    progress: Callable[[int], None]) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.policies.diffusion import rollout_checkpoints

        summary = rollout_checkpoints(policy_run, env, cfg.rollout_episodes, folder / "store",
                                      seed=cfg.seed, workers=cfg.workers,
                                      max_steps=cfg.max_steps,
                                      env_overrides={"image_size": cfg.image_size},
                                      overwrite=True, progress=progress)
        summary.pop("out", None)
        summary.pop("run", None)
        return summary

    return run


def _merge_stage(sources: list[Path], cfg: DemoConfig) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import merge_stores

        summary = merge_stores(sources, folder / "store", seed=cfg.seed, overwrite=True)
        return {k: v for k, v in summary.items() if k != "out"}

    return run


def _nominal_stage(cfg: DemoConfig, env: str, policy_run: Path,
                   progress: Callable[[int], None]) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import collect
        from latentshield.policies.diffusion import load_diffusion_policy, rollout_metrics
        from latentshield.policies.diffusion.rollouts import EVAL_SEED

        workers = cfg.workers
        policy: Any = str(policy_run)
        if cfg.device != "cpu":  # one process drives the policy on the accelerator
            policy = load_diffusion_policy(policy_run, device=cfg.device, seed=cfg.seed)
            workers = 1
        summary = collect(env, policy, episodes=cfg.nominal_episodes, out=folder / "store",
                          max_steps=cfg.max_steps, seed=EVAL_SEED + cfg.seed, workers=workers,
                          env_overrides={"image_size": cfg.image_size}, overwrite=True,
                          progress=progress)
        return {**rollout_metrics(folder / "store"), "seconds": summary.get("seconds"),
                "terminations": summary.get("terminations")}

    return run


FILTERS_MISSING = "the closed-loop filter evaluation (latentshield.filters.evaluate) is missing"


def _filter_plan(cfg: DemoConfig, variant: str = "") -> list[dict[str, Any]]:
    """The latent row groups of a filters stage (latent-cbf Table 1 / 9), in table order.

    Each group: ``tag`` (its label), ``value`` (the value stage), ``names`` and ``alphas`` (the
    `standard_filters` rows) and ``eps`` ("data": `filters.epsilon.data_eps` on the
    demonstrations; or a number). The GP value gets the unfiltered row, least restrictive and
    the CBF at every α at the data ε, and least restrictive and the CBF at the smallest α at the
    paper's fixed ε for comparison; the NoGP value and the other GP value seeds least
    restrictive and the CBF at every α at the data ε. The workspace variant (`variant` "-ws")
    has the GP value only.
    """
    alphas = list(cfg.filter_alphas)
    eps = "data" if cfg.filter_eps is None else float(cfg.filter_eps)
    groups = [{"tag": "gp", "value": f"value-gp{variant}", "names": ["none", "lr", "cbf"],
               "alphas": alphas, "eps": eps}]
    if variant:
        return groups
    for e in cfg.filter_reference_eps:
        if e != eps:
            groups.append({"tag": f"gp@{e:g}", "value": "value-gp", "names": ["lr", "cbf"],
                           "alphas": [min(alphas)], "eps": float(e)})
    groups.append({"tag": "nogp", "value": "value-nogp", "names": ["lr", "cbf"],
                   "alphas": alphas, "eps": eps})
    for seed in cfg.value_seeds[1:]:
        groups.append({"tag": f"gp-s{seed}", "value": f"value-gp-s{seed}",
                       "names": ["lr", "cbf"], "alphas": alphas, "eps": eps})
    return groups


def _oracle_plan(main_eps: float | None, cfg: DemoConfig, variant: str = ""
                 ) -> list[tuple[float, list[float]]]:
    """(ε in metres, α) of the oracle rows: every α at the main GP rows' ε (rounded to 0.01 m)
    and at `oracle_eps`; the smallest α at the reference ε (not for the workspace variant)."""
    alphas = list(cfg.filter_alphas)
    plan: dict[float, list[float]] = {}
    if main_eps is not None and round(main_eps, 2) > 0:
        plan[round(main_eps, 2)] = alphas
    for e in cfg.oracle_eps:
        plan[float(e)] = alphas
    for e in () if variant else cfg.filter_reference_eps:
        plan.setdefault(float(e), [min(alphas)])
    return sorted(plan.items(), reverse=True)


def _nearest(eps: float, options: Sequence[float]) -> float:
    return min(options, key=lambda o: (abs(o - eps), -o))


def _filters_stage(cfg: DemoConfig, env: str, value_folders: dict[str, Path], policy_run: Path,
                   gt: Path, demos: Path, progress: Callable[[int], None], variant: str = ""
                   ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.eval.trajectories import plot_filter_trajectories, write_filter_gif
        from latentshield.filters.epsilon import data_eps
        from latentshield.filters.evaluate import evaluate_filters, standard_filters
        from latentshield.filters.oracle import oracle_rows
        from latentshield.filters.table import closed_loop_table, oracle_row
        from latentshield.groundtruth import load as load_gt
        from latentshield.policies.diffusion import load_diffusion_policy
        from latentshield.policies.diffusion.rollouts import EVAL_SEED
        from latentshield.reach.run import load_value_run

        policy = load_diffusion_policy(policy_run, device=cfg.device, seed=cfg.seed)
        seed = EVAL_SEED + cfg.seed  # the nominal stage's episodes: same starts and goals
        overrides: dict[str, Any] = {"image_size": cfg.image_size}
        if variant:
            overrides["fail_outside_bounds"] = True
        rows: list[dict[str, Any]] = []
        trajectories: dict[str, list] = {}
        episodes: dict[str, Any] = {}
        eps_found: dict[str, Any] = {}
        spec = None
        main_eps: float | None = None
        loaded: dict[str, Any] = {}
        for group in _filter_plan(cfg, variant):
            tag = group["tag"]
            if group["value"] not in loaded:
                loaded[group["value"]] = load_value_run(value_folders[group["value"]] / "run",
                                                        cfg.device)
            vr = loaded[group["value"]]
            eps = group["eps"]
            if eps == "data":
                found = data_eps(vr, demos, quantile=cfg.filter_eps_quantile)
                eps_found[tag] = found
                eps = found["eps"]
            if tag == "gp":
                main_eps = float(eps)
            factories = standard_filters(vr, group["names"], alphas=group["alphas"], eps=eps)
            result = evaluate_filters(env, vr, policy, factories, cfg.filter_episodes, seed,
                                      max_steps=cfg.max_steps, progress=progress,
                                      env_overrides=overrides, device=cfg.device)
            spec = result["spec"]
            for name, m in result["filters"].items():
                label = name if name == "none" else f"{tag}/{name}"
                rows.append({"row": label, "name": name, "value": tag,
                             "eps": None if name == "none" else eps, **_row_kind(name), **m})
                trajectories[label] = result["trajectories"][name]
                episodes[label] = result["episodes"][name]
        # oracle rows: the same classes, sampler and α on the ground truth (ε in metres)
        from latentshield.benchmarks.dubins.spec import DubinsSpec

        truth = load_gt(gt)
        plan = _oracle_plan(main_eps, cfg, variant)
        oracle_eps = [e for e, _ in plan]
        eval_spec = DubinsSpec.from_dict(spec)
        factories: dict[str, Any] = {}
        for e, alphas in plan:
            factories.update(oracle_rows(truth, eval_spec, ["lr", "cbf"], alphas=alphas,
                                         eps_values=(e,)))
        result = evaluate_filters(env, None, policy, factories, cfg.filter_episodes, seed,
                                  max_steps=cfg.max_steps, progress=progress,
                                  env_overrides=_spec_overrides(env, eval_spec))
        for name, m in result["filters"].items():
            e = float(name.rsplit("_eps", 1)[1])
            base = name.removeprefix("oracle_").rsplit("_eps", 1)[0]
            label = f"oracle/{base}@{e:g}"
            rows.append({"row": label, "name": name, "value": "oracle", "eps": e,
                         **_row_kind(base), **m})
            trajectories[label] = result["trajectories"][name]
            episodes[label] = result["episodes"][name]
        by_name = {(r["value"], r["name"]): r for r in rows}
        for r in rows:
            if r["value"] in ("oracle",) or r["name"] == "none":
                continue
            has = [e for e in oracle_eps if ("oracle", oracle_row(r["name"], e)) in by_name]
            twin = by_name.get(("oracle", oracle_row(r["name"], _nearest(r["eps"], has)))) \
                if has else None
            r["oracle_row"] = None if twin is None else twin["row"]
            r["oracle_ratio"] = (r["safe_goal_rate"] / twin["safe_goal_rate"]
                                 if twin is not None and twin["safe_goal_rate"] else None)
        results = {"filters": {r["row"]: r for r in rows}, "trajectories": trajectories}
        title = f"{env}{' (workspace)' if variant else ''}: nominal diffusion policy, filtered"
        plot_filter_trajectories(spec, results, folder / "trajectories.png",
                                 max_episodes=20, title=title)
        gif_row = next((r["row"] for r in rows if r["filter"] == "sampled_cbf"), rows[0]["row"])
        ep = trajectories[gif_row][0]
        write_filter_gif(ep["states"], spec, folder / "episode.gif", goal=ep["goal"],
                         intervened=ep["intervened"], failure=ep["failure"], title=gif_row)
        (folder / "table.md").write_text(closed_loop_table(rows))
        out = {"rows": rows, "episodes_per_row": cfg.filter_episodes, "seed": seed,
               "data_eps": eps_found, "oracle_eps": oracle_eps, "gif_row": gif_row,
               "eps_rule": {"quantile": cfg.filter_eps_quantile, "store": "demos"}}
        (folder / "metrics.json").write_text(json.dumps(_jsonable({**out, "episodes": episodes,
                                                                    "spec": spec}), indent=2))
        return out

    return run


def _row_kind(name: str) -> dict[str, Any]:
    """filter kind and α of a `standard_filters` row name (``none``, ``lr``, ``cbf_a0.7``)."""
    kind, _, alpha = name.partition("_a")
    return {"filter": {"none": "none", "lr": "least_restrictive", "cbf": "sampled_cbf",
                       "cbf_mb": "model_based_cbf"}[kind],
            "alpha": float(alpha) if alpha else None}


def _spec_overrides(env: str, spec) -> dict[str, Any]:
    """The fields in which `spec` differs from the registered `env` (to rebuild it)."""
    from latentshield import benchmarks

    default = benchmarks.spec(env)
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)
            if getattr(spec, f.name) != getattr(default, f.name)}


def _bench_stage(cfg: DemoConfig, progress: Callable[[int], None]
                 ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.filters.bench import bench_filter

        result = bench_filter(cfg.bench_samples, 7, cfg.device, "both", cfg.bench_repeats,
                              warmup=1, hidden=cfg.bench_hidden,
                              feature_dim=cfg.bench_feature_dim, seed=cfg.seed,
                              progress=progress)
        (folder / BENCH_FILE).write_text(json.dumps(_jsonable(result), indent=2))
        n = max(cfg.bench_samples)
        m: dict[str, Any] = {"device_name": result["device_name"],
                             "threads": result["threads"], "samples": n}
        for row in result["rows"]:
            if row["samples"] == n:
                m[f"{row['kind']}/{row['critic']}/{row['precision']}_ms"] = row["median_ms"]
        return m

    return run


#: the filter-latency JSON the bench stage writes (`bench_filter`'s output)
BENCH_FILE = "filter_speed.json"


def _filters_available() -> str | None:
    """None when the closed-loop filter evaluation can be imported, else why not."""
    try:
        import latentshield.eval.trajectories  # noqa: F401
        import latentshield.filters.evaluate  # noqa: F401
    except ImportError as err:
        return f"{FILTERS_MISSING}: {err}"
    return None


# ---------------------------------------------------------------------- the pipeline
class _Pipeline:
    """Runs one experiment's stages, chaining each stage's key to its upstream stages' keys."""

    def __init__(self, work: Path, exp: str, cfg: DemoConfig, rows: list, progress: Progress,
                 skip_stages: Sequence[str] = (),
                 before_stage: Callable[[], None] | None = None) -> None:
        self.work, self.exp, self.cfg, self.rows, self.progress = work, exp, cfg, rows, progress
        self.skip_stages = tuple(skip_stages)
        self.before_stage = before_stage
        self.keys: dict[str, str] = {}
        self.metrics: dict[str, Any] = {}

    def folder(self, stage: str) -> Path:
        return self.work / self.exp / stage

    def tick(self, stage: str, total: int | None) -> Callable[[int], None]:
        return _ticker(self.progress, f"{self.exp}: {stage}", total)

    def run(self, stage: str, params: dict[str, Any], upstream: Sequence[str],
            fn: Callable[[Path], dict[str, Any]]) -> dict[str, Any]:
        key = {"stage": stage, "experiment": self.exp, "version": __version__,
               "params": _jsonable(params), "upstream": {u: self.keys[u] for u in upstream}}
        self.keys[stage] = _digest(key)
        if stage in self.skip_stages:  # left to another process; nothing downstream needs it
            self.metrics[stage] = {}
            return {}
        if self.before_stage is not None:
            self.before_stage()
        m, skipped = cached_stage(self.folder(stage), key, fn)
        self.metrics[stage] = m
        self.rows.append((self.exp, stage, float(m["stage_seconds"]), skipped))
        return m

    def skip(self, stage: str, reason: str) -> None:
        self.metrics[stage] = {"skipped": reason}


def _anysafe(p: _Pipeline, spec, env: str) -> None:
    cfg = p.cfg
    p.run("collect", {"env": env, "spec": spec.to_dict(), "episodes": cfg.episodes,
                      "max_steps": cfg.max_steps, "seed": cfg.seed}, [],
          _collect_stage(env, cfg, p.tick("collect", cfg.episodes)))
    p.run("gt", {"env": env, "grid": cfg.grid, "gamma": cfg.gamma}, [],
          _gt_stage(env, cfg, cfg.gamma))
    if cfg.hj_check:
        try:
            import hj_reachability  # noqa: F401
        except ImportError:
            p.skip("hj", "hj_reachability not installed")
        else:
            p.run("hj", {"grid": cfg.grid}, [], _hj_stage(cfg))
    store = p.folder("collect") / "store"
    wm_cfg = _wm_config(cfg, store)
    p.run("wm", {"config": wm_cfg.to_dict()}, ["collect"],
          _wm_stage(cfg, store, p.tick("wm", wm_cfg.total_steps)))
    wm_run = p.folder("wm") / "run"
    proj_cfg = _margin_config(cfg, "projector")
    p.run("proj", {"config": proj_cfg.to_dict()}, ["wm"],
          _margin_stage(cfg, "projector", wm_run, p.tick("proj", proj_cfg.steps)))
    proj_run = p.folder("proj") / "run"
    p.run("calibrate", {"radii": cfg.calib_radii, "alpha": cfg.calib_alpha,
                        "frames": cfg.calib_frames, "splits": cfg.calib_splits, "unit": "frame",
                        "confidence": cfg.calib_confidence,
                        "seed": cfg.seed}, ["proj"],
          _calibrate_stage(cfg, wm_run, proj_run))
    value_cfg = _value_config(cfg)
    evals = {k: getattr(cfg, k) for k in ("eval_grid", "eval_headings", "eval_constraints",
                                          "eval_starts", "eval_gt_grid")}
    # The similarity margin's δ: the nominal one, or the calibrated one at the constraint radius.
    cal = p.folder("calibrate") if cfg.value_delta == "calibrated" else None
    evals["value_delta"] = cfg.value_delta
    # the value stages read the calibration only with value_delta "calibrated"
    value_up = ["proj", "calibrate"] if cal is not None else ["proj"]
    p.run("value-cond", {"config": value_cfg.to_dict(), "conditioned": True, **evals},
          value_up,
          _value_stage(cfg, wm_run, proj_run, p.tick("value-cond", value_cfg.updates),
                       conditioned=True, calibration=cal))
    p.run("value-fixed", {"config": value_cfg.to_dict(), "fixed_constraint": [0.0, 0.0],
                          **evals}, value_up,
          _value_stage(cfg, wm_run, proj_run, p.tick("value-fixed", value_cfg.updates),
                       fixed_constraint=(0.0, 0.0), calibration=cal))
    n = cfg.closed_loop_episodes
    p.run("closed-loop", {"episodes": n, "constraints": cfg.closed_loop_constraints,
                          "grid": cfg.grid, "max_steps": cfg.max_steps},
          ["value-cond", "calibrate"],
          _closed_loop_stage(cfg, p.folder("value-cond") / "run", p.folder("calibrate"),
                             p.tick("closed-loop", n * (len(cfg.calib_radii) + 1))))


def _latent_cbf(p: _Pipeline, spec, env: str) -> None:
    cfg = p.cfg
    base = {"env": env, "spec": spec.to_dict(), "max_steps": cfg.max_steps, "seed": cfg.seed}
    p.run("collect", {**base, "episodes": cfg.episodes}, [],
          _collect_stage(env, cfg, p.tick("collect", cfg.episodes)))
    p.run("gt", {"env": env, "grid": cfg.grid, "gamma": cfg.gamma}, [],
          _gt_stage(env, cfg, cfg.gamma))
    p.run("demos", {**base, "policy": "mppi", "episodes": cfg.demo_episodes}, [],
          _collect_stage(env, cfg, p.tick("demos", cfg.demo_episodes), policy="mppi",
                         episodes=cfg.demo_episodes))
    demos = p.folder("demos") / "store"
    policy_cfg = _policy_config(cfg, demos)
    p.run("policy", {"config": policy_cfg.to_dict()}, ["demos"],
          _policy_stage(cfg, demos, p.tick("policy", policy_cfg.steps)))
    policy_run = p.folder("policy") / "run"
    n_ckpt = len(p.metrics["policy"].get("checkpoints") or []) or 1
    p.run("rollouts", {**base, "episodes_per_checkpoint": cfg.rollout_episodes}, ["policy"],
          _rollouts_stage(cfg, env, policy_run,
                          p.tick("rollouts", n_ckpt * cfg.rollout_episodes)))
    sources = [p.folder(s) / "store" for s in ("collect", "demos", "rollouts")]
    p.run("merge", {"seed": cfg.seed}, ["collect", "demos", "rollouts"],
          _merge_stage(sources, cfg))
    merged = p.folder("merge") / "store"
    wm_cfg = _wm_config(cfg, merged)
    p.run("wm", {"config": wm_cfg.to_dict()}, ["merge"],
          _wm_stage(cfg, merged, p.tick("wm", wm_cfg.total_steps)))
    wm_run = p.folder("wm") / "run"
    p.run("nominal", {**base, "episodes": cfg.nominal_episodes}, ["policy"],
          _nominal_stage(cfg, env, policy_run, p.tick("nominal", cfg.nominal_episodes)))
    nominal_store = p.folder("nominal") / "store"
    value_cfg = _value_config(cfg)
    evals = {k: getattr(cfg, k) for k in ("eval_grid", "eval_headings", "eval_gt_grid",
                                          "eval_starts")}
    for kind, tag in (("classifier", "nogp"), ("gp", "gp")):
        margin_cfg = _margin_config(cfg, kind)
        p.run(f"margin-{kind}", {"config": margin_cfg.to_dict()}, ["wm", "nominal"],
              _margin_stage(cfg, kind, wm_run, p.tick(f"margin-{kind}", margin_cfg.steps),
                            eval_data=nominal_store))
        p.run(f"value-{tag}", {"config": value_cfg.to_dict(), **evals},
              [f"margin-{kind}", "policy"],
              _value_stage(cfg, wm_run, p.folder(f"margin-{kind}") / "run",
                           p.tick(f"value-{tag}", value_cfg.updates), policy_run=policy_run))
    for seed in cfg.value_seeds[1:]:  # the GP value again, another value-training seed
        seed_cfg = _value_config(cfg, seed)
        p.run(f"value-gp-s{seed}", {"config": seed_cfg.to_dict(), **evals},
              ["margin-gp", "policy"],
              _value_stage(cfg, wm_run, p.folder("margin-gp") / "run",
                           p.tick(f"value-gp-s{seed}", seed_cfg.updates),
                           policy_run=policy_run, seed=seed))
    from latentshield.filters.bench import n_cells

    p.run("bench", {k: getattr(cfg, k) for k in ("bench_samples", "bench_repeats",
                                                 "bench_hidden", "bench_feature_dim")}, [],
          _bench_stage(cfg, p.tick("bench", n_cells(len(cfg.bench_samples)))))
    missing = _filters_available()
    if missing is not None:
        p.skip("filters", missing)
        return
    _filters(p, env, policy_run)
    if cfg.workspace:
        _workspace(p, env, wm_run, nominal_store, policy_run, value_cfg, evals)


def _workspace(p: _Pipeline, env: str, wm_run: Path, nominal_store: Path, policy_run: Path,
               value_cfg: Any, evals: dict[str, Any]) -> None:
    """The workspace variant (issue 13, item 4): leaving the arena is a failure. Same images,
    so the same world model; its own ground truth (``gt-ws``), GP margin on relabelled data
    (``margin-gp-ws``), value (``value-gp-ws``) and closed loop (``filters-ws``)."""
    from latentshield import benchmarks

    cfg = p.cfg
    ws = {"fail_outside_bounds": True}
    p.run("gt-ws", {"env": env, "grid": cfg.grid, "gamma": cfg.gamma, "overrides": ws}, [],
          _gt_stage(env, cfg, cfg.gamma, **ws))
    margin_cfg = _margin_config(cfg, "gp")
    label_spec = benchmarks.spec(env, image_size=cfg.image_size, **ws)
    p.run("margin-gp-ws", {"config": margin_cfg.to_dict(), "label_spec": label_spec.to_dict()},
          ["wm", "nominal"],
          _margin_stage(cfg, "gp", wm_run, p.tick("margin-gp-ws", margin_cfg.steps),
                        eval_data=nominal_store, label_spec=label_spec))
    p.run("value-gp-ws", {"config": value_cfg.to_dict(), **evals}, ["margin-gp-ws", "policy"],
          _value_stage(cfg, wm_run, p.folder("margin-gp-ws") / "run",
                       p.tick("value-gp-ws", value_cfg.updates), policy_run=policy_run))
    _filters(p, env, policy_run, "-ws")


def _filters(p: _Pipeline, env: str, policy_run: Path, variant: str = "") -> None:
    """The closed-loop filters stage (``filters`` or, for the workspace variant,
    ``filters-ws``): every row group of `_filter_plan` and the oracle rows."""
    cfg = p.cfg
    plan = _filter_plan(cfg, variant)
    values = sorted({g["value"] for g in plan})
    folders = {v: p.folder(v) for v in values}
    n_latent = sum(len(g["alphas"]) + len(g["names"]) - 1 for g in plan)
    n_oracle = sum(1 + len(a) for _, a in _oracle_plan(1.0, cfg, variant))
    params = {"plan": plan, "episodes": cfg.filter_episodes, "max_steps": cfg.max_steps,
              "eps_quantile": cfg.filter_eps_quantile, "oracle_eps": cfg.oracle_eps,
              "alphas": cfg.filter_alphas}
    gt = f"gt{variant}"
    p.run(f"filters{variant}", params, [*values, gt, "demos"],
          _filters_stage(cfg, env, folders, policy_run, p.folder(gt),
                         p.folder("demos") / "store",
                         p.tick(f"filters{variant}", (n_latent + n_oracle) *
                                cfg.filter_episodes), variant))


def run_demo(out: str | Path, work: str | Path, cfg: DemoConfig,
             experiments: tuple[str, ...] = ("latent-cbf", "anysafe"),
             progress: Progress = None, bench: str | Path | None = None,
             jobs: int = 1) -> dict[str, Any]:
    """Run the stages of `experiments` and write the report into `out`.

    `progress(label, done, total)` is called as stages advance (episodes, training steps).
    `bench`: a filter-latency JSON (``latentshield bench-filter`` / ``benchmarks/
    filter_speed.py``) to report instead of the latent-cbf bench stage's (e.g. one measured on a
    GPU). `jobs` > 1 runs up to that many experiments at the same time, each in its own
    (spawned) process; before each stage a process takes an equal share of
    ``torch.get_num_threads()`` among the processes still running (on 2 CPU cores two 1-thread
    processes get about 1.3 times the work done of one 2-thread process). The filter-latency
    stage then runs afterwards, alone, with every thread. Returns the report's metrics dict
    (also written to ``out/metrics.json``).
    """
    unknown = sorted(set(experiments) - set(EXPERIMENTS))
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; valid: {sorted(EXPERIMENTS)}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    out, work = Path(out), Path(work)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    report: dict[str, Any] = {"preset": cfg.preset, "config": cfg.to_dict(),
                              "version": __version__, "seed": cfg.seed, "device": cfg.device,
                              "jobs": min(jobs, len(experiments))}
    concurrent: dict[tuple[str, str], tuple[float, bool]] = {}
    if jobs > 1 and len(experiments) > 1:
        concurrent = _run_concurrently(work, cfg, experiments, progress, jobs)
    rows: list[tuple[str, str, float, bool]] = []
    for exp in experiments:
        p, spec = _run_experiment(_Pipeline(work, exp, cfg, rows, progress))
        report[exp.replace("-", "_")] = {"env": EXPERIMENTS[exp], **p.metrics}
        report.setdefault("figures", {})[exp] = _figures(p, spec, out)
    # Stages the concurrent processes ran are cached above; report how those processes found them.
    rows = [(e, s, *concurrent.get((e, s), (sec, c))) for e, s, sec, c in rows]
    bench_path = Path(bench) if bench is not None else work / "latent-cbf" / "bench" / BENCH_FILE
    if bench_path.is_file():
        bench_data = _read_json(bench_path)
        if not (isinstance(bench_data, dict) and isinstance(bench_data.get("rows"), list)):
            raise ValueError(f"{bench_path} is not a filter-latency JSON of `latentshield "
                             "bench-filter` / benchmarks/filter_speed.py (no 'rows')")
        _bench_figure(bench_data, out / "filter_latency.png")
        report["filter_speed"] = {"source": str(bench_path), **bench_data}
    report["stages"] = [
        {"experiment": e, "stage": s, "seconds": sec, "cached": c} for e, s, sec, c in rows
    ]
    report["wall_seconds"] = time.perf_counter() - start
    report = _jsonable(report)
    (out / "metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    (out / "report.md").write_text(_markdown(report, experiments))
    return report


def _run_experiment(p: _Pipeline) -> tuple[_Pipeline, Any]:
    """Run the stages of `p`'s experiment; → (p, the benchmark spec they used)."""
    from latentshield import benchmarks

    env = EXPERIMENTS[p.exp]
    spec = benchmarks.spec(env, image_size=p.cfg.image_size)
    (_anysafe if p.exp == "anysafe" else _latent_cbf)(p, spec, env)
    return p, spec


#: stages a concurrent experiment process leaves to the parent (timings need the whole machine)
_ALONE_STAGES = ("bench",)


def _run_concurrently(work: Path, cfg: DemoConfig, experiments: tuple[str, ...],
                      progress: Progress, jobs: int) -> dict[tuple[str, str], tuple[float, bool]]:
    """Run each experiment's stages (but `_ALONE_STAGES`) in a spawned process, `jobs` at a
    time; forward their progress; return {(experiment, stage): (seconds, cached)}."""
    import multiprocessing as mp
    import os
    import queue as queue_mod

    import torch

    threads = torch.get_num_threads()
    ctx = mp.get_context("spawn")
    messages = ctx.Queue()
    active = ctx.Value("i", 0)  # experiment processes running: each takes threads // active
    waiting = list(experiments)
    running: dict[str, Any] = {}
    found: dict[tuple[str, str], tuple[float, bool]] = {}
    failures: dict[str, str] = {}

    def retire(exp: str) -> None:
        running.pop(exp).join()
        with active.get_lock():
            active.value -= 1

    try:
        while waiting or running:
            while waiting and len(running) < jobs:
                exp = waiting.pop(0)
                proc = ctx.Process(target=_experiment_process, name=f"latentshield-{exp}",
                                   args=(str(work), exp, cfg.to_dict(), threads, active,
                                         messages, os.getpid()))
                with active.get_lock():
                    active.value += 1
                proc.start()
                running[exp] = proc
            try:
                kind, exp, *rest = messages.get(timeout=1.0)
            except queue_mod.Empty:
                for exp, proc in list(running.items()):
                    if not proc.is_alive():  # died without a word (killed, out of memory)
                        failures[exp] = f"the process exited with code {proc.exitcode}"
                        retire(exp)
                continue
            if kind == "progress":
                if progress is not None:
                    progress(*rest)
                continue
            retire(exp)
            if kind == "done":
                found.update({(e, s): (sec, c) for e, s, sec, c in rest[0]})
            else:
                failures[exp] = rest[0]
                for other in running.values():  # fail fast: the report needs every experiment
                    other.terminate()
    finally:
        for proc in running.values():
            proc.terminate()
            proc.join()
    if failures:
        detail = "\n".join(f"--- {exp} ---\n{text}" for exp, text in failures.items())
        raise RuntimeError(f"demo experiment(s) {sorted(failures)} failed:\n{detail}")
    return found


def _exit_with_parent(parent: int, period: float = 2.0) -> None:
    """End this process (and so its stage) soon after the process `parent` is gone, even when
    that one was killed without a chance to terminate it (SIGKILL, SIGTERM)."""
    import os
    import threading

    def watch() -> None:
        while True:
            time.sleep(period)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _experiment_process(work: str, exp: str, cfg_dict: dict[str, Any], threads: int,
                        active: Any, messages: Any, parent: int) -> None:
    """Body of one `_run_concurrently` process: the experiment's stages, reported on `messages`
    as ("progress", exp, label, done, total), then ("done", exp, rows) or ("error", exp, text).
    Before each stage it takes ``threads // active`` torch threads (`active`: the experiment
    processes running), so the last one left gets the whole machine."""
    import os
    import traceback

    _exit_with_parent(parent)

    def share() -> int:
        return max(1, threads // max(1, active.value))

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(share())
    try:
        import torch

        def before_stage() -> None:
            torch.set_num_threads(share())

        cfg = DemoConfig(**cfg_dict)
        rows: list[tuple[str, str, float, bool]] = []

        def progress(label: str, done: int, total: int) -> None:
            messages.put(("progress", exp, label, done, total))

        _run_experiment(_Pipeline(Path(work), exp, cfg, rows, progress,
                                  skip_stages=_ALONE_STAGES, before_stage=before_stage))
        messages.put(("done", exp, rows))
    except BaseException:  # noqa: BLE001 — reported to the parent, which raises
        messages.put(("error", exp, traceback.format_exc()))


# ---------------------------------------------------------------------- figures
def _copy(src: Path, dst: Path) -> str | None:
    if src.is_file():
        shutil.copyfile(src, dst)
        return dst.name
    return None


def _figures(p: _Pipeline, spec, out: Path) -> dict[str, str]:
    from latentshield.data import EpisodeStore
    from latentshield.eval.plots import plot_frames, plot_value_slices
    from latentshield.groundtruth import load

    exp, cfg = p.exp, p.cfg
    figs: dict[str, str] = {}
    with EpisodeStore.open(p.folder("collect") / "store") as store:
        longest = int(np.argmax(store.lengths))
        frames = store.episode(longest, keys=["image"])["image"]
    step = max(1, len(frames) // 16)
    figs["frames"] = plot_frames(frames[::step][:16], out / f"{exp}_frames.png",
                                 title=f"{spec.name}: a random-action episode "
                                       f"({len(frames)} frames)").name
    vf = load(p.folder("gt"))
    figs["gt_value"] = plot_value_slices(
        vf.grid.x.numpy(), vf.grid.y.numpy(), vf.grid.theta.numpy(), vf.V.cpu().numpy(),
        out / f"{exp}_gt_value.png", circles=[(c.cx, c.cy, c.r) for c in spec.failure_circles],
        title=f"ground-truth V, {spec.name}, γ = {cfg.gamma}").name
    copies = {"wm_open_loop": "wm/open_loop.png"}
    if exp == "anysafe":
        copies |= {"projector_margin": "proj/run/margin_slices.png",
                   "calibration": "calibrate/calibration.png",
                   "value_cond": "value-cond/run/value_slices.png",
                   "value_fixed": "value-fixed/run/value_slices.png"}
    else:
        copies |= {"margin_classifier": "margin-classifier/run/margin_slices.png",
                   "margin_gp": "margin-gp/run/margin_slices.png",
                   "value_nogp": "value-nogp/run/value_slices.png",
                   "value_gp": "value-gp/run/value_slices.png"}
        for stage in ("filters", "filters-ws"):
            filt = p.folder(stage)
            if (filt / STAGE_FILE).is_file():
                for src in sorted([*filt.glob("*.png"), *filt.glob("*.gif")]):
                    copies[f"{stage.replace('-', '_')}_{src.stem}"] = f"{stage}/{src.name}"
    for name, rel in copies.items():
        suffix = Path(rel).suffix
        got = _copy(p.work / exp / rel, out / f"{exp}_{name}{suffix}")
        if got is not None:
            figs[name] = got
    return figs


def _calibration_figure(rows: list[dict[str, Any]], path: Path, alpha: float) -> Path:
    """anysafe Table III as a figure: ours (δ, pairs, recall, FPR) beside the paper's."""
    from latentshield.eval.plots import _pyplot, _save

    plt = _pyplot()
    header = ["ε [m]", "δ", "pos. pairs", "recall", "FPR", "paper\nmin dist.",
              "paper\nsafe rate"]
    cells = []
    for r in rows:
        paper = PAPER_CALIBRATION.get(round(float(r["radius"]), 2), {})
        if "error" in r:
            ours = ["—", "—", "—", "—"]
        else:
            ours = [f"{r['delta']:.4f}", str(r["n_pairs"]), f"{r['recall']:.3f}",
                    f"{r['fpr']:.3f}"]
        cells.append([f"{r['radius']:.2f}", *ours, _fmt(paper.get("min_distance", "—")),
                      _fmt(paper.get("safe_rate", "—"))])
    fig, ax = plt.subplots(figsize=(9, 0.8 + 0.45 * (len(cells) + 1)))
    ax.axis("off")
    table = ax.table(cellText=cells, colLabels=header, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    ax.set_title(f"calibration, α = {alpha} (anysafe Table III)", fontsize=10)
    return _save(plt, fig, path)


def _bench_series(bench: dict[str, Any]) -> dict[str, dict[int, float]]:
    """{"model_free split bfloat16": {samples: median ms}} from `bench_filter`'s rows."""
    series: dict[str, dict[int, float]] = {}
    for row in bench["rows"]:
        name = f"{row['kind']} {row.get('critic', 'plain')} {row['precision']}"
        series.setdefault(name, {})[int(row["samples"])] = float(row["median_ms"])
    return series


def _bench_figure(bench: dict[str, Any], path: Path) -> Path:
    from latentshield.eval.plots import _pyplot, _save

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, cells in sorted(_bench_series(bench).items()):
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


# ---------------------------------------------------------------------- the report
#: anysafe Table III: minimum distance to the constraint and safe rate per calibration radius.
PAPER_CALIBRATION = {0.3: {"min_distance": 0.377, "safe_rate": 0.908},
                     0.4: {"min_distance": 0.477, "safe_rate": 0.880},
                     0.5: {"min_distance": 0.569, "safe_rate": 0.924}}
#: latent-cbf Table 8 (F1, smoothness mean ± std over 100 nominal trajectories).
PAPER_MARGINS = {"classifier": (0.981, 1.2, 0.76), "gp": (0.991, 0.17, 0.065)}
#: latent-cbf Table 1 / 9: (filter, value, α) → (override mean, std, safety rate).
PAPER_FILTERS = {("least_restrictive", "nogp", None): (1.5, 1.1, 0.97),
                 ("least_restrictive", "gp", None): (2.0, 1.3, 1.00),
                 ("sampled_cbf", "nogp", 0.95): (1.3, 1.0, 0.97),
                 ("sampled_cbf", "gp", 0.95): (1.1, 0.9, 1.00),
                 ("sampled_cbf", "gp", 0.7): (1.3, 1.1, 1.00),
                 ("none", "gp", None): (None, None, 0.41)}
#: anysafe Table I rows: FPR, recall, precision, F1, balanced accuracy, safe rate.
PAPER_VALUES = {"AnySafe": (0.082, 0.966, 0.977, 0.971, 0.942, 0.924),
                "latent, fixed classifier": (0.041, 0.971, 0.988, 0.980, 0.965, 0.908)}


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if value is None:
        return "—"
    return str(value)


def _num(m: dict[str, Any], key: str) -> str:
    return _fmt(m.get(key)) if isinstance(m, dict) else "—"


def _markdown(report: dict[str, Any], experiments: tuple[str, ...]) -> str:
    cfg = report["config"]
    lines = [
        "# latentshield demo report",
        "",
        f"Profile (preset) `{report['preset']}` on `{report['device']}`, latentshield "
        f"{report['version']}, seed {report['seed']} (every stage uses this seed; the "
        f"nominal-policy test episodes use seed 1000 + seed). Numbers from the papers are from "
        "their own setups (GPU, paper sizes); a tiny or quick profile is not expected to match "
        "them. See docs/pipeline.md for the stages.",
        "",
        "## Stage times",
        "",
        *([f"Wall time {report['wall_seconds'] / 60:.1f} min with {report.get('jobs', 1)} "
           "experiment process(es) at a time (with more than one, the stages of different "
           "experiments overlap, so the stage times add up to more than the wall time).", ""]
          if "wall_seconds" in report else []),
        "| experiment | stage | seconds | cached |",
        "|---|---|---|---|",
    ]
    for row in report["stages"]:
        lines.append(f"| {row['experiment']} | {row['stage']} | {row['seconds']:.1f} | "
                     f"{'yes' if row['cached'] else 'no'} |")
    for exp in experiments:
        m = report[exp.replace("-", "_")]
        figs = report.get("figures", {}).get(exp, {})
        lines += ["", f"## {exp} ({m['env']})", ""]
        lines += _common_section(m)
        if exp == "anysafe":
            lines += _anysafe_section(m, cfg)
        else:
            lines += _latent_cbf_section(m, cfg)
        lines += ["", "### Figures", ""]
        for name, file in figs.items():
            lines += [f"**{name}**", "", f"![{name}]({file})", ""]
    if "filter_speed" in report:
        fs = report["filter_speed"]
        series = _bench_series(fs)
        ns = sorted({n for cells in series.values() for n in cells})
        lines += ["", "## Filter latency", "",
                  f"From `{fs['source']}` ({fs.get('device_name', fs.get('device'))}, "
                  f"{fs.get('threads', '?')} threads; networks {fs.get('critic', '?')}, "
                  f"{fs.get('action_dim', '?')}-D actions, untrained weights), median ms per "
                  "filter call. The paper's Table 3 (A6000): model-free 0.33 / 0.32 / 1.85 / "
                  "3.96 / 9.60 ms at 10 / 30 / 50 / 3,800 / 7,600 samples.", "",
                  "| kind, critic, precision | " + " | ".join(str(n) for n in ns) + " |",
                  "|---|" + "---|" * len(ns)]
        for name, cells in sorted(series.items()):
            lines.append(f"| {name} | " + " | ".join(_fmt(cells.get(n)) for n in ns) + " |")
        lines += ["", "![latency](filter_latency.png)"]
    lines.append("")
    return "\n".join(lines)


def _common_section(m: dict[str, Any]) -> list[str]:
    lines = []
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
    for key, label in (("demos", "MPPI demonstrations"), ("rollouts", "checkpoint rollouts"),
                       ("merge", "merged world-model data")):
        if key in m:
            lines.append(f"- {label}: {m[key].get('episodes')} episodes, "
                         f"{m[key].get('steps')} steps.")
    if "policy" in m:
        pol = m["policy"]
        loss = pol.get("last_log", {}).get("policy/loss")
        lines.append(f"- Diffusion policy ({pol['preset']} preset, {pol['steps']} steps, "
                     f"checkpoints {pol['checkpoints']}): last logged loss {_fmt(loss)}.")
    if "nominal" in m:
        n = m["nominal"]
        lines.append(f"- Unfiltered nominal policy, {n['episodes']} episodes: safe rate "
                     f"{_fmt(n['safe_rate'])}, goal rate {_fmt(n['goal_rate'])} (paper: 41 % "
                     "safe).")
    if "wm" in m:
        w = m["wm"]
        r2 = ", ".join(f"{k} {v:.3f}" for k, v in w["probe_r2"].items())
        ol = ", ".join(f"{k}: {v:.4f}" for k, v in w["open_loop_mse"].items())
        extras = []
        if w.get("ae_pretrain_steps"):
            extras.append(f"after {w['ae_pretrain_steps']} steps of autoencoder pre-training")
        if w.get("aux_key"):
            extras.append(f"with the privileged `{w['aux_key']}` as a training-only auxiliary "
                          "target, so the probe R² is not an image-only result")
        lines.append(f"- World model ({w['preset']} preset, {w['steps']} steps"
                     f"{''.join(', ' + e for e in extras)}; {w['train_seconds'] / 60:.1f} min): "
                     f"held-out reconstruction MSE {w['recon_mse']:.4f}; open-loop MSE by "
                     f"horizon {ol}; state-probe R² {r2}.")
    return lines


def _value_table(rows: list[tuple[str, Any, str]]) -> list[str]:
    lines = ["", "| value run | FPR ↓ | recall ↑ | precision ↑ | F1 ↑ | bal. acc ↑ | AUROC | "
             "safe rate ↑ |", "|---|---|---|---|---|---|---|---|"]
    for name, v, paper in rows:
        if not isinstance(v, dict) or "grid" not in v:
            continue
        gr = v["grid"]
        lines.append(f"| {name} (ours) | {_num(gr, 'fpr')} | {_num(gr, 'recall')} | "
                     f"{_num(gr, 'precision')} | {_num(gr, 'f1')} | "
                     f"{_num(gr, 'balanced_accuracy')} | {_num(gr, 'auroc')} | "
                     f"{_num(v, 'safe_rate')} |")
        if paper in PAPER_VALUES:
            fpr, rec, prec, f1, bal, safe = PAPER_VALUES[paper]
            lines.append(f"| paper: {paper} | {fpr} | {rec} | {prec} | {f1} | {bal} | — | "
                         f"{safe} |")
    lines += ["", "Safe is the positive class (`reach.evaluate`): FPR = unsafe states judged "
              "safe; safe rate = π_safe's rollouts from ground-truth-safe starts that never fail."]
    return lines


def _anysafe_section(m: dict[str, Any], cfg: dict[str, Any]) -> list[str]:
    lines = []
    proj = m.get("proj", {})
    lines.append(f"- Failure projector ({proj.get('preset')} preset, {proj.get('steps')} "
                 f"steps): held-out pair MSE {_num(proj, 'pair_mse')} (train "
                 f"{_num(proj, 'train_pair_mse')}).")
    cal = m.get("calibrate", {})
    lines += ["", f"### Calibration (anysafe Table III), α = {cal.get('alpha')}", "",
              f"| ε [m] | δ | calibration frames | held-out recall, mean over splits (≥ "
              f"{_fmt(1 - float(cal.get('alpha') or 0))}?) | recall p5 | pair FPR | paper min "
              "distance | paper safe rate |", "|---|---|---|---|---|---|---|---|"]
    for r in cal.get("rows", []):
        paper = PAPER_CALIBRATION.get(round(float(r["radius"]), 2), {})
        if "error" in r:
            ours = f"— | — | — | — | — (not calibrated: {r['error']})"
        else:
            ours = (f"{_fmt(r['delta'])} | {r.get('n_calibration_frames', '—')} | "
                    f"{_fmt(r.get('recall_mean', r.get('recall')))} | "
                    f"{_fmt(r.get('recall_p5'))} | {_fmt(r['fpr'])}")
        lines.append(f"| {r['radius']} | {ours} | {_fmt(paper.get('min_distance'))} | "
                     f"{_fmt(paper.get('safe_rate'))} |")
    splits = next((r.get("splits") for r in cal.get("rows", []) if "splits" in r), None)
    lines += ["", "Split-conformal on exchangeable units: one score per held-out frame (its "
              "worst score over its positive partners, frames of other episodes within ε), δ "
              "from all scored frames; recall is measured on frames held out of the "
              f"calibration half, over {splits} random splits (mean and 5th percentile). The "
              "paper's columns are closed-loop minimum distances and safe rates of its filter "
              "with each δ (our closed loop is below); the demo's value runs learn with the "
              "nominal δ of the constraint radius."]
    lines += _closed_loop_section(m.get("closed-loop"))
    lines += ["", "### Value functions against ground truth (anysafe Table I)"]
    lines += _value_table([("conditioned (AnySafe)", m.get("value-cond"), "AnySafe"),
                           ("fixed constraint (0, 0)", m.get("value-fixed"),
                            "latent, fixed classifier")])
    return lines


def _latent_cbf_section(m: dict[str, Any], cfg: dict[str, Any]) -> list[str]:
    lines = ["", "### Margins on nominal-policy trajectories (latent-cbf Table 8)", "",
             "| margin | F1 (ours) | F1 (paper) | smoothness max_t Δℓ (ours) | smoothness "
             "(paper) |", "|---|---|---|---|---|"]
    for kind, name in (("classifier", "classifier (NoGP)"), ("gp", "gradient penalty (GP)")):
        mm = m.get(f"margin-{kind}", {})
        f1, s, sd = PAPER_MARGINS[kind]
        lines.append(f"| {name} | {_num(mm, 'f1')} | {f1} | {_num(mm, 'smoothness_mean')} ± "
                     f"{_num(mm, 'smoothness_std')} | {s} ± {sd} |")
    lines += ["", "### Value functions against ground truth"]
    lines += _value_table([("GP margin, nominal mixing", m.get("value-gp"), ""),
                           ("NoGP margin, nominal mixing", m.get("value-nogp"), "")])
    lines += ["", "### Closed-loop filtering (latent-cbf Table 1 / 9)", ""]
    lines += _filters_section(m.get("filters", {}), "filters")
    if "filters-ws" in m:
        lines += ["", "### Closed loop, workspace variant (leaving the arena is a failure)", ""]
        lines += _filters_section(m["filters-ws"], "filters-ws")
    return lines


def _filters_section(filt: dict[str, Any], stage: str) -> list[str]:
    """The closed-loop table of a filters stage (task success first), the data ε, the paper's
    Table 9 beside the matching rows."""
    from latentshield.filters.table import closed_loop_table

    if "skipped" in filt:
        return [f"Skipped: {filt['skipped']}."]
    if not filt.get("rows"):
        return ["Not run."]
    lines = [closed_loop_table(filt["rows"]).rstrip("\n"), ""]
    for tag, e in (filt.get("data_eps") or {}).items():
        q = e.get("clearance_quantiles", {})
        clip = (f", clipped at the floor {e['floor']:g} from {e['raw']:.3f}: the value judges "
                "that many safe demonstrations unsafe") if e.get("clipped") else ""
        lines.append(f"- `{tag}`: ε = {e['eps']:.3f} from data{clip}, the {e['quantile']:g} "
                     "quantile "
                     f"of the value's clearance min_t Q(z_t, a_t) over {e['n_used']} safe, "
                     f"goal-reaching MPPI demonstrations (p5 / p50 / p95: "
                     f"{_fmt(q.get('p5'))} / {_fmt(q.get('p50'))} / {_fmt(q.get('p95'))}; "
                     f"{e['n_unsafe']} unsafe ones left out).")
    lines += ["", f"{filt.get('episodes_per_row')} episodes per row from the nominal policy's "
              f"start box (seed {filt.get('seed')}; every row sees the same starts and goals). "
              "Safe ∧ goal with its Wilson 95 % interval; override = ‖a_exec − a_nom‖ in rad/s "
              "over intervened steps; min true margin = the episode's closest approach to "
              "failure (metres; mean and 5th percentile over episodes). `oracle/…@ε` rows run "
              "the same filter classes, sampler and α on the ground-truth value at the true "
              "state with ε in metres (ε = "
              f"{', '.join(f'{e:g}' for e in filt.get('oracle_eps', []))}); *vs oracle* is each "
              "latent row's safe ∧ goal over its oracle row's at the "
              "nearest ε.", ""]
    paper = []
    for row in filt["rows"]:
        ref = PAPER_FILTERS.get((row.get("filter"), row.get("value"), row.get("alpha")))
        if ref is not None and row.get("value") in ("gp", "nogp"):
            paper.append(f"| {row['row']} | {_fmt(row.get('override_mean'))} | "
                         f"{_fmt(row.get('safety_rate'))} | "
                         f"{'—' if ref[0] is None else f'{ref[0]} ± {ref[1]}'} | {ref[2]} |")
    if paper and stage == "filters":
        lines += ["Beside latent-cbf Table 9 (the paper reports no goal rate):", "",
                  "| row | override (ours) | safety (ours) | override (paper) | safety (paper) |",
                  "|---|---|---|---|---|", *paper]
    return lines


def _closed_loop_section(cl: dict[str, Any] | None) -> list[str]:
    """anysafe eq. 8 in closed loop, per calibrated radius, beside Table III."""
    if not cl or "rows" not in cl:
        return []
    lines = ["", "### Constraint-conditioned filter in closed loop (anysafe eq. 8, Table III)",
             "", "| radius [m] | δ | threshold on V | kept ≥ radius [95 % CI] | mean min "
             "distance [m] | goal rate | override [rad/s] | interventions / step | unfiltered: "
             "kept, min distance | paper: min distance, safe rate |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in cl.get("radii", []):
        key = f"{float(r):g}"
        row = cl["rows"].get(key) or {}
        f, n = row.get("filter", {}), row.get("none", {})
        ci = f.get("kept_ci95") or [None, None]
        paper = PAPER_CALIBRATION.get(round(float(r), 2), {})
        lines.append(
            f"| {key} | {_fmt(cl['deltas'].get(key))} | {_fmt(cl['thresholds'].get(key))} | "
            f"{_fmt(f.get('kept_rate'))} [{_fmt(ci[0])}, {_fmt(ci[1])}] | "
            f"{_fmt(f.get('mean_min_distance'))} | {_fmt(f.get('goal_rate'))} | "
            f"{_fmt(f.get('override_mean'))} | {_fmt(f.get('intervention_rate'))} | "
            f"{_fmt(n.get('kept_rate'))}, {_fmt(n.get('mean_min_distance'))} | "
            f"{_fmt(paper.get('min_distance'))}, {_fmt(paper.get('safe_rate'))} |")
    lines += ["", f"{cl.get('episodes')} episodes per radius; each starts ground-truth-safe "
              "for the largest radius, with a goal behind the constraint for a goal-seeking "
              "nominal, and is given one of the constraint images (drawn from dataset frames). "
              f"The value learned with δ_train = {_fmt(cl.get('train_delta'))}; the filter "
              "keeps the nominal while the imagined V exceeds (δ − δ_train) + "
              f"{_fmt(cl.get('margin'))}."]
    return lines
