"""The Dubins ground truth: value iteration on an (x, y, θ) grid over the spec's bounds.

The adapter between a `DubinsSpec` and the generic solver of `latentshield.groundtruth`: it
builds the grid (`Grid.from_box` over ``spec.bounds``), the margin ℓ = `dynamics.margin` and the
interpolation stencils of the next states f(s, a) = `dynamics.step` (`dubins_stencils`), and runs
`groundtruth.value_iteration.fixed_point` on them (the fixed points, latent-cbf-paper eqs. (3)
and (4), are in that module's docstring). `DubinsBenchmark.solve` calls `solve`; the rest of the
library reaches it as ``latentshield.groundtruth.solve(spec, ...)``.

Leaving the grid's box. By default a next state f(s, a) outside the box is read off the grid
clamped to the box's edge (`grid.interpolate`), so leaving the arena is neither failure nor
reward. With ``spec.fail_outside_bounds`` (the workspace variant) the outside of the arena is
failure instead: such a next state is an *exit*, valued ℓ(f(s, a)) (< 0, `dynamics.margin`)
rather than interpolated (`dubins_exits`, the ``exits`` of `fixed_point`). ℓ(f) bounds the true
value there from above (V ≤ ℓ everywhere) and has its sign, which is what the solve needs.
"""

from __future__ import annotations

import time

import torch

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.spec import DubinsSpec
from latentshield.groundtruth.grid import Grid, interpolation_stencil
from latentshield.groundtruth.value_iteration import (
    Progress,
    ValueFunction,
    check_gamma,
    check_positive_int,
    check_tol,
    fixed_point,
)

__all__ = ["dubins_exits", "dubins_grid", "dubins_stencils", "solve"]


def dubins_grid(spec: DubinsSpec, n: int, n_theta: int | None = None) -> Grid:
    """The n × n × n_theta grid over ``spec.bounds`` squared (`Grid.from_box`); `n_theta`
    defaults to `n`."""
    lo, hi = spec.bounds
    return Grid.from_box(lo, hi, n, n_theta)


def dubins_stencils(spec: DubinsSpec, grid: Grid, actions: torch.Tensor,
                    device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ℓ (S,), stencil indices (K, S, 8) and weights (K, S, 8) of `spec` on `grid`.

    S = grid.size in flat order; `actions` (K,) are normalised to [-1, 1]. Next states come from
    `dynamics.step` in float64 and the margin from `dynamics.margin`; ℓ and the weights are
    returned in `dtype` on `device`.
    """
    states = grid.states(torch.float64, device).reshape(-1, 3)
    ell = dynamics.margin(spec, states)
    indices, weights = [], []
    for a in actions.tolist():
        idx, w = interpolation_stencil(grid, dynamics.step(spec, states, float(a)))
        indices.append(idx)
        weights.append(w.to(dtype))
    return ell.to(dtype), torch.stack(indices), torch.stack(weights)


def dubins_exits(spec: DubinsSpec, grid: Grid, actions: torch.Tensor,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The exits of `fixed_point` for `spec` on `grid`: mask (K, S) and value (K, S).

    mask[a, s] is True where the next state f(s, a) (`dynamics.step`, float64) lies outside the
    grid's box in x or y; value[a, s] is ℓ(f(s, a)) = `dynamics.margin` there (0 elsewhere),
    in `dtype` on `device`. For a spec with ``fail_outside_bounds`` whose bounds are the grid's
    box (`dubins_grid`), every exit has ℓ < 0: leaving the arena is failure.
    """
    states = grid.states(torch.float64, device).reshape(-1, 3)
    x_lo, x_hi = float(grid.x[0]), float(grid.x[-1])
    y_lo, y_hi = float(grid.y[0]), float(grid.y[-1])
    masks, values = [], []
    for a in actions.tolist():
        nxt = dynamics.step(spec, states, float(a))
        x, y = nxt[:, 0], nxt[:, 1]
        out = (x < x_lo) | (x > x_hi) | (y < y_lo) | (y > y_hi)
        masks.append(out)
        values.append(torch.where(out, dynamics.margin(spec, nxt), 0.0).to(dtype))
    return torch.stack(masks), torch.stack(values)


def solve(spec: DubinsSpec, n: int = 61, n_theta: int | None = None, gamma: float = 1.0,
          n_actions: int = 3, tol: float = 1e-6, max_iters: int = 10_000,
          device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
          progress: Progress = None) -> ValueFunction:
    """The grid value function of a Dubins `spec` by value iteration (see the module docstring).

    Grid: ``dubins_grid(spec, n, n_theta)``. ℓ is `dynamics.margin` (signed distance, metres),
    f is `dynamics.step` with the normalised actions ``linspace(-1, 1, n_actions)`` (the default
    3 is bang-bang plus straight, which contains the continuous-time optimal controls).
    With ``spec.fail_outside_bounds`` a next state outside the arena is failure, valued by its
    margin (`dubins_exits`, module docstring); otherwise it is clamped to the arena's edge.
    γ = 1 solves the undiscounted fixed point, γ < 1 the discounted one. Stops when the residual
    falls below `tol` or after `max_iters` sweeps (then ``converged`` is False); `progress(1)` is
    called after each sweep. `solve_seconds` covers building the stencils and iterating.
    """
    if not isinstance(spec, DubinsSpec):
        raise TypeError(f"spec must be a DubinsSpec, got {type(spec).__name__}")
    if not spec.has_failure_set:
        raise ValueError(f"spec {spec.name!r} has no failure set; every state is safe")
    gamma = check_gamma(gamma)
    tol = check_tol(tol)
    max_iters = check_positive_int("max_iters", max_iters)
    n_actions = check_positive_int("n_actions", n_actions, minimum=2)
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    start = time.perf_counter()
    grid = dubins_grid(spec, n, n_theta)
    actions = torch.linspace(-1.0, 1.0, n_actions, dtype=torch.float64)
    ell, indices, weights = dubins_stencils(spec, grid, actions, device, dtype)
    exits = dubins_exits(spec, grid, actions, device, dtype) if spec.fail_outside_bounds else None
    values, residual, iterations = fixed_point(ell, indices, weights, gamma, tol, max_iters,
                                               progress, exits=exits)
    del indices, weights, exits
    seconds = time.perf_counter() - start
    return ValueFunction(grid=grid, V=values.reshape(grid.shape), gamma=gamma, residual=residual,
                         iterations=iterations, solve_seconds=seconds, converged=residual < tol,
                         tol=tol, actions=tuple(actions.tolist()), spec=spec.to_dict())
