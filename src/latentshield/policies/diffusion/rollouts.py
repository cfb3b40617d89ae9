"""Closed-loop rollouts of a diffusion policy: evaluation, and §9.2's world-model data.

* `rollout_metrics(store)`: safe rate (episodes that never entered the failure set), goal rate,
  and how the other episodes ended.
* `evaluate_policy`: collect episodes with a policy (by default from the start box of its
  demonstrations) and compute those metrics.
* `rollout_checkpoints`: latent-cbf-paper §9.2 (after Sun and Song 2025) adds to the world
  model's data "trajectories of rolling out intermediate DP checkpoints at OOD initial
  conditions". Every checkpoint of a run is rolled out for a number of episodes from an
  out-of-distribution start box (default: the whole state space, x, y over the spec's bounds and
  θ ∈ [−π, π), rather than the demonstrations' box), and all episodes go into one store whose
  episodes record the ``checkpoint_step`` they came from.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from latentshield.data.collect import collect
from latentshield.data.store import EpisodeStore, store_context
from latentshield.policies.diffusion.policy import DiffusionPolicy, load_diffusion_policy
from latentshield.policies.diffusion.run import checkpoint_step, checkpoints, read_run_config
from latentshield.provenance import run_digest

__all__ = ["evaluate_policy", "ood_start", "rollout_checkpoints", "rollout_metrics"]

#: Seed of `evaluate_policy`'s collection: not 0, the seed the demonstrations are usually
#: collected with, whose episode seeds would replay the training starts and goals.
EVAL_SEED = 1000


def rollout_metrics(store: EpisodeStore | str | Path) -> dict[str, Any]:
    """Outcome rates of the episodes in `store` (a store or its path).

    → episodes, safe_rate (never in failure, initial state included), goal_rate (terminated at
    the goal), safe_goal_rate (both), out_of_bounds_rate, max_steps_rate (truncated),
    mean_steps.
    """
    with store_context(store) as st:
        n = len(st)
        if n == 0:
            raise ValueError(f"{st.path}: no episodes to evaluate")
        unsafe = np.logical_or.reduceat(st.read("failure"), st.starts)
        ends = st.terminations()
        mean_steps = float(np.mean(st.lengths - 1))
    goal = np.array([e == "goal_reached" for e in ends])
    safe = ~unsafe
    return {
        "episodes": n,
        "safe_rate": float(safe.mean()),
        "goal_rate": float(goal.mean()),
        "safe_goal_rate": float((safe & goal).mean()),
        "out_of_bounds_rate": float(np.mean([e == "out_of_bounds" for e in ends])),
        "max_steps_rate": float(np.mean([e == "max_steps" for e in ends])),
        "mean_steps": mean_steps,
    }


def evaluate_policy(policy: DiffusionPolicy | str | Path, env_name: str, *, episodes: int,
                    out: str | Path, seed: int = EVAL_SEED, workers: int = 1,
                    max_steps: int | None = None, env_overrides: Mapping[str, Any] | None = None,
                    overwrite: bool = False, progress: Callable[[int], None] | None = None,
                    batch: int = 1) -> dict[str, Any]:
    """Roll `policy` (a policy, or a run / checkpoint path) out unfiltered for `episodes`
    episodes into the store `out`; → `rollout_metrics` plus ``collect`` (collect's summary).

    Starts come from the policy's ``default_env_overrides`` (its demonstrations' start box)
    unless `env_overrides` says otherwise. `batch` episodes run together (`collect`'s).
    """
    if not isinstance(policy, DiffusionPolicy):
        policy = load_diffusion_policy(policy)
    summary = collect(env_name, policy, episodes=episodes, out=out, seed=seed, workers=workers,
                      max_steps=max_steps, env_overrides=env_overrides, overwrite=overwrite,
                      progress=progress, batch=batch)
    return {**rollout_metrics(out), "collect": summary}


def ood_start(env_name: str) -> dict[str, Any]:
    """The out-of-distribution start box of benchmark `env_name` (`Benchmark.ood_start`;
    Dubins: x and y over the spec's bounds, θ over [−π, π))."""
    from latentshield.benchmarks import registry

    spec = registry.spec(env_name)
    return registry.get(spec).ood_start(spec)


def rollout_checkpoints(
    run: str | Path,
    env_name: str,
    episodes_per_checkpoint: int,
    out: str | Path,
    *,
    start: Mapping[str, tuple[float, float]] | None = None,
    steps: Sequence[int] | None = None,
    seed: int = 0,
    workers: int = 1,
    max_steps: int | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    batch: int = 1,
) -> dict[str, Any]:
    """Roll out every checkpoint of diffusion-policy run `run` (or those whose step is in
    `steps`) for `episodes_per_checkpoint` episodes from `start` (default `ood_start`) into one
    new store `out`.

    Checkpoint k (0-based, oldest first) is collected with seed ``seed · 1000 + k`` so that
    checkpoints see different starts; `env_overrides` (e.g. ``image_size``) apply on top of
    `start`. Episodes keep collect's metadata, plus ``checkpoint_step``; ``episode_index``
    numbers them across the whole store. `batch` episodes run together (`collect`'s).
    `progress(n)` counts episodes. → a summary: out, run,
    checkpoints (steps), episodes, steps (rows), terminations, metrics (`rollout_metrics`).
    """
    run, out = Path(run), Path(out)
    read_run_config(run)
    chosen = checkpoints(run)
    if steps is not None:
        wanted = {int(s) for s in steps}
        have = {checkpoint_step(p) for p in chosen}
        missing = sorted(wanted - have)
        if missing:
            raise ValueError(f"{run}: no checkpoint at step(s) {missing}; it has "
                             f"{sorted(have)}")
        chosen = [p for p in chosen if checkpoint_step(p) in wanted]
    if not chosen:
        raise ValueError(f"{run}: no checkpoints to roll out (checkpoints/step_N)")
    if isinstance(episodes_per_checkpoint, bool) or not isinstance(
            episodes_per_checkpoint, int) or episodes_per_checkpoint < 1:
        raise ValueError(f"episodes_per_checkpoint must be a positive integer, got "
                         f"{episodes_per_checkpoint!r}")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty; pass overwrite=True (--overwrite) to "
                              "replace it")
    overrides = {**(start or ood_start(env_name)), **(env_overrides or {})}
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = Path(tempfile.mkdtemp(prefix=f".{out.name}.parts.", dir=out.parent))
    store = None
    steps_of = [checkpoint_step(p) for p in chosen]
    terminations: Counter[str] = Counter()
    jobs = [_Part(env_name, str(ckpt), episodes_per_checkpoint, str(parts / ckpt.name),
                  int(seed) * 1000 + k, max_steps, overrides, batch)
            for k, ckpt in enumerate(chosen)]
    try:
        for step, (part, summary) in zip(steps_of, _collect_parts(jobs, workers, progress),
                                         strict=True):
            terminations.update(summary["terminations"])
            with EpisodeStore.open(part) as src:
                if store is None:
                    store = EpisodeStore.create(
                        out, image_size=src.image_size, proprio_dim=src.shape("proprio")[0],
                        action_dim=src.shape("action")[0], state_dim=src.shape("state")[0],
                        spec=src.spec, overwrite=overwrite,
                        attrs={"collection": {**src.attrs["collection"],
                                              "policy": f"diffusion-checkpoints:{run}",
                                              "seed": int(seed)},
                               "rollout_checkpoints": {
                                   "run": str(run.resolve()), "digest": run_digest(run),
                                   "checkpoints": steps_of,
                                   "episodes_per_checkpoint": episodes_per_checkpoint}})
                _copy_episodes(src, store, step)
            shutil.rmtree(part)
    finally:
        if store is not None:
            store.close()
        shutil.rmtree(parts, ignore_errors=True)
    with EpisodeStore.open(out) as result:
        n, rows = len(result), result.total_steps
    return {"out": str(out), "run": str(run), "env": env_name,
            "checkpoints": steps_of,
            "episodes_per_checkpoint": episodes_per_checkpoint, "episodes": n, "steps": rows,
            "start": {k: list(v) for k, v in overrides.items() if k.startswith("init_")},
            "terminations": dict(sorted(terminations.items())),
            "metrics": rollout_metrics(out)}


class _Part(NamedTuple):
    """One checkpoint's collection into its part store (picklable, for the helpers)."""

    env_name: str
    ckpt: str
    episodes: int
    out: str
    seed: int
    max_steps: int | None
    overrides: Mapping[str, Any]
    batch: int


def _collect_part(job: _Part, workers: int = 1,
                  progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    return collect(job.env_name, load_diffusion_policy(job.ckpt), episodes=job.episodes,
                   out=job.out, seed=job.seed, workers=workers, max_steps=job.max_steps,
                   env_overrides=job.overrides, progress=progress, batch=job.batch)


def _collect_parts(jobs: list[_Part], workers: int, progress: Callable[[int], None] | None
                   ) -> Iterator[tuple[Path, dict[str, Any]]]:
    """Each checkpoint's episodes into its part store, in checkpoint order; → (part, collect's
    summary). A checkpoint's collection is split over the `workers` when it has a task for each
    (one task is one lockstep batch of `batch` episodes, or a few episodes); when it has fewer
    (say one batch of 50 with 2 workers), whole checkpoints run side by side instead, the
    helper processes claiming them from the first on and this one from the last, so that no
    worker idles. Either way each part equals ``collect(..., workers=1)``'s."""
    episodes, batch = jobs[0].episodes, jobs[0].batch
    if workers == 1 or len(jobs) == 1 or batch == 1 or -(-episodes // batch) >= workers:
        for job in jobs:
            yield Path(job.out), _collect_part(job, workers=workers, progress=progress)
        return
    ctx = mp.get_context("spawn")  # as collect's helpers: forking under zarr's threads is unsafe
    claims = ctx.Array("i", [0, len(jobs)])  # [next from the front, end of the unclaimed]
    done = ctx.Value("i", 0)  # episodes the helpers have finished
    seen = 0

    def tick(n: int) -> None:
        nonlocal seen
        if progress is not None:
            with done.get_lock():
                helped, seen = done.value - seen, done.value
            progress(n + helped)

    helpers = min(workers - 1, len(jobs) - 1)
    with ProcessPoolExecutor(helpers, mp_context=ctx, initializer=_claimer_init,
                             initargs=(claims, done, torch.get_num_threads())) as pool:
        futures = [pool.submit(_claim_and_collect, jobs) for _ in range(helpers)]
        summaries: dict[int, dict[str, Any]] = {}
        try:
            while (k := _claim(claims, front=False)) is not None:
                summaries[k] = _collect_part(jobs[k], progress=tick)
            for future in futures:
                summaries.update(future.result())
        except BaseException:  # an error, or the caller stopped: nothing more is claimed
            with claims.get_lock():
                claims[0] = claims[1]
            raise
    tick(0)
    for k, job in enumerate(jobs):
        yield Path(job.out), summaries[k]


_CLAIMS: Any = None
_DONE: Any = None


def _claimer_init(claims: Any, done: Any, threads: int) -> None:
    global _CLAIMS, _DONE
    _CLAIMS, _DONE = claims, done
    torch.set_num_threads(threads)  # the parent's share (a demo lane's), not every core


def _claim(claims: Any, *, front: bool) -> int | None:
    with claims.get_lock():
        if claims[0] >= claims[1]:
            return None
        if front:
            claims[0] += 1
            return claims[0] - 1
        claims[1] -= 1
        return claims[1]


def _claim_and_collect(jobs: list[_Part]) -> dict[int, dict[str, Any]]:
    def tick(n: int) -> None:
        with _DONE.get_lock():
            _DONE.value += n

    out = {}
    while (k := _claim(_CLAIMS, front=True)) is not None:
        out[k] = _collect_part(jobs[k], progress=tick)
    return out


def _copy_episodes(src: EpisodeStore, dst: EpisodeStore, step: int, batch: int = 32) -> None:
    for first in range(0, len(src), batch):
        idx = range(first, min(first + batch, len(src)))
        episodes = [src.episode(i) for i in idx]
        metas = []
        for i in idx:
            meta = src.metadata(i)
            meta["checkpoint_step"] = step
            meta["checkpoint_episode"] = meta.get("episode_index", i)
            meta["episode_index"] = len(dst) + len(metas)
            metas.append(meta)
        dst.append_many(episodes, metas)
