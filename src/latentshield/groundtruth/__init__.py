"""Ground-truth safety value functions on a grid: value iteration and an hj_reachability check.

`solve(spec, n)` gives a `ValueFunction` of a Dubins benchmark by discrete-time value iteration
(discounted for γ < 1, undiscounted for γ = 1); `hj_brt` is the continuous-time backward reachable
tube from hj_reachability (optional dependency, ``pip install 'latentshield[gt]'``).
"""

from latentshield.groundtruth.grid import Grid, interpolate, interpolation_stencil
from latentshield.groundtruth.hj import hj_brt, unsafe_iou
from latentshield.groundtruth.value_iteration import (
    ValueFunction,
    dubins_exits,
    dubins_stencils,
    fixed_point,
    load,
    solve,
)

__all__ = [
    "Grid",
    "ValueFunction",
    "dubins_exits",
    "dubins_stencils",
    "fixed_point",
    "hj_brt",
    "interpolate",
    "interpolation_stencil",
    "load",
    "solve",
    "unsafe_iou",
]
