"""Collect episodes from a benchmark with a policy into an `EpisodeStore`, on several processes.

Episode i is run with seeds derived only from (seed, i) (`episode_seeds`), so a store's content
does not depend on the number of workers and an interrupted collection resumed with
``resume=True`` equals an uninterrupted one. With ``batch > 1`` (episodes stepped together,
`latentshield.data.lockstep`) that holds up to the float rounding of the policy's batched
network, which depends on which episodes share a batch. ``workers − 1`` spawned helper
processes and the calling process simulate; the calling process is the single writer and
appends episodes in index order, committing every ``commit_steps`` steps or ``commit_seconds``
seconds, whichever comes first (a killed collection loses at most that much).

Each episode: ``obs, info = env.reset(seed=env_seed)`` gives row 0 (o_0, a_{−1} = 0,
is_first); every ``env.step(a_t)`` gives the next row (o_{t+1}, a_t, r_t and the labels of
s_{t+1}), until the env terminates or truncates (after ``max_steps`` steps).

Fast path: for a policy with ``needs_observation = False`` on a benchmark whose frame-free env
(``Benchmark.make_env(spec, frames=False)``) observes ``image=None`` (the Dubins benchmarks; not
an env-only registered one), the env is stepped without drawing images and the episode's frames
are rendered afterwards in one ``Benchmark.render`` call. Frames depend only on (state, goal), so
the stored bytes equal those of normal stepping (``fast=False`` forces normal stepping; tests
compare the two).

Helpers are started with the ``spawn`` method, so with ``workers > 1`` the calling program's
main module must be importable (a script guarded by ``if __name__ == "__main__":``, not code
piped on stdin); a helper that dies makes `collect` raise ``BrokenProcessPool``, keeping the
episodes committed so far.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from latentshield import benchmarks
from latentshield.config import POSITIVE_INT, integer
from latentshield.data.lockstep import batch_of, run_lockstep
from latentshield.data.policies import Policy, make_policy
from latentshield.data.store import EpisodeStore, StoreError

__all__ = ["collect", "episode_seeds", "run_episode", "run_episodes", "termination"]

#: Renders an episode's frames: states (T, D) float64 and goals (T, 2) float64 or None →
#: images (T, S, S, 3) uint8 (`Benchmark.render` with the spec bound).
Render = Callable[[np.ndarray, np.ndarray | None], np.ndarray]


def episode_seeds(seed: int, index: int) -> tuple[int, int]:
    """(env seed, policy seed) of episode `index` of a collection seeded with `seed`."""
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(2)
    return int(state[0]), int(state[1])


def termination(terminated: bool, truncated: bool, info: Mapping[str, Any]) -> str:
    """Why an episode stopped, as stored in its metadata: ``out_of_bounds``, ``goal_reached``
    or ``failure`` (the first true one in `info`) or ``terminated`` when it terminated,
    ``max_steps`` when truncated, else ``running``."""
    if terminated:
        for key in ("out_of_bounds", "goal_reached", "failure"):
            if info.get(key):
                return key
        return "terminated"
    return "max_steps" if truncated else "running"


def _jsonable(value: Any) -> Any:
    if value is None:
        return None
    return np.asarray(value, dtype=np.float64).tolist()


class _Recording:
    """A `lockstep.Stepper` that records one episode as `run_episode` returns it."""

    def __init__(self, env_seed: int, policy_seed: int, max_steps: int, action_shape) -> None:
        self.env_seed, self.policy_seed = env_seed, policy_seed
        self.max_steps, self.action_shape = max_steps, tuple(action_shape)
        self.steps = 0

    def start(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> None:
        self.images, self.proprio = [obs["image"]], [obs["proprio"]]
        self.actions: list[np.ndarray] = []
        self.states, self.failure = [info["state"]], [info["failure"]]
        self.margin, self.reward = [info["margin"]], [0.0]
        self.goal, self.initial_state = info.get("goal"), info["state"]
        self.terminated = self.truncated = False
        self.info = info

    def action(self, obs: Mapping[str, Any], info: Mapping[str, Any],
               nominal: np.ndarray) -> np.ndarray:
        return np.asarray(nominal, dtype=np.float32).reshape(self.action_shape)

    def record(self, action: np.ndarray, obs: Mapping[str, Any], reward: float,
               terminated: bool, truncated: bool, info: Mapping[str, Any]) -> bool:
        self.steps += 1
        self.images.append(obs["image"])
        self.proprio.append(obs["proprio"])
        self.actions.append(action)
        self.states.append(info["state"])
        self.failure.append(info["failure"])
        self.margin.append(info["margin"])
        self.reward.append(reward)
        self.terminated, self.truncated, self.info = terminated, truncated, info
        return terminated or truncated or self.steps >= self.max_steps

    def result(self, render: Render | None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        n = self.steps + 1
        state_arr = np.asarray(self.states, dtype=np.float64)
        if render is not None:
            goals = (None if self.goal is None
                     else np.repeat(np.asarray(self.goal, np.float64)[None], n, 0))
            image_arr = render(state_arr, goals)
        else:
            image_arr = np.stack(self.images)
        action_arr = np.zeros((n, *self.action_shape), dtype=np.float32)
        if self.steps:
            action_arr[1:] = np.stack(self.actions)
        is_terminal = np.zeros(n, dtype=bool)
        is_terminal[-1] = bool(self.terminated)
        episode = {
            "image": image_arr, "proprio": np.asarray(self.proprio, dtype=np.float32),
            "action": action_arr, "state": state_arr,
            "failure": np.asarray(self.failure, dtype=bool),
            "margin": np.asarray(self.margin, dtype=np.float32),
            "reward": np.asarray(self.reward, dtype=np.float32), "is_terminal": is_terminal}
        meta = {"env_seed": self.env_seed, "policy_seed": self.policy_seed, "steps": self.steps,
                "termination": termination(self.terminated, self.truncated, self.info),
                "initial_state": _jsonable(self.initial_state), "goal": _jsonable(self.goal)}
        return episode, meta


def run_episodes(envs: Sequence[Any], policy: Any, seeds: Sequence[tuple[int, int]], *,
                 max_steps: int, render: Render | None = None
                 ) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Run ``len(seeds)`` episodes together (`latentshield.data.lockstep`), episode i on
    ``envs[i]`` with seeds ``seeds[i]`` = (env seed, policy seed), the policy stepping them as
    one batch (``batch_of(policy, len(seeds))``); → each episode as `run_episode` returns it."""
    batch = batch_of(policy, len(seeds))
    records = [_Recording(int(e), int(p), max_steps, env.action_space.shape)
               for (e, p), env in zip(seeds, envs, strict=True)]
    run_lockstep(envs, batch, seeds, records)
    return [r.result(render) for r in records]


def run_episode(env, policy: Policy, *, env_seed: int, policy_seed: int, max_steps: int,
                render: Render | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run one episode; → (episode arrays for `EpisodeStore.append`, metadata).

    `env` is a gymnasium env with ``{"image", "proprio"}`` observations and ``state`` /
    ``failure`` / ``margin`` in ``info``. With `render` (the fast path) its observations carry
    no image (``Benchmark.make_env(spec, frames=False)``) and the frames are rendered at the end
    in one call ``render(states (T, D), goals (T, 2) or None)`` (`Render`).
    A policy with ``needs_info = True`` is called as ``policy.act(obs, info)`` with the env's
    ``info`` of the same step (see `latentshield.policies.base.PrivilegedPolicy`).
    """
    return run_episodes([env], policy, [(env_seed, policy_seed)], max_steps=max_steps,
                        render=render)[0]


# ---------------------------------------------------------------------- env construction
def _fast_possible(env_name: str, spec: Any) -> bool:
    """Whether benchmark `env_name` can step `spec` frame-free: its
    ``make_env(spec, frames=False)`` observes ``image=None`` (an env-only registered benchmark's
    env ignores ``frames`` and draws, so it takes the normal path)."""
    env = benchmarks.get(env_name).make_env(spec, frames=False)
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    return obs.get("image") is None


def _make_env(env_name: str, overrides: Mapping[str, Any], fast: bool
              ) -> tuple[Any, Render | None]:
    """(env, `Render` of the fast path or None) of benchmark `env_name` under `overrides`."""
    if not fast:
        return benchmarks.make(env_name, **overrides), None
    bench, spec = benchmarks.get(env_name), benchmarks.spec(env_name, **overrides)
    return bench.make_env(spec, frames=False), functools.partial(bench.render, spec)


class _Runner:
    """Runs episodes by index; one per process. With ``batch > 1`` a list of indices runs as
    one lockstep batch (`run_episodes`), each slot on its own env."""

    def __init__(self, env_name: str, overrides: Mapping[str, Any], policy: Policy,
                 fast: bool, seed: int, max_steps: int, batch: int = 1) -> None:
        self.envs = [_make_env(env_name, overrides, fast)]
        self.render = self.envs[0][1]
        self.env_name, self.overrides, self.fast = env_name, dict(overrides), fast
        self.policy = policy
        self.seed, self.max_steps, self.batch = seed, max_steps, batch
        self.meta_common = {"env": env_name, "policy": _policy_name(policy), "seed": seed}

    def __call__(self, indices: list[int]) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
        return [out for k in range(0, len(indices), self.batch)
                for out in self._run(indices[k:k + self.batch])]

    def _run(self, indices: list[int]) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
        while len(self.envs) < len(indices):
            self.envs.append(_make_env(self.env_name, self.overrides, self.fast))
        seeds = [episode_seeds(self.seed, i) for i in indices]
        results = run_episodes([env for env, _ in self.envs[:len(indices)]], self.policy,
                               seeds, max_steps=self.max_steps, render=self.render)
        return [(episode, {**self.meta_common, "episode_index": i, **meta})
                for i, (episode, meta) in zip(indices, results, strict=True)]


_WORKER_RUNNER: _Runner | None = None


def _worker_init(*args: Any) -> None:
    global _WORKER_RUNNER
    _WORKER_RUNNER = _Runner(*args)


def _worker_run(indices: list[int]):
    assert _WORKER_RUNNER is not None
    return _WORKER_RUNNER(indices)


def _policy_name(policy: Policy) -> str:
    return str(getattr(policy, "name", type(policy).__name__))


def _ordered_results(runner_args: tuple, indices: range, workers: int, batch: int = 1,
                     ) -> Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Episodes for `indices`, in order, simulated by `workers` processes: this one and
    ``workers − 1`` helpers. This process (also the writer) simulates tasks itself while the
    oldest helper task is unfinished, so no core idles and none is oversubscribed. With
    ``batch > 1`` a task is one lockstep batch of `batch` consecutive indices."""
    if len(indices) == 0:
        return
    local = _Runner(*runner_args, batch)
    if workers == 1:
        for k in range(0, len(indices), batch):
            yield from local(list(indices[k:k + batch]))
        return
    helpers = workers - 1
    # Tasks of a few episodes amortise inter-process overhead.
    size = batch if batch > 1 else max(1, min(_TASK_EPISODES, len(indices) // (4 * workers)))
    tasks = iter([list(indices[i:i + size]) for i in range(0, len(indices), size)])
    # spawn, not fork: forking under zarr's and torch's threads is unsafe. Unlike
    # multiprocessing.Pool, the executor fails (BrokenProcessPool) when a worker dies.
    with ProcessPoolExecutor(helpers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init, initargs=(*runner_args, batch)) as pool:
        slots: collections.deque = collections.deque()  # futures and finished lists, in order

        def submit() -> None:
            task = next(tasks, None)
            if task is not None:
                slots.append(pool.submit(_worker_run, task))

        try:
            for _ in range(2 * helpers):
                submit()
            while slots:
                head = slots[0]
                if isinstance(head, Future):
                    if not head.done():
                        task = next(tasks, None)
                        if task is not None:
                            slots.append(local(task))
                            continue
                    results = head.result()
                    slots.popleft()
                    submit()
                else:
                    results = slots.popleft()
                yield from results
        finally:
            for slot in slots:
                if isinstance(slot, Future):
                    slot.cancel()


_TASK_EPISODES = 8


# ---------------------------------------------------------------------- collect
def collect(
    env_name: str,
    policy: Policy | str = "random",
    *,
    episodes: int,
    out: str | os.PathLike,
    max_steps: int | None = None,
    seed: int = 0,
    workers: int = 1,
    env_overrides: Mapping[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    fast: bool | None = None,
    commit_steps: int = 2048,
    commit_seconds: float = 1.0,
    batch: int = 1,
) -> dict[str, Any]:
    """Collect `episodes` episodes of benchmark `env_name` driven by `policy` into store `out`.

    `policy` is a registered name (see `latentshield.data.policies.policy_names`) or a `Policy`
    object (picklable when ``workers > 1``). `max_steps` (default: the spec's) becomes the
    spec's ``max_steps``, so the env truncates there; `env_overrides` replace other spec fields
    (e.g. ``image_size``) and, key by key, the policy's ``default_env_overrides`` if it has
    any (MPPI's are its demonstration start box). `workers` processes simulate: this one,
    which also writes, and ``workers − 1`` spawned helpers. With `resume`,
    an existing store made by the same (env, spec, policy, seed) is extended up to `episodes`;
    `overwrite` replaces an existing store. `fast` (default: when possible) renders each
    episode's frames in one batch, see the module docstring. `batch` > 1 steps that many
    consecutive episodes together, the policy acting for all of them at once (a policy with
    ``batched(n)``, such as the diffusion policy; `latentshield.data.lockstep`): much faster
    for a policy that runs a network, and equal to one-at-a-time collection up to float
    rounding. `progress(n)` is called with the number of episodes just committed.

    Returns a JSON-able summary: out, env, policy, seed, workers, fast, episodes (in the store),
    new_episodes, steps (new rows), total_steps, seconds, steps_per_second, terminations.
    """
    for name, value, low in (("episodes", episodes, 1), ("workers", workers, 1),
                             ("seed", seed, 0), ("commit_steps", commit_steps, 1),
                             ("batch", batch, 1)):
        integer(low, what=f"an integer ≥ {low}")(name, value)
    overrides = dict(env_overrides or {})
    if max_steps is not None:
        max_steps = POSITIVE_INT("max_steps", max_steps)
        if overrides.get("max_steps", max_steps) != max_steps:
            raise ValueError(f"max_steps={max_steps} contradicts env_overrides['max_steps']="
                             f"{overrides['max_steps']}")
        overrides["max_steps"] = max_steps
    probe = benchmarks.make(env_name, **overrides)
    if isinstance(policy, str):
        policy = make_policy(policy, probe.action_space)
    elif not (callable(policy) and hasattr(policy, "reset")):
        raise TypeError(f"policy must be a policy name or a Policy (reset + __call__), got "
                        f"{policy!r}")
    if batch > 1:
        batch_of(policy, batch)  # a ValueError now for a policy that cannot
    defaults = dict(getattr(policy, "default_env_overrides", None) or {})
    if defaults:  # the policy's preferred spec fields, e.g. its start distribution
        overrides = {**defaults, **overrides}
        probe.close()
        probe = benchmarks.make(env_name, **overrides)
    spec = benchmarks.spec(env_name, **overrides)
    can_fast = (not getattr(policy, "needs_observation", True)
                and _fast_possible(env_name, spec))
    if fast is None:
        fast = can_fast
    elif fast and not can_fast:
        raise ValueError("fast=True needs a benchmark that renders its own frames (its "
                         "make_env(spec, frames=False) observes image=None, e.g. Dubins) and a "
                         "policy with needs_observation = False")
    obs_space = probe.observation_space
    image_shape = obs_space["image"].shape
    if len(image_shape) != 3 or image_shape[0] != image_shape[1] or image_shape[2] != 3:
        raise ValueError(f"collect needs square RGB images, got observation shape {image_shape}")
    limit = int(getattr(spec, "max_steps", max_steps or 0)) or None
    if limit is None:
        raise ValueError("max_steps is required for a benchmark whose spec has none")
    _, info0 = probe.reset(seed=0)
    state_dim = int(np.asarray(info0["state"]).size)
    probe.close()

    spec_dict = spec.to_dict() if hasattr(spec, "to_dict") else None
    policy_name = _policy_name(policy)
    collection = json.loads(json.dumps({"env": env_name, "policy": policy_name, "seed": int(seed),
                                        "env_overrides": overrides}))
    out = Path(out)
    store = _open_output(out, resume=resume, overwrite=overwrite, episodes=int(episodes),
                         spec_dict=spec_dict, collection=collection, image_size=image_shape[0],
                         proprio_dim=obs_space["proprio"].shape[0],
                         action_dim=int(np.prod(probe.action_space.shape)), state_dim=state_dim)
    t0 = time.perf_counter()
    new_steps = 0
    terminations: collections.Counter = collections.Counter()
    first = len(store)
    try:
        runner_args = (env_name, overrides, policy, bool(fast), int(seed), limit)
        buffer: list = []
        buffered_steps = 0
        last_commit = time.monotonic()

        def commit() -> None:
            nonlocal buffered_steps, last_commit, new_steps
            if not buffer:
                return
            store.append_many([ep for ep, _ in buffer], [m for _, m in buffer])
            n = len(buffer)
            new_steps += buffered_steps
            buffer.clear()
            buffered_steps = 0
            last_commit = time.monotonic()
            if progress is not None:
                progress(n)

        try:
            for episode, meta in _ordered_results(runner_args, range(first, episodes), workers,
                                                  batch):
                buffer.append((episode, meta))
                buffered_steps += len(episode["image"])
                terminations[meta["termination"]] += 1
                if (buffered_steps >= commit_steps
                        or time.monotonic() - last_commit >= commit_seconds):
                    commit()
        except BaseException:
            # Keep the finished episodes of a collection that fails or is interrupted.
            if buffer:
                with contextlib.suppress(Exception):  # the original error is the one to report
                    commit()
            raise
        commit()
        seconds = time.perf_counter() - t0
        summary = {
            "out": str(out), "env": env_name, "policy": policy_name, "seed": int(seed),
            "workers": int(workers), "fast": bool(fast), "episodes": len(store),
            "new_episodes": len(store) - first, "steps": new_steps,
            "total_steps": store.total_steps, "seconds": seconds,
            "steps_per_second": new_steps / seconds if seconds > 0 else float("nan"),
            "terminations": dict(sorted(terminations.items()))}
    finally:
        store.close()
    return summary


def _open_output(out: Path, *, resume: bool, overwrite: bool, episodes: int, spec_dict,
                 collection: dict, image_size: int, proprio_dim: int, action_dim: int,
                 state_dim: int) -> EpisodeStore:
    if resume and overwrite:
        raise ValueError("resume and overwrite are mutually exclusive")
    if resume and out.is_dir() and any(out.iterdir()):
        store = EpisodeStore.open(out, mode="a")
        try:
            have = store.attrs.get("collection")
            have = have if isinstance(have, dict) else {}
            for key in ("env", "policy", "seed", "env_overrides"):
                if have.get(key) != collection[key]:
                    raise StoreError(f"cannot resume collection into {out}: it was collected "
                                     f"with {key}={have.get(key)!r}, not {collection[key]!r}")
            if store.spec != spec_dict:
                raise StoreError(f"cannot resume collection into {out}: its benchmark spec "
                                 "differs from this one")
            n = len(store)
            if n and store.metadata(n - 1).get("episode_index") != n - 1:
                raise StoreError(f"cannot resume collection into {out}: its episodes are not "
                                 "episodes 0..n-1 of one collection")
            if n > episodes:
                raise StoreError(f"cannot resume collection into {out}: it already holds {n} "
                                 f"episodes, more than the {episodes} asked for (resume only "
                                 f"extends a collection; ask for at least {n})")
        except BaseException:
            store.close()
            raise
        return store
    return EpisodeStore.create(out, image_size=image_size, proprio_dim=proprio_dim,
                               action_dim=action_dim, state_dim=state_dim, spec=spec_dict,
                               attrs={"collection": collection}, overwrite=overwrite)
