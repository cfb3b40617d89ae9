"""Split-conformal calibration over exchangeable units (frames), worked by hand."""

import numpy as np
import pytest
import torch

from latentshield.margins.calibration import (
    conformal_rank,
    conformal_threshold,
    frame_scores,
    split_conformal,
)


def test_finite_sample_quantile_by_hand():
    scores = [7.0, 2.0, 9.0, 4.0, 1.0, 8.0, 3.0, 6.0, 5.0]  # N = 9, sorted 1 … 9
    # δ = the k-th smallest, k = ⌈(1 − α)(N + 1)⌉: the empirical quantile of level k/N.
    # α = 0.2: k = ⌈0.8 · 10⌉ = 8. α = 0.25: k = ⌈0.75 · 10⌉ = 8, where the uncorrected
    # 0.75-quantile would be the ⌈0.75 · 9⌉ = 7th smallest.
    assert split_conformal(scores, 0.2).delta == 8.0
    assert split_conformal(scores, 0.25).delta == 8.0
    assert split_conformal(scores, 0.25).rank == 8
    assert conformal_threshold(scores, 0.1) == 9.0  # ⌈0.9 · 10⌉ = 9 = N (no split: 4 too few)
    # a split of N = 4 at α = 0.5: calibration half n = 2, k = ⌈0.5 · 3⌉ = 2 → δ_s = the larger
    # calibration score; δ on all four: k = ⌈0.5 · 5⌉ = 3 → 3
    r = split_conformal([4.0, 1.0, 3.0, 2.0], 0.5, splits=6, seed=1)
    assert r.delta == 3.0 and r.n_calibration == 2 and r.n_test == 2
    arr = np.array([4.0, 1.0, 3.0, 2.0])
    for cal, delta, recall in zip(r.calibration, r.deltas, r.recalls, strict=True):
        assert cal.sum() == 2 and delta == arr[cal].max()
        assert recall == np.mean(arr[~cal] <= delta)
    assert r.recall_mean == pytest.approx(r.recalls.mean())
    assert r.recall_p5 == pytest.approx(np.percentile(r.recalls, 5))
    assert r.recall_bound == pytest.approx([0.5, 0.5 + 1 / 3])


def test_one_score_per_frame():
    # three frames against four: the worst (largest) −cos over each frame's positive pairs
    scores = np.array([[-0.9, -0.5, -0.7, 0.2],
                       [-0.1, -0.2, -0.3, -0.4],
                       [0.3, -0.6, 0.9, -0.8]])
    positive = np.array([[True, True, True, False],
                         [False, False, False, False],
                         [False, True, False, False]])
    got = frame_scores(torch.from_numpy(scores), torch.from_numpy(positive))
    np.testing.assert_array_equal(np.isnan(got), [False, True, False])
    assert got[0] == -0.5 and got[2] == -0.6  # frame 0 in three pairs: one score
    # a hub frame in 50 positive pairs (with 50 leaves) is one unit among 51, not 50 of 100
    n = 51
    sc = np.zeros((n, n))
    pos = np.zeros((n, n), dtype=bool)
    pos[0, 1:] = pos[1:, 0] = True
    sc[0, 1:] = sc[1:, 0] = np.linspace(-1, 0, n - 1)
    per_frame = frame_scores(sc, pos)
    assert per_frame.shape == (n,) and not np.isnan(per_frame).any()
    assert per_frame[0] == 0.0  # the hub's worst pair
    np.testing.assert_array_equal(per_frame[1:], np.linspace(-1, 0, n - 1))
    assert split_conformal(per_frame, 0.1).calibration.shape == (20, n)
    with pytest.raises(ValueError, match="same shape"):
        frame_scores(sc, pos[:2])


def test_iid_scores_keep_the_promise_over_splits():
    """Exchangeable units: the mean held-out recall over 20 splits is ≥ 1 − α (up to noise)."""
    alpha = 0.05
    scores = np.random.default_rng(0).standard_normal(2000)
    r = split_conformal(scores, alpha, splits=20, seed=3)
    assert r.splits == 20 and r.n_calibration == 1000 and r.n_test == 1000
    low, high = r.recall_bound  # [0.95, 0.95 + 1/1001]
    assert low - 0.01 <= r.recall_mean <= high + 0.01
    assert r.recall_p5 <= r.recall_mean and r.recall_p5 >= low - 0.03
    assert r.delta == conformal_threshold(scores, alpha)
    k = conformal_rank(1000, alpha)  # ⌈0.95 · 1001⌉ = 951
    assert k == 951
    for cal, delta in zip(r.calibration, r.deltas, strict=True):
        assert delta == np.sort(scores[cal])[k - 1]


def test_split_conformal_is_deterministic_under_the_seed():
    scores = np.random.default_rng(1).standard_normal(300)
    a = split_conformal(scores, 0.1, splits=5, seed=7)
    b = split_conformal(scores, 0.1, splits=5, seed=7)
    c = split_conformal(scores, 0.1, splits=5, seed=8)
    np.testing.assert_array_equal(a.calibration, b.calibration)
    np.testing.assert_array_equal(a.recalls, b.recalls)
    np.testing.assert_array_equal(a.deltas, b.deltas)
    assert a.delta == b.delta == c.delta  # δ on all scores does not depend on the splits
    assert not np.array_equal(a.calibration, c.calibration)


def test_bad_input_raises_clear_errors():
    scores = np.arange(100.0)
    for alpha in (0.0, 1.0, -0.1, 1.5, True, "0.1"):
        with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\)"):
            split_conformal(scores, alpha)
    for splits in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="splits must be an integer ≥ 1"):
            split_conformal(scores, 0.1, splits=splits)
    for few in ([], [1.0]):
        with pytest.raises(ValueError, match="too few calibration units.*at least 2"):
            split_conformal(few, 0.1)
    with pytest.raises(ValueError, match="too small for 50 calibration scores"):
        split_conformal(scores, 0.01)  # n = 50 per half: ⌈0.99 · 51⌉ = 51 > 50
    with pytest.raises(ValueError, match="calibration_fraction"):
        split_conformal(scores, 0.1, calibration_fraction=1.0)
    with pytest.raises(ValueError, match="finite"):
        split_conformal([1.0, float("nan"), 2.0], 0.1)


def test_confidence_rank_by_hand():
    # n = 100, α = 0.05: the plain rank is ⌈0.95 · 101⌉ = 96. With confidence 0.9 it is the
    # smallest k with P(Bin(100, 0.95) ≥ k) ≤ 0.1: P(≥ 99) = 0.0371, P(≥ 98) = 0.1183.
    from latentshield.margins.calibration import binomial_upper_tail, conformal_rank

    assert conformal_rank(100, 0.05) == 96
    assert binomial_upper_tail(100, 0.95, 99) == pytest.approx(0.03708, abs=1e-4)
    assert binomial_upper_tail(100, 0.95, 98) == pytest.approx(0.11826, abs=1e-4)
    assert conformal_rank(100, 0.05, confidence=0.9) == 99
    assert binomial_upper_tail(10, 0.5, 0) == 1.0 and binomial_upper_tail(10, 0.5, 11) == 0.0
    with pytest.raises(ValueError, match="confidence"):
        conformal_rank(100, 0.05, confidence=1.0)
    with pytest.raises(ValueError, match="too small"):
        conformal_rank(100, 0.05, confidence=0.99999)


def test_confidence_keeps_the_promise_per_split():
    # i.i.d. scores: with confidence 0.9 about 90 % of the splits reach 1 − α or more, and the
    # mean is above 1 − α by a margin (the plain rank's mean sits at 1 − α).
    from latentshield.margins.calibration import split_conformal

    scores = np.random.default_rng(3).normal(size=4000)
    plain = split_conformal(scores, 0.05, splits=40, seed=1)
    sure = split_conformal(scores, 0.05, splits=40, seed=1, confidence=0.9)
    assert sure.rank > plain.rank and sure.delta >= plain.delta
    assert sure.recall_mean > plain.recall_mean
    assert (sure.recalls >= 0.95).mean() >= 0.75
