"""Episode-store integrity: per-chunk checksums, check-store, old stores, safe --overwrite and
resume limits (issue 18, points 5, 6 and 8)."""

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.data import EpisodeStore, StoreError, collect

SIZE = 8
LENGTHS = (5, 7, 3, 9, 6)  # 30 steps; image chunks of 4 steps, other arrays of 8


def _episode(rng, n):
    action = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    action[0] = 0
    return {
        "image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
        "proprio": rng.normal(size=(n, 2)).astype(np.float32),
        "action": action,
        "state": rng.normal(size=(n, 3)),
        "failure": rng.random(n) < 0.3,
        "margin": rng.normal(size=n).astype(np.float32),
    }


def _store(path, seed=0):
    rng = np.random.default_rng(seed)
    eps = [_episode(rng, n) for n in LENGTHS]
    with EpisodeStore.create(path, image_size=SIZE, proprio_dim=2, action_dim=1,
                             image_chunk=4, step_chunk=8) as s:
        s.append_many(eps[:2], [{"i": 0}, {"i": 1}])  # two commits: chunks extended in place
        s.append_many(eps[2:], [{"i": i} for i in range(2, 5)])
    return eps


def _episodes_of_rows(start, stop):
    starts = np.cumsum((0,) + LENGTHS[:-1])
    return [i for i, (a, n) in enumerate(zip(starts, LENGTHS, strict=True))
            if a < stop and a + n > start]


def _chunk_file(path, key, j):
    suffix = "/0/0/0" if key == "image" else ("/0" if key == "state" else "")
    return path / key / "c" / f"{j}{suffix}"


def _flip(file, offset=None, n=8):
    data = bytearray(file.read_bytes())
    at = len(data) // 2 if offset is None else offset
    for i in range(at, min(at + n, len(data))):
        data[i] ^= 0xFF
    file.write_bytes(bytes(data))


def _json_out(result):
    """The JSON summary a command printed (after any progress bar)."""
    return json.loads(result.stdout[result.stdout.index("{"):])


def test_checksummed_store_reads_back_exactly(tmp_path):
    eps = _store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s") as s:
        assert s.has_checksums and s.format_version == 2 and s.verify() == []
        for i, ep in enumerate(eps):
            got = s.episode(i)
            for k, v in ep.items():
                np.testing.assert_array_equal(got[k], v.astype(s.dtype(k)))
        rows = np.array([[0, 29], [13, 4]])
        np.testing.assert_array_equal(s.take("state", rows), s.read("state")[rows])
    index = json.loads((tmp_path / "s" / "index.json").read_text())
    assert len(index["chunk_crc32"]["image"]) == 8 and len(index["chunk_crc32"]["state"]) == 4


@pytest.mark.parametrize("key,j", [("image", 3), ("state", 1), ("margin", 2)])
def test_flipped_bytes_in_a_chunk_raise_a_store_error_naming_episode_and_array(
        tmp_path, key, j):
    path = tmp_path / "s"
    _store(path)
    _flip(_chunk_file(path, key, j))
    c = 4 if key == "image" else 8
    damaged = _episodes_of_rows(j * c, min((j + 1) * c, 30))
    with EpisodeStore.open(path) as s:
        with pytest.raises(StoreError, match=rf"array '{key}' of episode\(s\) ") as info:
            s.read(key)
        assert str(damaged) in str(info.value) and str(path) in str(info.value)
        with pytest.raises(StoreError, match=f"array '{key}'"):
            s.episode(damaged[0])
    with EpisodeStore.open(path) as s:  # a fresh object: a random-row read checks too
        with pytest.raises(StoreError, match=f"array '{key}'"):
            s.take(key, np.array([j * c]))
        intact = [i for i in range(len(LENGTHS)) if i not in damaged]
        s.episode(intact[0], keys=[key])  # other chunks still read


def test_a_chunk_swapped_in_from_another_store_is_detected(tmp_path):
    _store(tmp_path / "a", seed=0)
    _store(tmp_path / "b", seed=1)  # same layout, other data: valid zstd, wrong content
    for key in ("image", "state"):
        shutil.copyfile(_chunk_file(tmp_path / "b", key, 1), _chunk_file(tmp_path / "a", key, 1))
    with EpisodeStore.open(tmp_path / "a") as s:
        with pytest.raises(StoreError, match="does not match the checksum"):
            s.read("image", 4, 8)
        damage = s.verify()
    assert {(d.array, d.chunk) for d in damage} == {("image", 1), ("state", 1)}


def test_a_damaged_zstd_header_is_a_store_error_not_a_runtime_error(tmp_path):
    path = tmp_path / "s"
    _store(path)
    _flip(_chunk_file(path, "image", 0), offset=0, n=4)  # the zstd magic number
    with EpisodeStore.open(path) as s:
        with pytest.raises(StoreError, match=r"array 'image' of episode\(s\) \[0\].*cannot be "
                                             "decoded"):
            s.episode(0)


def test_check_store_reports_exactly_the_damaged_episodes(tmp_path):
    path = tmp_path / "s"
    _store(path)
    ok = CliRunner().invoke(main, ["check-store", str(path)])
    assert ok.exit_code == 0, ok.output
    report = _json_out(ok)
    assert report["ok"] and report["checksums"] and report["damaged_episodes"] == []
    assert report["chunks_checked"] == 8 + 9 * 4
    _flip(_chunk_file(path, "image", 4))  # rows 16..19: episode 3 only
    _flip(_chunk_file(path, "margin", 0), offset=0, n=4)  # rows 0..7: episodes 0 and 1
    bad = CliRunner().invoke(main, ["check-store", str(path)])
    assert bad.exit_code == 1, bad.output
    report = _json_out(bad)
    assert not report["ok"] and report["damaged_episodes"] == [0, 1, 3]
    chunks = {(d["array"], d["chunk"]): d for d in report["damaged_chunks"]}
    assert set(chunks) == {("image", 4), ("margin", 0)}
    assert chunks[("image", 4)]["episodes"] == [3] and chunks[("image", 4)]["rows"] == [16, 20]
    assert "cannot be decoded" in chunks[("margin", 0)]["problem"]


def _as_version_1(path):
    """Rewrite a store's manifest and commit record exactly as format version 1 wrote them."""
    root = json.loads((path / "zarr.json").read_text())
    root["attributes"]["latentshield"]["version"] = 1
    (path / "zarr.json").write_text(json.dumps(root))
    index = json.loads((path / "index.json").read_text())
    index.pop("chunk_crc32")
    index["version"] = 1
    (path / "index.json").write_text(json.dumps(index))


def test_a_version_1_store_opens_appends_and_check_store_says_it_has_no_checksums(tmp_path):
    path = tmp_path / "old"
    eps = _store(path)
    _as_version_1(path)
    with EpisodeStore.open(path) as s:
        assert not s.has_checksums and s.format_version == 1
        np.testing.assert_array_equal(s.episode(3)["image"], eps[3]["image"])
    with EpisodeStore.open(path, mode="a") as s:
        s.append(_episode(np.random.default_rng(9), 4))
    assert "chunk_crc32" not in json.loads((path / "index.json").read_text())
    r = CliRunner().invoke(main, ["check-store", str(path)])
    assert r.exit_code == 0, r.output
    report = _json_out(r)
    assert report["checksums"] is False and "no checksums" in report["note"]
    assert report["format_version"] == 1 and report["episodes"] == 6


def test_check_store_of_a_folder_that_is_no_store_is_a_clear_error(tmp_path):
    (tmp_path / "x").mkdir()
    r = CliRunner().invoke(main, ["check-store", str(tmp_path / "x")])
    assert r.exit_code != 0 and "not an episode store" in r.output


# ---------------------------------------------------------------------- --overwrite
COLLECT = ["collect", "--env", "dubins-anysafe", "--episodes", "1", "--size", "16",
           "--max-steps", "5"]


def test_overwrite_never_deletes_a_folder_that_only_looks_like_a_store(tmp_path):
    photos = tmp_path / "photos"
    (photos / "image").mkdir(parents=True)
    (photos / "image" / "cat.png").write_bytes(b"\x89PNG cat")
    r = CliRunner().invoke(main, [*COLLECT, "--overwrite", "--out", str(photos)])
    assert r.exit_code != 0 and "refusing to overwrite" in r.output
    assert "not an episode store" in r.output
    assert (photos / "image" / "cat.png").read_bytes() == b"\x89PNG cat"


def test_overwrite_refuses_a_store_holding_a_foreign_file_and_deletes_nothing(tmp_path):
    out = tmp_path / "s"
    assert CliRunner().invoke(main, [*COLLECT, "--out", str(out)]).exit_code == 0
    (out / "image" / "c" / "notes.txt").write_text("mine")  # inside an array's folder
    r = CliRunner().invoke(main, [*COLLECT, "--overwrite", "--out", str(out)])
    assert r.exit_code != 0 and "not the store's own" in r.output
    assert "image/c/notes.txt" in r.output
    assert (out / "image" / "c" / "notes.txt").read_text() == "mine"
    assert (out / "index.json").is_file()  # nothing of the store was deleted either
    (out / "image" / "c" / "notes.txt").unlink()
    r = CliRunner().invoke(main, [*COLLECT, "--overwrite", "--out", str(out), "--seed", "3"])
    assert r.exit_code == 0, r.output
    with EpisodeStore.open(out) as s:
        assert s.attrs["collection"]["seed"] == 3


# ---------------------------------------------------------------------- resume limits
def test_resume_with_fewer_episodes_than_stored_is_refused(tmp_path):
    kw = {"max_steps": 5, "env_overrides": {"image_size": 16}}
    collect("dubins-anysafe", "random", episodes=3, out=tmp_path / "s", **kw)
    with pytest.raises(StoreError, match="already holds 3 episodes, more than the 2 asked for"):
        collect("dubins-anysafe", "random", episodes=2, out=tmp_path / "s", resume=True, **kw)
    summary = collect("dubins-anysafe", "random", episodes=3, out=tmp_path / "s", resume=True,
                      **kw)
    assert summary["episodes"] == 3 and summary["new_episodes"] == 0
    r = CliRunner().invoke(main, ["collect", "--env", "dubins-anysafe", "--episodes", "1",
                                  "--size", "16", "--max-steps", "5", "--resume", "--out",
                                  str(tmp_path / "s")])
    assert r.exit_code != 0 and "already holds 3 episodes" in r.output
