"""A continuous-time backward reachable tube of the Dubins car with hj_reachability.

This is an independent check of the discrete-time grid solver in `value_iteration`: the
level-set PDE solution of

    ẋ = v cos θ,  ẏ = v sin θ,  θ̇ = a,  |a| ≤ max_turn_rate,

where the control maximises the value (it tries to avoid failure, F = {ℓ < 0}) and the tube is
the set of states from which failure cannot be avoided within the horizon. θ is periodic.

hj_reachability (and jax) are optional: install them with ``pip install 'latentshield[gt]'``.
They are imported inside the functions that need them.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.spec import DubinsSpec
from latentshield.groundtruth.grid import Grid

_INSTALL_HINT = "pip install 'latentshield[gt]'"

ACCURACIES = ("low", "medium", "high", "very_high")


def _import_hj() -> tuple[Any, Any]:
    try:
        import hj_reachability as hj
        import jax
        import jax.numpy as jnp  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"the hj_reachability cross-check needs jax and hj_reachability: {_INSTALL_HINT}"
        ) from err
    return jax, hj


def _dubins_dynamics(hj: Any, speed: float, max_turn_rate: float) -> Any:
    import jax.numpy as jnp

    class _DubinsCar(hj.ControlAndDisturbanceAffineDynamics):
        """ẋ = v cos θ, ẏ = v sin θ, θ̇ = a; the control maximises, no disturbance."""

        def __init__(self) -> None:
            super().__init__(
                "max",
                "min",
                hj.sets.Box(jnp.array([-max_turn_rate]), jnp.array([max_turn_rate])),
                hj.sets.Box(jnp.zeros(1), jnp.zeros(1)),
            )

        def open_loop_dynamics(self, state, time):  # noqa: ARG002
            _, _, theta = state
            return jnp.array([speed * jnp.cos(theta), speed * jnp.sin(theta), 0.0])

        def control_jacobian(self, state, time):  # noqa: ARG002
            return jnp.array([[0.0], [0.0], [1.0]])

        def disturbance_jacobian(self, state, time):  # noqa: ARG002
            return jnp.zeros((3, 1))

    return _DubinsCar()


def hj_brt(
    spec: DubinsSpec,
    grid: Grid | int,
    horizon: float,
    *,
    accuracy: str = "high",
    n_theta: int | None = None,
    return_seconds: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, float]:
    """The backward reachable tube's value at `horizon` seconds, (Nx, Ny, Nθ) float64 on `grid`.

    `grid` is a `Grid` or a node count n (then ``Grid.from_spec(spec, n, n_theta)``). The value is
    ℓ at horizon 0 (ℓ = `dynamics.margin`, signed distance in metres) and is non-increasing in the
    horizon; {V < 0} is the set of states that cannot avoid failure for `horizon` seconds. hj's
    grid is built over the same box with θ periodic over [-π, π) without endpoint, which is
    node-for-node our grid (checked); outside the box hj extrapolates away from zero, while our
    grid solver clamps, so the two differ near the box's edges. With ``spec.fail_outside_bounds``
    ℓ ≤ 0 on the box's edge, so the extrapolation keeps the outside failed, as the grid solver's
    exits do.

    `accuracy` is hj_reachability's preset (upwind scheme and Runge-Kutta order). With
    `return_seconds` the result is ``(V, seconds)``, the wall time of the solve (jit included).
    """
    if isinstance(grid, int) and not isinstance(grid, bool):
        grid = Grid.from_spec(spec, grid, n_theta)
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid or an int, got {type(grid).__name__}")
    if not isinstance(horizon, int | float) or not math.isfinite(horizon) or horizon <= 0:
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
    if accuracy not in ACCURACIES:
        raise ValueError(f"accuracy must be one of {ACCURACIES}, got {accuracy!r}")
    if not spec.has_failure_set:
        raise ValueError(f"spec {spec.name!r} has no failure set; the tube is empty")
    jax, hj = _import_hj()
    import jax.numpy as jnp

    nx, ny, nt = grid.shape
    lo = np.array([float(grid.x[0]), float(grid.y[0]), -math.pi])
    hi = np.array([float(grid.x[-1]), float(grid.y[-1]), math.pi])
    hj_grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(lo), jnp.array(hi)), (nx, ny, nt), periodic_dims=2
    )
    for ours, theirs in zip((grid.x, grid.y, grid.theta), hj_grid.coordinate_vectors,
                            strict=True):
        if not np.allclose(ours.numpy(), np.asarray(theirs), atol=1e-5):
            raise RuntimeError("hj_reachability's grid does not match ours node for node")

    ell = dynamics.margin(spec, grid.states()).numpy()
    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    car = _dubins_dynamics(hj, spec.speed, spec.max_turn_rate)
    start = time.perf_counter()
    values = hj.step(settings, car, hj_grid, 0.0, jnp.asarray(ell), -float(horizon),
                     progress_bar=False)
    values = np.asarray(jax.block_until_ready(values), dtype=np.float64)
    seconds = time.perf_counter() - start
    out = torch.from_numpy(values.copy())
    return (out, seconds) if return_seconds else out


def unsafe_iou(v_a: torch.Tensor | np.ndarray, v_b: torch.Tensor | np.ndarray, grid: Grid,
               box: float = 1.0) -> float:
    """Intersection over union of {V_a < 0} and {V_b < 0} over grid nodes with |x|, |y| ≤ box.

    `v_a` and `v_b` are (Nx, Ny, Nθ) values on `grid`. Both sets empty gives 1.0.
    """
    if tuple(v_a.shape) != grid.shape or tuple(v_b.shape) != grid.shape:
        raise ValueError(f"values must have the grid's shape {grid.shape}, got "
                         f"{tuple(v_a.shape)} and {tuple(v_b.shape)}")
    if not box > 0:
        raise ValueError(f"box must be positive, got {box!r}")
    tol = 1e-9
    inside_x = grid.x.abs() <= box + tol
    inside_y = grid.y.abs() <= box + tol
    mask = (inside_x[:, None, None] & inside_y[None, :, None]).expand(grid.shape)
    a = (torch.as_tensor(v_a).detach().cpu() < 0) & mask
    b = (torch.as_tensor(v_b).detach().cpu() < 0) & mask
    union = int((a | b).sum())
    if union == 0:
        return 1.0
    return int((a & b).sum()) / union
