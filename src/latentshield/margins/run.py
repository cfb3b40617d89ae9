"""Margin run folders: ``config.json`` + ``model.safetensors``, and `load_margin`.

Layout of a run folder RUN::

    RUN/config.json         format "latentshield.margin", version, kind, library version, the
                            kind's config, feature_dim, the world-model run it was trained on
                            (``world_model``: path and `provenance.run_digest`) and the data
                            (store path, episodes, steps)
    RUN/model.safetensors   the margin's weights (the projector's for kind "projector")
    RUN/metrics.json        held-out metrics (written by `margins.train.train_margin`)
    RUN/log.jsonl           training scalars ``margin/...``

`load_margin(RUN)` needs nothing else and loads no pickle.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import torch

from latentshield import __version__
from latentshield.checkpoint import CheckpointError, load_module, read_record, save_module
from latentshield.margins.base import Margin
from latentshield.margins.config import CONFIGS
from latentshield.margins.network import MLPMargin
from latentshield.margins.projector import FailureProjector, SimilarityMargin

RUN_FORMAT = "latentshield.margin"
RUN_VERSION = 1


def build_margin(config: Any, feature_dim: int, *, delta: float = 0.0) -> Margin:
    """An untrained margin of `config`'s kind for features of size `feature_dim`."""
    kind = getattr(config, "kind", None)
    if kind in ("classifier", "gp"):
        return MLPMargin(feature_dim, config.hidden, kind=kind)
    if kind == "projector":
        return SimilarityMargin(FailureProjector(feature_dim, config.hidden, config.out_dim),
                                delta=delta)
    raise ValueError(f"not a margin config: {config!r}")


def _weights_module(margin: Margin) -> torch.nn.Module:
    return margin.projector if isinstance(margin, SimilarityMargin) else margin


def save_margin_run(out: str | Path, margin: Margin, config: Any, *,
                    world_model: dict[str, Any], data: dict[str, Any]) -> Path:
    """Write ``config.json`` and ``model.safetensors`` of a trained margin to `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = {"format": RUN_FORMAT, "version": RUN_VERSION, "kind": config.kind,
           "library_version": __version__, "config": config.to_dict(),
           "feature_dim": int(margin.feature_dim), "world_model": world_model, "data": data}
    save_module(_weights_module(margin), out / "model.safetensors")
    (out / "config.json").write_text(json.dumps(cfg, indent=2))
    return out


def read_margin_config(run: str | Path) -> dict[str, Any]:
    """The checked ``config.json`` of a margin run."""
    path = Path(run) / "config.json"
    cfg = read_record(path, fmt=RUN_FORMAT, max_version=RUN_VERSION, what="margin run")
    if cfg.get("kind") not in CONFIGS:
        raise CheckpointError(f"{path}: unknown margin kind {cfg.get('kind')!r}; known: "
                              f"{sorted(CONFIGS)}")
    return cfg


def check_margin_world_model(run: str | Path, cfg: dict[str, Any] | None = None,
                             world_model_run: str | Path | None = None) -> None:
    """Refuse a margin run whose world model is not the one it was trained on.

    `world_model_run` is the world-model run the caller will use the margin with (default:
    the one its ``config.json`` names; when that folder is gone the margin cannot be checked
    and a `ProvenanceWarning` says so). Raises `provenance.UpstreamMismatchError` naming both
    runs; a margin run written before digests were recorded warns.
    """
    from latentshield.provenance import ProvenanceWarning, check_upstream, recorded_digest

    cfg = read_margin_config(run) if cfg is None else cfg
    entry = cfg.get("world_model") or {}
    path = world_model_run if world_model_run is not None else entry.get("run")
    if path is None:
        warnings.warn(f"margin run {run} names no world-model run", ProvenanceWarning,
                      stacklevel=2)
        return
    if world_model_run is None and not (Path(path) / "config.json").is_file():
        warnings.warn(f"margin run {run}: its world-model run {path} is gone, so the margin "
                      "cannot be checked against it", ProvenanceWarning, stacklevel=2)
        return
    check_upstream(recorded_digest(entry), path, what="world-model",
                   downstream=f"margin run {run}")


def load_margin(run: str | Path, device: str | torch.device = "cpu", *,
                delta: float = 0.0, world_model_run: str | Path | None = None) -> Margin:
    """The trained margin of a run folder, in eval mode on `device`.

    `delta` is the threshold of a similarity margin (kind "projector"; e.g. the ``delta`` that
    ``latentshield calibrate`` wrote); other kinds ignore it. The margin is checked against
    `world_model_run` (default: the world-model run it names), see `check_margin_world_model`.
    """
    cfg = read_margin_config(run)
    check_margin_world_model(run, cfg, world_model_run)
    try:
        config = CONFIGS[cfg["kind"]].from_dict(cfg["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{run}/config.json: bad {cfg['kind']} config: {err}") from None
    margin = build_margin(config, int(cfg["feature_dim"]), delta=delta)
    load_module(_weights_module(margin), Path(run) / "model.safetensors", device)
    return margin.to(device).eval()
