"""The stage cache: a stage runs unless its folder holds a finished record with the same key."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from latentshield import __version__
from latentshield.serialize import jsonable as _jsonable

STAGE_FILE = "stage.json"
ATTEMPT_FILE = "attempt.json"


def key_digest(obj: Any) -> str:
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
    digest = key_digest(key)
    found = finished_metrics(folder, digest)
    if found is not None:
        return found, True
    folder.mkdir(parents=True, exist_ok=True)
    record_path.unlink(missing_ok=True)
    attempt_path = folder / ATTEMPT_FILE
    previous = read_json(attempt_path) or {}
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


def finished_metrics(folder: Path, digest: str) -> dict[str, Any] | None:
    """The metrics of the finished stage in `folder` if its record has key digest `digest`."""
    record = read_json(folder / STAGE_FILE)
    if isinstance(record, dict) and record.get("digest") == digest:
        return record["metrics"]
    return None


def resume_attempt(folder: Path) -> bool:
    """Whether the stage in `folder` is re-running an interrupted attempt with the same key."""
    return bool((read_json(folder / ATTEMPT_FILE) or {}).get("resume"))


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def fresh(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    return path


def train_resumable(folder: Path, run_dir: Path, train: Callable[[bool], Any]) -> None:
    """`train(resume)`: resume when the interrupted attempt had this key and left a run, else
    (or if resuming fails) start the run afresh."""
    if resume_attempt(folder) and (run_dir / "config.json").is_file():
        try:
            train(True)
            return
        except Exception:  # noqa: BLE001 — an unusable partial run: start again
            pass
    fresh(run_dir)
    train(False)
