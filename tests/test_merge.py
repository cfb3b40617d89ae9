"""merge_stores / merge-data: the union of stores, shuffled, sources kept, mismatches refused."""

import numpy as np
import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.data import EpisodeStore, StoreError, collect, merge_stores


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    collect("dubins-gap", "random", episodes=5, out=root / "a", max_steps=6, seed=0,
            env_overrides={"image_size": 16})
    # another start box (init_* differ) is still the same benchmark
    collect("dubins-gap", "random", episodes=3, out=root / "b", max_steps=6, seed=1,
            env_overrides={"image_size": 16, "init_x": (-1.5, -1.0)})
    collect("dubins-gap", "random", episodes=2, out=root / "c", max_steps=6, seed=2,
            env_overrides={"image_size": 16, "dt": 0.05})
    collect("dubins-gap", "random", episodes=2, out=root / "d", max_steps=6, seed=2,
            env_overrides={"image_size": 24})
    return root


def test_merge_keeps_every_episode_and_records_its_source(stores, tmp_path):
    summary = merge_stores([stores / "a", stores / "b"], tmp_path / "m", seed=3)
    assert summary["episodes"] == 8 and summary["sources"] == [5, 3]
    with EpisodeStore.open(tmp_path / "m") as m, EpisodeStore.open(stores / "a") as a, \
            EpisodeStore.open(stores / "b") as b:
        src = {0: a, 1: b}
        seen = set()
        for i in range(len(m)):
            meta = m.metadata(i)
            seen.add((meta["source"], meta["source_index"]))
            orig = src[meta["source"]].episode(meta["source_index"])
            got = m.episode(i)
            for key in ("image", "action", "state", "failure"):
                assert np.array_equal(got[key], orig[key]), key
        assert seen == {(0, i) for i in range(5)} | {(1, i) for i in range(3)}
        assert m.total_steps == a.total_steps + b.total_steps
        order = [m.metadata(i)["source"] for i in range(len(m))]
    assert order != sorted(order)  # shuffled: the held-out tail mixes sources
    merge_stores([stores / "a", stores / "b"], tmp_path / "m2", seed=3)
    with EpisodeStore.open(tmp_path / "m2") as m2:
        assert [m2.metadata(i)["source"] for i in range(len(m2))] == order
    merge_stores([stores / "a", stores / "b"], tmp_path / "m3", shuffle=False)
    with EpisodeStore.open(tmp_path / "m3") as m3:
        assert [m3.metadata(i)["source"] for i in range(len(m3))] == [0] * 5 + [1] * 3


def test_merge_refuses_other_dynamics_or_layout(stores, tmp_path):
    with pytest.raises(StoreError, match="different benchmark"):
        merge_stores([stores / "a", stores / "c"], tmp_path / "x")
    with pytest.raises(StoreError, match="image_size"):
        merge_stores([stores / "a", stores / "d"], tmp_path / "y")
    with pytest.raises(ValueError):
        merge_stores([], tmp_path / "z")


def test_merge_data_cli(stores, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["merge-data", str(stores / "a"), str(stores / "b"), "--out",
                               str(tmp_path / "m")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["merge-data", str(stores / "a"), str(stores / "c"), "--out",
                               str(tmp_path / "n")])
    assert res.exit_code != 0 and "different benchmark" in res.output
