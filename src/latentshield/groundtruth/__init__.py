"""Ground-truth safety value functions on a grid: value iteration and an hj_reachability check.

`solve(spec, n)` gives a `ValueFunction` of a benchmark by discrete-time value iteration
(discounted for γ < 1, undiscounted for γ = 1); `hj_brt` is the continuous-time backward reachable
tube from hj_reachability (optional dependency, ``pip install 'latentshield[gt]'``). Both go
through the spec's `Benchmark` (`solvers`); the generic pieces are the grid (`grid`), the fixed
point (`value_iteration.fixed_point`) and the tube solve (`hj.backward_reachable_tube`).
"""

from latentshield.groundtruth.grid import Grid, interpolate, interpolation_stencil
from latentshield.groundtruth.hj import backward_reachable_tube, unsafe_iou
from latentshield.groundtruth.solvers import hj_brt, solve, solved_spec
from latentshield.groundtruth.value_iteration import ValueFunction, fixed_point, load

__all__ = ["Grid", "ValueFunction", "backward_reachable_tube", "fixed_point", "hj_brt",
           "interpolate", "interpolation_stencil", "load", "solve", "solved_spec", "unsafe_iou"]
