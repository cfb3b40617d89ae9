"""The process pool: experiments side by side, each lane of an experiment (`experiments.LANES`)
in a spawned process sharing the torch threads, reporting progress and results to the parent."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from latentshield.demo.config import DemoConfig
from latentshield.demo.experiments import LANES, lane_owns, run_experiment
from latentshield.demo.pipeline import Pipeline, Progress

#: stages a concurrent experiment process leaves to the parent (timings need the whole machine)
_ALONE_STAGES = ("bench",)


def lanes(experiments: tuple[str, ...]) -> list[tuple[str, str]]:
    """The (experiment, lane) processes in the order they start: every experiment's first lane,
    then the further lanes (they wait for the first lanes' stages)."""
    first = [(e, LANES[e][0]) for e in experiments]
    return first + [(e, lane) for e in experiments for lane in LANES[e][1:]]


def run_concurrently(work: Path, cfg: DemoConfig, experiments: tuple[str, ...],
                     progress: Progress, jobs: int, until: str | None = None
                     ) -> dict[tuple[str, str], tuple[float, bool]]:
    """Run each experiment lane's stages (but `_ALONE_STAGES`) in a spawned process, `jobs` at
    a time, each lane up to stage `until` when given; forward their progress; return
    {(experiment, stage): (seconds, cached)}."""
    import multiprocessing as mp
    import os
    import queue as queue_mod

    import torch

    threads = torch.get_num_threads()
    ctx = mp.get_context("spawn")
    messages = ctx.Queue()
    active = ctx.Value("i", 0)  # experiment processes running: each takes threads // active
    # a first lane is named by its experiment, a further one "experiment:lane"
    waiting = [e if lane == LANES[e][0] else f"{e}:{lane}" for e, lane in lanes(experiments)]
    running: dict[str, Any] = {}
    found: dict[tuple[str, str], tuple[float, bool]] = {}
    failures: dict[str, str] = {}

    def retire(exp: str) -> None:
        running.pop(exp).join()
        with active.get_lock():
            active.value -= 1

    try:
        while waiting or running:
            while waiting and len(running) < jobs:
                exp = waiting.pop(0)
                proc = ctx.Process(target=_experiment_process,
                                   name=f"latentshield-{exp.replace(':', '-')}",
                                   args=(str(work), exp, cfg.to_dict(), threads, active,
                                         messages, os.getpid(), until))
                with active.get_lock():
                    active.value += 1
                proc.start()
                running[exp] = proc
            try:
                kind, exp, *rest = messages.get(timeout=1.0)
            except queue_mod.Empty:
                for exp, proc in list(running.items()):
                    if not proc.is_alive():  # died without a word (killed, out of memory)
                        failures[exp] = f"the process exited with code {proc.exitcode}"
                        retire(exp)
                if failures:  # a lane waiting for this one's stages would wait for ever
                    break
                continue
            if kind == "progress":
                if progress is not None:
                    progress(*rest)
                continue
            retire(exp)
            if kind == "done":
                found.update({(e, s): (sec, c) for e, s, sec, c in rest[0]})
            else:
                failures[exp] = rest[0]
                break  # fail fast (the finally below ends the others): the report needs all
    finally:
        for proc in running.values():
            proc.terminate()
            proc.join()
    if failures:
        detail = "\n".join(f"--- {exp} ---\n{text}" for exp, text in failures.items())
        raise RuntimeError(f"demo experiment(s) {sorted(failures)} failed:\n{detail}")
    return found


def _exit_with_parent(parent: int, period: float = 2.0) -> None:
    """End this process (and so its stage) soon after the process `parent` is gone, even when
    that one was killed without a chance to terminate it (SIGKILL, SIGTERM)."""
    import os
    import threading

    def watch() -> None:
        while True:
            time.sleep(period)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _experiment_process(work: str, unit: str, cfg_dict: dict[str, Any], threads: int,
                        active: Any, messages: Any, parent: int, until: str | None = None) -> None:
    """Body of one `run_concurrently` process: the stages of lane `unit` ("experiment" for its
    first lane, "experiment:lane" for another), reported on `messages` as ("progress", unit,
    label, done, total), then ("done", unit, rows) or ("error", unit, text). Before each stage
    it takes ``threads // active`` torch threads (`active`: the lane processes running), so the
    last one left gets the whole machine."""
    import os
    import traceback

    _exit_with_parent(parent)

    def share() -> int:
        return max(1, threads // max(1, active.value))

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(share())
    try:
        import torch

        def before_stage() -> None:
            torch.set_num_threads(share())

        cfg = DemoConfig(**cfg_dict)
        rows: list[tuple[str, str, float, bool]] = []

        def progress(label: str, done: int, total: int) -> None:
            messages.put(("progress", unit, label, done, total))

        exp, _, lane = unit.partition(":")
        lane = lane or LANES[exp][0]
        run_experiment(Pipeline(Path(work), exp, cfg, rows, progress,
                                skip_stages=_ALONE_STAGES, before_stage=before_stage,
                                owns=lambda stage: lane_owns(exp, lane, stage), until=until))
        messages.put(("done", unit, rows))
    except BaseException:  # noqa: BLE001 — reported to the parent, which raises
        messages.put(("error", unit, traceback.format_exc()))
