"""Calibrating a failure projector's threshold δ on labelled held-out episodes (anysafe §V-A).

`calibrate_projector` encodes held-out episodes with the world model, splits them (by episode)
into a calibration half and a test half, and draws up to `frames` frames from each. A pair of
frames from *different* episodes is positive when their positions lie within `radius` of each
other (anysafe Table III uses radii 0.3 / 0.4 / 0.5 m). δ is the conformal threshold of the
positive calibration pairs' scores −sim (`calibration.similarity_threshold`), so a positive test
pair is flagged (−sim ≤ δ) with probability at least 1 − α; the test half reports the recall and
the false-positive rate actually reached.

anysafe's §V-C writes the label as 1{‖Δp‖² < ε}; its text and Table III treat ε as a distance
in metres ("pairs within ε = 0.5 m", minimum distances ≈ ε + 0.1). Here `radius` is a distance.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from latentshield.margins.calibration import (
    conformal_rank,
    detection_rates,
    pairs_within,
    similarity_threshold,
)
from latentshield.margins.encode import FeatureSet, episode_features
from latentshield.margins.projector import SimilarityMargin


@torch.no_grad()
def _pair_similarities(margin: SimilarityMargin, data: FeatureSet, rows: np.ndarray,
                       radius: float) -> tuple[np.ndarray, np.ndarray]:
    """cos similarities and positive labels of all cross-episode pairs among `rows`."""
    z = margin.projector(data.features[torch.from_numpy(rows)].to(margin.device))
    z = torch.nn.functional.normalize(z, dim=-1, eps=1e-8).cpu().double()
    i, j, positive = pairs_within(data.positions[rows], data.episode[rows], radius)
    gram = (z @ z.T).numpy()  # (n, n) cosines; cheaper than gathering (M, D) pairs
    sims = gram[i, j]
    return sims, positive


def _frames(n: int, frames: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, size=min(n, frames), replace=False))


def calibrate_projector(wm, margin: SimilarityMargin, store, episodes, *, alpha: float,
                        radius: float, frames: int = 3000, seed: int = 0,
                        progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """δ with a recall guarantee for `margin` from the labelled `episodes` of `store`.

    Returns {"delta", "alpha", "radius", "n_pairs" (positive calibration pairs), "recall",
    "fpr", "precision" (on the test half), "n_test_pos", "n_test_neg", "recall_bound" = [1 − α,
    1 − α + 1/(N + 1)], ...}. Raises ValueError when there are no positive calibration pairs or
    α is too small for their number.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    episodes = np.asarray(episodes, dtype=np.int64)
    if episodes.size < 2:
        raise ValueError("calibration needs at least two held-out episodes (one to calibrate "
                         "on, one to test)")
    rng = np.random.default_rng(seed)
    order = rng.permutation(episodes)
    half = order.size // 2
    cal_eps, test_eps = np.sort(order[:half]), np.sort(order[half:])
    data = episode_features(wm, store, np.concatenate([cal_eps, test_eps]), progress=progress)
    in_cal = np.isin(data.episode, cal_eps)
    cal_rows = np.flatnonzero(in_cal)
    test_rows = np.flatnonzero(~in_cal)
    cal_rows = cal_rows[_frames(cal_rows.size, frames, rng)]
    test_rows = test_rows[_frames(test_rows.size, frames, rng)]

    sims, positive = _pair_similarities(margin, data, cal_rows, radius)
    pos_sims = sims[positive]
    if pos_sims.size == 0:
        raise ValueError(f"no positive calibration pairs: no two frames of different episodes "
                         f"lie within radius {radius} among {cal_rows.size} frames of "
                         f"{cal_eps.size} episodes; use more data or a larger radius")
    delta = similarity_threshold(pos_sims, alpha)
    n = int(pos_sims.size)
    k = conformal_rank(n, alpha)
    test_sims, test_pos = _pair_similarities(margin, data, test_rows, radius)
    rates = detection_rates(test_sims, test_pos, delta)
    return {
        "delta": float(delta),
        "alpha": float(alpha),
        "radius": float(radius),
        "n_pairs": n,
        "n_calibration_negatives": int((~positive).sum()),
        "conformal_rank": k,
        "recall_bound": [1.0 - alpha, 1.0 - alpha + 1.0 / (n + 1)],
        "recall": rates["recall"],
        "fpr": rates["fpr"],
        "precision": rates["precision"],
        "n_test_pos": rates["n_pos"],
        "n_test_neg": rates["n_neg"],
        "n_calibration_frames": int(cal_rows.size),
        "n_test_frames": int(test_rows.size),
        "calibration_episodes": int(cal_eps.size),
        "test_episodes": int(test_eps.size),
    }
