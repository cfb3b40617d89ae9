"""Self-describing training checkpoints without pickle.

A checkpoint folder holds::

    model.safetensors       the module's state_dict
    optimizer.safetensors   every tensor of the optimizer state (``state.<param>.<name>``) and
                            the torch RNG state (``rng.torch``)
    state.json              format, version, library version, step, the optimizer's
                            param_groups, the names of its state entries, and the caller's
                            JSON-serialisable ``extra`` (e.g. a sampler's RNG state)

It is written to a temporary folder and renamed into place, so a kill never leaves a
half-written checkpoint under its final name.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from latentshield import __version__

CHECKPOINT_FORMAT = "latentshield.checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint or run folder that cannot be read: names the path and the problem."""


def _contiguous(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in tensors.items()}


def save_module(module: nn.Module, path: str | Path) -> None:
    """Write a module's state_dict as safetensors (atomically)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_file(_contiguous(module.state_dict()), str(tmp))
    os.replace(tmp, path)


def load_module(module: nn.Module, path: str | Path, device: str | torch.device = "cpu") -> None:
    """Load safetensors weights into `module` strictly, with an error naming mismatches."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file missing")
    tensors = load_file(str(path), device=str(device))
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not match the model: {err}") from None


def save_checkpoint(folder: str | Path, *, model: nn.Module, optimizer: torch.optim.Optimizer,
                    step: int, extra: dict[str, Any] | None = None) -> Path:
    """Write a training checkpoint to `folder` (replacing any previous one there)."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file(_contiguous(model.state_dict()), str(tmp / "model.safetensors"))
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
    entries: dict[str, list[str]] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in opt["state"].items():
        entries[str(pid)] = []
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{pid}.{name}"] = value
                entries[str(pid)].append(name)
            else:
                scalars.setdefault(str(pid), {})[name] = value
    save_file(_contiguous(tensors), str(tmp / "optimizer.safetensors"))
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "library_version": __version__,
        "step": int(step),
        "param_groups": opt["param_groups"],
        "state_entries": entries,
        "state_scalars": scalars,
        "extra": extra or {},
    }
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def read_record(path: str | Path, *, fmt: str, max_version: int, what: str) -> dict[str, Any]:
    """A self-describing JSON record (``{"format": fmt, "version": v, ...}``), checked.

    Raises `CheckpointError` naming the path when the file is missing (``not a <what>``), is not
    valid JSON, carries another format tag, or a version newer than `max_version`.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path.parent}: not a {what} ({path.name} missing)")
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: corrupted ({err})") from None
    got = record.get("format") if isinstance(record, dict) else None
    if got != fmt:
        raise CheckpointError(f"{path}: format {got!r} is not {fmt!r} (not a {what})")
    if int(record.get("version", 0)) > max_version:
        raise CheckpointError(
            f"{path}: {what} format version {record['version']} is newer than this "
            f"latentshield ({__version__}) reads (≤ {max_version}); upgrade latentshield"
        )
    return record


def read_checkpoint_state(folder: str | Path) -> dict[str, Any]:
    """The checked ``state.json`` of a checkpoint folder."""
    return read_record(Path(folder) / "state.json", fmt=CHECKPOINT_FORMAT,
                       max_version=CHECKPOINT_VERSION, what="checkpoint")


def load_checkpoint(folder: str | Path, *, model: nn.Module, optimizer: torch.optim.Optimizer,
                    device: str | torch.device = "cpu", restore_rng: bool = True
                    ) -> dict[str, Any]:
    """Restore model, optimizer and (optionally) the torch RNG; returns ``state.json``."""
    folder = Path(folder)
    state = read_checkpoint_state(folder)
    load_module(model, folder / "model.safetensors", device)
    tensors = load_file(str(folder / "optimizer.safetensors"), device="cpu")
    opt_state: dict[int, dict[str, Any]] = {}
    for pid, names in state["state_entries"].items():
        entry: dict[str, Any] = {}
        for name in names:
            value = tensors[f"state.{pid}.{name}"]
            entry[name] = value if name == "step" else value.to(device)
        entry.update(state["state_scalars"].get(pid, {}))
        opt_state[int(pid)] = entry
    optimizer.load_state_dict({"state": opt_state, "param_groups": state["param_groups"]})
    if restore_rng:
        torch.set_rng_state(tensors["rng.torch"])
    return state


class OptimizerGroup:
    """Several optimizers seen as one by `save_checkpoint` / `load_checkpoint`.

    Its ``state_dict`` concatenates the members' (parameter ids are offset so they stay unique;
    each param group records its member in ``"member"``) and ``load_state_dict`` splits it back.
    Used for learners with one optimizer per network (DDPG's actor and critic).
    """

    def __init__(self, *optimizers: torch.optim.Optimizer) -> None:
        if not optimizers:
            raise ValueError("OptimizerGroup needs at least one optimizer")
        self.optimizers = optimizers

    def state_dict(self) -> dict[str, Any]:
        state: dict[int, Any] = {}
        groups: list[dict[str, Any]] = []
        offset = 0
        for member, opt in enumerate(self.optimizers):
            sd = opt.state_dict()
            n = sum(len(g["params"]) for g in sd["param_groups"])
            for pid, st in sd["state"].items():
                state[int(pid) + offset] = st
            for g in sd["param_groups"]:
                groups.append({**g, "params": [p + offset for p in g["params"]],
                               "member": member})
            offset += n
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        offset = 0
        for member, opt in enumerate(self.optimizers):
            groups = [g for g in state_dict["param_groups"] if g.get("member") == member]
            ids = [p for g in groups for p in g["params"]]
            if len(groups) != len(opt.param_groups):
                raise CheckpointError(f"optimizer {member}: checkpoint has {len(groups)} param "
                                      f"groups, the optimizer {len(opt.param_groups)}")
            sub_state = {p - offset: st for p, st in state_dict["state"].items()
                         if int(p) in ids}
            sub_groups = [{k: v for k, v in g.items() if k != "member"}
                          | {"params": [p - offset for p in g["params"]]} for g in groups]
            opt.load_state_dict({"state": sub_state, "param_groups": sub_groups})
            offset += len(ids)
