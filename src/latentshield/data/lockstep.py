"""Several episodes of one policy stepped together ("lockstep"), one env per episode.

A diffusion policy samples an action chunk with ten passes of a network, far cheaper per
episode in a batch of episodes than alone (docs/pusht.md). `run_lockstep` steps ``n`` episodes,
slot i on its own env with its own (env seed, policy seed); every step it asks the policy for
the actions of all running slots at once, hands each slot's action to that slot's `Stepper`
(which records the episode and may change the action, as a safety filter does) and steps that
slot's env. A slot whose episode ended is left out of later steps.

A policy steps slots through the `BatchPolicy` protocol. `batch_of(policy, n)` gives one:
``policy.batched(n)`` where the policy has it (`DiffusionPolicyBatch`), and for ``n = 1`` an
adapter that drives any `Policy` as `collect` always has (``act(obs, info)`` for a privileged
one). With one slot, `run_lockstep` makes exactly the calls of a plain episode loop, in the same
order, so single episodes are unchanged; with more, each episode's actions are those it would
take alone up to the float rounding of a batched network evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["BatchPolicy", "Stepper", "batch_of", "run_lockstep"]


@runtime_checkable
class BatchPolicy(Protocol):
    """`n` episodes of a policy: ``reset(seeds)`` starts slot i with ``seeds[i]``, and
    ``act(obs, slots, infos)`` returns the actions (k, A) of the running `slots` given their
    observations (and the envs' infos, for a privileged policy), in the order of `slots`."""

    n: int
    name: str

    def reset(self, seeds: Sequence[int]) -> None: ...

    def act(self, obs: Sequence[Mapping[str, Any]], slots: Sequence[int],
            infos: Sequence[Mapping[str, Any]] | None = None) -> np.ndarray: ...


class Stepper(Protocol):
    """One slot's episode: ``start(obs, info)`` after the env's reset; ``action(obs, info,
    nominal)`` the action to execute given the policy's (a filter's decision, or the nominal
    itself); ``record(action, obs, reward, terminated, truncated, info)`` after the env's step,
    → whether the episode is over."""

    def start(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> None: ...

    def action(self, obs: Mapping[str, Any], info: Mapping[str, Any],
               nominal: np.ndarray) -> np.ndarray: ...

    def record(self, action: np.ndarray, obs: Mapping[str, Any], reward: float,
               terminated: bool, truncated: bool, info: Mapping[str, Any]) -> bool: ...


class _OneSlot:
    """Any `Policy` as a one-slot `BatchPolicy`: ``policy(obs)``, or ``policy.act(obs, info)``
    when it sets ``needs_info``."""

    n = 1

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.name = str(getattr(policy, "name", type(policy).__name__))
        self._act = policy.act if getattr(policy, "needs_info", False) else None

    def reset(self, seeds: Sequence[int]) -> None:
        if len(seeds) != 1:
            raise ValueError(f"a one-slot policy takes one seed, got {len(seeds)}")
        self.policy.reset(seeds[0])

    def act(self, obs: Sequence[Mapping[str, Any]], slots: Sequence[int],
            infos: Sequence[Mapping[str, Any]] | None = None) -> np.ndarray:
        if list(slots) != [0]:
            raise ValueError(f"a one-slot policy steps slot 0 only, got slots {list(slots)}")
        if self._act is None:
            raw = self.policy(obs[0])
        else:
            if infos is None:
                raise ValueError(f"policy {self.name} needs the env's info (needs_info)")
            raw = self._act(obs[0], infos[0])
        return np.asarray(raw)[None]


def batch_of(policy: Any, n: int) -> BatchPolicy:
    """`policy` stepping `n` episodes together: ``policy.batched(n)`` when it has one, any
    policy for ``n = 1``; otherwise a `ValueError` (run its episodes one at a time)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"the number of episodes stepped together must be a positive "
                         f"integer, got {n!r}")
    batched = getattr(policy, "batched", None)
    if n > 1 and callable(batched):
        return batched(n)
    if n == 1:
        return _OneSlot(policy)
    name = getattr(policy, "name", type(policy).__name__)
    raise ValueError(f"policy {name} cannot step several episodes together (it has no "
                     f"batched(n)); use a batch of 1")


def run_lockstep(envs: Sequence[Any], policy: BatchPolicy, seeds: Sequence[tuple[int, int]],
                 steppers: Sequence[Stepper], *,
                 options: Sequence[Mapping[str, Any] | None] | None = None,
                 prepare: Callable[[Sequence[int], Sequence[Any], Sequence[Any]], None]
                 | None = None) -> None:
    """Run ``len(seeds)`` episodes: slot i resets ``envs[i]`` with env seed ``seeds[i][0]``
    (and ``options[i]``), the policy's slot i with policy seed ``seeds[i][1]``, and
    ``steppers[i]`` records it. Returns when every stepper has said its episode is over.
    ``prepare(slots, obs, infos)``, where given, is called every step with the running slots
    and their observations and infos before their steppers' actions (e.g. to batch work the
    steppers share: `latentshield.filters.latent.step_together`)."""
    n = len(seeds)
    if not (len(envs) == len(steppers) == n == policy.n) or n == 0:
        raise ValueError(f"give one env, one stepper and one policy slot per episode: "
                         f"{len(seeds)} seeds, {len(envs)} envs, {len(steppers)} steppers, "
                         f"{policy.n} policy slots")
    if options is not None and len(options) != n:
        raise ValueError(f"give one reset option per episode, got {len(options)} for {n}")
    policy.reset([int(p) for _, p in seeds])
    obs: list[Any] = [None] * n
    infos: list[Any] = [None] * n
    for i, (env_seed, _) in enumerate(seeds):
        obs[i], infos[i] = envs[i].reset(seed=int(env_seed),
                                         options=None if options is None else options[i])
        steppers[i].start(obs[i], infos[i])
    running = list(range(n))
    while running:
        now, now_infos = [obs[i] for i in running], [infos[i] for i in running]
        nominal = policy.act(now, running, now_infos)
        if prepare is not None:
            prepare(running, now, now_infos)
        still = []
        for i, nom in zip(running, nominal, strict=True):
            action = steppers[i].action(obs[i], infos[i], nom)
            obs[i], reward, terminated, truncated, infos[i] = envs[i].step(action)
            if not steppers[i].record(action, obs[i], reward, bool(terminated),
                                      bool(truncated), infos[i]):
                still.append(i)
        running = still
