"""Lanes of the demo's experiments: which process computes which stage, and waiting for
another lane's stages."""

import threading
import time

import pytest
from test_demo import ANYSAFE_STAGES, LATENT_CBF_STAGES

from latentshield.demo import DemoConfig, cached_stage
from latentshield.demo.experiments import LANES, lane_owns, run_experiment
from latentshield.demo.parallel import lanes
from latentshield.demo.pipeline import Pipeline, wait_for_stage


def test_every_stage_has_exactly_one_lane():
    for exp, stages in (("latent-cbf", LATENT_CBF_STAGES), ("anysafe", ANYSAFE_STAGES)):
        for stage in stages:
            owners = [lane for lane in LANES[exp] if lane_owns(exp, lane, stage)]
            assert len(owners) == 1, (exp, stage, owners)
    second = [s for s in LATENT_CBF_STAGES if lane_owns("latent-cbf", "seeds-ws", s)]
    assert second == ["value-gp-s1", "gt-ws", "margin-gp-ws", "value-gp-ws", "filters-ws"]
    # first lanes start first, so a further lane never holds a process its upstream needs
    assert lanes(("latent-cbf", "anysafe")) == [("latent-cbf", "main"), ("anysafe", "main"),
                                                 ("latent-cbf", "seeds-ws")]


def _chain(p: Pipeline, computed: list[str]) -> None:
    def stage(name):
        def fn(folder):
            computed.append(name)
            return {"name": name}
        return fn

    p.run("a", {"n": 1}, [], stage("a"))
    p.run("b", {"n": 2}, ["a"], stage("b"))
    p.run("c", {"n": 3}, ["b"], stage("c"))
    p.run("d", {"n": 4}, ["a", "c"], stage("d"))


def test_a_lane_computes_its_stages_and_waits_for_the_upstream_of_the_others(tmp_path):
    cfg = DemoConfig.tiny()
    waited: list[str] = []

    def fake_wait(folder, digest):
        waited.append(folder.name)
        return {"name": folder.name, "stage_seconds": 0.0}

    computed: list[str] = []
    mine = {"b", "d"}
    p = Pipeline(tmp_path, "x", cfg, [], None, owns=lambda s: s in mine, wait=fake_wait)
    _chain(p, computed)
    assert computed == ["b", "d"]  # a and c are another lane's
    assert waited == ["a", "c"]    # a before b, c before d; a only once
    # the same chain in one process (no lanes) computes everything, with the same keys
    full = Pipeline(tmp_path / "one", "x", cfg, [], None)
    done: list[str] = []
    _chain(full, done)
    assert done == ["a", "b", "c", "d"] and full.keys == p.keys


def test_wait_for_stage_returns_when_the_other_lane_finishes(tmp_path):
    folder = tmp_path / "s"
    key = {"stage": "s", "params": {}}
    from latentshield.demo.cache import key_digest

    def other_lane():
        time.sleep(0.3)
        cached_stage(folder, key, lambda f: {"value": 7})

    thread = threading.Thread(target=other_lane)
    thread.start()
    start = time.monotonic()
    metrics = wait_for_stage(folder, key_digest(key), poll=0.05)
    thread.join()
    assert metrics["value"] == 7 and time.monotonic() - start >= 0.25


def test_need_waits_once_for_another_lanes_stage_and_never_for_its_own(tmp_path):
    waited: list[str] = []

    def fake_wait(folder, digest):
        waited.append(folder.name)
        return {"name": folder.name, "stage_seconds": 0.0}

    p = Pipeline(tmp_path, "x", DemoConfig.tiny(), [], None, owns=lambda s: s == "b",
                 wait=fake_wait)
    p.run("a", {"n": 1}, [], lambda f: {"name": "a"})
    p.need("a")
    p.need("a")
    p.run("b", {"n": 2}, ["a"], lambda f: {"name": "b"})
    p.need("b")
    assert waited == ["a"]
    alone = Pipeline(tmp_path / "one", "x", DemoConfig.tiny(), [], None, wait=fake_wait)
    alone.run("a", {"n": 1}, [], lambda f: {"name": "a"})
    alone.need("a")
    assert waited == ["a"]  # one process computes everything: nothing to wait for


def test_a_further_lane_waits_for_the_data_it_sizes_its_configs_by(tmp_path):
    """With latent-cbf alone (``demo --experiments latent-cbf``) its seeds-ws lane starts beside
    the main lane, before the demonstrations exist: it must wait for them, not open a store that
    is not there yet (the policy's config is sized by the demonstrations' store)."""

    class Waited(Exception):
        pass

    def fake_wait(folder, digest):
        raise Waited(folder.name)

    p = Pipeline(tmp_path, "latent-cbf", DemoConfig.tiny(), [], None,
                 owns=lambda s: lane_owns("latent-cbf", "seeds-ws", s), wait=fake_wait)
    with pytest.raises(Waited, match="demos"):
        run_experiment(p)
    assert not (tmp_path / "latent-cbf" / "demos").exists()
