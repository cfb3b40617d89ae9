"""Evaluating margins on held-out trajectories and over the (x, y) plane.

Shapes: N steps, E trajectories, F features, K constraints, n grid points per axis.

For an unconditioned margin (classifier, smooth) the values along trajectories are ℓ(z_t). For
the similarity margin the benchmark's failure set is a union of discs (``Benchmark.failure_discs``:
the obstacles of ``dubins-gap``, the constraint disc of ``dubins-anysafe``): each disc becomes a
constraint — the features of the robot rendered at its centre (`encode_states`) with the nominal
threshold δ(r) = r²/√2 − 1 of its radius (`projector.nominal_delta`) — and the margin of the
union is the minimum over discs, min_k ℓ(z; z_k, δ_k) (negative iff inside some disc's latent
failure set).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.margins.base import Margin
from latentshield.margins.encode import FeatureSet, encode_states
from latentshield.margins.metrics import trajectory_metrics
from latentshield.margins.projector import SimilarityMargin, nominal_delta, similarity_target


@torch.no_grad()
def margin_values(margin: Margin, features: torch.Tensor, constraint: torch.Tensor | None = None,
                  *, delta: float | None = None, batch: int = 8192) -> np.ndarray:
    """ℓ of features (N, F) (with one constraint (C,) or (1, C) for a similarity margin) → (N,)."""
    kwargs = {"delta": delta} if isinstance(margin, SimilarityMargin) else {}
    out = [margin(features[lo: lo + batch], constraint, **kwargs).cpu()
           for lo in range(0, features.shape[0], batch)]
    return torch.cat(out).double().numpy() if out else np.zeros(0)


def disc_constraints(wm, spec, *, history: int = 4, theta: float = 0.0
                     ) -> tuple[torch.Tensor, list[float], list[tuple[float, float, float]]]:
    """One constraint per failure disc of `spec` (``Benchmark.failure_discs``): features (K, F)
    of the robot at each disc's centre (heading `theta`, ``Benchmark.states_at``), nominal δ per
    disc, and the discs (cx, cy, r)."""
    bench = benchmarks.get(spec)
    circles = list(bench.failure_discs(spec))
    if not circles:
        raise ValueError(f"benchmark {spec.name!r} has no failure discs to condition on")
    states = bench.states_at(spec, np.array([[cx, cy] for cx, cy, _ in circles]), theta)
    feats = encode_states(wm, spec, states, history=history)
    unit = bench.similarity_unit(spec)
    return feats, [nominal_delta(r, unit) for _, _, r in circles], circles


def workspace_point(bench: Any, spec: Any, fx: float, fy: float) -> tuple[float, float]:
    """The point at fractions (fx, fy) of the square workspace (``Benchmark.workspace``), e.g.
    (0.5, 0.5) its centre: a benchmark-free place for a figure's constraint."""
    lo, hi = bench.workspace(spec)
    return (lo + fx * (hi - lo), lo + fy * (hi - lo))


def union_values(margin: SimilarityMargin, features: torch.Tensor, constraints: torch.Tensor,
                 deltas: Sequence[float]) -> np.ndarray:
    """min_k ℓ(z; z_k, δ_k): features (N, F), constraints (K, F), deltas (K,) → (N,)."""
    vals = [margin_values(margin, features, constraints[k], delta=float(d))
            for k, d in enumerate(deltas)]
    return np.min(np.stack(vals), 0)


def evaluate_margin(margin: Margin, data: FeatureSet, *, wm=None, spec=None,
                    history: int = 4) -> dict[str, Any]:
    """`trajectory_metrics` of a margin along the trajectories of `data`.

    A similarity margin needs the world model `wm` and the benchmark `spec` to encode its disc
    constraints (module docstring); its result adds ``delta_nominal`` and ``constraints``.
    """
    if isinstance(margin, SimilarityMargin):
        if wm is None or spec is None:
            raise ValueError("evaluating a similarity margin needs the world model and the "
                             "benchmark spec (to encode the failure discs as constraints)")
        cons, deltas, circles = disc_constraints(wm, spec, history=history)
        values = union_values(margin, data.features, cons, deltas)
        return trajectory_metrics(values, data.failure, data.lengths) | {
            "delta_nominal": deltas, "constraints": [list(c) for c in circles]}
    return trajectory_metrics(margin_values(margin, data.features), data.failure, data.lengths)


@torch.no_grad()
def pair_mse(margin: SimilarityMargin, data: FeatureSet, *, n_pairs: int = 4096,
             seed: int = 0, unit: float = 1.0) -> float:
    """MSE of cos(Ẽ(z₁), Ẽ(z₂)) against `similarity_target` on `n_pairs` uniform random pairs,
    positions measured in `unit` (``Benchmark.similarity_unit``)."""
    gen = torch.Generator().manual_seed(seed)
    n = len(data)
    i = torch.randint(n, (n_pairs,), generator=gen)
    j = torch.randint(n, (n_pairs,), generator=gen)
    pos = torch.from_numpy(data.positions / unit).float()
    target = similarity_target(pos[i], pos[j])
    dev = margin.device
    sim = margin.projector.similarity(data.features[i].to(dev), data.features[j].to(dev)).cpu()
    return float((sim - target).square().mean())


@torch.no_grad()
def margin_slice(wm, margin: Margin, spec, *, n: int = 41, theta: float = 0.0,
                 constraint: torch.Tensor | None = None, delta: float | None = None,
                 history: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The margin over the (x, y) plane at heading `theta` (latent-cbf-paper Fig. 2).

    Renders the robot at an n × n grid of the workspace (``Benchmark.workspace``,
    ``Benchmark.states_at``), encodes each state after a short history (`encode_states`) and
    evaluates the margin (with `constraint` (F,) and `delta` for a similarity margin). Returns
    x (n,), y (n,), values (n, n) indexed [ix, iy].
    """
    bench = benchmarks.get(spec)
    lo, hi = bench.workspace(spec)
    xs = np.linspace(lo, hi, n)
    ys = np.linspace(lo, hi, n)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    states = bench.states_at(spec, np.stack([gx.ravel(), gy.ravel()], -1), theta)  # (n², D)
    feats = encode_states(wm, spec, states, history=history)
    values = margin_values(margin, feats, constraint, delta=delta)
    return xs, ys, values.reshape(n, n)
