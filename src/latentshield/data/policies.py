"""Data-collection policies: a tiny protocol, the uniform random policy and a name lookup
(``random``, ``random_held``, ``mppi``, ``goal_seeking``, ``pusht_demo``)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces


@runtime_checkable
class Policy(Protocol):
    """What `latentshield.data.collect.collect` drives.

    ``reset(seed)`` starts an episode (the seed fixes everything random in it) and
    ``__call__(obs)`` maps the current observation to an action (A,). ``name`` is stored in the
    episode metadata. A policy with ``needs_observation = False`` promises not to look at
    ``obs["image"]``, which lets collection render an episode's frames in one batch (it then
    receives ``obs["image"] = None``). Policies sent to worker processes must be picklable.
    A policy that needs privileged state sets ``needs_info = True`` and is then driven through
    ``act(obs, info)`` instead (`latentshield.policies.base.PrivilegedPolicy`); it may also
    give ``default_env_overrides`` that `collect` applies under the caller's overrides.
    """

    name: str
    needs_observation: bool

    def reset(self, seed: int) -> None: ...

    def __call__(self, obs: dict[str, Any]) -> np.ndarray: ...


class RandomPolicy:
    """Actions drawn i.i.d. uniformly from a Box action space, [low, high) per dimension.

    hold > 1 holds each draw for a number of steps drawn uniformly from 1 … hold (one integer
    draw after each action draw). I.i.d. actions average out within a few steps, so their data
    never show a sustained turn or push; on held ones the anysafe chain's value and safety
    policy learn that turning away saves the car (docs/safe-and-successful.md, "Held random
    actions").
    """

    name = "random"
    needs_observation = False

    def __init__(self, action_space: spaces.Box, seed: int | None = None, *,
                 hold: int = 1) -> None:
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
            raise ValueError(f"hold must be a positive integer, got {hold!r}")
        self.hold = hold
        if hold > 1:
            self.name = "random_held"
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"RandomPolicy needs a Box action space, got {action_space!r}")
        low = np.asarray(action_space.low, dtype=np.float64)
        high = np.asarray(action_space.high, dtype=np.float64)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("RandomPolicy needs a bounded action space")
        self._low, self._high = low, high
        self._dtype = np.dtype(action_space.dtype)
        self._shape = action_space.shape
        self.reset(seed)

    def reset(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._block = np.empty((0, *self._shape), dtype=self._dtype)
        self._next = 0
        self._held, self._left = None, 0

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        """→ (A,) action in the space's dtype.

        Draws come in blocks for speed; the stream equals one ``uniform`` draw per call (hold
        1). With hold > 1 a draw is repeated for its drawn number of steps.
        """
        if self.hold > 1:
            if self._left == 0:
                self._held = self._rng.uniform(self._low, self._high,
                                               self._shape).astype(self._dtype)
                self._left = int(self._rng.integers(1, self.hold + 1))
            self._left -= 1
            return self._held.copy()
        if self._next == len(self._block):
            # Bounds are exact in the space's dtype, so rounding keeps draws inside them.
            self._block = self._rng.uniform(self._low, self._high,
                                            (_BLOCK, *self._shape)).astype(self._dtype)
            self._next = 0
        self._next += 1
        return self._block[self._next - 1].copy()


_BLOCK = 128
#: the longest hold of ``random_held`` (steps): 16 is the look-ahead's horizon, 0.8 s and up to
#: 1 rad of turning for dubins-anysafe
HELD_STEPS = 16


#: The benchmark whose demonstrator the policy name ``mppi`` is (it plans on that spec).
MPPI_BENCHMARK = "dubins-gap"
#: The benchmark whose demonstrator the policy name ``pusht_demo`` is (the scripted pusher; it
#: reads each episode's failure discs from ``info``, so it drives ``pusht-anysafe`` too).
PUSHT_DEMO_BENCHMARK = "pusht-keepout"


def _demonstrator(benchmark: str, action_space: spaces.Space) -> Policy:
    """The demonstrator of `benchmark`'s default spec, through the Benchmark interface: MPPI on
    dubins-gap (`benchmarks.dubins.mppi`), the PushT pusher (`benchmarks.pusht.demonstrator`)."""
    from latentshield import benchmarks  # lazy: no import cycle

    spec = benchmarks.spec(benchmark)
    return benchmarks.get(spec).demonstrator(spec, action_space=action_space)


def _goal_seeking(action_space: spaces.Space) -> Policy:
    # proportional heading control towards info["goal"], scaled for dubins-anysafe's 1.25 rad/s
    from latentshield.policies.goal_seeking import GoalSeekingPolicy  # lazy: no import cycle

    return GoalSeekingPolicy(action_space=action_space)


_POLICIES: dict[str, Callable[..., Policy]] = {
    "random": RandomPolicy, "random_held": functools.partial(RandomPolicy, hold=HELD_STEPS),
    "mppi": functools.partial(_demonstrator, MPPI_BENCHMARK), "goal_seeking": _goal_seeking,
    "pusht_demo": functools.partial(_demonstrator, PUSHT_DEMO_BENCHMARK)}


def policy_names() -> list[str]:
    """The names `make_policy` accepts, sorted."""
    return sorted(_POLICIES)


def make_policy(name: str, action_space: spaces.Space, seed: int | None = None) -> Policy:
    """Build the policy registered as `name` for `action_space`; reset it with `seed` if given.

    Besides the registered names, `name` may be a trained diffusion policy's run folder or
    checkpoint folder, optionally prefixed ``diffusion:`` (bare ``diffusion`` is an error
    asking for the path).
    """
    ctor = _POLICIES.get(name)
    if ctor is not None:
        policy = ctor(action_space)
    else:  # a trained policy's run path, or None if `name` is no such thing
        from latentshield.policies.diffusion.policy import policy_from_name  # lazy: torch

        policy = policy_from_name(name, action_space)
        if policy is None:
            raise ValueError(f"unknown policy {name!r}; valid policies are {policy_names()}, "
                             "or a trained policy's run folder (diffusion:RUN)")
    if seed is not None:
        policy.reset(seed)
    return policy
