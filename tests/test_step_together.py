"""`filters.latent.step_together`: one batched posterior step for the filters of lockstep
episodes, equal to each filter stepping alone up to float rounding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentshield.filters import LeastRestrictiveFilter, NoFilter, SampledCBFFilter
from latentshield.filters.latent import step_together
from latentshield.reach.ddpg import Actor, Critic
from latentshield.worldmodels.rssm import RSSMConfig, RSSMWorldModel

SIZE = 16


def _parts():
    torch.manual_seed(0)
    wm = RSSMWorldModel(RSSMConfig.tiny(image_size=SIZE)).eval()
    f = wm.features(wm.initial(1)).shape[-1]
    return wm, Critic(f, 1, hidden=(16, 16)).eval(), Actor(f, 1, hidden=(16, 16)).eval()


def _obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"image": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
            "proprio": rng.standard_normal(2).astype(np.float32)}


def _run(filters, n_steps: int, seed: int, together: bool):
    """Each filter its own observation sequence (seeded by its index); → the posteriors and
    FilterInfos after every step."""
    rngs = [np.random.default_rng(seed + i) for i in range(len(filters))]
    obs = [_obs(r) for r in rngs]
    for filt, o in zip(filters, obs, strict=True):
        filt.reset(o)
    states, infos = [], []
    for t in range(n_steps):
        if t:
            obs = [_obs(r) for r in rngs]
        if together:
            prepared = step_together(filters, obs)
            latent = sum(not isinstance(f, NoFilter) for f in filters)
            assert prepared == (0 if t == 0 else latent)  # the first call does not step
        step = [f(o, np.array([0.3 * np.sin(t + i)], np.float32))[1]
                for i, (f, o) in enumerate(zip(filters, obs, strict=True))]
        infos.append(step)
        states.append([None if isinstance(f, NoFilter) else f.state for f in filters])
    return states, infos


def test_filters_stepped_together_decide_as_they_would_alone():
    wm, critic, actor = _parts()

    def make():
        return [SampledCBFFilter(wm, critic, actor, eps=0.0, alpha=0.7),
                LeastRestrictiveFilter(wm, critic, actor, eps=0.0), NoFilter(1),
                SampledCBFFilter(wm, critic, actor, eps=0.1, alpha=0.85)]

    alone_states, alone_infos = _run(make(), 6, seed=3, together=False)
    joint_states, joint_infos = _run(make(), 6, seed=3, together=True)
    for sa, sj in zip(alone_states, joint_states, strict=True):
        for a, j in zip(sa, sj, strict=True):
            if a is None:
                continue
            for key in a:
                torch.testing.assert_close(j[key], a[key], atol=1e-5, rtol=1e-5)
    for ia, ij in zip(alone_infos, joint_infos, strict=True):
        for a, j in zip(ia, ij, strict=True):
            assert a.filter == j.filter
            np.testing.assert_allclose(j.action, a.action, atol=1e-5)
            if a.value is not None:
                assert j.value == pytest.approx(a.value, abs=1e-5)


def test_a_prepared_filter_given_another_observation_steps_alone():
    wm, critic, actor = _parts()
    rng = np.random.default_rng(0)
    o0, o1, other = _obs(rng), _obs(rng), _obs(rng)
    pair = [LeastRestrictiveFilter(wm, critic, actor, eps=0.0) for _ in range(2)]
    ref = LeastRestrictiveFilter(wm, critic, actor, eps=0.0)
    for f in (*pair, ref):
        f.reset(o0)
        f(o0, np.zeros(1, np.float32))
    assert step_together(pair, [o1, o1]) == 2
    pair[0](other, np.zeros(1, np.float32))  # not the observation it was prepared with
    ref(other, np.zeros(1, np.float32))
    for key in ref.state:
        torch.testing.assert_close(pair[0].state[key], ref.state[key], atol=0, rtol=0)


def test_step_together_leaves_lone_and_unstarted_filters_alone():
    wm, critic, actor = _parts()
    rng = np.random.default_rng(1)
    o = _obs(rng)
    lone = LeastRestrictiveFilter(wm, critic, actor, eps=0.0)
    assert step_together([lone], [o]) == 0  # never reset
    lone.reset(o)
    lone(o, np.zeros(1, np.float32))
    assert step_together([lone, NoFilter(1)], [o, o]) == 0  # one world model, one filter
    with pytest.raises(ValueError, match="one observation per filter"):
        step_together([lone], [o, o])
    with pytest.raises(ValueError, match="image"):
        other = LeastRestrictiveFilter(wm, critic, actor, eps=0.0)
        other.reset(o)
        other(o, np.zeros(1, np.float32))
        step_together([lone, other], [o, {"image": o["image"][:4], "proprio": o["proprio"]}])
