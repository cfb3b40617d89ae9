"""Provenance of runs: a digest of every upstream run, recorded downstream, checked on load.

A run that was built from another run records ``{"run": <absolute path>, "digest": <hex>}``
for it (`upstream`), and the loader compares the digest with the upstream folder as it is now
(`check_upstream`), so a world model replaced by another of the same size is refused instead of
silently filtering in the wrong latent space. The references:

* margin run ``config.json``: ``world_model`` (the world-model run it was trained on);
* value run ``config.json``: ``world_model``, ``margin`` and, when a diffusion policy drove
  imagination, ``nominal_run``;
* calibration ``metrics.json`` (``latentshield calibrate``) and the demo's
  ``calibration.json``: ``world_model_digest`` and ``projector_digest``;
* constraint library ``constraints.json``: ``world_model_digest``.

`run_digest(RUN)` is the SHA-256, in hex, over these files of RUN, in this order:

1. ``config.json`` (``state.json`` for a checkpoint folder ``step_*``, which has none);
2. the final weights ``model.safetensors``; a run without them yet (killed before it
   finished) uses the ``model.safetensors`` of its checkpoint ``checkpoints/step_N`` with the
   largest N (``step_N.tmp`` debris is ignored), which is what its loader loads.

Each file enters as its name (UTF-8), a NUL byte, its length as 8 big-endian bytes and its
bytes, so the digest depends on file contents only (not on the folder's path or file times):
a copy of a run has the digest of the original, and a rerun that writes identical bytes gets
the identical digest. Metrics, logs, figures and older checkpoints are not covered.

Runs written before digests were recorded load with a `ProvenanceWarning` (never a print).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Any

from latentshield.checkpoint import _STEP_FOLDER, CheckpointError

_CHUNK = 1 << 20


class UpstreamMismatchError(CheckpointError):
    """An upstream run is not the one a downstream run was built from (names both)."""


class ProvenanceWarning(UserWarning):
    """A run records no digest of an upstream run (written before digests existed), or the
    upstream run it names is gone, so the reference cannot be checked."""


def digest_files(path: str | Path) -> list[Path]:
    """The files `run_digest` hashes for the run or checkpoint folder `path`, in order.

    Raises `CheckpointError` naming `path` when it holds no run config or no weights.
    """
    path = Path(path)
    config = path / "config.json"
    if not config.is_file():
        config = path / "state.json"  # a checkpoint folder
    if not config.is_file():
        raise CheckpointError(f"{path}: not a run (config.json missing)")
    weights = path / "model.safetensors"
    if not weights.is_file():
        ckpts = sorted((int(m.group(1)), p / "model.safetensors")
                       for p in (path / "checkpoints").glob("step_*")
                       if (m := _STEP_FOLDER.fullmatch(p.name))
                       and (p / "model.safetensors").is_file())
        if not ckpts:
            raise CheckpointError(f"{path}: no model.safetensors and no checkpoint")
        weights = ckpts[-1][1]
    return [config, weights]


def run_digest(path: str | Path) -> str:
    """SHA-256 (64 hex digits) of a run's config and final weights (module docstring)."""
    h = hashlib.sha256()
    for file in digest_files(path):
        h.update(file.name.encode() + b"\0")
        h.update(file.stat().st_size.to_bytes(8, "big"))
        with file.open("rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
    return h.hexdigest()


def upstream(path: str | Path) -> dict[str, str]:
    """The record of an upstream run: ``{"run": absolute path, "digest": run_digest}``."""
    path = Path(path)
    return {"run": str(path.resolve()), "digest": run_digest(path)}


def check_upstream(recorded: str | None, path: str | Path, *, what: str,
                   downstream: str | Path) -> None:
    """Refuse `path` as the `what` run of `downstream` unless its digest is `recorded`.

    `recorded` None (a downstream run written before digests were recorded) warns with
    `ProvenanceWarning` and accepts. A missing upstream run raises `CheckpointError`; a
    different one `UpstreamMismatchError` naming both runs.
    """
    path = Path(path)
    if recorded is None:
        warnings.warn(f"{downstream} records no digest of its {what} run {path} (written "
                      "before latentshield recorded one), so it cannot check that this is the "
                      f"{what} it was built from", ProvenanceWarning, stacklevel=3)
        return
    try:
        current = run_digest(path)
    except CheckpointError as err:
        raise CheckpointError(f"{downstream}: its {what} run cannot be read: {err}") from None
    if current != recorded:
        raise UpstreamMismatchError(
            f"{downstream} was built from the {what} run {path} with digest {recorded[:12]}…, "
            f"but {path} now holds a different {what} (digest {current[:12]}…: its config or "
            f"weights changed); restore that {what} run or rebuild {downstream} from this one")


def recorded_digest(entry: Any) -> str | None:
    """The ``digest`` of an upstream record (a dict), or None when it has none."""
    if isinstance(entry, dict) and isinstance(entry.get("digest"), str):
        return entry["digest"]
    return None


__all__ = ["ProvenanceWarning", "UpstreamMismatchError", "check_upstream", "digest_files",
           "recorded_digest", "run_digest", "upstream"]
