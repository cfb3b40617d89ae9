"""Conformal calibration of the similarity threshold δ (anysafe-paper eq. 6), pure functions.

Class-conditioned split conformal prediction: only *positive* units (states the user deems in
failure, e.g. within a radius of a constraint) are scored, with a nonconformity score S that is
small when the failure is detected. With N calibration scores S₁ … S_N,

    k = ⌈(1 − α)(N + 1)⌉,   δ = S₍ₖ₎ (the k-th smallest),

i.e. the empirical quantile of level ⌈(N + 1)(1 − α)⌉ / N (the finite-sample correction), and a
test unit is declared detected when S ≤ δ. If the test score and the N calibration scores are
exchangeable, P(S_test ≤ δ) ≥ 1 − α (recall ≥ 1 − α), and ≤ 1 − α + 1/(N + 1) for distinct
scores.

Exchangeability is a property of the *units*, not of the scores' formula. Pairs of frames that
share frames are not exchangeable under a split of the frames, so the units here are frames:
`frame_scores` gives every frame ONE score, the worst case over its positive pairs,

    S_i = max_{j ∈ P(i)} −cos(z̃_i, z̃_j),   P(i) = the positive partners of frame i,

(a frame is detected iff *all* its positive pairs are flagged, −sim ≤ δ), computed once on the
whole pool of frames so that it does not depend on the split. A uniformly random split of the
scored frames then makes the calibration and test scores exchangeable (conditional on the pool),
and `split_conformal` measures the held-out recall over many such splits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from latentshield.margins.metrics import _np


def _as_1d(values: Any, what: str) -> np.ndarray:
    arr = _np(values, np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} must be finite")
    return arr


def binomial_upper_tail(n: int, p: float, k: int) -> float:
    """P(Binomial(n, p) ≥ k), summed in log space (exact for the sizes used here)."""
    if k <= 0:
        return 1.0
    if k > n:
        return 0.0
    i = np.arange(k, n + 1, dtype=np.float64)
    log_pmf = (math.lgamma(n + 1) - np.array([math.lgamma(v + 1) for v in i])
               - np.array([math.lgamma(n - v + 1) for v in i])
               + i * math.log(p) + (n - i) * math.log1p(-p))
    top = log_pmf.max()
    return float(min(1.0, math.exp(top) * np.exp(log_pmf - top).sum()))


def conformal_rank(n: int, alpha: float, confidence: float | None = None) -> int:
    """The 1-based rank k of the conformal quantile among N scores.

    ``confidence`` None: k = ⌈(1 − α)(N + 1)⌉, recall ≥ 1 − α *in expectation* over the
    calibration draw. ``confidence`` c ∈ (0, 1): the smallest k whose recall is ≥ 1 − α with
    probability ≥ c over the calibration draw (training-conditional, Vovk 2012): for distinct
    exchangeable scores the recall of the k-th smallest is Beta(k, N + 1 − k), and
    P(Beta(k, N + 1 − k) < 1 − α) = P(Binomial(N, 1 − α) ≥ k) ≤ 1 − c.

    Raises ValueError when k > N (too few scores for α and the confidence): no finite threshold
    has the guarantee, and the error says how many scores are needed for α alone.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if confidence is not None and (isinstance(confidence, bool) or not isinstance(
            confidence, int | float) or not 0 < confidence < 1):
        raise ValueError(f"confidence must be None or in (0, 1), got {confidence!r}")
    if n < 1:
        raise ValueError("no calibration scores: conformal calibration needs at least one "
                         "(positive) calibration pair")
    # round() absorbs binary floating-point error, e.g. (1 − 0.1)·10 = 9.000000000000002.
    k = math.ceil(round((1.0 - alpha) * (n + 1), 9))
    if confidence is not None and k <= n:
        while k <= n and binomial_upper_tail(n, 1.0 - alpha, k) > 1.0 - confidence:
            k += 1
    if k > n:
        need = math.ceil(round((1.0 - alpha) / alpha, 9))
        raise ValueError(f"alpha = {alpha} is too small for {n} calibration scores: the "
                         f"⌈(1 − α)(N + 1)⌉ = {k}-th smallest does not exist; use at least "
                         f"{need} scores or a larger alpha")
    return k


def conformal_threshold(scores: Any, alpha: float, confidence: float | None = None) -> float:
    """Split-conformal threshold δ: the ⌈(1 − α)(N + 1)⌉-th smallest of N scores (N,).

    Guarantee: if the N calibration scores and a test score S are exchangeable, then
    P(S ≤ δ) ≥ 1 − α over the draw of calibration and test data; if the scores are almost surely
    distinct, also P(S ≤ δ) = ⌈(1 − α)(N + 1)⌉ / (N + 1) ≤ 1 − α + 1/(N + 1). α too small for N
    (⌈(1 − α)(N + 1)⌉ > N) raises ValueError, as does an empty or non-finite score list.
    """
    arr = _as_1d(scores, "scores")
    k = conformal_rank(arr.size, alpha, confidence)
    return float(np.partition(arr, k - 1)[k - 1])


def similarity_threshold(positive_similarities: Any, alpha: float) -> float:
    """δ for the similarity margin from the similarities (N,) of the positive calibration pairs.

    Nonconformity −sim, so δ = conformal_threshold(−sim, α) and a pair is a failure when
    −sim ≤ δ (`margins.projector`). Guarantee (class-conditional, anysafe eq. 6):
    P(−sim_test ≤ δ | y_test = 1) ≥ 1 − α for a positive test unit exchangeable with the N
    calibration ones (pairs that share frames are not: see the module docstring).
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
    pos = _np(positive, bool)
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


def frame_scores(scores: Any, positive: Any) -> np.ndarray:
    """One nonconformity score per frame: the worst case over the frame's positive pairs.

    scores (R, N) pair scores, e.g. −cos(z̃_i, z̃_j) of row frame i and column frame j;
    positive (R, N) bool, True where (i, j) is a positive pair → (R,) with
    S_i = max_{j : positive[i, j]} scores[i, j], NaN for a frame with no positive pair (it has
    no failure to detect and is no calibration unit). A frame in many pairs still gets one score.
    """
    sc = np.asarray(scores.cpu() if isinstance(scores, torch.Tensor) else scores,
                    dtype=np.float64)
    pos = _np(positive, bool)
    if sc.ndim != 2 or pos.shape != sc.shape:
        raise ValueError(f"scores must be (R, N) and positive of the same shape, got {sc.shape} "
                         f"and {pos.shape}")
    if not np.isfinite(sc[pos]).all():
        raise ValueError("scores of positive pairs must be finite")
    worst = np.where(pos, sc, -np.inf).max(axis=1, initial=-np.inf)
    return np.where(np.isfinite(worst), worst, np.nan)


@dataclass(frozen=True)
class SplitConformal:
    """Split-conformal δ and its held-out recall over S random calibration/test splits.

    delta: δ on all N scores (the threshold to use); rank: its k = ⌈(1 − α)(N + 1)⌉;
    deltas (S,): each split's δ on its n_calibration scores; recalls (S,): the fraction of that
    split's N − n_calibration test scores ≤ its δ; calibration (S, N) bool: the split masks.
    """

    alpha: float
    delta: float
    rank: int
    deltas: np.ndarray
    recalls: np.ndarray
    calibration: np.ndarray
    n_calibration: int

    @property
    def splits(self) -> int:
        return int(self.recalls.size)

    @property
    def n_test(self) -> int:
        return int(self.calibration.shape[1]) - self.n_calibration

    @property
    def recall_mean(self) -> float:
        return float(self.recalls.mean())

    @property
    def recall_p5(self) -> float:
        """5th percentile (linear interpolation) of the held-out recalls."""
        return float(np.percentile(self.recalls, 5))

    @property
    def recall_bound(self) -> list[float]:
        """[1 − α, 1 − α + 1/(n + 1)]: the expected held-out recall of one split (n its
        calibration size; the upper end holds for distinct scores)."""
        return [1.0 - self.alpha, 1.0 - self.alpha + 1.0 / (self.n_calibration + 1)]


def split_conformal(scores: Any, alpha: float, *, splits: int = 20, seed: int = 0,
                    calibration_fraction: float = 0.5,
                    confidence: float | None = None) -> SplitConformal:
    """δ on all scores (N,) and the held-out recall of split conformal over `splits` splits.

    Each split draws a uniformly random ⌊N · calibration_fraction⌋ of the scores (one per unit,
    e.g. `frame_scores`) for calibration, takes δ_s = `conformal_threshold` of them and reports
    the fraction of the other scores ≤ δ_s. For exchangeable units the mean over splits is
    ≥ 1 − α in expectation; with `confidence` c (`conformal_rank`) each split's recall is
    ≥ 1 − α with probability ≥ c. The returned δ uses all N scores (the most data, the same
    guarantee for a new exchangeable unit). Deterministic in `seed`. Raises ValueError for α
    outside (0, 1), splits < 1, fewer than two scores, an empty half, or α too small for the
    calibration size.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if isinstance(splits, bool) or not isinstance(splits, int | np.integer) or splits < 1:
        raise ValueError(f"splits must be an integer ≥ 1, got {splits!r}")
    if not 0 < calibration_fraction < 1:
        raise ValueError(f"calibration_fraction must be in (0, 1), got {calibration_fraction!r}")
    arr = _as_1d(scores, "scores")
    n = arr.size
    n_cal = int(math.floor(n * calibration_fraction))
    if n < 2 or n_cal < 1 or n_cal >= n:
        raise ValueError(f"too few calibration units: {n} scores leave no calibration or no "
                         f"test unit at calibration_fraction {calibration_fraction}; split "
                         f"conformal needs at least 2 (one to calibrate on, one to test)")
    # α too small for one split's calibration half → ValueError
    conformal_rank(n_cal, alpha, confidence)
    rank = conformal_rank(n, alpha, confidence)
    delta = float(np.partition(arr, rank - 1)[rank - 1])
    rng = np.random.default_rng(seed)
    masks = np.zeros((splits, n), dtype=bool)
    deltas, recalls = np.empty(splits), np.empty(splits)
    for s in range(splits):
        cal = rng.permutation(n)[:n_cal]
        masks[s, cal] = True
        deltas[s] = conformal_threshold(arr[cal], alpha, confidence)
        recalls[s] = float((arr[~masks[s]] <= deltas[s]).mean())
    return SplitConformal(alpha=float(alpha), delta=delta, rank=rank, deltas=deltas,
                          recalls=recalls, calibration=masks, n_calibration=n_cal)
