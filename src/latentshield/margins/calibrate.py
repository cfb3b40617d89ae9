"""Calibrating a failure projector's threshold δ on labelled held-out episodes (anysafe §V-A).

`calibrate_projector` encodes the held-out episodes with the world model and draws a pool of up
to 2 · `frames` of their frames. A pair of frames from *different* episodes is positive when
their positions lie within `radius` of each other (anysafe Table III uses radii 0.3 / 0.4 /
0.5 m). The calibration unit is the frame, not the pair: pairs that share frames are not
exchangeable, and a δ calibrated on them misses its promised recall. Each pool frame i with at
least one positive partner gets ONE score, the worst case over its positive pairs in the pool,

    S_i = max_{j : ep(j) ≠ ep(i), ‖p_i − p_j‖ < radius} −cos(Ẽ(z_i), Ẽ(z_j)),

so frame i, read as a constraint, is detected (S_i ≤ δ) iff every pool state within `radius`
of it is flagged as its failure (−sim ≤ δ). The scores are fixed before any split, so a random
split of the scored frames makes them exchangeable, and

    δ = S₍ₖ₎,  k = ⌈(1 − α)(N + 1)⌉  over all N scored frames (`calibration.split_conformal`)

is the δ returned for use. With `confidence` c (default 0.9) k is raised to the smallest rank
whose recall is ≥ 1 − α with probability ≥ c over the calibration draw (`conformal_rank`): the
plain rank promises 1 − α only on average, so a mean over splits falls below it about half of
the time.

Its promise, P(S_test ≤ δ) ≥ 1 − α, is checked on `splits` random half/half splits of the scored
frames: each split calibrates δ_s on one half and measures on the other the frame recall (mean
and 5th percentile over splits reported), and, over pairs of two test frames, the pair-level
recall, false-positive rate and precision (means over splits).

The guarantee is conditional on the pool: frames of one episode are correlated, so carrying it
to new episodes assumes the held-out episodes are representative. anysafe's §V-C writes the
label as 1{‖Δp‖² < ε}; its text and Table III treat ε as a distance in metres ("pairs within
ε = 0.5 m", minimum distances ≈ ε + 0.1). Here `radius` is a distance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

from latentshield.margins.calibration import SplitConformal, frame_scores, split_conformal
from latentshield.margins.encode import episode_features
from latentshield.margins.projector import SimilarityMargin

_BLOCK = 128  # rows of the (n, n) pair matrices held at once


def _pair_blocks(z: torch.Tensor, positions: np.ndarray, episode: np.ndarray, radius: float
                 ) -> Iterator[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Row blocks (lo, score (R, n) = −cos, positive (R, n), negative (R, n)) of all ordered
    pairs of the n frames; pairs within one episode are neither positive nor negative."""
    pos = torch.from_numpy(np.asarray(positions, dtype=np.float64))
    ep = torch.from_numpy(np.asarray(episode))
    for lo in range(0, z.shape[0], _BLOCK):
        hi = min(lo + _BLOCK, z.shape[0])
        score = -(z[lo:hi] @ z.T)
        other = ep[lo:hi, None] != ep[None, :]
        near = torch.cdist(pos[lo:hi], pos, compute_mode="donot_use_mm_for_euclid_dist") < radius
        yield lo, score, other & near, other & ~near


def _pair_counts(z: torch.Tensor, positions: np.ndarray, episode: np.ndarray, radius: float,
                 delta: float) -> np.ndarray:
    """[flagged positives, positives, flagged negatives, negatives] over the ordered pairs of
    the n frames, flagged meaning −cos ≤ δ."""
    out = np.zeros(4)
    for _, score, positive, negative in _pair_blocks(z, positions, episode, radius):
        flagged = score <= delta
        out += [int((flagged & positive).sum()), int(positive.sum()),
                int((flagged & negative).sum()), int(negative.sum())]
    return out


def _ratio(num: np.ndarray, den: np.ndarray) -> float:
    """Mean over splits of num / den, skipping splits with den = 0 (NaN if all are 0)."""
    ok = den > 0
    return float((num[ok] / den[ok]).mean()) if ok.any() else float("nan")


def calibrate_projector(wm, margin: SimilarityMargin, store, episodes, *, alpha: float,
                        radius: float, frames: int = 3000, splits: int = 20, seed: int = 0,
                        confidence: float | None = 0.9,
                        progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """δ with a per-frame recall guarantee for `margin` from the labelled `episodes` of `store`.

    Draws a pool of up to 2 · `frames` frames (so `frames` per half of a split), scores each
    frame with a positive partner once (module docstring) and returns

    * "delta": δ on all N scored frames (use this), "conformal_rank": its k among N,
      "confidence": c (None: the plain rank);
    * "unit": "frame", "splits", "n_frames" (pool), "n_units" (= N), "n_calibration_frames" /
      "n_test_frames" (units per half of a split);
    * "recall" = "recall_mean", "recall_p5": mean and 5th percentile over the splits of the
      held-out frame recall (fraction of test frames whose every positive pair is flagged);
      "split_recalls"; "recall_bound" = [1 − α, 1 − α + 1/(n + 1)], n = "n_calibration_frames";
    * "pair_recall", "fpr", "precision": means over the splits of the pair-level rates over
      pairs of two test frames at that split's δ_s; "n_test_pos", "n_test_neg": mean numbers of
      such positive / negative pairs; "delta_splits_mean": the mean of the δ_s;
    * "n_pairs", "n_calibration_negatives": positive / negative pairs in the pool;
      "alpha", "radius", "n_episodes".

    Deterministic in `seed`. Raises ValueError for α outside (0, 1), radius ≤ 0, splits < 1,
    fewer than two episodes, no positive pair, or α too small for the calibration half.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    if isinstance(splits, bool) or not isinstance(splits, int) or splits < 1:
        raise ValueError(f"splits must be an integer ≥ 1, got {splits!r}")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    episodes = np.sort(np.asarray(episodes, dtype=np.int64))
    if np.unique(episodes).size < 2:
        raise ValueError("calibration needs at least two held-out episodes (positive pairs "
                         "are pairs of frames from different episodes)")
    frame_seed, split_seed = np.random.SeedSequence(seed).spawn(2)
    data = episode_features(wm, store, episodes, progress=progress)
    rng = np.random.default_rng(frame_seed)
    rows = np.sort(rng.choice(len(data), size=min(len(data), 2 * frames), replace=False))
    positions, episode = data.positions[rows], data.episode[rows]
    with torch.no_grad():  # unit projector embeddings (n, D), float64 CPU
        z = margin.projector(data.features[torch.from_numpy(rows)].to(margin.device))
        z = torch.nn.functional.normalize(z, dim=-1, eps=1e-8).cpu().double()

    scores = np.empty(rows.size)
    n_pos = n_neg = 0
    for lo, score, positive, negative in _pair_blocks(z, positions, episode, radius):
        scores[lo: lo + score.shape[0]] = frame_scores(score, positive)
        n_pos += int(positive.sum())
        n_neg += int(negative.sum())
    units = np.flatnonzero(~np.isnan(scores))
    if units.size == 0:
        raise ValueError(f"no positive calibration pairs: no two frames of different episodes "
                         f"lie within radius {radius} among {rows.size} frames of "
                         f"{episodes.size} episodes; use more data or a larger radius")
    sc: SplitConformal = split_conformal(scores[units], alpha, splits=splits,
                                         seed=int(split_seed.generate_state(1)[0]),
                                         confidence=confidence)
    counts = np.stack([  # (S, 4) over the pairs of two test frames of each split
        _pair_counts(z[torch.from_numpy(test)], positions[test], episode[test], radius, d)
        for test, d in zip((units[~cal] for cal in sc.calibration), sc.deltas, strict=True)])
    tp, n_pos_test, fp, n_neg_test = counts.T
    return {
        "confidence": confidence,
        "delta": sc.delta,
        "alpha": float(alpha),
        "radius": float(radius),
        "unit": "frame",
        "splits": sc.splits,
        "conformal_rank": sc.rank,
        "recall_bound": sc.recall_bound,
        "recall": sc.recall_mean,
        "recall_mean": sc.recall_mean,
        "recall_p5": sc.recall_p5,
        "split_recalls": sc.recalls.tolist(),
        "delta_splits_mean": float(sc.deltas.mean()),
        "pair_recall": _ratio(tp, n_pos_test),
        "fpr": _ratio(fp, n_neg_test),
        "precision": _ratio(tp, tp + fp),
        "n_test_pos": int(round(n_pos_test.mean() / 2)),  # ordered → unordered pairs
        "n_test_neg": int(round(n_neg_test.mean() / 2)),
        "n_pairs": n_pos // 2,
        "n_calibration_negatives": n_neg // 2,
        "n_frames": int(rows.size),
        "n_units": int(units.size),
        "n_calibration_frames": sc.n_calibration,
        "n_test_frames": sc.n_test,
        "n_episodes": int(episodes.size),
    }
