"""Diffusion-policy run folders: ``config.json``, checkpoints, and which weights to load.

Layout::

    RUN/config.json              format "latentshield.diffusion-policy", version, library
                                 version, the config, and the data it was trained on (store
                                 path, episode and example counts, benchmark spec, start box)
    RUN/model.safetensors        the policy's final weights (the EMA ones when EMA is on),
                                 written when training finishes
    RUN/checkpoints/step_N/      periodic checkpoints (`latentshield.checkpoint` layout): their
                                 model.safetensors holds ``model.*`` (trained) and ``ema.*``
                                 weights; only the newest ``keep_optimizer_checkpoints`` keep
                                 their optimizer state (resumable), older ones stay loadable
                                 as policies (needed for the §9.2 rollouts of intermediate
                                 checkpoints)
    RUN/log.jsonl                training scalars (``policy/…``)

`resolve_weights` accepts either the run folder or one of its checkpoint folders.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from latentshield import __version__
from latentshield.checkpoint import CheckpointError, read_record
from latentshield.policies.diffusion.config import DiffusionPolicyConfig

RUN_FORMAT = "latentshield.diffusion-policy"
RUN_VERSION = 1

__all__ = ["RUN_FORMAT", "RUN_VERSION", "checkpoint_step", "checkpoints", "is_policy_path",
           "read_run_config", "resolve_weights", "run_config", "run_summary"]


def run_config(config: DiffusionPolicyConfig, data: dict[str, Any]) -> dict[str, Any]:
    """The ``config.json`` dict of a run."""
    return {"format": RUN_FORMAT, "version": RUN_VERSION, "library_version": __version__,
            "config": config.to_dict(), "data": data}


def read_run_config(run: str | Path) -> dict[str, Any]:
    """The checked ``config.json`` of a run folder, with ``config`` parsed to a
    `DiffusionPolicyConfig`."""
    run = Path(run)
    if not run.exists():
        raise CheckpointError(f"{run}: no such diffusion-policy run (the folder does not exist)")
    cfg = read_record(run / "config.json", fmt=RUN_FORMAT, max_version=RUN_VERSION,
                      what="diffusion-policy run")
    try:
        cfg["config"] = DiffusionPolicyConfig.from_dict(cfg["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{run / 'config.json'}: bad diffusion-policy config: {err}"
                              ) from None
    return cfg


def checkpoints(run: str | Path) -> list[Path]:
    """The run's complete checkpoint folders ``checkpoints/step_N``, oldest first."""
    folder = Path(run) / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir()
                  if p.is_dir() and p.name.startswith("step_") and not p.name.endswith(".tmp")
                  and (p / "state.json").is_file() and (p / "model.safetensors").is_file())


def checkpoint_step(folder: str | Path) -> int:
    """N of a ``step_N`` folder."""
    name = Path(folder).name
    try:
        return int(name.split("_", 1)[1])
    except (IndexError, ValueError):
        raise CheckpointError(f"{folder}: not a checkpoint folder (expected step_N)") from None


def is_policy_path(path: str | Path) -> bool:
    """Whether `path` is a diffusion-policy run folder or one of its checkpoint folders."""
    p = Path(path)
    for run in (p, p.parent.parent):
        cfg = run / "config.json"
        if cfg.is_file() and (run == p or p.parent.name == "checkpoints"):
            try:
                return json.loads(cfg.read_text()).get("format") == RUN_FORMAT
            except (OSError, ValueError, AttributeError):
                return False
    return False


def resolve_weights(path: str | Path) -> tuple[Path, Path, str | None, int | None]:
    """Where a policy's weights are: → (run folder, weights file, key prefix, step).

    A run folder gives its ``model.safetensors`` (prefix None, step None) or, if training has
    not finished, its newest checkpoint; a checkpoint folder ``RUN/checkpoints/step_N`` gives
    its EMA weights (prefix ``"ema."``, or ``"model."`` without EMA) and N.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such diffusion-policy run or checkpoint")
    if (path / "config.json").is_file():
        run = path
        weights = run / "model.safetensors"
        if weights.is_file():
            read_run_config(run)
            return run, weights, None, None
        ckpts = checkpoints(run)
        if not ckpts:
            read_run_config(run)
            raise CheckpointError(f"{run}: no model.safetensors and no checkpoint (has "
                                  "training started?)")
        path = ckpts[-1]
    if path.parent.name != "checkpoints" or not (path / "state.json").is_file():
        raise CheckpointError(f"{path}: neither a diffusion-policy run (config.json) nor one of "
                              "its checkpoints (RUN/checkpoints/step_N)")
    run = path.parent.parent
    cfg = read_run_config(run)
    weights = path / "model.safetensors"
    if not weights.is_file():
        raise CheckpointError(f"{path}: weights file missing")
    prefix = "ema." if cfg["config"].ema_decay > 0 else "model."
    return run, weights, prefix, checkpoint_step(path)


def run_summary(run: str | Path) -> dict[str, Any]:
    """A JSON-able summary of a run folder: config, data, whether it finished, checkpoint steps.
    """
    cfg = read_run_config(run)
    return {"run": str(run), "config": cfg["config"].to_dict(), "data": cfg.get("data"),
            "finished": (Path(run) / "model.safetensors").is_file(),
            "checkpoints": [checkpoint_step(p) for p in checkpoints(run)],
            "library_version": cfg.get("library_version")}
