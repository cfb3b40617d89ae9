"""The data stage: episode store, crash safety, window sampler, collection, bad inputs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from latentshield import benchmarks
from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.render import render_batch
from latentshield.cli import main as cli_main
from latentshield.data import (
    EpisodeStore,
    RandomPolicy,
    StoreError,
    WindowSampler,
    collect,
    make_policy,
)

SIZE = 16


# ---------------------------------------------------------------------- helpers
def synthetic_episode(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    action = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    action[0] = 0
    terminal = np.zeros(n, dtype=bool)
    terminal[-1] = rng.random() < 0.5
    return {
        "image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
        "proprio": rng.normal(size=(n, 2)).astype(np.float32),
        "action": action,
        "state": rng.normal(size=(n, 3)),
        "failure": rng.random(n) < 0.3,
        "margin": rng.normal(size=n).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "is_terminal": terminal,
    }


def new_store(path: Path, **kw) -> EpisodeStore:
    kw = {"image_size": SIZE, "proprio_dim": 2, "action_dim": 1, "image_chunk": 8,
          "step_chunk": 16, **kw}
    return EpisodeStore.create(path, **kw)


def filled_store(path: Path, lengths=(5, 20, 1, 33, 12), seed=0):
    rng = np.random.default_rng(seed)
    eps = [synthetic_episode(rng, n) for n in lengths]
    metas = [{"i": i, "name": f"ep{i}", "nested": {"x": [1.5, None]},
              **({"termination": ("goal_reached", "max_steps")[i % 4 // 2]} if i % 2 == 0 else {})}
             for i in range(len(eps))]
    with new_store(path, spec={"format": "test-spec", "k": 1}, attrs={"who": "test"}) as s:
        s.append(eps[0], metas[0])
        s.append_many(eps[1:], metas[1:])
    return eps, metas


def assert_stores_equal(a: EpisodeStore, b: EpisodeStore, n: int | None = None) -> None:
    n = len(b) if n is None else n
    assert len(a) >= n and len(b) >= n
    stop = int(b.starts[n - 1] + b.lengths[n - 1])
    np.testing.assert_array_equal(a.lengths[:n], b.lengths[:n])
    for k in b.keys:
        np.testing.assert_array_equal(a.read(k, 0, stop), b.read(k, 0, stop), err_msg=k)
    assert [a.metadata(i) for i in range(n)] == [b.metadata(i) for i in range(n)]


SMALL = {"image_size": SIZE}


@pytest.fixture(scope="module")
def gap_store(tmp_path_factory) -> Path:
    """A small collected dubins-gap store (goal and obstacles drawn), fast path."""
    out = tmp_path_factory.mktemp("gap") / "store"
    collect("dubins-gap", "random", episodes=30, max_steps=40, out=out, seed=3,
            env_overrides=SMALL, commit_steps=64)
    return out


# ---------------------------------------------------------------------- store round trip
def test_round_trip(tmp_path):
    eps, metas = filled_store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s") as s:
        assert len(s) == 5
        assert s.total_steps == sum(len(e["image"]) for e in eps)
        np.testing.assert_array_equal(s.lengths, [5, 20, 1, 33, 12])
        np.testing.assert_array_equal(s.starts, [0, 5, 25, 26, 59])
        assert s.spec == {"format": "test-spec", "k": 1}
        assert s.attrs == {"who": "test"}
        assert s.manifest["format"] == "latentshield.episodes"
        for i, (ep, meta) in enumerate(zip(eps, metas, strict=True)):
            got = s.episode(i)
            n = len(ep["image"])
            for k, v in ep.items():
                np.testing.assert_array_equal(got[k], v, err_msg=k)
                assert got[k].dtype == s.dtype(k)
            np.testing.assert_array_equal(got["is_first"], np.arange(n) == 0)
            np.testing.assert_array_equal(got["is_last"], np.arange(n) == n - 1)
            assert s.metadata(i) == meta
        assert s.dtype("state") == np.float64 and s.shape("image") == (SIZE, SIZE, 3)
        with pytest.raises(IndexError):
            s.episode(5)
        with pytest.raises(KeyError, match="unknown array 'nope'"):
            s.read("nope")


def test_lazy_slicing(tmp_path):
    eps, _ = filled_store(tmp_path / "s")
    full = {k: np.concatenate([e[k] for e in eps]) for k in ("image", "margin", "state")}
    with EpisodeStore.open(tmp_path / "s") as s:
        for a, b in [(0, 1), (3, 19), (7, 9), (15, 60), (0, s.total_steps)]:
            for k, v in full.items():
                np.testing.assert_array_equal(s.read(k, a, b), v[a:b])
        rows = np.array([[3, 40], [40, 0]])
        np.testing.assert_array_equal(s.take("image", rows), full["image"][rows])
        assert s.episode(1, keys=["margin"]).keys() == {"margin"}
    # Episode 4 (rows 59..70) must be readable without the chunks of the other episodes.
    image_dir = tmp_path / "s" / "image" / "c"
    for f in image_dir.iterdir():
        if int(f.name) < 59 // 8:
            shutil.rmtree(f) if f.is_dir() else f.unlink()
    with pytest.raises(StoreError, match="missing the chunk file"):
        EpisodeStore.open(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s", check_chunks=False) as s:
        np.testing.assert_array_equal(s.episode(4)["image"], eps[4]["image"])


def test_append_after_reopen_and_trim(tmp_path):
    filled_store(tmp_path / "s")
    rng = np.random.default_rng(9)
    extra = synthetic_episode(rng, 7)
    with EpisodeStore.open(tmp_path / "s", mode="a") as s:
        assert s.append(extra, {"extra": True}) == 5
    with EpisodeStore.open(tmp_path / "s") as s:
        assert len(s) == 6 and s.metadata(5) == {"extra": True}
        # episodes 0, 2, 4 were appended with one, the others without
        assert s.terminations() == ["goal_reached", None, "max_steps", None, "goal_reached", None]
        np.testing.assert_array_equal(s.episode(5)["image"], extra["image"])
        assert zarr.open_array(str(tmp_path / "s" / "image"), mode="r").shape[0] == s.total_steps


# ---------------------------------------------------------------------- collection
def test_action_convention_against_dynamics(gap_store):
    spec = benchmarks.spec("dubins-gap", max_steps=40, **SMALL)
    assert EpisodeStore.open(gap_store).spec == spec.to_dict()
    with EpisodeStore.open(gap_store) as s:
        assert len(s) == 30
        for i in range(len(s)):
            ep, meta = s.episode(i), s.metadata(i)
            n = len(ep["action"])
            assert n == meta["steps"] + 1 <= 41
            np.testing.assert_array_equal(ep["action"][0], [0.0])
            assert np.all(np.abs(ep["action"]) <= 1)
            np.testing.assert_array_equal(ep["is_first"], np.arange(n) == 0)
            np.testing.assert_array_equal(ep["is_last"], np.arange(n) == n - 1)
            np.testing.assert_array_equal(ep["state"][0], meta["initial_state"])
            for t in range(1, n):  # row t's action produced row t's state
                nxt = dynamics.step(spec, ep["state"][t - 1], np.float64(ep["action"][t, 0]))
                np.testing.assert_array_equal(ep["state"][t], nxt)
            theta = ep["state"][:, 2]
            np.testing.assert_array_equal(
                ep["proprio"], np.stack([np.cos(theta), np.sin(theta)], -1).astype(np.float32))
            m = dynamics.margin(spec, ep["state"])
            np.testing.assert_array_equal(ep["margin"], m.astype(np.float32))
            np.testing.assert_array_equal(ep["failure"], m < 0)
            goals = np.repeat(np.asarray(meta["goal"])[None], n, 0)
            np.testing.assert_array_equal(ep["image"], render_batch(spec, ep["state"], goals))
            assert ep["is_terminal"][-1] == (meta["termination"] != "max_steps")
            assert meta["termination"] in ("out_of_bounds", "goal_reached", "max_steps")
            if meta["termination"] == "max_steps":  # a terminal step 40 is not truncation
                assert n == 41
            assert meta["env"] == "dubins-gap" and meta["policy"] == "random"
            assert meta["episode_index"] == i and meta["seed"] == 3


def test_fast_path_is_byte_identical(tmp_path, gap_store):
    summary = collect("dubins-gap", "random", episodes=30, max_steps=40, out=tmp_path / "slow",
                      seed=3, env_overrides=SMALL, fast=False)
    assert summary["fast"] is False and summary["episodes"] == 30
    with EpisodeStore.open(gap_store) as fast, EpisodeStore.open(tmp_path / "slow") as slow:
        assert_stores_equal(fast, slow)


def test_workers_give_identical_stores(tmp_path):
    kw = {"episodes": 16, "max_steps": 25, "seed": 1, "env_overrides": SMALL, "commit_steps": 50}
    calls: list[int] = []
    s1 = collect("dubins-anysafe", "random", out=tmp_path / "w1", workers=1, **kw)
    s2 = collect("dubins-anysafe", "random", out=tmp_path / "w2", workers=2,
                 progress=calls.append, **kw)
    assert sum(calls) == 16
    assert s1["steps"] == s2["steps"] and s2["workers"] == 2
    with EpisodeStore.open(tmp_path / "w1") as a, EpisodeStore.open(tmp_path / "w2") as b:
        assert_stores_equal(a, b)


def test_crash_safety_sigkill_and_resume(tmp_path):
    out = tmp_path / "killed"
    kw = {"max_steps": 30, "seed": 5, "env_overrides": SMALL}
    script = textwrap.dedent(f"""
        from latentshield.data.collect import collect
        collect("dubins-anysafe", "random", episodes=10**6, out={str(out)!r},
                commit_steps=16, commit_seconds=0.01, **{kw!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                committed = json.loads((out / "index.json").read_text())["episodes"]
            except (OSError, ValueError, KeyError):
                committed = 0
            if committed >= 25 or proc.poll() is not None:
                break
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    with EpisodeStore.open(out) as s:  # readable, holding complete episodes
        n = len(s)
        assert n >= 25
        assert s.total_steps == int(s.lengths.sum())
        for i in range(n):
            ep = s.episode(i, keys=["is_first", "is_last", "action"])
            assert ep["is_first"][0] and not ep["is_first"][1:].any()
            assert ep["is_last"][-1] and not ep["is_last"][:-1].any()
            assert s.metadata(i)["episode_index"] == i
    # The committed episodes equal a clean collection of as many episodes ...
    collect("dubins-anysafe", "random", episodes=n + 4, out=tmp_path / "clean", **kw)
    with EpisodeStore.open(out) as s, EpisodeStore.open(tmp_path / "clean") as clean:
        assert_stores_equal(s, clean, n)
    # ... and resuming overwrites the uncommitted tail and completes the same collection.
    summary = collect("dubins-anysafe", "random", episodes=n + 4, out=out, resume=True, **kw)
    assert summary["new_episodes"] == 4
    with EpisodeStore.open(out) as s, EpisodeStore.open(tmp_path / "clean") as clean:
        assert len(s) == n + 4
        assert_stores_equal(s, clean)


def test_uncommitted_tail_is_ignored_then_overwritten(tmp_path):
    """What a writer killed between writing rows and committing leaves behind."""
    path = tmp_path / "s"
    eps, _ = filled_store(path)
    image = zarr.open_array(str(path / "image"), mode="r+")
    image.resize((90, SIZE, SIZE, 3))
    image[71:90] = 7
    debris = path / "image" / "c" / "9" / "0" / "0" / "0.deadbeef.partial"
    debris.write_bytes(b"half a chunk")
    with open(path / "episodes.jsonl", "ab") as f:
        f.write(b'{"length":19,"meta":{"half":')
    with EpisodeStore.open(path) as s:
        assert len(s) == 5 and s.total_steps == 71
    extra = synthetic_episode(np.random.default_rng(3), 4)
    with EpisodeStore.open(path, mode="a") as s:
        s.append(extra, {"after": "crash"})
    with EpisodeStore.open(path) as s:
        assert len(s) == 6 and s.total_steps == 75 and s.metadata(5) == {"after": "crash"}
        np.testing.assert_array_equal(s.episode(5)["image"], extra["image"])
        np.testing.assert_array_equal(s.episode(3)["image"], eps[3]["image"])
    assert zarr.open_array(str(path / "image"), mode="r").shape[0] == 75
    assert not debris.exists()


def test_reader_refresh_sees_new_commits(tmp_path):
    filled_store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s") as reader:
        with EpisodeStore.open(tmp_path / "s", mode="a") as writer:
            writer.append(synthetic_episode(np.random.default_rng(2), 9), {"new": 1})
        assert len(reader) == 5
        reader.refresh()
        assert len(reader) == 6 and reader.metadata(5) == {"new": 1}
        assert reader.episode(5)["image"].shape == (9, SIZE, SIZE, 3)


def test_resume_refuses_a_different_collection(tmp_path):
    kw = {"episodes": 3, "max_steps": 10, "env_overrides": SMALL}
    collect("dubins-anysafe", "random", out=tmp_path / "s", seed=0, **kw)
    with pytest.raises(StoreError, match="seed=0, not 1"):
        collect("dubins-anysafe", "random", out=tmp_path / "s", seed=1, resume=True, **kw)
    with pytest.raises(StoreError, match="not empty"):
        collect("dubins-anysafe", "random", out=tmp_path / "s", seed=0, **kw)
    summary = collect("dubins-anysafe", "random", out=tmp_path / "s", seed=1, overwrite=True,
                      **kw)
    assert summary["episodes"] == 3


def test_cli_collect(tmp_path):
    out = tmp_path / "cli"
    args = ["--env", "dubins-anysafe", "--policy", "random", "--episodes", "4", "--max-steps",
            "10", "--size", str(SIZE), "--out", str(out)]
    result = CliRunner().invoke(cli_main, ["collect", *args])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{"):])
    assert summary["episodes"] == 4 and summary["policy"] == "random"
    with EpisodeStore.open(out) as s:
        assert len(s) == 4 and s.image_size == SIZE
    bad = CliRunner().invoke(cli_main, ["collect", *args[:3], "greedy", *args[4:]])
    assert bad.exit_code != 0 and "unknown policy 'greedy'" in bad.output
    again = CliRunner().invoke(cli_main, ["collect", *args])
    assert again.exit_code != 0 and "not empty" in again.output


def test_random_policy():
    space = benchmarks.make("dubins-anysafe").action_space
    p = make_policy("random", space, seed=4)
    a = np.array([p({}) for _ in range(500)])
    assert a.shape == (500, 1) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    assert a.min() < -0.9 and a.max() > 0.9
    p.reset(4)
    np.testing.assert_array_equal([p({}) for _ in range(500)], a)
    assert isinstance(p, RandomPolicy) and p.needs_observation is False
    with pytest.raises(ValueError,
                       match=r"unknown policy 'nope'; valid policies are \[.*'random'.*\]"):
        make_policy("nope", space)


def test_held_random_policy_holds_each_draw_for_1_to_hold_steps():
    space = benchmarks.make("dubins-anysafe").action_space
    p = make_policy("random_held", space, seed=4)
    assert p.name == "random_held" and p.hold == 16 and p.needs_observation is False
    a = np.array([p({})[0] for _ in range(4000)])
    assert a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    # runs of equal actions: every run is 1..16 steps (a run may join two equal draws: never,
    # for continuous draws), their mean near 8.5, and all lengths occur
    change = np.flatnonzero(np.diff(a) != 0)
    runs = np.diff(np.concatenate([[-1], change]))
    assert runs.min() >= 1 and runs.max() <= 16 and set(runs) == set(range(1, 17))
    assert 7.5 < runs.mean() < 9.5
    p.reset(4)
    np.testing.assert_array_equal([p({})[0] for _ in range(4000)], a)
    # hold 1 is the i.i.d. stream, draw for draw
    iid, one = make_policy("random", space, seed=4), RandomPolicy(space, seed=4, hold=1)
    np.testing.assert_array_equal([iid({}) for _ in range(300)], [one({}) for _ in range(300)])
    assert one.name == "random"
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="hold must be a positive integer"):
            RandomPolicy(space, hold=bad)
    # the anysafe chain collects with it where asked; earlier records stay as they were
    from latentshield.demo import DemoConfig

    assert "anysafe_collect" not in DemoConfig.tiny().to_dict()
    assert DemoConfig.tiny(anysafe_collect="random_held").to_dict()["anysafe_collect"] == \
        "random_held"
    with pytest.raises(ValueError, match="anysafe_collect"):
        DemoConfig.tiny(anysafe_collect="mppi")


# ---------------------------------------------------------------------- sampler
def test_sampler_shapes_and_windows(gap_store):
    spec = benchmarks.spec("dubins-gap", max_steps=40, **SMALL)
    with EpisodeStore.open(gap_store) as s:
        sampler = WindowSampler(s, batch_size=6, length=8, seed=0)
        assert set(sampler.episodes) == {i for i in range(len(s)) if s.lengths[i] >= 8}
        for _ in range(5):
            batch = sampler.sample()
            assert batch["image"].shape == (6, 8, SIZE, SIZE, 3)
            assert batch["image"].dtype == np.uint8
            assert batch["proprio"].shape == (6, 8, 2) and batch["action"].shape == (6, 8, 1)
            assert batch["state"].shape == (6, 8, 3) and batch["failure"].shape == (6, 8)
            for k in ("margin", "reward", "is_first", "is_last", "is_terminal"):
                assert batch[k].shape == (6, 8)
            assert not batch["is_first"][:, 1:].any()
            assert not batch["is_last"][:, :-1].any()
            np.testing.assert_array_equal(batch["is_first"][:, 0], batch["offset"] == 0)
            for b in range(6):
                e, o = int(batch["episode"][b]), int(batch["offset"][b])
                assert o + 8 <= s.lengths[e]
                ep = s.episode(e)
                for k in s.keys:
                    np.testing.assert_array_equal(batch[k][b], ep[k][o:o + 8], err_msg=k)
                st, act = batch["state"][b], batch["action"][b]
                for t in range(1, 8):  # consecutive under the dynamics: one episode
                    np.testing.assert_array_equal(
                        st[t], dynamics.step(spec, st[t - 1], np.float64(act[t, 0])))


def test_sampler_determinism_subsets_and_options(gap_store):
    with EpisodeStore.open(gap_store) as s:
        def batches(**kw):
            return [WindowSampler(s, 4, 5, **kw).sample() for _ in range(1)] + \
                list(WindowSampler(s, 4, 5, **kw).iter(3))

        a, b, c = batches(seed=7), batches(seed=7), batches(seed=8)
        for x, y in zip(a, b, strict=True):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        assert any(not np.array_equal(x["offset"], y["offset"])
                   or not np.array_equal(x["episode"], y["episode"]) for x, y in zip(a, c,
                                                                                   strict=True))
        keys = ["margin", "image", "state"]
        lazy = WindowSampler(s, 4, 5, seed=2, keys=keys, cache_bytes=0)
        variants = [WindowSampler(s, 4, 5, seed=2, keys=keys, in_memory=["margin"]).iter(3),
                    WindowSampler(s, 4, 5, seed=2, keys=keys).iter(3, prefetch=2),
                    WindowSampler(s, 4, 5, seed=2, keys=keys, cache_bytes=1).iter(3)]
        for x, *others in zip(lazy.iter(3), *variants, strict=True):
            assert set(x) == {"margin", "image", "state", "episode", "offset"}
            for y in others:
                for k in x:
                    np.testing.assert_array_equal(x[k], y[k])
        long_eps = [i for i in range(len(s)) if s.lengths[i] >= 5]
        held_out = long_eps[:3]
        sub = WindowSampler(s, 16, 5, seed=0, episodes=held_out)
        assert set(sub.sample()["episode"]) <= set(held_out)
        with pytest.raises(ValueError, match="no episode .* long enough for windows of length"):
            WindowSampler(s, 2, 1000)
        with pytest.raises(KeyError, match="unknown array"):
            WindowSampler(s, 2, 2, keys=["pixels"])
        with pytest.raises(ValueError, match="batch_size must be a positive integer"):
            WindowSampler(s, 0, 2)
        with pytest.raises(IndexError):
            WindowSampler(s, 2, 2, episodes=[len(s)])


# ---------------------------------------------------------------------- bad stores
def _edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _manifest(data):
    return data["attributes"]["latentshield"]


BAD_STORES = {
    "no such directory": lambda p: shutil.rmtree(p),
    "not a directory": lambda p: (shutil.rmtree(p), p.write_text("hello")),
    r"no zarr.json: not a zarr store": lambda p: (shutil.rmtree(p), p.mkdir(),
                                                 (p / "notes.txt").write_text("x")),
    "foreign zarr group": lambda p: (shutil.rmtree(p), zarr.create_group(str(p))),
    r"foreign zarr store \(its root is a 'array'": lambda p: (
        shutil.rmtree(p), zarr.create_array(str(p), shape=(3,), dtype="f4")),
    "foreign format 'someone.else'": lambda p: _edit_json(
        p / "zarr.json", lambda d: _manifest(d).update(format="someone.else")),
    "format version 99 is newer": lambda p: _edit_json(
        p / "zarr.json", lambda d: _manifest(d).update(version=99)),
    r"missing array\(s\) \['margin'\]": lambda p: shutil.rmtree(p / "margin"),
    r"array 'image' holds 20 steps but index.json commits 71": lambda p: zarr.open_array(
        str(p / "image"), mode="r+").resize((20, SIZE, SIZE, 3)),
    "missing index.json": lambda p: (p / "index.json").unlink(),
    "corrupted index.json": lambda p: (p / "index.json").write_bytes(b"{\x00garbage"),
    "episodes.jsonl is truncated": lambda p: (p / "episodes.jsonl").write_text('{"a":1}\n'),
    "episodes.jsonl is corrupted": lambda p: (p / "episodes.jsonl").write_bytes(
        (p / "episodes.jsonl").read_bytes().replace(b'"i":3', b'"i":4')),
    "commits 6 episodes but": lambda p: _edit_json(
        p / "index.json", lambda d: d.update(episodes=6)),
    "steps but the episodes in episodes.jsonl sum to 71": lambda p: _edit_json(
        p / "index.json", lambda d: d.update(steps=72)),
    "array 'state' has per-step shape": lambda p: _edit_json(
        p / "zarr.json", lambda d: _manifest(d).update(state_dim=4)),
}


@pytest.mark.parametrize("problem", list(BAD_STORES))
def test_bad_store_gives_store_error(tmp_path, problem):
    path = tmp_path / "s"
    filled_store(path)
    BAD_STORES[problem](path)
    with pytest.raises(StoreError, match=problem) as info:
        EpisodeStore.open(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_single_writer_and_safe_overwrite(tmp_path):
    filled_store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s", mode="a"):
        with pytest.raises(StoreError, match="open for writing by another process"):
            EpisodeStore.open(tmp_path / "s", mode="a")
        with EpisodeStore.open(tmp_path / "s") as reader:  # readers are never blocked
            assert len(reader) == 5
    other = tmp_path / "precious"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    with pytest.raises(StoreError, match="not empty"):
        new_store(other)
    with pytest.raises(StoreError, match="refusing to overwrite .* not an episode store"):
        new_store(other, overwrite=True)
    assert (other / "thesis.tex").exists()
    with new_store(tmp_path / "s", overwrite=True) as s:
        assert len(s) == 0
    with EpisodeStore.open(tmp_path / "s") as s:
        with pytest.raises(StoreError, match="not open for appending"):
            s.append(synthetic_episode(np.random.default_rng(0), 3))


# ---------------------------------------------------------------------- bad appends
def _bad(key, value):
    def edit(ep):
        ep[key] = value(ep) if callable(value) else value
    return edit


BAD_APPENDS = {
    r"missing key\(s\) \['margin'\]": lambda ep: ep.pop("margin"),
    r"unknown key\(s\) \['pixels'\]": _bad("pixels", np.zeros(3)),
    r"episode\['image'\] must have shape \(L, 16, 16, 3\)": _bad(
        "image", lambda ep: ep["image"][:, :8]),
    r"episode\['image'\] must have dtype uint8, got float32": _bad(
        "image", lambda ep: ep["image"].astype(np.float32)),
    r"episode\['failure'\] must have dtype bool": _bad(
        "failure", lambda ep: ep["failure"].astype(int)),
    r"episode\['proprio'\] has a non-finite value at step 2": _bad(
        "proprio", lambda ep: np.where(np.arange(6)[:, None] == 2, np.nan, ep["proprio"])),
    r"episode\['margin'\] has a non-finite value": _bad(
        "margin", lambda ep: np.full(6, np.nan)),
    r"episode\['state'\] has 5 steps but episode\['image'\] has 6": _bad(
        "state", lambda ep: ep["state"][:5]),
    r"episode\['action'\] row 0 must be zeros": _bad("action", lambda ep: ep["action"] + 0.5),
    r"episode\['is_first'\] must be True only at step 0": _bad("is_first", np.ones(6, bool)),
    r"episode\['is_terminal'\] may be True only at the last step": _bad(
        "is_terminal", np.ones(6, bool)),
    r"episode\['state'\] must be numeric": _bad("state", lambda ep: ep["state"].astype(str)),
    r"image'\] has no steps": lambda ep: ep.update({k: v[:0] for k, v in ep.items()}),
}


@pytest.mark.parametrize("problem", list(BAD_APPENDS))
def test_bad_append_names_the_key(tmp_path, problem):
    with new_store(tmp_path / "s") as s:
        ep = synthetic_episode(np.random.default_rng(1), 6)
        BAD_APPENDS[problem](ep)
        with pytest.raises(ValueError, match=problem):
            s.append(ep)
        assert len(s) == 0 and s.total_steps == 0
    with EpisodeStore.open(tmp_path / "s") as s:
        assert len(s) == 0


def test_bad_metadata_names_the_key(tmp_path):
    with new_store(tmp_path / "s") as s:
        ep = synthetic_episode(np.random.default_rng(1), 4)
        with pytest.raises(ValueError, match=r"metadata\['goal'\] is not JSON-serialisable"):
            s.append(ep, {"goal": np.zeros(2)})
        with pytest.raises(ValueError, match=r"metadata\['x'\]\[1\] must be finite"):
            s.append(ep, {"x": [1.0, float("inf")]})
        assert s.append(ep, {"ok": 1}) == 0


def test_margin_may_be_infinite(tmp_path):
    with new_store(tmp_path / "s") as s:
        ep = synthetic_episode(np.random.default_rng(1), 4)
        ep["margin"] = np.full(4, np.inf)
        s.append(ep)
        np.testing.assert_array_equal(s.read("margin"), np.full(4, np.inf, np.float32))


def test_no_stray_files_outside(tmp_path):
    filled_store(tmp_path / "s")
    names = {p.name for p in (tmp_path / "s").iterdir()}
    assert names >= {"zarr.json", "index.json", "episodes.jsonl", "image", "action"}
    assert not [n for n in names if n.endswith(".tmp")]
    assert os.listdir(tmp_path) == ["s"]
