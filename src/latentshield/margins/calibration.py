"""Conformal calibration of the similarity threshold δ (anysafe-paper eq. 6), pure functions.

Class-conditioned split conformal prediction: only the *positive* calibration pairs (two states
that the user deems the same failure, e.g. positions within a radius) are used, with the
nonconformity score −sim(z̃, z̃′). δ is the ⌈(1 − α)(N + 1)⌉-th smallest of the N scores, and a
test pair is declared a failure when −sim ≤ δ. For a positive test pair exchangeable with the
calibration pairs this detects the failure with probability at least 1 − α (recall ≥ 1 − α).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def _as_1d(values: Any, what: str) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} must be finite")
    return arr


def conformal_rank(n: int, alpha: float) -> int:
    """k = ⌈(1 − α)(N + 1)⌉, the 1-based rank of the conformal quantile among N scores.

    Raises ValueError when k > N (N < (1 − α)/α): with so few scores no finite threshold has the
    guarantee, and the error says how many are needed.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if n < 1:
        raise ValueError("no calibration scores: conformal calibration needs at least one "
                         "(positive) calibration pair")
    # round() absorbs binary floating-point error, e.g. (1 − 0.1)·10 = 9.000000000000002.
    k = math.ceil(round((1.0 - alpha) * (n + 1), 9))
    if k > n:
        need = math.ceil(round((1.0 - alpha) / alpha, 9))
        raise ValueError(f"alpha = {alpha} is too small for {n} calibration scores: the "
                         f"⌈(1 − α)(N + 1)⌉ = {k}-th smallest does not exist; use at least "
                         f"{need} scores or a larger alpha")
    return k


def conformal_threshold(scores: Any, alpha: float) -> float:
    """Split-conformal threshold δ: the ⌈(1 − α)(N + 1)⌉-th smallest of N scores (N,).

    Guarantee: if the N calibration scores and a test score S are exchangeable, then
    P(S ≤ δ) ≥ 1 − α over the draw of calibration and test data; if the scores are almost surely
    distinct, also P(S ≤ δ) = ⌈(1 − α)(N + 1)⌉ / (N + 1) ≤ 1 − α + 1/(N + 1). α too small for N
    (⌈(1 − α)(N + 1)⌉ > N) raises ValueError, as does an empty or non-finite score list.
    """
    arr = _as_1d(scores, "scores")
    k = conformal_rank(arr.size, alpha)
    return float(np.partition(arr, k - 1)[k - 1])


def similarity_threshold(positive_similarities: Any, alpha: float) -> float:
    """δ for the similarity margin from the similarities (N,) of the positive calibration pairs.

    Nonconformity −sim, so δ = conformal_threshold(−sim, α) and a pair is a failure when
    −sim ≤ δ (`margins.projector`). Guarantee (class-conditional, anysafe eq. 6):
    P(−sim_test ≤ δ | y_test = 1) ≥ 1 − α for an exchangeable positive test pair.
    """
    sims = _as_1d(positive_similarities, "positive_similarities")
    if sims.size == 0:
        raise ValueError("no positive calibration pairs: nothing to calibrate δ on (is the "
                         "radius too small, or the calibration data too small?)")
    return conformal_threshold(-sims, alpha)


def detection_rates(similarities: Any, positive: Any, delta: float) -> dict[str, float | int]:
    """Recall, false-positive rate and precision of the rule "failure ⟺ −sim ≤ δ".

    similarities (M,), positive (M,) bool labels → {"recall", "fpr", "precision", "n_pos",
    "n_neg"} (a rate with no pairs to count is NaN).
    """
    sims = _as_1d(similarities, "similarities")
    pos = np.asarray(positive.cpu() if isinstance(positive, torch.Tensor) else positive,
                     dtype=bool)
    if pos.shape != sims.shape:
        raise ValueError(f"positive {pos.shape} must match similarities {sims.shape}")
    flagged = -sims <= delta
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    tp, fp = int((flagged & pos).sum()), int((flagged & ~pos).sum())
    nan = float("nan")
    return {
        "recall": tp / n_pos if n_pos else nan,
        "fpr": fp / n_neg if n_neg else nan,
        "precision": tp / (tp + fp) if tp + fp else nan,
        "n_pos": n_pos,
        "n_neg": n_neg,
    }


def pairs_within(positions: Any, groups: Any, radius: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs i < j of points from different groups, labelled by distance.

    positions (N, 2), groups (N,) (e.g. episode ids: pairs within one episode are left out, so
    near-in-time frames of the same trajectory do not pose as independent positives) →
    (i (M,), j (M,), positive (M,) = ‖p_i − p_j‖ < radius).
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    pos = np.asarray(positions, dtype=np.float64)
    grp = np.asarray(groups)
    if pos.ndim != 2 or pos.shape[1] != 2 or grp.shape != (pos.shape[0],):
        raise ValueError(f"positions must be (N, 2) and groups (N,), got {pos.shape} and "
                         f"{grp.shape}")
    i, j = np.triu_indices(pos.shape[0], k=1)
    keep = grp[i] != grp[j]
    i, j = i[keep], j[keep]
    dist = np.hypot(*(pos[i] - pos[j]).T)
    return i, j, dist < radius
