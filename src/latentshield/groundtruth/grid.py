"""A regular (x, y, θ) grid and pure multilinear interpolation on it, θ periodic.

Axes: x and y span a box [lo, hi] with both endpoints (a benchmark's workspace, e.g. a Dubins
spec's `bounds`: `Grid.from_box`); θ has `n_theta` points over [-π, π) without the endpoint and
wraps around. Values on the grid are (Nx, Ny, Nθ) tensors, indexed
``values[i, j, k] = V(x[i], y[j], theta[k])``; the flat index of node (i, j, k) is
``(i * Ny + j) * Nθ + k`` (row-major, what ``values.reshape(-1)`` gives).

Off-grid semantics: x and y are clamped to the grid's edges before interpolating, so a position
outside the box takes the value at the nearest point of the box's edge (at the same θ); θ is
wrapped, so it is never off-grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from latentshield.config import integer


@dataclass(frozen=True)
class Grid:
    """Coordinate vectors of a regular (x, y, θ) grid.

    `x` (Nx,) and `y` (Ny,) are increasing and evenly spaced with both endpoints; `theta` (Nθ,)
    is ``-π + 2π k / Nθ``, k = 0..Nθ-1, periodic. All three are float64 CPU tensors.
    """

    x: torch.Tensor
    y: torch.Tensor
    theta: torch.Tensor

    def __post_init__(self) -> None:
        for name in ("x", "y", "theta"):
            v = getattr(self, name)
            if not isinstance(v, torch.Tensor) or v.ndim != 1:
                raise ValueError(f"Grid.{name} must be a 1-D tensor")
            object.__setattr__(self, name, v.detach().to("cpu", torch.float64))
        for name in ("x", "y", "theta"):
            v = getattr(self, name)
            if len(v) < 3:
                raise ValueError(f"Grid.{name} needs at least 3 points, got {len(v)}")
            d = torch.diff(v)
            if name != "theta" and not (bool((d > 0).all())
                                        and torch.allclose(d, d[0].expand_as(d), rtol=1e-6)):
                raise ValueError(f"Grid.{name} must be increasing and evenly spaced")
        if not torch.allclose(self.theta, _theta_nodes(len(self.theta)), atol=1e-9):
            raise ValueError("Grid.theta must be -π + 2π k / Nθ for k = 0..Nθ-1")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_box(cls, lo: float, hi: float, n: int, n_theta: int | None = None) -> Grid:
        """An n × n × n_theta grid over the box [lo, hi]² (x and y); `n_theta` defaults to `n`.

        A benchmark's adapter passes its workspace, e.g. ``Grid.from_box(*spec.bounds, n)``.
        """
        n_theta = n if n_theta is None else n_theta
        n, n_theta = (integer(3, what="an integer >= 3")(name, value)
                      for name, value in (("n", n), ("n_theta", n_theta)))
        axis = torch.linspace(lo, hi, n, dtype=torch.float64)
        return cls(axis, axis.clone(), _theta_nodes(n_theta))

    # ------------------------------------------------------------------ derived
    @property
    def shape(self) -> tuple[int, int, int]:
        """(Nx, Ny, Nθ)."""
        return (len(self.x), len(self.y), len(self.theta))

    @property
    def size(self) -> int:
        """Nx · Ny · Nθ."""
        return math.prod(self.shape)

    @property
    def spacing(self) -> tuple[float, float, float]:
        """(Δx, Δy, Δθ)."""
        return (float(self.x[1] - self.x[0]), float(self.y[1] - self.y[0]),
                2 * math.pi / len(self.theta))

    def states(self, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
               ) -> torch.Tensor:
        """Every node's state, (Nx, Ny, Nθ, 3) with ``[..., i, j, k, :] = (x_i, y_j, θ_k)``."""
        mesh = torch.meshgrid(self.x, self.y, self.theta, indexing="ij")
        return torch.stack(mesh, dim=-1).to(device=device, dtype=dtype)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return all(a.shape == b.shape and bool(torch.equal(a, b))
                   for a, b in ((self.x, other.x), (self.y, other.y), (self.theta, other.theta)))

    __hash__ = None  # type: ignore[assignment]


def _theta_nodes(n_theta: int) -> torch.Tensor:
    return -math.pi + 2 * math.pi * torch.arange(n_theta, dtype=torch.float64) / n_theta


def _axis_clamped(coord: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower node index (...,) and weight of the upper node for a clamped, non-periodic axis."""
    n = len(axis)
    pos = ((coord - float(axis[0])) / float(axis[1] - axis[0])).clamp(0.0, n - 1.0)
    i0 = pos.floor().clamp(max=n - 2)
    return i0.long(), pos - i0


def _axis_periodic(coord: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower node index (...,) and weight of the upper node for θ over [-π, π), periodic."""
    pos = torch.remainder((coord + math.pi) * (n / (2 * math.pi)), float(n))
    i0 = pos.floor()
    frac = (pos - i0).clamp(0.0, 1.0)
    return torch.remainder(i0.long(), n), frac


def interpolation_stencil(grid: Grid, states: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The multilinear stencil of `states` (..., 3) on `grid`.

    Returns flat node indices (..., 8) long and weights (..., 8) (non-negative, summing to 1,
    same dtype as `states`) with ``interpolate(values, grid, states) ==
    (values.reshape(-1)[indices] * weights).sum(-1)``. Corner c has offsets
    (c >> 2 & 1, c >> 1 & 1, c & 1) in (x, y, θ) from the lower corner. x and y are clamped to the
    grid's edges, θ is periodic (see the module docstring).
    """
    if states.shape[-1:] != (3,):
        raise ValueError(f"states must have shape (..., 3), got {tuple(states.shape)}")
    if not states.is_floating_point():
        raise ValueError("states must be a floating-point tensor")
    nx, ny, nt = grid.shape
    work = states.to(torch.float64)
    ix, fx = _axis_clamped(work[..., 0], grid.x.to(work.device))
    iy, fy = _axis_clamped(work[..., 1], grid.y.to(work.device))
    it, ft = _axis_periodic(work[..., 2], nt)
    it1 = torch.remainder(it + 1, nt)
    indices, weights = [], []
    for c in range(8):
        dx, dy, dt = (c >> 2) & 1, (c >> 1) & 1, c & 1
        indices.append(((ix + dx) * ny + iy + dy) * nt + (it1 if dt else it))
        weights.append((fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
                       * (ft if dt else 1.0 - ft))
    return torch.stack(indices, dim=-1), torch.stack(weights, dim=-1).to(states.dtype)


def interpolate(values: torch.Tensor, grid: Grid, states: torch.Tensor) -> torch.Tensor:
    """Multilinear interpolation of grid `values` (Nx, Ny, Nθ) at `states` (..., 3) → (...,).

    θ is periodic; x and y are clamped to the grid's edges, so off-grid positions take the value
    at the nearest edge. The result has `values`' dtype and device.
    """
    if tuple(values.shape) != grid.shape:
        raise ValueError(f"values must have the grid's shape {grid.shape}, got "
                         f"{tuple(values.shape)}")
    idx, w = interpolation_stencil(grid, states.to(values.device))
    flat = values.reshape(-1)
    return (flat[idx] * w.to(values.dtype)).sum(-1)
