"""The ground truth of any registered benchmark, through the `Benchmark` interface.

`solve` and `hj_brt` hand a spec to its benchmark's solver (`Benchmark.solve`,
`Benchmark.solve_hj`; for the Dubins car `latentshield.benchmarks.dubins.groundtruth.solve` and
`latentshield.benchmarks.dubins.hj.hj_brt`), and `solved_spec` reads back the spec a
`ValueFunction` was solved for. These are the only ground-truth functions that know the registry:
the generic solver (`grid`, `value_iteration`, `hj`) sits below the benchmarks, which use it.
"""

from __future__ import annotations

from typing import Any

from latentshield import benchmarks
from latentshield.groundtruth.value_iteration import ValueFunction

__all__ = ["hj_brt", "solve", "solved_spec"]


def solve(spec: Any, n: int | None = None, **options: Any) -> ValueFunction:
    """The ground-truth value function of `spec`: ``benchmarks.get(spec).solve(spec, ...)``.

    `n` is the number of grid points per axis (the benchmark's default when None). For the
    Dubins benchmarks the other options are ``n_theta``, ``gamma`` (default 1: undiscounted),
    ``n_actions``, ``tol``, ``max_iters``, ``device``, ``dtype`` and ``progress``
    (`benchmarks.dubins.groundtruth.solve`, default n = 61).
    """
    if n is not None:
        options["n"] = n
    return benchmarks.get(spec).solve(spec, **options)


def hj_brt(spec: Any, grid: Any, horizon: float, **options: Any) -> Any:
    """hj_reachability's backward reachable tube of `spec` at `horizon` seconds on `grid` (a
    `Grid` or a node count): ``benchmarks.get(spec).solve_hj(spec, grid=grid, horizon=horizon,
    ...)``. For the Dubins benchmarks the options are ``accuracy``, ``n_theta`` and
    ``return_seconds`` (`benchmarks.dubins.hj.hj_brt`)."""
    return benchmarks.get(spec).solve_hj(spec, grid=grid, horizon=horizon, **options)


def solved_spec(value_function: ValueFunction) -> Any:
    """The spec `value_function` was solved for, read from its ``spec`` dict by the registry
    (`benchmarks.spec_from_dict`)."""
    return benchmarks.spec_from_dict(value_function.spec)
