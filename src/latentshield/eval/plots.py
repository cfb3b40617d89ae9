"""Figures people would rather look at than read. All functions write a PNG and return its path.

matplotlib is used with the non-interactive Agg backend; nothing is shown on screen.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | Path, title: str = "") -> Path:
    """Write `fig` (with `title` as its suptitle, if any) to `path` as a PNG (creating
    folders), close it, return the path."""
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _field_panel(plt, ax, x: np.ndarray, y: np.ndarray, values: np.ndarray, vmax: float,
                 circles: Sequence[tuple[float, float, float]] = ()):
    """One heat map of values (Nx, Ny) over the (x, y) plane, coloured in [−vmax, vmax], with
    its zero level in black and `circles` (cx, cy, r) dashed green; returns the mesh."""
    im = ax.pcolormesh(x, y, values.T, cmap="RdBu", vmin=-vmax, vmax=vmax, shading="nearest")
    if np.nanmin(values) < 0 < np.nanmax(values):
        ax.contour(x, y, values.T, levels=[0.0], colors="k", linewidths=1.5)
    for cx, cy, r in circles:
        ax.add_patch(plt.Circle((cx, cy), r, fill=False, color="#1a9e3f", lw=1.4, ls="--"))
    ax.set_aspect("equal")
    return im


def plot_value_slices(
    x: np.ndarray,
    y: np.ndarray,
    theta: np.ndarray,
    V: np.ndarray,
    path: str | Path,
    *,
    headings: Sequence[float] = (0.0, math.pi / 4, math.pi / 2),
    circles: Sequence[tuple[float, float, float]] = (),
    title: str = "",
) -> Path:
    """Heat maps of V(x, y, θ) at the grid headings nearest `headings`, zero level in black.

    x (Nx,), y (Ny,), theta (Nθ,), V (Nx, Ny, Nθ); `circles` (cx, cy, r) are outlined dashed green
    (the true failure set).
    """
    plt = _pyplot()
    V = np.asarray(V)
    if V.shape != (len(x), len(y), len(theta)):
        raise ValueError(f"V has shape {V.shape}, expected {(len(x), len(y), len(theta))}")
    vmax = float(np.nanmax(np.abs(V))) or 1.0
    fig, axes = plt.subplots(1, len(headings), figsize=(4 * len(headings), 3.6), squeeze=False)
    for ax, h in zip(axes[0], headings, strict=True):
        k = int(np.argmin(np.abs(np.angle(np.exp(1j * (theta - h))))))
        im = _field_panel(plt, ax, x, y, V[:, :, k], vmax, circles)
        ax.set_title(f"θ = {theta[k]:.2f} rad")
        ax.set_xlabel("x [m]")
    axes[0][0].set_ylabel("y [m]")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label="V")
    return _save(plt, fig, path, title)


def plot_value_slices_pair(xs: np.ndarray, thetas: Sequence[float], learned: Sequence[np.ndarray],
                           truth: Sequence[np.ndarray],
                           circles: Sequence[tuple[float, float, float]], path: str | Path, *,
                           title: str = "") -> Path:
    """Learned (top row) vs ground-truth (bottom row) value slices at `thetas`.

    xs (N,) grid coordinates used for both axes; learned[k], truth[k] (N, N) indexed [x, y]; the
    zero level is drawn in black, `circles` (cx, cy, r) dashed green (the failure discs,
    ``Benchmark.failure_discs``).
    """
    plt = _pyplot()
    k = len(thetas)
    fig, axes = plt.subplots(2, k, figsize=(3.6 * k, 6.6), squeeze=False)
    for row, (name, values) in enumerate((("learned", learned), ("ground truth", truth))):
        for col, (th, v) in enumerate(zip(thetas, values, strict=True)):
            ax = axes[row][col]
            _field_panel(plt, ax, xs, xs, v, float(np.nanmax(np.abs(v))) or 1.0, circles)
            ax.set_title(f"{name}, θ = {th:.2f} rad", fontsize=9)
    return _save(plt, fig, path, title)


def plot_frames(images: np.ndarray, path: str | Path, *, ncols: int = 8, title: str = "") -> Path:
    """A grid of (N, H, W, 3) uint8 frames."""
    plt = _pyplot()
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3), got {images.shape}")
    n = len(images)
    ncols = max(1, min(ncols, n))
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(1.6 * ncols, 1.6 * nrows), squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < n:
            ax.imshow(images[i], interpolation="nearest")
    return _save(plt, fig, path, title)


def plot_open_loop(window: np.ndarray, true: np.ndarray, pred: np.ndarray, context: int,
                   path: str | Path, *, max_cols: int = 12) -> Path:
    """True vs predicted frames along an open-loop rollout.

    window (T, S, S, 3) in [0, 1] (its first `context` frames were observed); true and pred
    (K, S, S, 3) are the next K frames and the world model's imagined predictions.
    """
    plt = _pyplot()
    k = len(true)
    cols = sorted(set(np.linspace(0, k - 1, min(k, max_cols)).round().astype(int)))
    fig, axes = plt.subplots(2, len(cols) + 1, figsize=(1.5 * (len(cols) + 1), 3.3),
                             squeeze=False)
    axes[0][0].imshow(np.clip(window[context - 1], 0, 1), interpolation="nearest")
    axes[0][0].set_title(f"context\nt={context - 1}", fontsize=8)
    axes[1][0].axis("off")
    for j, c in enumerate(cols, start=1):
        axes[0][j].imshow(np.clip(true[c], 0, 1), interpolation="nearest")
        axes[0][j].set_title(f"+{c + 1}", fontsize=8)
        axes[1][j].imshow(np.clip(pred[c], 0, 1), interpolation="nearest")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][1].set_ylabel("true", fontsize=8)
    axes[1][1].set_ylabel("imagined", fontsize=8)
    fig.suptitle("open-loop rollout: true (top) vs world model (bottom)", fontsize=9)
    return _save(plt, fig, path)


def plot_margin_slices(
    x: np.ndarray,
    y: np.ndarray,
    panels: Sequence[tuple],
    path: str | Path,
    *,
    circles: Sequence[tuple[float, float, float]] = (),
    title: str = "",
) -> Path:
    """Heat maps of margins ℓ over the (x, y) plane side by side, zero level in black.

    x (Nx,), y (Ny,); each panel is (title, values (Nx, Ny)) or (title, values, circles) with
    its own discs. `circles` (cx, cy, r), drawn dashed green on every panel, mark the true
    failure set (latent-cbf-paper Fig. 2, anysafe-paper Fig. 3). Colours span [-1, 1].
    """
    plt = _pyplot()
    if not panels:
        raise ValueError("plot_margin_slices needs at least one panel")
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), squeeze=False)
    im = None
    for ax, panel in zip(axes[0], panels, strict=True):
        name, values = panel[0], np.asarray(panel[1], dtype=np.float64)
        own = tuple(panel[2]) if len(panel) > 2 else ()
        if values.shape != (len(x), len(y)):
            raise ValueError(f"panel {name!r} has shape {values.shape}, expected "
                             f"{(len(x), len(y))}")
        im = _field_panel(plt, ax, x, y, values, 1.0, (*circles, *own))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x [m]")
    axes[0][0].set_ylabel("y [m]")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label="ℓ")
    return _save(plt, fig, path, title)
