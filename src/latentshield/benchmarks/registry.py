"""Name → benchmark registry: ``make(name, **overrides)`` and ``spec(name)``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym

from latentshield.benchmarks.dubins.env import DubinsEnv
from latentshield.benchmarks.dubins.spec import (
    DubinsSpec,
    dubins_anysafe,
    dubins_gap,
    dubins_gap_workspace,
)

_REGISTRY: dict[str, tuple[Callable[[], DubinsSpec], Callable[..., gym.Env]]] = {
    "dubins-gap": (dubins_gap, DubinsEnv),
    "dubins-gap-workspace": (dubins_gap_workspace, DubinsEnv),
    "dubins-anysafe": (dubins_anysafe, DubinsEnv),
}


def names() -> list[str]:
    """The registered benchmark names, sorted."""
    return sorted(_REGISTRY)


def register(name: str, spec_fn: Callable[[], Any], env_cls: Callable[..., gym.Env]) -> None:
    """Add a benchmark: ``spec_fn()`` builds its spec and ``env_cls(spec)`` its environment."""
    if name in _REGISTRY:
        raise ValueError(f"benchmark {name!r} is already registered")
    _REGISTRY[name] = (spec_fn, env_cls)


def _entry(name: str):
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown benchmark {name!r}; valid names are {names()}") from None


def spec(name: str, **overrides: Any) -> DubinsSpec:
    """The frozen spec of benchmark `name`, with spec fields optionally overridden."""
    spec_fn, _ = _entry(name)
    out = spec_fn()
    return out.replace(**overrides) if overrides else out


def make(name: str, *, render_mode: str | None = None, **overrides: Any) -> gym.Env:
    """A fresh gymnasium env of benchmark `name`; keyword overrides replace spec fields."""
    _, env_cls = _entry(name)
    return env_cls(spec(name, **overrides), render_mode=render_mode)
