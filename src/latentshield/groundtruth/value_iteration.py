"""Discrete-time safety value iteration on a grid: the ground-truth value functions.

Two fixed points over a finite action set A, with ℓ the margin (ℓ < 0 is failure) and
V(f(s, a)) read off the grid by multilinear interpolation:

* discounted, γ < 1 (what the critic learns, latent-cbf-paper eq. (4), anysafe-paper eq. (2)):
  ``V = (1 - γ) ℓ + γ min{ℓ, max_a V(f(s, a))}``
* undiscounted, γ = 1 (latent-cbf-paper eq. (3)): ``V = min{ℓ, max_a V(f(s, a))}``.

Both iterations start from V = ℓ and are monotone non-increasing from there (each sweep's V is
≤ the previous one), and both satisfy V ≤ ℓ and V < 0 wherever ℓ < 0. The residual is
``max |V_{k+1} - V_k|`` of the last sweep. For γ = 1 the iteration is not a contraction but it is
monotone and bounded below by min ℓ; for γ < 1 it contracts at rate γ, so a residual r only
bounds the error by r·γ/(1-γ) in the worst case. In practice the min with ℓ stops every chain at
the local minima of ℓ along it, and on the Dubins benchmarks the iteration reaches an exact
fixed point (residual 0 in float64) after a number of sweeps set by the time the tube takes to
converge (about horizon/dt), whatever γ is.

`fixed_point` is the generic core over precomputed interpolation stencils; a benchmark's adapter
builds them for its spec and returns a `ValueFunction`, which can be queried, saved and loaded
(the Dubins one is `latentshield.benchmarks.dubins.groundtruth.solve`, reached through
`latentshield.groundtruth.solve` and the `Benchmark` interface).

Leaving the grid's box. A next state f(s, a) outside the box is read off the grid clamped to the
box's edge (`grid.interpolate`) unless the adapter marks it an *exit* (the ``exits`` of
`fixed_point`): then it is valued by a given number instead of interpolated (the Dubins
adapter's workspace variant values it by its margin ℓ(f(s, a)) < 0).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentshield.config import integer, real
from latentshield.groundtruth.grid import Grid, interpolate

VALUE_FILE = "value.npz"
VALUE_FORMAT = "latentshield.groundtruth-value"
VALUE_VERSION = 1

Progress = Callable[[int], None] | None

# The scalar fields of a `ValueFunction` as its file holds them, in order, with their readers.
_SCALARS: dict[str, Callable[[Any], Any]] = {
    "gamma": float, "residual": float, "iterations": int, "solve_seconds": float,
    "converged": bool, "tol": float}


# ---------------------------------------------------------------------------------------- core
def check_gamma(gamma: Any) -> float:
    return real(0.0, 1.0, low_open=True, as_float=True)("gamma", gamma)


def check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    return integer(minimum, what=f"an integer >= {minimum}")(name, value)


def check_tol(tol: Any) -> float:
    return real(0.0, low_open=True, as_float=True, what="a positive number")("tol", tol)


def _backup_operator(indices: torch.Tensor, weights: torch.Tensor,
                     exits: tuple[torch.Tensor, torch.Tensor] | None = None
                     ) -> Callable[[torch.Tensor], torch.Tensor]:
    """V (S,) → max_a Σ_m w[a, s, m] V[idx[a, s, m]], (S,).

    With `exits` = (mask (K, S) bool, value (K, S)), the term of a masked (a, s) is value[a, s]
    instead. Uses one sparse CSR matrix-vector product over all actions where the device
    supports it (faster than gathering on CPU), else a gather.
    """
    k, s, m = indices.shape
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "CSR support is in beta"
            crow = torch.arange(0, k * s * m + 1, m, device=indices.device, dtype=torch.int64)
            matrix = torch.sparse_csr_tensor(crow, indices.reshape(-1), weights.reshape(-1),
                                             (k * s, s), check_invariants=False)
            torch.mv(matrix, torch.zeros(s, dtype=weights.dtype, device=weights.device))
    except (RuntimeError, NotImplementedError):  # pragma: no cover - device without CSR mv
        matrix = None

    def backup(values: torch.Tensor) -> torch.Tensor:
        if matrix is None:
            q = (values[indices] * weights).sum(-1)
        else:
            q = torch.mv(matrix, values).view(k, s)
        if exits is not None:
            q = torch.where(exits[0], exits[1], q)
        return q.amax(0)

    return backup


def fixed_point(ell: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor, gamma: float,
                tol: float = 1e-6, max_iters: int = 10_000, progress: Progress = None, *,
                exits: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, float, int]:
    """Value iteration to the safety fixed point over precomputed interpolation stencils.

    Shapes: S states, K actions, M stencil points. `ell` (S,) is the margin, `indices` (K, S, M)
    long are the states that f(s, a) interpolates between and `weights` (K, S, M) (same dtype
    and device as `ell`, non-negative, each row summing to 1) their weights, so that
    ``V(f(s, a)) = Σ_m weights[a, s, m] · V[indices[a, s, m]]``. `exits`, optional, is
    (mask (K, S) bool, value (K, S) finite, `ell`'s dtype and device): where mask[a, s] the
    next state has left the grid into a region of known value, and V(f(s, a)) = value[a, s]
    replaces the interpolation (the stencil of a masked pair is then ignored).

    For γ < 1 iterates V ← (1 - γ) ℓ + γ min{ℓ, max_a V(f(s, a))}, for γ = 1
    V ← min{ℓ, max_a V(f(s, a))}, from V = ℓ, until the residual max |V_{k+1} - V_k| < `tol`
    or `max_iters` sweeps. Calls `progress(1)` after each sweep.

    Returns (V (S,), residual of the last sweep, number of sweeps).
    """
    gamma = check_gamma(gamma)
    tol = check_tol(tol)
    max_iters = check_positive_int("max_iters", max_iters)
    if ell.ndim != 1 or not ell.is_floating_point():
        raise ValueError(f"ell must be a floating-point (S,) tensor, got shape {tuple(ell.shape)}")
    s = ell.shape[0]
    if indices.ndim != 3 or indices.shape[1] != s or weights.shape != indices.shape:
        raise ValueError(f"indices and weights must both be (K, S={s}, M), got "
                         f"{tuple(indices.shape)} and {tuple(weights.shape)}")
    if indices.dtype != torch.int64:
        raise ValueError(f"indices must be int64, got {indices.dtype}")
    if weights.dtype != ell.dtype or weights.device != ell.device or indices.device != ell.device:
        raise ValueError("ell, indices and weights must share a device; weights ell's dtype")
    if not bool(torch.isfinite(ell).all()):
        raise ValueError("ell must be finite")
    if indices.numel() and (int(indices.min()) < 0 or int(indices.max()) >= s):
        raise ValueError(f"indices must lie in [0, {s})")
    one = torch.ones((), dtype=weights.dtype, device=weights.device)
    if bool((weights < 0).any()) or not torch.allclose(weights.sum(-1), one, atol=1e-4):
        raise ValueError("weights must be non-negative and sum to 1 over the stencil")
    if exits is not None:
        exits = _check_exits(exits, indices.shape[:2], ell)

    backup = _backup_operator(indices, weights, exits)
    scaled_ell = (1.0 - gamma) * ell if gamma < 1.0 else None
    values = ell.clone()
    residual = math.inf
    iterations = 0
    while iterations < max_iters:
        new = torch.minimum(ell, backup(values))
        if scaled_ell is not None:
            new.mul_(gamma).add_(scaled_ell)
        residual = float((new - values).abs().max())
        values = new
        iterations += 1
        if progress is not None:
            progress(1)
        if residual < tol:
            break
    return values, residual, iterations


def _check_exits(exits: Any, shape: tuple[int, int], ell: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        mask, value = exits
    except (TypeError, ValueError):
        raise ValueError("exits must be a pair (mask (K, S) bool, value (K, S))") from None
    if tuple(mask.shape) != tuple(shape) or tuple(value.shape) != tuple(shape):
        raise ValueError(f"exits must be (K, S) = {tuple(shape)}, got mask "
                         f"{tuple(mask.shape)} and value {tuple(value.shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"the exit mask must be bool, got {mask.dtype}")
    if value.dtype != ell.dtype or value.device != ell.device or mask.device != ell.device:
        raise ValueError("exit values must have ell's dtype and device, the mask its device")
    if not bool(torch.isfinite(value[mask]).all()):
        raise ValueError("exit values must be finite where the mask is set")
    return mask, value


# ---------------------------------------------------------------------------------------- values
@dataclass(frozen=True, eq=False)
class ValueFunction:
    """A solved grid value function with how it was solved.

    `V` (Nx, Ny, Nθ) holds the values at `grid`'s nodes; `spec` is the benchmark's spec as a dict
    (``spec.to_dict()``; `latentshield.groundtruth.solved_spec` reads it back through the
    benchmark registry); `actions` the normalised action set; `residual` the last sweep's
    max |V_{k+1} - V_k| and `converged` whether it fell below `tol` within the sweep budget.
    """

    grid: Grid
    V: torch.Tensor
    gamma: float
    residual: float
    iterations: int
    solve_seconds: float
    converged: bool
    tol: float
    actions: tuple[float, ...]
    spec: dict[str, Any]

    def __post_init__(self) -> None:
        if tuple(self.V.shape) != self.grid.shape:
            raise ValueError(f"V must have the grid's shape {self.grid.shape}, got "
                             f"{tuple(self.V.shape)}")
        check_gamma(self.gamma)

    # ------------------------------------------------------------------ use
    def query(self, states: torch.Tensor) -> torch.Tensor:
        """V at arbitrary states (..., 3) → (...,), multilinear, θ periodic, x/y clamped.

        Positions outside the grid's box take the value at the nearest point of its edge.
        """
        return interpolate(self.V, self.grid, states)

    def metrics(self) -> dict[str, Any]:
        """JSON-serialisable facts about the solve."""
        nx, ny, nt = self.grid.shape
        solve = ("solve_seconds", "residual", "iterations", "converged", "gamma", "tol")
        return {**{name: getattr(self, name) for name in solve}, "n_actions": len(self.actions),
                "nx": nx, "ny": ny, "n_theta": nt,
                "unsafe_fraction": float((self.V < 0).double().mean())}

    # ------------------------------------------------------------------ files
    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write ``value.npz`` into `directory` (created if missing) and return its path.

        Arrays: ``x`` (Nx,), ``y`` (Ny,), ``theta`` (Nθ,), ``V`` (Nx, Ny, Nθ), ``actions`` (K,),
        scalars ``gamma``, ``residual``, ``iterations``, ``solve_seconds``, ``converged``,
        ``tol``, ``version``, and ``spec``/``format`` as unicode strings (JSON for the spec).
        Readable with ``np.load(path, allow_pickle=False)``.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / VALUE_FILE
        np.savez(
            path,
            format=np.array(VALUE_FORMAT),
            version=np.array(VALUE_VERSION),
            **{axis: getattr(self.grid, axis).numpy() for axis in ("x", "y", "theta")},
            V=self.V.detach().cpu().numpy(),
            actions=np.array(self.actions, dtype=np.float64),
            **{name: np.array(getattr(self, name)) for name in _SCALARS},
            spec=np.array(json.dumps(self.spec, sort_keys=True)),
        )
        return path

    @classmethod
    def load(cls, directory: str | os.PathLike[str], device: str | torch.device = "cpu"
             ) -> ValueFunction:
        """Read what `save` wrote in `directory` (V onto `device`)."""
        path = Path(directory) / VALUE_FILE
        if not path.is_file():
            raise FileNotFoundError(f"no {VALUE_FILE} in {str(directory)!r}")
        with np.load(path, allow_pickle=False) as data:
            fmt = str(data["format"]) if "format" in data else None
            if fmt != VALUE_FORMAT:
                raise ValueError(f"{path} is not a ground-truth value file (format {fmt!r})")
            version = int(data["version"])
            if version > VALUE_VERSION:
                raise ValueError(f"{path} has version {version}; this code reads up to "
                                 f"{VALUE_VERSION}")
            return cls(
                grid=Grid(*(torch.from_numpy(data[axis].copy()) for axis in ("x", "y", "theta"))),
                V=torch.from_numpy(data["V"].copy()).to(device),
                **{name: read(data[name]) for name, read in _SCALARS.items()},
                actions=tuple(float(a) for a in data["actions"]),
                spec=json.loads(str(data["spec"])),
            )


def load(directory: str | os.PathLike[str], device: str | torch.device = "cpu"
         ) -> ValueFunction:
    """`ValueFunction.load`."""
    return ValueFunction.load(directory, device=device)
