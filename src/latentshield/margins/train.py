"""Training margins on frozen world-model features, and the run-level `train_margin`.

Shapes: N training steps (rows), F features, B batch.

The heads train on tensors of detached posterior features (`margins.encode.episode_features`)
with Adam:

* `fit_mlp_margin` — classifier (hinge sign loss, δ = 0.75) or smooth (WGAN-GP + sign) margin;
  every batch is class-balanced, ``batch_size // 2`` safe and as many failed features drawn with
  replacement (failures are the minority);
* `fit_projector` — the failure projector on random pairs with the MSE to the ground-truth
  position similarity (plus near pairs, see `ProjectorConfig.hard_fraction`).

`train_margin` does the whole stage: encode the training split of the world model's store,
fit, write the run folder (`margins.run`), evaluate on held-out trajectories and write
``metrics.json`` (and a figure when asked), optionally with failure labels recomputed under
another spec (`label_spec`, `relabelled`), e.g. the workspace variant of the store's benchmark.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.data import EpisodeStore
from latentshield.logger import JsonlLogger, MultiLogger, ScalarLogger, TensorBoardLogger
from latentshield.margins.classifier import hinge_sign_loss
from latentshield.margins.config import ClassifierConfig, ProjectorConfig, SmoothConfig
from latentshield.margins.encode import FeatureSet, encode_states, episode_features
from latentshield.margins.evaluate import evaluate_margin, margin_slice, pair_mse, workspace_point
from latentshield.margins.network import MLPMargin
from latentshield.margins.projector import (
    FailureProjector,
    SimilarityMargin,
    nominal_delta,
    pair_loss,
    similarity_target,
)
from latentshield.margins.run import save_margin_run
from latentshield.margins.smooth import wgan_gp_loss
from latentshield.serialize import jsonable as _jsonable

Progress = Callable[[int], None] | None


def _features(features: torch.Tensor) -> torch.Tensor:
    if not isinstance(features, torch.Tensor) or features.ndim != 2:
        raise ValueError("features must be a (N, F) tensor")
    if not torch.isfinite(features).all():
        raise ValueError("features contain non-finite values")
    return features.detach().float()


def fit_mlp_margin(features: torch.Tensor, failure: Any, config: ClassifierConfig | SmoothConfig,
                   *, device: str | torch.device = "cpu", progress: Progress = None,
                   logger: ScalarLogger | None = None) -> MLPMargin:
    """Train a classifier or smooth margin on features (N, F) with failure labels (N,) bool."""
    feats = _features(features)
    fail = np.asarray(failure.cpu() if isinstance(failure, torch.Tensor) else failure, bool)
    if fail.shape != (feats.shape[0],):
        raise ValueError(f"failure labels {fail.shape} must be ({feats.shape[0]},)")
    safe_idx = torch.from_numpy(np.flatnonzero(~fail))
    fail_idx = torch.from_numpy(np.flatnonzero(fail))
    if fail_idx.numel() == 0 or safe_idx.numel() == 0:
        missing = "failed" if fail_idx.numel() == 0 else "safe"
        raise ValueError(f"the training data hold no {missing} states; a margin needs both "
                         "classes (collect more or longer episodes)")
    device = torch.device(device)
    torch.manual_seed(config.seed)
    model = MLPMargin(feats.shape[1], config.hidden, kind=config.kind).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    feats = feats.to(device)
    half = config.batch_size // 2

    def ell(z: torch.Tensor) -> torch.Tensor:
        return model.margin(z, None)

    model.train()
    for step in range(config.steps):
        zs = feats[safe_idx[torch.randint(safe_idx.numel(), (half,), generator=gen)]]
        zf = feats[fail_idx[torch.randint(fail_idx.numel(), (half,), generator=gen)]]
        if isinstance(config, SmoothConfig):
            loss, parts = wgan_gp_loss(ell, zs, zf, lambda_w=config.lambda_w,
                                       lambda_gp=config.lambda_gp,
                                       lambda_sign=config.lambda_sign, beta=config.beta,
                                       sign_delta=config.sign_delta, generator=gen)
        else:
            loss = hinge_sign_loss(ell(zs), ell(zf), config.delta)
            parts = {}
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = step + 1
        if logger is not None and (done % config.log_every == 0 or done == config.steps):
            logger.log(done, {"margin/loss": float(loss.detach())}
                       | {f"margin/{k}": float(v) for k, v in parts.items()})
        if progress is not None:
            progress(1)
    return model.eval()


def fit_projector(features: torch.Tensor, positions: Any, config: ProjectorConfig, *,
                  device: str | torch.device = "cpu", progress: Progress = None,
                  logger: ScalarLogger | None = None) -> SimilarityMargin:
    """Train the failure projector on features (N, F) with privileged positions (N, 2); returns
    it inside a `SimilarityMargin` with δ = 0."""
    feats = _features(features)
    pos = torch.as_tensor(np.asarray(positions, dtype=np.float32))
    if pos.shape != (feats.shape[0], 2):
        raise ValueError(f"positions {tuple(pos.shape)} must be ({feats.shape[0]}, 2)")
    n = feats.shape[0]
    if n < 2:
        raise ValueError("the projector needs at least two training features")
    device = torch.device(device)
    torch.manual_seed(config.seed)
    proj = FailureProjector(feats.shape[1], config.hidden, config.out_dim).to(device)
    opt = torch.optim.Adam(proj.parameters(), lr=config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    feats = feats.to(device)
    b = config.batch_size
    n_hard = int(round(b * config.hard_fraction))
    proj.train()
    for step in range(config.steps):
        i = torch.randint(n, (b,), generator=gen)
        j = torch.randint(n, (b,), generator=gen)
        if n_hard:
            cand = torch.randint(n, (n_hard, config.hard_candidates), generator=gen)
            d = (pos[cand] - pos[i[:n_hard], None]).square().sum(-1)
            d[cand == i[:n_hard, None]] = math.inf
            j[:n_hard] = cand.gather(1, d.argmin(1, keepdim=True)).squeeze(1)
        target = similarity_target(pos[i], pos[j]).to(device)
        loss = pair_loss(proj, feats[i.to(device)], feats[j.to(device)], target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = step + 1
        if logger is not None and (done % config.log_every == 0 or done == config.steps):
            logger.log(done, {"margin/pair_mse": float(loss.detach())})
        if progress is not None:
            progress(1)
    return SimilarityMargin(proj.eval()).eval()


def fit_margin(config, features: torch.Tensor, failure: Any, positions: Any, **kwargs):
    """Dispatch on the config's kind (classifier / gp → labels; projector → positions)."""
    if isinstance(config, ProjectorConfig):
        return fit_projector(features, positions, config, **kwargs)
    if isinstance(config, ClassifierConfig | SmoothConfig):
        return fit_mlp_margin(features, failure, config, **kwargs)
    raise TypeError(f"not a margin config: {config!r}")


# ---------------------------------------------------------------------- the stage
def world_model_store(wm_run: Path) -> tuple[Path, float]:
    """(the store a world-model run was trained on, its holdout fraction)."""
    from latentshield.worldmodels.registry import read_run_config

    cfg = read_run_config(wm_run)
    data = cfg.get("data") or {}
    if "path" not in data:
        raise ValueError(f"{wm_run}/config.json names no training store; pass the data")
    return Path(data["path"]), float(cfg["config"].get("holdout_fraction", 0.1))


def _similarity_unit(spec: Any) -> float:
    """`Benchmark.similarity_unit` of `spec` (1.0, the metre, for a store without one)."""
    return 1.0 if spec is None else float(benchmarks.get(spec).similarity_unit(spec))


def store_spec(store) -> Any:
    """The benchmark spec recorded in a store's manifest (`benchmarks.spec_from_dict`), or None
    when it has none or one no registered benchmark reads."""
    spec = store.spec
    if spec is None:
        return None
    try:
        return benchmarks.spec_from_dict(spec)
    except (KeyError, NotImplementedError, TypeError, ValueError):
        return None


def _check_label_spec(spec: Any) -> None:
    """A TypeError unless `spec` is the spec object of a registered benchmark (not its dict)."""
    ok = not isinstance(spec, Mapping | str) and callable(getattr(spec, "to_dict", None))
    if ok:
        try:
            benchmarks.get(spec)
        except (KeyError, TypeError):
            ok = False
    if not ok:
        raise TypeError(f"label_spec must be a registered benchmark's spec (e.g. the DubinsSpec "
                        f"of benchmarks.spec(name)) or None, got {type(spec).__name__}")


def _failure_discs(spec: Any) -> tuple[tuple[float, float, float], ...] | None:
    """``Benchmark.failure_discs`` of `spec`, or None where `spec` is None or its benchmark has
    no geometry (an env-only registered one): then no disc constraints and no figure."""
    if spec is None:
        return None
    try:
        return benchmarks.get(spec).failure_discs(spec)
    except NotImplementedError:
        return None


def _same_store(a: Path, b: Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def eval_episodes(eval_store: Path, train_store: Path, n_episodes: int,
                  holdout_fraction: float) -> tuple[np.ndarray, str]:
    """The episodes to evaluate on: the held-out split of the training store, or all of
    another store. Returns (episode ids, "heldout" | "all")."""
    from latentshield.worldmodels.train import DataSplit

    if _same_store(eval_store, train_store):
        return DataSplit.of(n_episodes, holdout_fraction).heldout, "heldout"
    return np.arange(n_episodes), "all"


def relabelled(features: FeatureSet, spec: Any) -> FeatureSet:
    """`features` with failure labels recomputed from its privileged states (N, D) under `spec`:
    failure = ``Benchmark.margin``(spec, state) < 0, the margin taken in float64 as the
    environment labels it."""
    states = np.asarray(features.state, dtype=np.float64)
    if states.ndim != 2 or not np.isfinite(states).all():
        raise ValueError(f"privileged states must be finite (N, D), got shape {states.shape}")
    margin = np.asarray(benchmarks.get(spec).margin(spec, states), dtype=np.float64)
    return dataclasses.replace(features, failure=margin < 0)


def train_margin(
    world_model: str | Path,
    out: str | Path,
    config: ClassifierConfig | SmoothConfig | ProjectorConfig,
    *,
    data: str | Path | None = None,
    eval_data: str | Path | None = None,
    label_spec: Any = None,
    device: str | torch.device = "cpu",
    history: int = 4,
    figure: bool = True,
    tensorboard: bool = False,
    progress: Progress = None,
    encode_progress: Progress = None,
    extra_loggers: Sequence[ScalarLogger] = (),
) -> dict[str, Any]:
    """Train a margin of `config`'s kind on the world-model run `world_model`; write run `out`.

    `data` (default: the store the world model was trained on) supplies the training split —
    its first episodes, the world model's ``holdout_fraction`` held out (capped at
    ``config.max_episodes``, chosen evenly). `eval_data` (default: `data`) supplies the
    trajectories of the metrics: the held-out episodes when it is the training store, every
    episode otherwise (e.g. nominal-policy rollouts). `label_spec` (a registered benchmark's spec,
    default None: the stores' own labels) relabels both from their privileged states, failure =
    ``Benchmark.margin(label_spec, state) < 0``; it is recorded as ``data.label_spec`` in
    ``config.json`` and ``label_spec`` in the metrics (classifier and gp margins only: the
    projector learns positions, not labels). `progress(n)` counts training steps,
    `encode_progress(n)` encoded episodes. With `figure`, writes ``margin_slices.png``.
    `extra_loggers` (e.g. a `WandbLogger`) also receive the scalars and the figure (as
    ``margin/slices``); the caller closes them.

    Returns the metrics also written to ``out/metrics.json``.
    """
    from latentshield.provenance import upstream
    from latentshield.worldmodels.registry import load_world_model
    from latentshield.worldmodels.train import DataSplit

    wm_run, out = Path(world_model), Path(out)
    if (out / "config.json").exists():
        raise FileExistsError(f"{out} already holds a run; choose another output folder")
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise ValueError(f"history must be a positive integer, got {history!r}")
    if label_spec is not None:
        _check_label_spec(label_spec)
        if isinstance(config, ProjectorConfig):
            raise ValueError("label_spec relabels failure for the classifier and gp margins; "
                             "the projector trains on positions, not labels")
    wm = load_world_model(wm_run, device)
    default_store, holdout = world_model_store(wm_run)
    train_path = Path(data) if data is not None else default_store
    eval_path = Path(eval_data) if eval_data is not None else train_path
    store = EpisodeStore.open(train_path)
    train_eps = DataSplit.of(len(store), holdout).train
    if config.max_episodes is not None and train_eps.size > config.max_episodes:
        pick = np.linspace(0, train_eps.size - 1, config.max_episodes).round().astype(int)
        train_eps = train_eps[np.unique(pick)]
    feats = episode_features(wm, store, train_eps, progress=encode_progress)
    if label_spec is not None:
        stored_fraction = float(feats.failure.mean())
        feats = relabelled(feats, label_spec)

    out.mkdir(parents=True, exist_ok=True)
    loggers: list[ScalarLogger] = [JsonlLogger(out / "log.jsonl")]
    if tensorboard:
        loggers.append(TensorBoardLogger(out / "tensorboard"))
    logger = MultiLogger(*loggers, borrowed=extra_loggers)
    unit = _similarity_unit(store_spec(store))
    try:
        margin = fit_margin(config, feats.features, feats.failure, feats.positions / unit,
                            device=device, progress=progress, logger=logger)
    finally:
        logger.close()

    train_info = {"episodes": int(train_eps.size), "steps": len(feats),
                  "failure_fraction": float(feats.failure.mean())}
    data_info = {"path": str(train_path.resolve()), **train_info, "spec": store.spec}
    if label_spec is not None:
        data_info |= {"label_spec": label_spec.to_dict(),
                      "stored_failure_fraction": stored_fraction}
    wm_info = {**upstream(wm_run), "feature_dim": int(wm.feature_dim)}
    save_margin_run(out, margin, config, world_model=wm_info, data=data_info)

    eval_store = store if _same_store(eval_path, train_path) else EpisodeStore.open(eval_path)
    eps, which = eval_episodes(eval_path, train_path, len(eval_store), holdout)
    held = episode_features(wm, eval_store, eps, progress=encode_progress)
    if label_spec is not None:
        held = relabelled(held, label_spec)
    spec = store_spec(eval_store)
    discs = _failure_discs(spec)
    metrics: dict[str, Any] = {"kind": config.kind, "preset": config.preset}
    if isinstance(margin, SimilarityMargin):
        metrics["pair_mse"] = pair_mse(margin, held, seed=config.seed, unit=unit)
        metrics["train_pair_mse"] = pair_mse(margin, feats, seed=config.seed, unit=unit)
        if discs:
            metrics.update(evaluate_margin(margin, held, wm=wm, spec=spec, history=history))
    else:
        metrics.update(evaluate_margin(margin, held))
    metrics["eval"] = {"store": str(eval_path.resolve()), "episodes": which,
                       "n_episodes": int(eps.size)}
    metrics["train"] = train_info
    if label_spec is not None:
        metrics["label_spec"] = label_spec.to_dict()
    (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2, sort_keys=True))
    if figure and discs is not None:
        path = write_margin_figure(wm, margin, spec, out / "margin_slices.png", history=history)
        MultiLogger(borrowed=extra_loggers).log_image(config.steps, "margin/slices", path)
    return metrics


def write_margin_figure(wm, margin, spec, path: str | Path, *, n: int = 41,
                        history: int = 4) -> Path:
    """The margin over (x, y): at three headings for an unconditioned margin (latent-cbf-paper
    Fig. 2); for a similarity margin at θ = 0 for two constraint images (anysafe-paper Fig. 3):
    the spec's constraint centre (or (0, 0)) and (0.75, −0.6). The spec's failure discs
    (``Benchmark.failure_discs``) are outlined."""
    from latentshield.eval.plots import plot_margin_slices

    bench = benchmarks.get(spec)
    circles = list(bench.failure_discs(spec))
    panels = []
    if isinstance(margin, SimilarityMargin):
        radius = bench.constraint_radius(spec)
        delta = nominal_delta(radius, bench.similarity_unit(spec))
        centres = [bench.constraint_centre(spec) or workspace_point(bench, spec, 0.5, 0.5),
                   workspace_point(bench, spec, 0.75, 0.3)]
        for cx, cy in centres:
            at = bench.states_at(spec, np.array([[cx, cy]]), 0.0)  # (1, D)
            zc = encode_states(wm, spec, at, history=history)[0]
            x, y, v = margin_slice(wm, margin, spec, n=n, theta=0.0, constraint=zc, delta=delta,
                                   history=history)
            panels.append((f"constraint at ({cx:.2f}, {cy:.2f})", v, [(cx, cy, radius)]))
        return plot_margin_slices(
            x, y, panels, path,
            title=f"similarity margin, θ = 0, nominal δ = {delta:.3f} (r = {radius})")
    for theta in (0.0, math.pi / 4, math.pi / 2):
        x, y, v = margin_slice(wm, margin, spec, n=n, theta=theta, history=history)
        panels.append((f"θ = {theta:.2f} rad", v))
    return plot_margin_slices(x, y, panels, path, circles=circles,
                              title=f"{margin.kind} margin ℓ(z) over (x, y)")


