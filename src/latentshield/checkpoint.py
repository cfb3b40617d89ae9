"""Self-describing training checkpoints without pickle.

A checkpoint folder holds::

    model.safetensors       the module's state_dict
    optimizer.safetensors   every tensor of the optimizer state (``state.<param>.<name>``) and
                            the torch RNG state (``rng.torch``)
    state.json              format, version, library version, step, the optimizer's
                            param_groups, the names of its state entries, and the caller's
                            JSON-serialisable ``extra`` (e.g. a sampler's RNG state) and the
                            names of the caller's extra ``files``
    <name>.safetensors      each of the caller's extra tensor files (e.g. a replay buffer)

Everything is written to ``<folder>.tmp`` and the folder is then renamed into place in one
``os.replace``, so a kill never leaves a half-written checkpoint under its final name. A
leftover ``step_N.tmp`` is debris: `list_checkpoints` ignores it and `remove_partial_checkpoints`
deletes it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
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


def read_tensors(path: str | Path, device: str | torch.device = "cpu",
                 what: str = "tensor file") -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; `CheckpointError` naming the file when it is missing,
    empty, truncated or otherwise unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {what} missing")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        size = path.stat().st_size
        raise CheckpointError(f"{path}: {what} is corrupted or truncated ({size} bytes; {err})"
                              ) from None


def load_module(module: nn.Module, path: str | Path, device: str | torch.device = "cpu") -> None:
    """Load safetensors weights into `module` strictly, with an error naming mismatches."""
    path = Path(path)
    tensors = read_tensors(path, device, "weights file")
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not match the model: {err}") from None


def save_checkpoint(folder: str | Path, *, model: nn.Module, optimizer: torch.optim.Optimizer,
                    step: int, extra: dict[str, Any] | None = None,
                    files: Mapping[str, Mapping[str, torch.Tensor]] | None = None) -> Path:
    """Write a training checkpoint to `folder` (replacing any previous one there).

    `files` maps extra file names (``<name>.safetensors``) to the tensors they hold, e.g. a
    replay buffer; they are written with the rest before the single rename, so a checkpoint
    folder under its final name always holds everything a resume needs.
    """
    folder = Path(folder)
    files = dict(files or {})
    reserved = {"model.safetensors", "optimizer.safetensors", "state.json"}
    for name in files:
        if (not name.endswith(".safetensors") or Path(name).name != name
                or name in reserved):
            raise ValueError(f"checkpoint file name {name!r} must be a plain "
                             f"'<name>.safetensors' other than {sorted(reserved)}")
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
    for name, extra_tensors in files.items():
        save_file(_contiguous(dict(extra_tensors)), str(tmp / name))
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "library_version": __version__,
        "step": int(step),
        "param_groups": opt["param_groups"],
        "state_entries": entries,
        "state_scalars": scalars,
        "extra": extra or {},
        "files": sorted(files),
    }
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


_STEP_FOLDER = re.compile(r"step_(\d+)")


def list_checkpoints(parent: str | Path) -> list[Path]:
    """The complete checkpoint folders ``parent/step_N`` (with a ``state.json``), by step.

    A ``step_N.tmp`` folder (a checkpoint being written when its process was killed) and any
    other name are ignored; a missing `parent` has none.
    """
    parent = Path(parent)
    found = sorted((int(m.group(1)), p) for p in (parent.iterdir() if parent.is_dir() else ())
                   if (m := _STEP_FOLDER.fullmatch(p.name))
                   and p.is_dir() and (p / "state.json").is_file())
    return [p for _, p in found]


def remove_partial_checkpoints(parent: str | Path) -> list[Path]:
    """Delete the ``parent/step_N.tmp`` folders a killed writer left; returns them."""
    parent = Path(parent)
    removed = [p for p in (parent.iterdir() if parent.is_dir() else ())
               if p.is_dir() and p.name.endswith(".tmp")
               and _STEP_FOLDER.fullmatch(p.name[:-len(".tmp")])]
    for p in removed:
        shutil.rmtree(p, ignore_errors=True)
    return removed


def read_checkpoint_file(folder: str | Path, name: str) -> dict[str, torch.Tensor]:
    """One of the caller's extra ``files`` of a checkpoint (see `save_checkpoint`)."""
    return read_tensors(Path(folder) / name, "cpu", "checkpoint file")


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
    tensors = read_tensors(folder / "optimizer.safetensors", "cpu", "optimizer state")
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
            state.update({int(pid) + offset: st for pid, st in sd["state"].items()})
            groups.extend({**g, "params": [p + offset for p in g["params"]], "member": member}
                          for g in sd["param_groups"])
            offset += sum(len(g["params"]) for g in sd["param_groups"])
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
