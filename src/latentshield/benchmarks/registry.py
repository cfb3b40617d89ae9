"""Name → benchmark registry: ``make(name, **overrides)``, ``spec(name)``, ``get(name)``.

Every name is also registered with gymnasium (`gym_id`: ``latentshield/DubinsGap-v0``), so
``gymnasium.make("latentshield/DubinsGap-v0", image_size=32)`` works with gymnasium's wrappers
once this module is imported.

Each name holds a spec factory, an env class and a `Benchmark` (`benchmarks.base`): the
operations the pipeline needs on the name's specs. The three Dubins benchmarks share
`benchmarks.dubins.benchmark.DUBINS`, the two PushT benchmarks
`benchmarks.pusht.benchmark.PUSHT` (their envs and frames need the optional gym-pusht,
``latentshield[pusht]``, imported only when one is built or drawn). A benchmark registered with
only ``spec_fn`` and ``env_cls`` gets `EnvOnlyBenchmark`: it collects, trains world models,
margins and values, and every operation that needs the true dynamics raises
`NotImplementedError` naming it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import gymnasium.envs.registration as gym_registration

from latentshield.benchmarks.base import Benchmark, missing, raw_probe_targets
from latentshield.benchmarks.dubins.benchmark import DUBINS
from latentshield.benchmarks.dubins.env import DubinsEnv
from latentshield.benchmarks.dubins.spec import (
    SPEC_FORMAT,
    DubinsSpec,
    dubins_anysafe,
    dubins_gap,
    dubins_gap_workspace,
)
from latentshield.benchmarks.pusht.benchmark import PUSHT
from latentshield.benchmarks.pusht.env import PushTSafetyEnv
from latentshield.benchmarks.pusht.spec import SPEC_FORMAT as PUSHT_SPEC_FORMAT
from latentshield.benchmarks.pusht.spec import PushTSpec, pusht_anysafe, pusht_keepout


class _Entry(NamedTuple):
    spec_fn: Callable[[], Any]
    env_cls: Callable[..., gym.Env]
    benchmark: Benchmark


class EnvOnlyBenchmark:
    """The `Benchmark` of a name registered without one: specs and envs, nothing else."""

    state_names: tuple[str, ...] = ()
    angle_dims: tuple[int, ...] = ()
    action_names: tuple[str, ...] = ()
    action_units = "normalised"

    def __init__(self, name: str, spec_fn: Callable[[], Any],
                 env_cls: Callable[..., gym.Env]) -> None:
        self.name, self._spec_fn, self._env_cls = name, spec_fn, env_cls

    def spec_from_dict(self, data: Mapping[str, Any]) -> Any:
        reader = getattr(type(self._spec_fn()), "from_dict", None)
        if reader is None:
            raise missing(self.name, "spec reader (its spec has no from_dict)")
        return reader(dict(data))

    def make_env(self, spec: Any, *, render_mode: str | None = None,
                 frames: bool = True) -> gym.Env:
        return self._env_cls(spec, render_mode=render_mode)

    def probe_targets(self, spec: Any, states: Any) -> dict[str, Any]:
        """The state's raw components (`base.raw_probe_targets`)."""
        return raw_probe_targets(states)

    def similarity_unit(self, spec: Any) -> float:
        """1: positions as the env records them."""
        return 1.0

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("_"):
            raise AttributeError(attr)

        def unavailable(*args: Any, **kwargs: Any) -> Any:
            raise missing(self.name, f"{attr!r} (it was registered with only spec_fn and "
                                     "env_cls)")
        return unavailable


_REGISTRY: dict[str, _Entry] = {
    "dubins-gap": _Entry(dubins_gap, DubinsEnv, DUBINS),
    "dubins-gap-workspace": _Entry(dubins_gap_workspace, DubinsEnv, DUBINS),
    "dubins-anysafe": _Entry(dubins_anysafe, DubinsEnv, DUBINS),
    "pusht-keepout": _Entry(pusht_keepout, PushTSafetyEnv, PUSHT),
    "pusht-anysafe": _Entry(pusht_anysafe, PushTSafetyEnv, PUSHT),
}


# Spec format tag / spec type -> its Benchmark, for specs whose name is not registered (e.g. a
# spec renamed with ``replace(name=...)``).
_FORMATS: dict[str, Benchmark] = {SPEC_FORMAT: DUBINS, PUSHT_SPEC_FORMAT: PUSHT}
_TYPES: dict[type, Benchmark] = {DubinsSpec: DUBINS, PushTSpec: PUSHT}

# Gymnasium ids not spelled by `gym_id`'s rule (the T of PushT is a capital).
_GYM_IDS: dict[str, str] = {"pusht-keepout": "latentshield/PushTKeepout-v0",
                            "pusht-anysafe": "latentshield/PushTAnysafe-v0"}


#: The gymnasium namespace every benchmark is registered under (`gym_id`).
GYM_NAMESPACE = "latentshield"


def gym_id(name: str) -> str:
    """The gymnasium id of benchmark `name`: ``dubins-gap`` → ``latentshield/DubinsGap-v0``
    (v0 is a spec's version 1; `gymnasium.make` needs ``import latentshield.benchmarks``
    first, or the id ``"latentshield.benchmarks:latentshield/DubinsGap-v0"``). The PushT names
    keep PushT's capital T: ``pusht-keepout`` → ``latentshield/PushTKeepout-v0``."""
    if name in _GYM_IDS:
        return _GYM_IDS[name]
    camel = "".join(part[:1].upper() + part[1:] for part in name.replace("_", "-").split("-"))
    return f"{GYM_NAMESPACE}/{camel}-v0"


def gym_make(name: str, render_mode: str | None = None, **overrides: Any) -> gym.Env:
    """The gymnasium entry point of every registered benchmark (`make`)."""
    return make(name, render_mode=render_mode, **overrides)


def _register_gym(name: str) -> None:
    """Register `name` with gymnasium under `gym_id`, unless an env of that id exists."""
    if gym_id(name) not in gym_registration.registry:
        gym_registration.register(id=gym_id(name), kwargs={"name": name},
                                  entry_point="latentshield.benchmarks.registry:gym_make")


def names() -> list[str]:
    """The registered benchmark names, sorted."""
    return sorted(_REGISTRY)


def register(name: str, spec_fn: Callable[[], Any], env_cls: Callable[..., gym.Env],
             benchmark: Benchmark | None = None) -> None:
    """Add a benchmark: ``spec_fn()`` builds its spec, ``env_cls(spec, render_mode=None)`` its
    environment and `benchmark` (a `Benchmark`, optional) the operations on its specs."""
    if name in _REGISTRY:
        raise ValueError(f"benchmark {name!r} is already registered")
    if benchmark is None:
        benchmark = EnvOnlyBenchmark(name, spec_fn, env_cls)
    _REGISTRY[name] = _Entry(spec_fn, env_cls, benchmark)
    _register_gym(name)


def _entry(name: str) -> _Entry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown benchmark {name!r}; valid names are {names()}") from None


def _name_of(name_or_spec: Any) -> str:
    if isinstance(name_or_spec, str):
        return name_or_spec
    name = (name_or_spec.get("name") if isinstance(name_or_spec, Mapping)
            else getattr(name_or_spec, "name", None))
    if not isinstance(name, str):
        raise TypeError(f"expected a benchmark name, spec or spec dict, got "
                        f"{type(name_or_spec).__name__}")
    return name


def get(name_or_spec: Any) -> Benchmark:
    """The `Benchmark` of a registered name, of a spec or of a spec dict (by its ``name``; a spec
    of an unregistered name by its type or format tag)."""
    name = _name_of(name_or_spec)
    if name not in _REGISTRY:
        if isinstance(name_or_spec, Mapping) and name_or_spec.get("format") in _FORMATS:
            return _FORMATS[name_or_spec["format"]]
        if type(name_or_spec) in _TYPES:
            return _TYPES[type(name_or_spec)]
    return _entry(name).benchmark


def spec(name: str, **overrides: Any) -> Any:
    """The frozen spec of benchmark `name`, with spec fields optionally overridden."""
    out = _entry(name).spec_fn()
    return out.replace(**overrides) if overrides else out


def spec_from_dict(data: Mapping[str, Any]) -> Any:
    """The spec recorded as `data` (``spec.to_dict()``), read by its benchmark's reader."""
    if not isinstance(data, Mapping):
        raise TypeError(f"a recorded spec must be a dict, got {type(data).__name__}")
    return get(data).spec_from_dict(data)


def as_spec(spec_or_dict: Any) -> Any:
    """A spec given as itself or as its dict."""
    return spec_from_dict(spec_or_dict) if isinstance(spec_or_dict, Mapping) else spec_or_dict


def make(name: str, *, render_mode: str | None = None, **overrides: Any) -> gym.Env:
    """A fresh gymnasium env of benchmark `name`; keyword overrides replace spec fields."""
    return _entry(name).env_cls(spec(name, **overrides), render_mode=render_mode)


for _name in _REGISTRY:
    _register_gym(_name)
