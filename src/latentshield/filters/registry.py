"""Filter kind name → class: ``make(kind, **kwargs)`` for configs and the command line."""

from __future__ import annotations

from typing import Any

from latentshield.filters.base import SafetyFilter
from latentshield.filters.constraint_conditioned import ConstraintConditionedFilter
from latentshield.filters.least_restrictive import LeastRestrictiveFilter
from latentshield.filters.passthrough import NoFilter
from latentshield.filters.sampled_cbf import ModelBasedCBFFilter, SampledCBFFilter

_KINDS: dict[str, type[SafetyFilter]] = {
    cls.kind: cls
    for cls in (NoFilter, LeastRestrictiveFilter, SampledCBFFilter, ModelBasedCBFFilter,
                ConstraintConditionedFilter)
}


def names() -> list[str]:
    """The filter kinds, sorted."""
    return sorted(_KINDS)


def make(kind: str, *args: Any, **kwargs: Any) -> SafetyFilter:
    """``make("sampled_cbf", world_model, critic, actor, eps=0.2, alpha=0.95)``; ``make("none",
    action_dim)``. An unknown kind is a `KeyError` listing the valid ones."""
    try:
        cls = _KINDS[kind]
    except KeyError:
        raise KeyError(f"unknown filter kind {kind!r}; valid kinds are {names()}") from None
    return cls(*args, **kwargs)
