"""Where training scalars go: a JSON-lines file always, TensorBoard or W&B when asked.

The library never prints; trainers call ``logger.log(step, {"wm/loss": ...})`` and the CLI picks
the sinks. Keys are namespaced (``wm/…``, ``margin/…``, ``value/…``, ``policy/…``).

A trainer owns the loggers it opens (``log.jsonl``, TensorBoard) and closes them; loggers it is
handed (``extra_loggers=``, e.g. a `WandbLogger` the CLI opened) it only logs to, since the
caller still logs the evaluation figures to them after training. A logger with a
``log_image(step, key, path)`` method also receives the figures.
"""

from __future__ import annotations

import json
import math
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

#: the file in a run folder that holds its W&B run, so that a resumed run continues it
WANDB_RUN_FILE = "wandb_run.json"


class ScalarLogger(Protocol):
    def log(self, step: int, scalars: dict[str, float]) -> None: ...

    def close(self) -> None: ...


class JsonlLogger:
    """Appends ``{"step": s, key: value, ...}`` lines to `path`.

    On resume, `truncate_after(step)` drops lines logged after the checkpoint being resumed, so
    the file never holds the same step twice.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("a")

    def truncate_after(self, step: int) -> None:
        self._fh.close()
        kept = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    if json.loads(line)["step"] <= step:
                        kept.append(line)
                except (json.JSONDecodeError, KeyError, TypeError):
                    continue  # a line cut by a kill
        self.path.write_text("".join(k + "\n" for k in kept))
        self._fh = self.path.open("a")

    def log(self, step: int, scalars: dict[str, float]) -> None:
        row = {"step": int(step)}
        for k, v in scalars.items():
            v = float(v)
            row[k] = v if math.isfinite(v) else str(v)
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class TensorBoardLogger:
    """TensorBoard scalars under `logdir` (needs the ``tensorboard`` package: ``[tb]`` extra)."""

    def __init__(self, logdir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError(
                "TensorBoard logging needs the tensorboard package: "
                "pip install 'latentshield[tb]'"
            ) from err
        self._writer = SummaryWriter(str(logdir))

    def log(self, step: int, scalars: dict[str, float]) -> None:
        for k, v in scalars.items():
            self._writer.add_scalar(k, float(v), int(step))

    def close(self) -> None:
        self._writer.close()


class MultiLogger:
    """Fans scalars (and figures, to the loggers that take them) out to several loggers.

    `close` closes `loggers`, not `borrowed` (loggers the caller opened and closes)."""

    def __init__(self, *loggers: ScalarLogger, borrowed: Sequence[ScalarLogger] = ()) -> None:
        self.loggers = loggers
        self.borrowed = tuple(borrowed)

    def log(self, step: int, scalars: dict[str, float]) -> None:
        for lg in (*self.loggers, *self.borrowed):
            lg.log(step, scalars)

    def log_image(self, step: int, key: str, path: str | Path) -> None:
        for lg in (*self.loggers, *self.borrowed):
            if hasattr(lg, "log_image"):
                lg.log_image(step, key, path)

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


class WandbLogger:
    """Scalars and figures to a Weights & Biases run (needs ``wandb``: the ``[wandb]`` extra).

    The W&B run id is drawn once and kept in ``run_dir/wandb_run.json`` (``{"project", "id"}``),
    so a run continued with `resume` continues the same W&B run (``resume="allow"``); a run
    without `resume` (or one that never logged to W&B) draws a new id. W&B keeps its own files
    where it always does (``WANDB_DIR``, default ``./wandb``; ``WANDB_MODE=offline`` for no
    network). Nothing happens until the first `log` / `log_image`: a command refused before
    training starts creates no W&B run and no file. W&B drops steps below the run's last one, so
    after a resume the steps a killed run had logged past its checkpoint are not logged again.
    """

    def __init__(self, project: str, run_dir: str | Path, *, config: Mapping[str, Any],
                 resume: bool, name: str | None = None) -> None:
        try:
            import wandb
        except ImportError as err:
            raise ImportError("W&B logging needs the wandb package: "
                              "pip install 'latentshield[wandb]'") from err
        if not project or "/" in project:
            raise ValueError(f"W&B project must be a plain name, got {project!r} (set the "
                             "entity with WANDB_ENTITY)")
        self._wandb = wandb
        self.project, self.run_dir = project, Path(run_dir)
        self.config, self.name = dict(config), name or self.run_dir.name
        self.id: str | None = None
        stored = self.stored_run(self.run_dir) if resume else None
        if stored is not None:
            if stored["project"] != project:
                raise ValueError(f"{self.run_dir} logs to the W&B project "
                                 f"{stored['project']!r}; resume it with that project, not "
                                 f"{project!r}")
            self.id = stored["id"]
        self._run: Any = None

    @staticmethod
    def stored_run(run_dir: str | Path) -> dict[str, str] | None:
        """The ``{"project", "id"}`` of the W&B run `run_dir` logged to, or None."""
        try:
            data = json.loads((Path(run_dir) / WANDB_RUN_FILE).read_text())
        except (OSError, ValueError):
            return None
        ok = isinstance(data, dict) and all(isinstance(data.get(k), str) and data[k]
                                            for k in ("project", "id"))
        return {"project": data["project"], "id": data["id"]} if ok else None

    def _started(self) -> Any:
        if self._run is None:
            resuming = self.id is not None
            if not resuming:  # W&B's alphabet: lowercase letters and digits
                self.id = "".join(secrets.choice("abcdefghijklmnopqrstuvwxyz0123456789")
                                  for _ in range(8))
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / WANDB_RUN_FILE).write_text(
                json.dumps({"project": self.project, "id": self.id}, indent=2) + "\n")
            self._run = self._wandb.init(
                project=self.project, id=self.id, name=self.name,
                resume="allow" if resuming else None, config=self.config,
                allow_val_change=True, settings=self._wandb.Settings(silent=True))
        return self._run

    def log(self, step: int, scalars: dict[str, float]) -> None:
        self._started().log({k: float(v) for k, v in scalars.items()}, step=int(step))

    def log_image(self, step: int, key: str, path: str | Path) -> None:
        """The image file `path` (e.g. a run's figure) as `key` at `step`."""
        self._started().log({key: self._wandb.Image(str(path))}, step=int(step))

    def summary(self, values: Mapping[str, Any]) -> None:
        """The finite numbers of `values` (nested dicts flattened to ``a/b`` keys) into the
        run's summary, e.g. the evaluation metrics."""
        flat: dict[str, float] = {}

        def walk(prefix: str, obj: Any) -> None:
            if isinstance(obj, Mapping):
                for k, v in obj.items():
                    walk(f"{prefix}{k}/", v)
            elif isinstance(obj, (int, float)) and math.isfinite(obj):
                flat[prefix[:-1]] = float(obj)

        walk("", values)
        if flat:
            self._started().summary.update(flat)

    def close(self, *, failed: bool = False) -> None:
        """Finish the W&B run (marked failed with `failed`); nothing if it never started."""
        if self._run is not None:
            self._run.finish(exit_code=1 if failed else 0)
            self._run = None
