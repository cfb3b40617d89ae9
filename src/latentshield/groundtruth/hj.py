"""Continuous-time backward reachable tubes with hj_reachability, and unsafe-set agreement.

This is an independent check of the discrete-time grid solver in `value_iteration`: the
level-set PDE solution of a benchmark's dynamics on the same (x, y, θ) grid, θ periodic, where
the control maximises the value (it tries to avoid failure, F = {ℓ < 0}) and the tube is the set
of states from which failure cannot be avoided within the horizon. `backward_reachable_tube` is
the generic solve on a `Grid` from ℓ at the nodes and hj_reachability dynamics; a benchmark's
adapter supplies those (the Dubins car's is `latentshield.benchmarks.dubins.hj.hj_brt`, reached
through `latentshield.groundtruth.hj_brt` and the `Benchmark` interface, as hj_reachability keeps
its systems apart from its solver). `unsafe_iou` compares two unsafe sets on a grid.

hj_reachability (and jax) are optional: install them with ``pip install 'latentshield[gt]'``.
They are imported inside the functions that need them.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from latentshield.groundtruth.grid import Grid

_INSTALL_HINT = "pip install 'latentshield[gt]'"

ACCURACIES = ("low", "medium", "high", "very_high")


def import_hj() -> tuple[Any, Any]:
    """(jax, hj_reachability), or an ImportError naming the extra that installs them."""
    try:
        import hj_reachability as hj
        import jax
        import jax.numpy as jnp  # noqa: F401
    except ImportError as err:
        raise ImportError("the hj_reachability cross-check needs jax and hj_reachability: "
                          f"{_INSTALL_HINT}") from err
    return jax, hj


def check_tube_args(grid: Any, horizon: Any, accuracy: Any) -> None:
    """TypeError / ValueError unless `grid` is a `Grid`, `horizon` a positive number of seconds
    and `accuracy` one of `ACCURACIES`."""
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid or an int, got {type(grid).__name__}")
    if not isinstance(horizon, int | float) or not math.isfinite(horizon) or horizon <= 0:
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
    if accuracy not in ACCURACIES:
        raise ValueError(f"accuracy must be one of {ACCURACIES}, got {accuracy!r}")


def backward_reachable_tube(grid: Grid, ell: np.ndarray, dynamics: Any, horizon: float, *,
                            accuracy: str = "high", return_seconds: bool = False
                            ) -> torch.Tensor | tuple[torch.Tensor, float]:
    """The tube's value at `horizon` seconds, (Nx, Ny, Nθ) float64 on `grid`.

    `ell` (Nx, Ny, Nθ) is the margin at the grid's nodes (the value at horizon 0); `dynamics` an
    hj_reachability dynamics over (x, y, θ) whose control maximises. hj's grid is built over the
    same box with θ periodic over [-π, π) without endpoint, which is node-for-node our grid
    (checked); outside the box hj extrapolates away from zero, while our grid solver clamps, so
    the two differ near the box's edges. The value is non-increasing in the horizon; {V < 0} is
    the set of states that cannot avoid failure for `horizon` seconds.

    `accuracy` is hj_reachability's preset (upwind scheme and Runge-Kutta order). With
    `return_seconds` the result is ``(V, seconds)``, the wall time of the solve (jit included).
    """
    check_tube_args(grid, horizon, accuracy)
    jax, hj = import_hj()
    import jax.numpy as jnp

    lo = np.array([float(grid.x[0]), float(grid.y[0]), -math.pi])
    hi = np.array([float(grid.x[-1]), float(grid.y[-1]), math.pi])
    hj_grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(lo), jnp.array(hi)), grid.shape, periodic_dims=2)
    for ours, theirs in zip((grid.x, grid.y, grid.theta), hj_grid.coordinate_vectors,
                            strict=True):
        if not np.allclose(ours.numpy(), np.asarray(theirs), atol=1e-5):
            raise RuntimeError("hj_reachability's grid does not match ours node for node")

    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    start = time.perf_counter()
    values = hj.step(settings, dynamics, hj_grid, 0.0, jnp.asarray(ell), -float(horizon),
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
    inside_x, inside_y = (axis.abs() <= box + 1e-9 for axis in (grid.x, grid.y))
    mask = (inside_x[:, None, None] & inside_y[None, :, None]).expand(grid.shape)
    a = (torch.as_tensor(v_a).detach().cpu() < 0) & mask
    b = (torch.as_tensor(v_b).detach().cpu() < 0) & mask
    union = int((a | b).sum())
    return int((a & b).sum()) / union if union else 1.0
