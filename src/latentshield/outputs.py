"""Output folders: a command never writes into a folder that holds another kind of output.

Every command that writes into ``--out`` names the kind of folder it makes: a run format
(``latentshield.world-model``, ``latentshield.margin``, ``latentshield.value``,
``latentshield.diffusion-policy``), an episode store (``latentshield.episodes``), or a result
kind (`RESULT_KINDS`: ground truth, calibration, filter evaluation, …). What a folder already
holds (`folder_kind`) is read from

* a store manifest (``zarr.json`` whose attributes carry the store's ``latentshield``
  manifest): the store's format;
* ``config.json`` with a ``format`` tag: that run format;
* ``output.json`` (``{"format": "latentshield.output", "kind": ...}``, written by
  `claim_output` into result folders): that result kind.

A folder of another kind is refused (`OutputError`), as is a file where a folder is wanted and
a folder that cannot be written. An empty folder, a folder of the same kind and a folder of
unknown content (none of the three files) are accepted; what the command then does with
existing contents (resume, refuse, overwrite a store) is the command's own rule.

`check_output` has no side effects (call it before long work); `claim_output` checks again,
creates the folder and, for a result kind, writes ``output.json``.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

from latentshield import __version__

MARKER = "output.json"
MARKER_FORMAT = "latentshield.output"
STORE = "latentshield.episodes"

#: result kinds (folders of results, not runs) → what they are called in messages
RESULT_KINDS: dict[str, str] = {
    "latentshield.ground-truth": "ground-truth solve (gt)",
    "latentshield.calibration": "calibration (calibrate)",
    "latentshield.filter-eval": "filter evaluation (eval-filter)",
    "latentshield.policy-eval": "policy evaluation (eval-policy)",
    "latentshield.demo-report": "demo report",
    "latentshield.demo-work": "demo work folder",
    "latentshield.reproduce": "reproduce folder",
}
_NAMES: dict[str, str] = {
    "latentshield.world-model": "world-model run",
    "latentshield.margin": "margin run",
    "latentshield.value": "value run",
    "latentshield.diffusion-policy": "diffusion-policy run",
    STORE: "episode store",
    **RESULT_KINDS,
}
_READ_ONLY = (errno.EACCES, errno.EPERM, errno.EROFS)


class OutputError(ValueError):
    """An output folder that holds another kind of output, or cannot be written."""


def describe(kind: str) -> str:
    return _NAMES.get(kind, repr(kind))


def _json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def folder_kind(path: str | Path) -> str | None:
    """What the folder `path` holds (module docstring), or None (missing, empty, unknown)."""
    path = Path(path)
    if not path.is_dir():
        return None
    root = _json(path / "zarr.json")
    if root is not None:
        manifest = (root.get("attributes") or {}).get("latentshield")
        if isinstance(manifest, dict) and isinstance(manifest.get("format"), str):
            return manifest["format"]
    config = _json(path / "config.json")
    if config is not None and isinstance(config.get("format"), str):
        return config["format"]
    marker = _json(path / MARKER)
    if marker is not None and marker.get("format") == MARKER_FORMAT and isinstance(
            marker.get("kind"), str):
        return marker["kind"]
    return None


def read_only_message(path: str | Path, err: OSError | None = None) -> str:
    reason = f" ({err.strerror})" if err is not None and err.strerror else ""
    return f"{path}: cannot write there{reason}: the folder is read-only; choose another --out"


def check_output(path: str | Path, kind: str) -> Path:
    """Refuse `path` as the output folder of `kind` (module docstring); no side effects."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} is a file, not a folder; choose another --out")
    found = folder_kind(path)
    if found is not None and found != kind:
        raise OutputError(f"{path} holds a {describe(found)}; refusing to write a "
                          f"{describe(kind)} into it (that would overwrite its files); choose "
                          "another --out")
    _check_writable(path)
    return path


def claim_output(path: str | Path, kind: str) -> Path:
    """`check_output`, then create the folder; a result kind also gets ``output.json``."""
    path = check_output(path, kind)
    try:
        path.mkdir(parents=True, exist_ok=True)
        if kind in RESULT_KINDS and folder_kind(path) != kind:
            tmp = path / (MARKER + ".tmp")
            tmp.write_text(json.dumps({"format": MARKER_FORMAT, "version": 1, "kind": kind,
                                       "library_version": __version__}, indent=2))
            os.replace(tmp, path / MARKER)
    except OSError as err:
        if err.errno in _READ_ONLY:
            raise OutputError(read_only_message(path, err)) from None
        raise
    return path


def check_file_output(path: str | Path) -> Path:
    """Refuse a file output (a figure, a JSON) inside a run, store or result folder, or where
    a folder is; no side effects."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a folder; give a file name")
    found = folder_kind(path.parent)
    if found is not None:
        raise OutputError(f"{path.parent} holds a {describe(found)}; refusing to write "
                          f"{path.name} into it; choose another --out")
    _check_writable(path.parent)
    return path


def _check_writable(folder: Path) -> None:
    """Refuse `folder` unless its nearest existing ancestor (or itself) is writable."""
    existing = next(p for p in (folder, *folder.parents) if p.exists() or p.parent == p)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(read_only_message(folder))


__all__ = ["MARKER", "OutputError", "RESULT_KINDS", "STORE", "check_file_output",
           "check_output", "claim_output", "describe", "folder_kind"]
