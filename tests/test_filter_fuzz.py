"""A fuzz test of the filters (issue 18): thousands of random and extreme inputs — image dtypes,
out-of-range and non-finite values, wrong shapes, empty proprio, huge and NaN nominals, chunks —
over the least-restrictive, sampled-CBF, model-based CBF and unfiltered rows of an untrained tiny
RSSM value run. Every valid input must give a finite action in [-1, 1]; every invalid one must
raise ValueError/TypeError and leave the filter's posterior where it was (no decision)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.filters import NoFilter
from latentshield.filters.evaluate import standard_filters
from latentshield.reach.run import networks
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.rssm.model import RSSMWorldModel

S, P, A = 16, 2, 1
CASES_PER_FILTER = 650
ROWS = ("lr", "cbf_a0.9", "cbf_mb_a0.9", "none")


# ---------------------------------------------------------------------- input generators
# Each returns (input, valid). A component is valid with probability 3/4, so about 4 in 10 calls
# are valid and decided, the rest refused. `exact`: only valid variants that keep the frame's
# content (a latent filter's first call must repeat the reset's observation).
P_VALID = 0.75


def pick(rng, options):
    return options[int(rng.integers(len(options)))]()


def images(rng, base, exact):
    """(image, valid) from a real frame `base` (S, S, 3) uint8."""
    if rng.random() < P_VALID:
        same = [lambda: base, lambda: base.astype(np.int64), lambda: base.astype(np.int16),
                lambda: base.astype(np.uint16), lambda: torch.from_numpy(base.copy()),
                lambda: base.tolist()]
        other = [lambda: np.zeros((S, S, 3), np.uint8),
                 lambda: np.full((S, S, 3), 255, np.int32),
                 lambda: rng.integers(0, 256, (S, S, 3)).astype(np.uint8)]
        return pick(rng, same if exact else same + other), True
    return pick(rng, [
        lambda: base.astype(np.float32) / 255,                       # the common mistake
        lambda: base.astype(np.float64),                             # floats in [0, 255]
        lambda: base.astype(np.float16),
        lambda: np.where(base > 100, 1000, base.astype(np.int64)),   # out of range
        lambda: np.where(base > 100, -5, base.astype(np.int64)),
        lambda: np.full((S, S, 3), np.nan, np.float32),
        lambda: np.full((S, S, 3), np.inf),
        lambda: base > 127,                                          # bool
        lambda: base[None],                                          # a batch
        lambda: base[..., :2],
        lambda: base[..., 0],
        lambda: np.zeros((0, 0, 3), np.uint8),
        lambda: np.zeros((S, S - 1, 3), np.uint8),                   # the world model's side
        lambda: torch.from_numpy(base.copy()).float(),
        lambda: np.full((S, S, 3), "x"),
        lambda: None,
    ]), False


def proprios(rng, base, exact):
    """(proprio, valid) around a real proprio `base` (P,)."""
    if rng.random() < P_VALID:
        same = [lambda: base, lambda: base.astype(np.float64),
                lambda: torch.from_numpy(base.copy()), lambda: list(map(float, base))]
        other = [lambda: np.array([1, 0]), lambda: rng.uniform(-1e3, 1e3, P)]
        return pick(rng, same if exact else same + other), True
    return pick(rng, [
        lambda: np.array([math.nan, 0.0]), lambda: np.array([0.0, math.inf]),
        lambda: np.array([-math.inf, math.nan]), lambda: np.array([1e39, 0.0]),
        lambda: np.zeros(0, np.float32), lambda: np.zeros(P + 1, np.float32),
        lambda: base[None], lambda: np.array([True, False]), lambda: np.array(["1", "0"]),
        lambda: None, lambda: np.float32(0.5), lambda: torch.tensor([math.nan, 0.0]),
    ]), False


def nominals(rng):
    """(nominal, valid): (A,) or chunks (H, A) in [-1, 1], or one of many invalid ones."""
    if rng.random() < P_VALID:
        h = int(rng.integers(1, 6))
        return pick(rng, [
            lambda: rng.uniform(-1, 1, A), lambda: rng.uniform(-1, 1, (h, A)),
            lambda: np.array([1.0]), lambda: np.array([-1.0]),
            lambda: np.array([rng.choice([-1, 0, 1])]),
            lambda: rng.uniform(-1, 1, A).astype(np.float32),
            lambda: torch.from_numpy(rng.uniform(-1, 1, (h, A))),
            lambda: [float(rng.uniform(-1, 1))], lambda: np.array([5e-324]),
        ]), True
    return pick(rng, [
        lambda: np.array([1e6]), lambda: np.array([-1e308]), lambda: np.array([1.0001]),
        lambda: np.array([math.nan]), lambda: np.array([math.inf]), lambda: np.array([-math.inf]),
        lambda: np.array([[0.5], [math.nan]]),          # NaN later in a chunk
        lambda: np.array([[0.5], [3.0]]),               # out of range later in a chunk
        lambda: np.zeros((0, A)), lambda: np.zeros(A + 1), lambda: np.float64(0.5),
        lambda: np.zeros((2, 2, A)), lambda: [True], lambda: "0.5", lambda: None,
    ]), False


# ---------------------------------------------------------------------- the fuzz test
@pytest.fixture(scope="module")
def rows():
    torch.manual_seed(0)
    wm = RSSMWorldModel(RSSMConfig.tiny(proprio_dim=P, action_dim=A)).eval()
    nets = networks(wm.feature_dim, A, 0, (16, 16)).eval()
    run = SimpleNamespace(world_model=wm, critic=nets["critic"], actor=nets["actor"],
                          constraint=None, path="tiny")
    out = standard_filters(run, ["lr", "cbf", "cbf_mb"], alphas=(0.9,), eps=0.0, chunk_size=16)
    # the unfiltered row, told the world model's sizes (without them any size passes)
    return {**out, "none": lambda: NoFilter(A, image_size=S, proprio_dim=P)}


def snapshot(filt):
    state = getattr(filt, "state", None)
    if state is None:
        return None
    return {k: v.clone() for k, v in state.items()}, getattr(filt, "_prev_action", None)


def same(a, b):
    if a is None or b is None:
        return a is None and b is None
    (sa, pa), (sb, pb) = a, b
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa) and (
        (pa is None and pb is None) or (pa is not None and pb is not None
                                        and torch.equal(pa, pb)))


@pytest.mark.parametrize("row", ROWS)
def test_fuzz_valid_inputs_give_finite_actions_and_invalid_ones_always_raise(rows, row):
    rng = np.random.default_rng(ROWS.index(row))
    env = benchmarks.make("dubins-gap", image_size=S)
    frames = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        for _ in range(3):
            frames.append(obs)
            obs, *_ = env.step(np.array([rng.uniform(-1, 1)]))
    filt = rows[row]()
    counts = {"valid": 0, "invalid": 0}
    first = None  # the frame of the last successful reset, until its first call
    started = False
    for case in range(CASES_PER_FILTER):
        is_reset = not started or rng.random() < 0.08
        exact = is_reset or first is not None
        base = first if first is not None and not is_reset \
            else frames[int(rng.integers(len(frames)))]
        image, image_ok = images(rng, base["image"], exact)
        proprio, proprio_ok = proprios(rng, base["proprio"], exact)
        obs = {"image": image, "proprio": proprio}
        nominal, nominal_ok = nominals(rng)
        ok = image_ok and proprio_ok and (is_reset or nominal_ok)
        before = snapshot(filt)
        if ok and is_reset:
            filt.reset(obs)
            first, started = base, True
        elif ok:
            action, info = filt(obs, nominal)
            assert isinstance(action, np.ndarray) and action.dtype == np.float32
            assert action.shape == (A,) and np.isfinite(action).all(), (case, action)
            assert np.all(np.abs(action) <= 1.0), (case, action)
            assert list(info.action) == action.tolist()
            first_nominal = np.asarray(nominal, np.float64).reshape(-1, A)[0]
            assert info.nominal == tuple(first_nominal.astype(np.float32).tolist())
            first = None
        else:
            with pytest.raises((ValueError, TypeError)):
                filt.reset(obs) if is_reset else filt(obs, nominal)
            assert same(snapshot(filt), before), (case, "a refused input moved the filter")
        counts["valid" if ok else "invalid"] += 1
    # both kinds are exercised in earnest; total inputs over the rows: 4 × 650 = 2,600 (no
    # wall-clock bound here: on a loaded machine one took 71 s, on an idle one well under 60)
    assert counts["valid"] >= 150 and counts["invalid"] >= 200, counts
