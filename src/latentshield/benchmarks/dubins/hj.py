"""A continuous-time backward reachable tube of the Dubins car with hj_reachability.

An independent check of the discrete-time grid solver (`benchmarks.dubins.groundtruth`): the
generic solve `latentshield.groundtruth.hj.backward_reachable_tube` of

    ẋ = v cos θ,  ẏ = v sin θ,  θ̇ = a,  |a| ≤ max_turn_rate,

θ periodic, the control maximising the value. `DubinsBenchmark.solve_hj` calls `hj_brt`, and
the rest of the library reaches it as ``latentshield.groundtruth.hj_brt(spec, ...)``.
hj_reachability (and jax) are optional (``pip install 'latentshield[gt]'``), imported inside
the functions that need them.
"""

from __future__ import annotations

from typing import Any

import torch

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.groundtruth import dubins_grid
from latentshield.benchmarks.dubins.spec import DubinsSpec
from latentshield.groundtruth.grid import Grid
from latentshield.groundtruth.hj import backward_reachable_tube, check_tube_args, import_hj

__all__ = ["hj_brt"]


def _dubins_dynamics(hj: Any, speed: float, max_turn_rate: float) -> Any:
    import jax.numpy as jnp

    class _DubinsCar(hj.ControlAndDisturbanceAffineDynamics):
        """ẋ = v cos θ, ẏ = v sin θ, θ̇ = a; the control maximises, no disturbance."""

        def __init__(self) -> None:
            super().__init__("max", "min",
                             hj.sets.Box(jnp.array([-max_turn_rate]), jnp.array([max_turn_rate])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state, time):  # noqa: ARG002
            _, _, theta = state
            return jnp.array([speed * jnp.cos(theta), speed * jnp.sin(theta), 0.0])

        def control_jacobian(self, state, time):  # noqa: ARG002
            return jnp.array([[0.0], [0.0], [1.0]])

        def disturbance_jacobian(self, state, time):  # noqa: ARG002
            return jnp.zeros((3, 1))

    return _DubinsCar()


def hj_brt(spec: DubinsSpec, grid: Grid | int, horizon: float, *, accuracy: str = "high",
           n_theta: int | None = None, return_seconds: bool = False
           ) -> torch.Tensor | tuple[torch.Tensor, float]:
    """The backward reachable tube's value at `horizon` seconds, (Nx, Ny, Nθ) float64 on `grid`.

    `grid` is a `Grid` or a node count n (then ``dubins_grid(spec, n, n_theta)``). The value is
    ℓ at horizon 0 (ℓ = `dynamics.margin`, signed distance in metres); `accuracy`,
    `return_seconds` and how hj's grid and the edges of the box are treated are
    `backward_reachable_tube`'s. With ``spec.fail_outside_bounds`` ℓ ≤ 0 on the box's edge, so
    hj's extrapolation keeps the outside failed, as the grid solver's exits do.
    """
    if not isinstance(spec, DubinsSpec):
        raise TypeError(f"spec must be a DubinsSpec, got {type(spec).__name__}")
    if isinstance(grid, int) and not isinstance(grid, bool):
        grid = dubins_grid(spec, grid, n_theta)
    check_tube_args(grid, horizon, accuracy)
    if not spec.has_failure_set:
        raise ValueError(f"spec {spec.name!r} has no failure set; the tube is empty")
    _, hj = import_hj()
    ell = dynamics.margin(spec, grid.states()).numpy()
    car = _dubins_dynamics(hj, spec.speed, spec.max_turn_rate)
    return backward_reachable_tube(grid, ell, car, horizon, accuracy=accuracy,
                                   return_seconds=return_seconds)
