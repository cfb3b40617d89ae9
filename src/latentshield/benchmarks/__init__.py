"""Benchmarks: versioned specs and gymnasium environments, by name."""

from latentshield.benchmarks.registry import make, names, register, spec

__all__ = ["make", "names", "register", "spec"]
