"""World-model run folders: the backend registry, ``config.json`` and `load_world_model`.

A run folder holds ``config.json`` (format, version, backend, library version, the backend's
config, the data it was trained on) and ``model.safetensors``; `load_world_model(RUN)` needs
nothing else and loads no pickle. A run killed before it finished has no ``model.safetensors``
yet; the newest checkpoint's weights are loaded instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from latentshield import __version__
from latentshield.checkpoint import CheckpointError, list_checkpoints, load_module, read_record
from latentshield.worldmodels.rssm import RSSMConfig, RSSMWorldModel

RUN_FORMAT = "latentshield.world-model"
RUN_VERSION = 1

#: backend name → (config class, model class)
BACKENDS: dict[str, tuple[type, type]] = {"rssm": (RSSMConfig, RSSMWorldModel)}


def build_world_model(backend: str, config: Any):
    try:
        _, model_cls = BACKENDS[backend]
    except KeyError:
        raise CheckpointError(f"unknown world-model backend {backend!r}; known: "
                              f"{sorted(BACKENDS)}") from None
    return model_cls(config)


def run_config(backend: str, config: Any, data: dict[str, Any]) -> dict[str, Any]:
    return {"format": RUN_FORMAT, "version": RUN_VERSION, "backend": backend,
            "library_version": __version__, "config": config.to_dict(), "data": data}


def read_run_config(run: str | Path, expect_backend: str | None = None) -> dict[str, Any]:
    """The checked ``config.json`` of a world-model run."""
    path = Path(run) / "config.json"
    cfg = read_record(path, fmt=RUN_FORMAT, max_version=RUN_VERSION, what="world-model run")
    if cfg.get("backend") not in BACKENDS:
        raise CheckpointError(f"{path}: unknown world-model backend {cfg.get('backend')!r}; "
                              f"known: {sorted(BACKENDS)}")
    if expect_backend is not None and cfg["backend"] != expect_backend:
        raise CheckpointError(f"{path}: a {cfg['backend']!r} run, expected {expect_backend!r}")
    return cfg


def latest_checkpoint(run: str | Path) -> Path | None:
    """The run's newest complete checkpoint ``checkpoints/step_N`` (``.tmp`` debris ignored)."""
    steps = list_checkpoints(Path(run) / "checkpoints")
    return steps[-1] if steps else None


def load_world_model(run: str | Path, device: str | torch.device = "cpu"):
    """The trained world model of a run folder, in eval mode on `device`."""
    cfg = read_run_config(run)
    config_cls, _ = BACKENDS[cfg["backend"]]
    try:
        config = config_cls.from_dict(cfg["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{run}/config.json: bad {cfg['backend']} config: {err}") from None
    model = build_world_model(cfg["backend"], config).to(device)
    weights = Path(run) / "model.safetensors"
    if not weights.is_file():
        ckpt = latest_checkpoint(run)
        if ckpt is None:
            raise CheckpointError(f"{run}: no model.safetensors and no checkpoint")
        weights = ckpt / "model.safetensors"
    load_module(model, weights, device)
    return model.eval()
