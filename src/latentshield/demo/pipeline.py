"""One experiment's stage chain: each stage's key includes its upstream stages' keys.

A chain may be split into lanes run by separate processes (`demo.parallel`): a `Pipeline` with
``owns`` computes only the stages it owns; before one of them runs it waits until the stage
folders of its upstream stages that another lane owns hold their finished records.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from latentshield import __version__
from latentshield.demo.cache import cached_stage, finished_metrics, key_digest
from latentshield.demo.config import DemoConfig
from latentshield.serialize import jsonable as _jsonable

Progress = Callable[[str, int, int], None] | None


def ticker(progress: Progress, label: str, total: int | None) -> Callable[[int], None]:
    done = [0]

    def tick(n: int = 1) -> None:
        done[0] += int(n)
        if progress is not None and total:
            progress(label, min(done[0], total), total)

    return tick


class ChainStopped(Exception):
    """Raised by `Pipeline.run` once the stage named by ``until`` is done (see `Pipeline`)."""


class Pipeline:
    """Runs one experiment's stages, chaining each stage's key to its upstream stages' keys.

    `until`: the chain ends (`ChainStopped`) once that stage is done, computed or found
    cached; the stages after it are neither run nor waited for.
    """

    def __init__(self, work: Path, exp: str, cfg: DemoConfig, rows: list, progress: Progress,
                 skip_stages: Sequence[str] = (), before_stage: Callable[[], None] | None = None,
                 owns: Callable[[str], bool] | None = None,
                 wait: Callable[[Path, str], dict[str, Any]] | None = None,
                 until: str | None = None) -> None:
        self.work, self.exp, self.cfg, self.rows, self.progress = work, exp, cfg, rows, progress
        self.until, self.skip_stages = until, tuple(skip_stages)
        self.before_stage, self.owns = before_stage, owns
        self.wait = wait if wait is not None else wait_for_stage
        self.keys: dict[str, str] = {}
        self.metrics: dict[str, Any] = {}

    def folder(self, stage: str) -> Path:
        return self.work / self.exp / stage

    def tick(self, stage: str, total: int | None) -> Callable[[int], None]:
        return ticker(self.progress, f"{self.exp}: {stage}", total)

    def run(self, stage: str, params: dict[str, Any], upstream: Sequence[str],
            fn: Callable[[Path], dict[str, Any]]) -> dict[str, Any]:
        m = self._run(stage, params, upstream, fn)
        if stage == self.until:
            raise ChainStopped(stage)
        return m

    def _run(self, stage: str, params: dict[str, Any], upstream: Sequence[str],
             fn: Callable[[Path], dict[str, Any]]) -> dict[str, Any]:
        key = {"stage": stage, "experiment": self.exp, "version": __version__,
               "params": _jsonable(params), "upstream": {u: self.keys[u] for u in upstream}}
        self.keys[stage] = key_digest(key)
        # left to another process (nothing downstream needs it), or another lane's (waited for
        # when a stage here needs it)
        if stage in self.skip_stages or (self.owns is not None and not self.owns(stage)):
            self.metrics[stage] = {}
            return {}
        for u in upstream:
            self.need(u)
        if self.before_stage is not None:
            self.before_stage()
        m, skipped = cached_stage(self.folder(stage), key, fn)
        self.metrics[stage] = m
        self.rows.append((self.exp, stage, float(m["stage_seconds"]), skipped))
        return m

    def need(self, stage: str) -> None:
        """Wait for `stage` (run above) if another lane computes it and it has not finished
        yet: before a stage that takes it as input, and before reading its folder outside a
        stage (a config sized by its store). A further lane starts at once when its experiment
        is the only one (``demo --experiments latent-cbf``), before the first lane's data."""
        if self.owns is not None and not self.owns(stage) and not self.metrics.get(stage):
            self.metrics[stage] = self.wait(self.folder(stage), self.keys[stage])

    def skip(self, stage: str, reason: str) -> None:
        self.metrics[stage] = {"skipped": reason}


def wait_for_stage(folder: Path, digest: str, poll: float = 2.0) -> dict[str, Any]:
    """Block until `folder` holds the finished record of the stage with key `digest` (computed
    by another lane's process); → its metrics. The parent ends every lane when one fails."""
    import time

    while (metrics := finished_metrics(folder, digest)) is None:
        time.sleep(poll)
    return metrics
