"""Reachability building blocks: the avoid Bellman target, the γ schedule, the replay buffer."""

import math

import pytest
import torch

from latentshield.reach import GammaSchedule, ReplayBuffer, avoid_target


def test_avoid_target_by_hand():
    ell = torch.tensor([0.5, 0.5, -0.2, 0.3])
    q_next = torch.tensor([0.8, -0.4, 0.9, 0.1])
    # γ = 0.9: (0.1·0.5 + 0.9·min(0.5, 0.8)) = 0.5; 0.05 + 0.9·(−0.4) = −0.31;
    # −0.02 + 0.9·(−0.2) = −0.2; 0.03 + 0.9·0.1 = 0.12
    y = avoid_target(ell, q_next, 0.9)
    torch.testing.assert_close(y, torch.tensor([0.5, -0.31, -0.2, 0.12]))
    # γ = 0 fits the margin; γ = 1 is the undiscounted min{ℓ, Q̄}
    torch.testing.assert_close(avoid_target(ell, q_next, 0.0), ell)
    torch.testing.assert_close(avoid_target(ell, q_next, 1.0), torch.minimum(ell, q_next))
    done = torch.tensor([False, True, False, True])
    torch.testing.assert_close(avoid_target(ell, q_next, 0.9, done),
                               torch.tensor([0.5, 0.5, -0.2, 0.3]))


def test_avoid_target_matches_a_naive_loop():
    g = torch.Generator().manual_seed(0)
    ell, q = torch.randn(50, generator=g), torch.randn(50, generator=g)
    y = avoid_target(ell, q, 0.97)
    for i in range(50):
        expect = (1 - 0.97) * float(ell[i]) + 0.97 * min(float(ell[i]), float(q[i]))
        assert math.isclose(float(y[i]), expect, rel_tol=1e-5, abs_tol=1e-6)


def test_avoid_target_fixed_point_is_never_above_the_margin():
    # iterate y ← T(y) on a 1-state loop: the fixed point is ℓ when ℓ is constant
    ell = torch.tensor([0.4])
    q = torch.tensor([1.0])
    for _ in range(200):
        q = avoid_target(ell, q, 0.95)
    torch.testing.assert_close(q, ell)


def test_avoid_target_bad_input():
    with pytest.raises(ValueError, match="must match"):
        avoid_target(torch.zeros(3), torch.zeros(4), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        avoid_target(torch.zeros(3), torch.zeros(3), 1.5)


def test_gamma_schedule():
    fixed = GammaSchedule(final=0.99, warmup=10)
    assert fixed(0) == 0.0 and fixed(9) == 0.0 and fixed(10) == 0.99 and fixed(10**6) == 0.99
    ann = GammaSchedule(final=0.9999, warmup=5, start=0.9, anneal=100)
    assert ann(4) == 0.0
    assert ann(5) == pytest.approx(0.9)
    # halfway in log(1 − γ): 1 − sqrt(0.1 · 0.0001) = 1 − 0.0031623
    assert ann(55) == pytest.approx(1 - math.sqrt(0.1 * 0.0001))
    assert ann(105) == pytest.approx(0.9999) and ann(10**6) == pytest.approx(0.9999)
    values = [ann(s) for s in range(5, 106)]
    assert values == sorted(values)
    with pytest.raises(ValueError, match="final"):
        GammaSchedule(final=1.0)
    with pytest.raises(ValueError, match="start"):
        GammaSchedule(final=0.9, start=0.99, anneal=10)


def _rows(n, f=4, a=1, c=0, offset=0.0):
    rows = {"features": torch.arange(n * f, dtype=torch.float32).reshape(n, f) + offset,
            "action": torch.zeros(n, a), "margin": torch.arange(n, dtype=torch.float32) + offset,
            "next_features": torch.zeros(n, f), "next_action": torch.zeros(n, a),
            "done": torch.zeros(n, dtype=torch.bool),
            "nominal": torch.arange(n) % 2 == 0}
    if c:
        rows["constraint"] = torch.ones(n, c)
    return rows


def test_replay_buffer_wraps_and_samples_deterministically():
    buf = ReplayBuffer(5, 4, 1, seed=3)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(2)
    buf.add(**_rows(3))
    assert len(buf) == 3
    buf.add(**_rows(4, offset=100.0))  # 7 rows into 5: the oldest two are overwritten
    assert len(buf) == 5
    margins = sorted(float(m) for m in buf._data["margin"])
    assert margins == [2.0, 100.0, 101.0, 102.0, 103.0]
    a = ReplayBuffer(5, 4, 1, seed=3)
    a.add(**_rows(5))
    b = ReplayBuffer(5, 4, 1, seed=3)
    b.add(**_rows(5))
    sa, sb = a.sample(8), b.sample(8)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert sa["features"].shape == (8, 4) and sa["done"].dtype == torch.bool
    assert sa["nominal"].dtype == torch.bool and sa["nominal"].shape == (8,)


def test_replay_buffer_round_trips_the_nominal_flag_and_reads_old_replays():
    buf = ReplayBuffer(6, 4, 1, seed=1)
    buf.add(**_rows(5))
    saved = buf.tensors()
    assert saved["nominal"].tolist() == [True, False, True, False, True]
    again = ReplayBuffer(6, 4, 1, seed=1)
    again.load_tensors(saved)
    assert torch.equal(again._data["nominal"], buf._data["nominal"])
    s1, s2 = buf.sample(7), again.sample(7)
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    # a replay saved before the flag existed: every row reads as a safety transition
    old = ReplayBuffer(6, 4, 1, seed=1)
    old.load_tensors({k: v for k, v in saved.items() if k != "nominal"})
    assert len(old) == 5 and not old._data["nominal"].any()
    assert torch.equal(old._data["margin"], buf._data["margin"])


def test_replay_buffer_bad_rows():
    buf = ReplayBuffer(10, 4, 1, constraint_dim=2)
    with pytest.raises(ValueError, match="missing \\['constraint'\\]"):
        buf.add(**_rows(2))
    rows = _rows(2, c=2)
    rows["action"] = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="action must have shape"):
        buf.add(**rows)
    rows = _rows(2, c=2)
    rows["margin"][0] = float("nan")
    with pytest.raises(ValueError, match="non-finite value in replay field 'margin'"):
        buf.add(**rows)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, 4, 1)


# ---------------------------------------------------------------- imagination
@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from latentshield.data import EpisodeStore, collect
    from latentshield.worldmodels.registry import load_world_model
    from latentshield.worldmodels.rssm import RSSMConfig
    from latentshield.worldmodels.train import train_world_model

    root = tmp_path_factory.mktemp("reach")
    collect("dubins-anysafe", "random", episodes=20, out=root / "store", max_steps=20,
            env_overrides={"image_size": 16})
    train_world_model(root / "store", root / "wm", RSSMConfig.tiny(steps=2))
    return load_world_model(root / "wm"), EpisodeStore.open(root / "store")


def test_imagination_env_resets_on_data_and_steps_with_the_prior(tiny_world):
    from latentshield.reach.imagination import ImaginationEnv

    wm, store = tiny_world
    calls = []

    def margin(feats, constraint):
        calls.append(constraint)
        return feats[:, 0].tanh() if constraint is None else (feats[:, 0] - constraint[:, 0])

    env = ImaginationEnv(wm, margin, store, num_envs=6, horizon=3, context=2, seed=1)
    f0, m0 = env.reset()
    assert f0.shape == (6, wm.feature_dim) and m0.shape == (6,)
    state0 = {k: v.clone() for k, v in env._state.items()}
    a = torch.zeros(6, 1)
    out = env.step(a)
    # the step is exactly the world model's prior step
    expect = wm.features(wm.imagine(state0, a))
    torch.testing.assert_close(out.features, expect)
    assert not out.done.any()
    env.step(a)
    last = env.step(a)
    assert last.done.all()
    with pytest.raises(RuntimeError, match="ended after 3 steps"):
        env.step(a)
    with pytest.raises(ValueError, match="in \\[-1, 1\\]"):
        env.reset()
        env.step(torch.full((6, 1), 2.0))
    c = torch.ones(6, 3)
    env.reset(constraint=c)
    assert calls[-1] is not None and calls[-1].shape == (6, 3)
    # same seed → same resets
    e1 = ImaginationEnv(wm, margin, store, num_envs=4, horizon=2, context=2, seed=7)
    e2 = ImaginationEnv(wm, margin, store, num_envs=4, horizon=2, context=2, seed=7)
    torch.testing.assert_close(e1.reset()[0], e2.reset()[0])


# ---------------------------------------------------------------- DDPG
def test_polyak_by_hand():
    from latentshield.reach.ddpg import polyak

    a, b = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    with torch.no_grad():
        a.weight.fill_(1.0), a.bias.fill_(0.0), b.weight.fill_(3.0), b.bias.fill_(2.0)
    polyak(a, b, 0.25)  # 0.75·1 + 0.25·3 = 1.5; 0.75·0 + 0.25·2 = 0.5
    assert float(a.weight.detach()) == pytest.approx(1.5)
    assert float(a.bias.detach()) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="tau"):
        polyak(a, b, 0.0)


def _batch(n=64, f=3, c=0, seed=0):
    g = torch.Generator().manual_seed(seed)
    batch = {"features": torch.randn(n, f, generator=g),
             "action": torch.rand(n, 1, generator=g) * 2 - 1,
             "margin": torch.rand(n, generator=g) * 2 - 1,
             "next_features": torch.randn(n, f, generator=g),
             "next_action": torch.rand(n, 1, generator=g) * 2 - 1,
             "done": torch.zeros(n, dtype=torch.bool),
             "nominal": torch.arange(n) % 3 == 0}
    if c:
        batch["constraint"] = torch.randn(n, c, generator=g)
    return batch


def test_critic_fits_the_margin_at_gamma_zero_and_actor_climbs_q():
    from latentshield.reach.ddpg import DDPG, DDPGConfig

    torch.manual_seed(0)
    agent = DDPG(3, 1, config=DDPGConfig(hidden=(64, 64), critic_lr=3e-3, actor_lr=3e-3))
    batch = _batch()
    losses = [agent.update(batch, gamma=0.0, update_actor=False)["value/critic_loss"]
              for _ in range(300)]
    assert losses[-1] < 0.05 * losses[0]  # γ = 0: Q(z, a) → ℓ(z)
    with torch.no_grad():
        q0 = agent.critic.q(batch["features"], agent.actor.action(batch["features"])).mean()
    for _ in range(100):
        agent.update(batch, gamma=0.0)
    with torch.no_grad():
        q1 = agent.critic.q(batch["features"], agent.actor.action(batch["features"])).mean()
        acts = agent.actor.action(batch["features"])
    assert q1 >= q0 - 1e-3 and acts.abs().max() <= 1.0


def test_bootstrap_option_chooses_the_next_action():
    from latentshield.reach.config import ValueConfig
    from latentshield.reach.ddpg import DDPG, DDPGConfig

    def target_mean(bootstrap, next_action, nominal):
        torch.manual_seed(0)
        agent = DDPG(3, 1, config=DDPGConfig(hidden=(8,), bootstrap=bootstrap))
        batch = _batch(16)
        batch["margin"] = torch.full((16,), 5.0)  # min{ℓ, Q̄} = Q̄: the target shows Q̄
        batch["next_action"] = next_action
        batch["nominal"] = torch.full((16,), nominal)
        return agent.update(batch, 0.9, update_actor=False)["value/target_mean"]

    lo, hi = torch.full((16, 1), -1.0), torch.full((16, 1), 1.0)
    # "stored": the target follows the stored next action; "actor": it ignores it
    assert target_mean("stored", lo, False) != pytest.approx(target_mean("stored", hi, False),
                                                             abs=1e-6)
    assert target_mean("actor", lo, True) == pytest.approx(target_mean("actor", hi, True),
                                                           abs=1e-6)
    # "paper": nominal rows follow the stored action, safety rows ignore it
    assert target_mean("paper", lo, True) != pytest.approx(target_mean("paper", hi, True),
                                                           abs=1e-6)
    assert target_mean("paper", lo, False) == pytest.approx(target_mean("paper", hi, False),
                                                            abs=1e-6)
    assert DDPGConfig().bootstrap == "actor" and ValueConfig().bootstrap == "actor"
    with pytest.raises(ValueError, match=r"bootstrap must be one of \['paper', 'stored', "
                                         r"'actor'\], got 'mean'"):
        DDPGConfig(bootstrap="mean")
    with pytest.raises(ValueError, match=r"ValueConfig.bootstrap must be one of"):
        ValueConfig(bootstrap="mean")


def test_bootstrap_actions_by_hand():
    from latentshield.reach.ddpg import bootstrap_actions

    stored = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    actor = torch.tensor([[-0.1, -0.2], [-0.3, -0.4], [-0.5, -0.6]])
    nominal = torch.tensor([True, False, True])
    # paper (eq. 7): rows 0 and 2 are nominal → stored a′; row 1 is the safety policy's → π̄(z′)
    expect = torch.tensor([[0.1, 0.2], [-0.3, -0.4], [0.5, 0.6]])
    assert torch.equal(bootstrap_actions("paper", stored, nominal, actor), expect)
    assert torch.equal(bootstrap_actions("stored", stored, None, None), stored)
    assert torch.equal(bootstrap_actions("actor", stored, nominal, actor), actor)
    with pytest.raises(ValueError, match="nominal"):
        bootstrap_actions("paper", stored, None, actor)
    with pytest.raises(ValueError, match="bool"):
        bootstrap_actions("paper", stored, nominal.float(), actor)
    with pytest.raises(ValueError, match=r"valid modes are \['paper', 'stored', 'actor'\]"):
        bootstrap_actions("mean", stored, nominal, actor)


@pytest.mark.parametrize("constraint_dim", [0, 2])
def test_target_uses_the_stored_action_for_nominal_rows_and_the_target_actor_otherwise(
        constraint_dim):
    from latentshield.reach.ddpg import DDPG, DDPGConfig
    from latentshield.reach.targets import avoid_target

    torch.manual_seed(0)
    agent = DDPG(3, 1, constraint_dim, DDPGConfig(hidden=(16,), critic_lr=1e-2, tau=0.5,
                                                  bootstrap="paper"))
    batch = _batch(12, c=constraint_dim, seed=1)
    batch["margin"] = torch.full((12,), 5.0)  # min{ℓ, Q̄} = Q̄: y shows the a′ chosen
    batch["next_action"] = torch.linspace(-1, 1, 12)[:, None]  # distinct stored a′
    batch["nominal"] = torch.tensor([True, False] * 6)
    agent.update(batch, 0.9)  # the targets move away from the online networks
    c, nf, nom = batch.get("constraint"), batch["next_features"], batch["nominal"]
    with torch.no_grad():
        pi_next = agent.actor_target.action(nf, c)
        q_stored = agent.critic_target.q(nf, batch["next_action"], c)
        q_actor = agent.critic_target.q(nf, pi_next, c)
        y = agent.target(batch, 0.9)
    assert not torch.allclose(q_stored, q_actor)  # the choice of a′ shows in y
    y_stored = avoid_target(batch["margin"], q_stored, 0.9, batch["done"])
    y_actor = avoid_target(batch["margin"], q_actor, 0.9, batch["done"])
    assert torch.allclose(y[nom], y_stored[nom]) and torch.allclose(y[~nom], y_actor[~nom])
    # and the same target drives `update`'s critic step
    mean = agent.update(batch, 0.9, update_actor=False)["value/target_mean"]
    assert mean == pytest.approx(float(y.mean()), rel=1e-6)
    # a batch without the flag cannot be bootstrapped the paper's way
    with pytest.raises(ValueError, match="'nominal' flag"):
        agent.target({k: v for k, v in batch.items() if k != "nominal"}, 0.9)


def test_conditioned_networks_need_their_constraint():
    from latentshield.reach.ddpg import DDPG, DDPGConfig

    agent = DDPG(3, 1, constraint_dim=2, config=DDPGConfig(hidden=(8,)))
    batch = _batch(8, c=2)
    agent.update(batch, 0.5)
    assert agent.actor.action(batch["features"], batch["constraint"]).shape == (8, 1)
    one = agent.critic.q(batch["features"], batch["action"], batch["constraint"][:1])
    assert one.shape == (8,)
    with pytest.raises(ValueError, match="needs a constraint"):
        agent.actor.action(batch["features"])
