"""Benchmarks: versioned specs, gymnasium environments and the `Benchmark` interface, by name."""

from latentshield.benchmarks.base import Benchmark, failed
from latentshield.benchmarks.registry import (
    as_spec,
    get,
    gym_id,
    make,
    names,
    register,
    spec,
    spec_from_dict,
)

__all__ = ["Benchmark", "as_spec", "failed", "get", "gym_id", "make", "names", "register",
           "spec", "spec_from_dict"]
