"""Where training scalars go: a JSON-lines file always, TensorBoard when asked.

The library never prints; trainers call ``logger.log(step, {"wm/loss": ...})`` and the CLI picks
the sinks. Keys are namespaced (``wm/…``, ``margin/…``, ``value/…``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Protocol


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
    """Fans scalars out to several loggers."""

    def __init__(self, *loggers: ScalarLogger) -> None:
        self.loggers = loggers

    def log(self, step: int, scalars: dict[str, float]) -> None:
        for lg in self.loggers:
            lg.log(step, scalars)

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()
