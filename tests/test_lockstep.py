"""Episodes stepped together (`latentshield.data.lockstep`): a diffusion policy's batched chunks
use each episode's own noise, and collecting or filtering in lockstep gives the episodes of
one-at-a-time runs up to float rounding; policies that cannot batch are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.data import EpisodeStore, collect
from latentshield.data.lockstep import batch_of
from latentshield.demo.config import DemoConfig
from latentshield.demo.stages.data import batch_key, filter_batch, filter_batch_key
from latentshield.demo.stages.training import wm_eval_settings, wm_stage_key
from latentshield.filters.evaluate import evaluate_filters
from latentshield.filters.passthrough import NoFilter
from latentshield.policies.diffusion import (
    DiffusionPolicy,
    DiffusionPolicyConfig,
    DiffusionPolicyModel,
)

SIZE = 16


def tiny_model(**overrides) -> DiffusionPolicyModel:
    torch.manual_seed(0)
    return DiffusionPolicyModel(DiffusionPolicyConfig.tiny(**overrides)).eval()


@pytest.mark.parametrize("overrides", [{}, {"ddim_eta": 1.0},
                                       {"ddim_eta": 1.0, "inference_steps": 20}])
def test_a_batch_draws_each_rows_noise_from_its_own_generator(overrides):
    # DDIM η = 0 (initial noise only), DDIM η = 1 (noise every step) and DDPM (all levels)
    model = tiny_model(**overrides)
    torch.manual_seed(1)
    images = torch.randint(0, 256, (3, 2, SIZE, SIZE, 3), dtype=torch.uint8)
    proprio = torch.rand(3, 2, 2)
    gens = [torch.Generator().manual_seed(s) for s in (5, 6, 7)]
    together = model.sample(images, proprio, generator=gens)
    for b, seed in enumerate((5, 6, 7)):
        alone = model.sample(images[b:b + 1], proprio[b:b + 1],
                             generator=torch.Generator().manual_seed(seed))
        torch.testing.assert_close(together[b], alone[0], atol=1e-5, rtol=0)
    # the rows differ: a second row is not the first one's noise again
    assert (together[0] - together[1]).abs().max() > 1e-2
    with pytest.raises(ValueError, match="one generator per batch row"):
        model.sample(images, proprio, generator=gens[:2])


def test_collect_in_lockstep_gives_the_one_at_a_time_episodes(tmp_path):
    policy = DiffusionPolicy(tiny_model(), name="tiny-diffusion")
    kwargs = dict(episodes=4, seed=3, max_steps=20, env_overrides={"image_size": SIZE})
    collect("dubins-gap", policy, out=tmp_path / "one", **kwargs)
    collect("dubins-gap", policy, out=tmp_path / "three", batch=3, **kwargs)  # blocks 3 + 1
    with EpisodeStore.open(tmp_path / "one") as a, EpisodeStore.open(tmp_path / "three") as b:
        assert len(a) == len(b) == 4
        np.testing.assert_array_equal(a.lengths, b.lengths)
        for i in range(4):
            ea, eb = a.episode(i, ["action", "state"]), b.episode(i, ["action", "state"])
            np.testing.assert_allclose(ea["action"], eb["action"], atol=1e-4)
            np.testing.assert_allclose(ea["state"], eb["state"], atol=1e-4)
            ma, mb = a.metadata(i), b.metadata(i)
            assert (ma["termination"], ma["episode_index"], ma["env_seed"]) == \
                (mb["termination"], mb["episode_index"], mb["env_seed"])


def test_a_policy_that_cannot_batch_is_refused_before_collecting(tmp_path):
    with pytest.raises(ValueError, match="batch of 1"):
        collect("dubins-gap", "random", episodes=2, out=tmp_path / "x", batch=2)
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="batch"):
        collect("dubins-gap", "random", episodes=2, out=tmp_path / "y", batch=0)
    with pytest.raises(ValueError, match="positive integer"):
        batch_of(DiffusionPolicy(tiny_model()), 0)


def test_a_batch_checks_its_slots():
    batch = DiffusionPolicy(tiny_model()).batched(2)
    batch.reset([0, 1])
    obs, _ = benchmarks.make("dubins-gap", image_size=SIZE).reset(seed=0)
    assert batch.act([obs, obs], [0, 1]).shape == (2, 1)
    with pytest.raises(ValueError, match="one observation per distinct slot"):
        batch.act([obs, obs], [1, 1])
    with pytest.raises(ValueError, match="one observation per distinct slot"):
        batch.act([obs], [2])
    with pytest.raises(ValueError, match="2 seeds"):
        batch.reset([0])


def test_filter_rows_in_lockstep_match_one_at_a_time():
    policy = DiffusionPolicy(tiny_model(), name="tiny-diffusion")
    rows = {"none": lambda: NoFilter(1)}
    kwargs = dict(episodes=3, seed=2, max_steps=15, env_overrides={"image_size": SIZE})
    one = evaluate_filters("dubins-gap", None, policy, rows, **kwargs)
    two = evaluate_filters("dubins-gap", None, policy, rows, batch=2, **kwargs)
    assert one.metrics["none"]["safety_rate"] == two.metrics["none"]["safety_rate"]
    for ea, eb in zip(one.trajectories["none"], two.trajectories["none"], strict=True):
        assert ea["steps"] == eb["steps"] and ea["termination"] == eb["termination"]
        np.testing.assert_allclose(ea["actions"], eb["actions"], atol=1e-4)
    with pytest.raises(ValueError, match="factories, not filters"):
        evaluate_filters("dubins-gap", None, policy, {"none": NoFilter(1)}, batch=2, **kwargs)


def test_latent_filter_rows_in_lockstep_share_their_posterior_steps(monkeypatch):
    from latentshield.filters import LeastRestrictiveFilter, SampledCBFFilter
    from latentshield.filters import latent as latent_mod
    from latentshield.reach.ddpg import Actor, Critic
    from latentshield.worldmodels.rssm import RSSMConfig, RSSMWorldModel

    torch.manual_seed(0)
    wm = RSSMWorldModel(RSSMConfig.tiny(image_size=SIZE)).eval()
    f = wm.features(wm.initial(1)).shape[-1]
    critic, actor = Critic(f, 1, hidden=(16, 16)).eval(), Actor(f, 1, hidden=(16, 16)).eval()
    rows = {"lr": lambda: LeastRestrictiveFilter(wm, critic, actor, eps=0.0),
            "cbf": lambda: SampledCBFFilter(wm, critic, actor, eps=0.0, alpha=0.7)}
    prepared: list[int] = []
    real = latent_mod.step_together

    def counted(filters, observations):
        prepared.append(real(filters, observations))
        return prepared[-1]

    monkeypatch.setattr("latentshield.filters.evaluate.step_together", counted)
    policy = DiffusionPolicy(tiny_model(), name="tiny-diffusion")
    kwargs = dict(episodes=3, seed=2, max_steps=12, env_overrides={"image_size": SIZE})
    one = evaluate_filters("dubins-gap", None, policy, rows, **kwargs)
    assert prepared == []  # one episode at a time: nothing to share
    three = evaluate_filters("dubins-gap", None, policy, rows, batch=3, **kwargs)
    assert max(prepared) == 3 and prepared[0] == 0  # the first call of an episode does not step
    for name in rows:
        for ea, eb in zip(one.trajectories[name], three.trajectories[name], strict=True):
            assert ea["steps"] == eb["steps"]
            np.testing.assert_allclose(ea["actions"], eb["actions"], atol=1e-4)


def test_the_demo_keys_change_only_where_the_new_settings_are_used():
    tiny = DemoConfig.tiny()
    assert batch_key(tiny) == {}
    assert batch_key(tiny.replace(rollout_batch=8)) == {"batch": 8}
    # the filters stages follow rollout_batch unless filter_batch is set
    assert filter_batch_key(tiny) == {}
    assert filter_batch_key(tiny.replace(rollout_batch=8)) == {"batch": 8}
    assert filter_batch_key(tiny.replace(rollout_batch=8, filter_batch=1)) == {}
    quick = DemoConfig.quick()
    assert batch_key(quick) == {} and filter_batch_key(quick) == {"batch": 50}
    assert filter_batch(quick.for_experiment("pusht")) == 50
    with pytest.raises(ValueError, match="filter_batch"):
        tiny.replace(filter_batch=0)
    wm_cfg = object.__new__(type("C", (), {"to_dict": lambda self: {"steps": 1}}))
    assert wm_stage_key(quick, wm_cfg) == {"config": {"steps": 1}}
    pusht = quick.for_experiment("pusht")
    assert wm_stage_key(pusht, wm_cfg) == {"config": {"steps": 1}, "probe_windows": 2048}
    assert wm_eval_settings(quick)["probe_windows"] == 256
    assert wm_eval_settings(pusht)["probe_windows"] == 2048
    assert wm_eval_settings(tiny)["probe_windows"] == 32
    assert pusht.wm["proprio_scale"] == 100.0 and pusht.rollout_batch == 50
    assert pusht.filter_sampler == "local" and quick.filter_sampler == "default"
    assert quick.for_experiment("latent-cbf").rollout_batch == 1
