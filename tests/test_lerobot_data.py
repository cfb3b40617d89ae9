"""LeRobot v3.0 datasets in and out: a hand-written v3 layout (image and video features), the
action shift, a tiny world model trained on the import, the round trip, and the refusals."""

import io
import json

import numpy as np
import pytest
from click.testing import CliRunner

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
PIL = pytest.importorskip("PIL.Image")

from latentshield.cli import main  # noqa: E402
from latentshield.data import EpisodeStore  # noqa: E402
from latentshield.data.lerobot import LeRobotError, export_lerobot, import_lerobot  # noqa: E402

LENGTHS = (5, 7, 6)
FPS = 10
IMAGE_KEY = "observation.images.top"


def _episodes(lengths=LENGTHS, side=(16, 16), seed=0, action_scale=1.0):
    """Per episode: frames (T, H, W, 3) uint8, state (T, 2), action (T, 1), collision (T,)."""
    rng = np.random.default_rng(seed)
    out = []
    for t in lengths:
        out.append({
            "frames": rng.integers(0, 256, (t, *side, 3), dtype=np.uint8),
            "state": rng.normal(size=(t, 2)).astype(np.float32),
            "action": (action_scale * rng.uniform(-1, 1, (t, 1))).astype(np.float32),
            "collision": (rng.uniform(size=t) < 0.4).astype(np.int64),
        })
    return out


def _png(frame):
    buf = io.BytesIO()
    PIL.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _write_mp4(path, frames):
    av = pytest.importorskip("av")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb", rate=FPS)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
        s.options = {"crf": "0", "preset": "ultrafast"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_v3(root, episodes, *, video=False, version="v3.0", meta_lengths=None):
    """A LeRobot v3.0 dataset written by hand, as lerobot lays it out: all episodes in
    data/chunk-000/file-000.parquet (and, with `video`, videos/<key>/chunk-000/file-000.mp4)."""
    side = list(episodes[0]["frames"].shape[1:])
    n = sum(len(e["action"]) for e in episodes)
    features = {
        IMAGE_KEY: {"dtype": "video" if video else "image", "shape": side,
                    "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": [1], "names": ["steer"]},
        "is_collision": {"dtype": "int64", "shape": [1], "names": None},
        **{k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
           for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")},
    }
    if video:
        features[IMAGE_KEY]["info"] = {"video.codec": "h264", "video.fps": FPS}
    info = {"codebase_version": version, "robot_type": "toy", "total_episodes": len(episodes),
            "total_frames": n, "total_tasks": 1, "chunks_size": 1000,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": FPS,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                           if video else None),
            "features": features}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    pq.write_table(pa.table({"task_index": [0], "task": ["push the block"]}),
                   root / "meta" / "tasks.parquet")
    cols = {k: [] for k in ("observation.state", "action", "is_collision", "timestamp",
                            "frame_index", "episode_index", "index", "task_index")}
    images, metas, start, t0 = [], [], 0, 0.0
    for e, ep in enumerate(episodes):
        t = len(ep["action"])
        cols["observation.state"] += ep["state"].tolist()
        cols["action"] += ep["action"][:, 0].tolist()
        cols["is_collision"] += ep["collision"].tolist()
        cols["timestamp"] += (np.arange(t) / FPS).tolist()
        cols["frame_index"] += list(range(t))
        cols["episode_index"] += [e] * t
        cols["index"] += list(range(start, start + t))
        cols["task_index"] += [0] * t
        images += [{"bytes": _png(f), "path": None} for f in ep["frames"]]
        meta = {"episode_index": e, "tasks": ["push the block"],
                "length": t if meta_lengths is None else meta_lengths[e],
                "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": start,
                "dataset_to_index": start + t, "stats/action/min": [float(ep["action"].min())],
                "stats/action/max": [float(ep["action"].max())]}
        if video:
            meta.update({f"videos/{IMAGE_KEY}/chunk_index": 0,
                         f"videos/{IMAGE_KEY}/file_index": 0,
                         f"videos/{IMAGE_KEY}/from_timestamp": t0,
                         f"videos/{IMAGE_KEY}/to_timestamp": t0 + t / FPS})
        metas.append(meta)
        start, t0 = start + t, t0 + t / FPS
    table = {"observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32())),
             "action": pa.array(cols["action"], pa.float32()),
             "is_collision": pa.array(cols["is_collision"], pa.int64()),
             "timestamp": pa.array(cols["timestamp"], pa.float32()),
             **{k: pa.array(cols[k], pa.int64())
                for k in ("frame_index", "episode_index", "index", "task_index")}}
    if video:
        _write_mp4(root / "videos" / IMAGE_KEY / "chunk-000" / "file-000.mp4",
                   np.concatenate([ep["frames"] for ep in episodes]))
    else:
        table[IMAGE_KEY] = pa.array(images, pa.struct([("bytes", pa.binary()),
                                                       ("path", pa.string())]))
    pq.write_table(pa.table(table), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(metas),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


def _check_store(store_path, episodes):
    with EpisodeStore.open(store_path) as s:
        assert len(s) == len(episodes) and s.image_size == 16
        for i, ep in enumerate(episodes):
            got = s.episode(i)
            np.testing.assert_array_equal(got["image"], ep["frames"])
            np.testing.assert_array_equal(got["proprio"], ep["state"])
            # store row t holds a_{t-1}; row 0 holds zeros; LeRobot's last action is dropped
            np.testing.assert_array_equal(got["action"][0], [0.0])
            np.testing.assert_array_equal(got["action"][1:], ep["action"][:-1])
            np.testing.assert_array_equal(got["failure"], ep["collision"] != 0)
            np.testing.assert_array_equal(got["margin"], np.where(ep["collision"], -1, 1))
            assert got["is_first"][0] and not got["is_first"][1:].any()
            assert s.metadata(i) == {"lerobot_episode_index": i, "tasks": ["push the block"]}
        return s.attrs


@pytest.fixture()
def imported(tmp_path):
    episodes = _episodes()
    root = write_v3(tmp_path / "ds", episodes)
    summary = import_lerobot(root, tmp_path / "store", image_key=IMAGE_KEY,
                             failure_key="is_collision")
    return episodes, tmp_path / "store", summary


def test_import_maps_frames_actions_and_failures(imported):
    episodes, store, summary = imported
    attrs = _check_store(store, episodes)
    assert summary["episodes"] == 3 and summary["steps"] == sum(LENGTHS)
    assert summary["proprio_key"] == "observation.state" and summary["fps"] == FPS
    assert attrs["lerobot"]["fps"] == FPS and attrs["lerobot"]["action_scale"] is None


def test_imported_store_trains_a_tiny_world_model(imported, tmp_path):
    from latentshield.worldmodels.rssm import RSSMConfig
    from latentshield.worldmodels.train import train_world_model

    _, store, _ = imported
    cfg = RSSMConfig.tiny(steps=2, seq_len=4, batch_size=2, proprio_dim=2, action_dim=1,
                          checkpoint_every=2)
    run = train_world_model(store, tmp_path / "wm", cfg)
    assert (run / "config.json").is_file()


def test_export_then_import_round_trips_frames_and_actions(imported, tmp_path):
    episodes, store, _ = imported
    out = tmp_path / "exported"
    r = CliRunner().invoke(main, ["export-lerobot", str(store), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["last_action"] == "repeat"
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(LENGTHS)
    assert info["features"]["observation.image"]["dtype"] == "image"
    assert info["splits"] == {"train": "0:3"} and info["robot_type"] == "toy"
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == sum(LENGTHS)
    assert set(info["features"]) == set(data.column_names)
    metas = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert metas["length"].to_pylist() == list(LENGTHS)
    assert metas["dataset_to_index"].to_pylist() == np.cumsum(LENGTHS).tolist()
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert np.asarray(stats["observation.image"]["mean"]).shape == (3, 1, 1)
    assert stats["action"]["count"] == [sum(LENGTHS)]
    assert pq.read_table(out / "meta" / "tasks.parquet")["task"].to_pylist()
    # LeRobot actions: the originals, except each episode's last, which repeats the previous one
    actions = data["action"].to_numpy()
    ep_index = data["episode_index"].to_numpy()
    for e, ep in enumerate(episodes):
        a = actions[ep_index == e]
        np.testing.assert_array_equal(a[:-1], ep["action"][:-1, 0])
        assert a[-1] == a[-2]
    r = CliRunner().invoke(main, ["import-lerobot", str(out), "--image-key", "observation.image",
                                  "--failure-key", "failure", "--out", str(tmp_path / "again")])
    assert r.exit_code == 0, r.output
    with EpisodeStore.open(store) as a, EpisodeStore.open(tmp_path / "again") as b:
        assert len(a) == len(b)
        for i in range(len(a)):
            x, y = a.episode(i), b.episode(i)
            for k in ("image", "proprio", "action", "failure", "is_first", "reward"):
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
            np.testing.assert_allclose(x["state"], y["state"], rtol=1e-6)


def test_video_features_are_decoded(tmp_path):
    pytest.importorskip("av")
    episodes = _episodes(seed=1)
    root = write_v3(tmp_path / "ds", episodes, video=True)
    import_lerobot(root, tmp_path / "store", image_key=IMAGE_KEY, failure_key="is_collision")
    _check_store(tmp_path / "store", episodes)  # lossless libx264rgb: the same frames


def test_failure_fn_and_normalized_actions(tmp_path, monkeypatch):
    episodes = _episodes(action_scale=3.0)
    root = write_v3(tmp_path / "ds", episodes)
    (tmp_path / "mylabels.py").write_text(
        "def failure(cols):\n    return cols['observation.state'][:, 0] > 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    args = ["import-lerobot", str(root), "--image-key", IMAGE_KEY, "--failure-fn",
            "mylabels:failure", "--out", str(tmp_path / "store")]
    r = CliRunner().invoke(main, args)
    assert r.exit_code != 0 and "--normalize-actions" in r.output and "range over" in r.output
    assert not (tmp_path / "store").exists()
    r = CliRunner().invoke(main, [*args, "--normalize-actions"])
    assert r.exit_code == 0, r.output
    lo = min(ep["action"].min() for ep in episodes)
    hi = max(ep["action"].max() for ep in episodes)
    with EpisodeStore.open(tmp_path / "store") as s:
        assert np.abs(s.read("action")).max() <= 1 + 1e-6
        assert s.attrs["lerobot"]["failure_fn"] == "mylabels:failure"
        np.testing.assert_array_equal(s.episode(1)["failure"], episodes[1]["state"][:, 0] > 0)
        ep0 = s.episode(0)["action"][1:, 0]
        np.testing.assert_allclose(ep0, (episodes[0]["action"][:-1, 0] - (hi + lo) / 2)
                                   / ((hi - lo) / 2), atol=1e-6)
    export_lerobot(tmp_path / "store", tmp_path / "out")  # export undoes the scaling
    data = pq.read_table(tmp_path / "out" / "data" / "chunk-000" / "file-000.parquet")
    a = data["action"].to_numpy()[data["episode_index"].to_numpy() == 0]
    np.testing.assert_allclose(a[:-1], episodes[0]["action"][:-1, 0], atol=1e-5)


def test_non_square_frames_are_refused_or_resized(tmp_path):
    episodes = _episodes(lengths=(5, 6), side=(16, 24))
    root = write_v3(tmp_path / "ds", episodes)
    with pytest.raises(LeRobotError, match="16×24, not square; pass --image-size"):
        import_lerobot(root, tmp_path / "a", image_key=IMAGE_KEY, failure_key="is_collision")
    summary = import_lerobot(root, tmp_path / "b", image_key=IMAGE_KEY,
                             failure_key="is_collision", image_size=8)
    assert summary["image_size"] == 8
    with EpisodeStore.open(tmp_path / "b") as s:
        assert s.read("image").shape == (11, 8, 8, 3)


def test_bad_datasets_are_refused(tmp_path):
    episodes = _episodes()
    old = write_v3(tmp_path / "old", episodes, version="v2.1")
    with pytest.raises(LeRobotError, match="codebase_version 'v2.1'"):
        import_lerobot(old, tmp_path / "s1", image_key=IMAGE_KEY, failure_key="is_collision")
    root = write_v3(tmp_path / "ds", episodes)
    r = CliRunner().invoke(main, ["import-lerobot", str(root), "--image-key", "observation.cam",
                                  "--failure-key", "is_collision", "--out", str(tmp_path / "s2")])
    assert r.exit_code == 1 and "no feature 'observation.cam'" in r.output
    assert IMAGE_KEY in r.output and "observation.state" in r.output
    r = CliRunner().invoke(main, ["import-lerobot", str(root), "--image-key", IMAGE_KEY,
                                  "--out", str(tmp_path / "s3")])
    assert r.exit_code != 0 and "exactly one of --failure-key and --failure-fn" in r.output
    bad = write_v3(tmp_path / "bad", episodes, meta_lengths=(5, 8, 6))
    with pytest.raises(LeRobotError, match="episode 1 has length 8 in meta/episodes but 7"):
        import_lerobot(bad, tmp_path / "s4", image_key=IMAGE_KEY, failure_key="is_collision")
    with pytest.raises(LeRobotError, match="returned shape"):  # a late error removes the store
        import_lerobot(root, tmp_path / "s6", image_key=IMAGE_KEY,
                       failure_fn=lambda cols: np.zeros(len(cols["index"]) + 1, bool))
    assert not (tmp_path / "s6").exists()
    import_lerobot(root, tmp_path / "s5", image_key=IMAGE_KEY, failure_key="is_collision")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep")
    with pytest.raises(LeRobotError, match="not an empty folder"):
        export_lerobot(tmp_path / "s5", tmp_path / "full")
