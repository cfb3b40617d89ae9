"""LeRobot datasets (format v3.0) in and out of an episode store, without lerobot itself.

Read and written with pyarrow, video frames decoded with PyAV (``pip install
'latentshield[lerobot]'``). A v3 root holds ``meta/info.json`` (``codebase_version``, ``fps``,
``features``, paths), ``meta/tasks.parquet``, ``meta/episodes/chunk-*/file-*.parquet`` (one row
per episode: ``length``, file indices, video timestamps, ``stats/<feature>/<stat>``),
``meta/stats.json``, ``data/chunk-*/file-*.parquet`` (one row per frame, many episodes per file)
and ``videos/<key>/chunk-*/file-*.mp4``.

Mapping (T = an episode's length, S the image side, P / A / D proprio, action, state widths):

* Steps. LeRobot's row t holds (o_t, a_t); the store's holds o_t with a_{t−1}. Import: store
  ``action[0] = 0`` and ``action[t] = a_{t−1}``; the last action a_{T−1}, followed by no
  observation, is dropped. Export: LeRobot ``action[t] = store action[t+1]``, and the last
  row, which the store does not hold, repeats the one before (`LAST_ACTION` "repeat":
  ``action[T−1] = action[T−2]``; zeros for a one-frame episode). So import → export → import
  gives the same store, and export → import keeps all actions but each episode's last.
  ``next.reward`` shifts alike (store ``reward[t] = next.reward[t−1]``; export writes 0 last);
  ``next.done`` on the last row is ``is_terminal``, and back.
* ``image`` (T, S, S, 3) uint8 ← ``--image-key``: an ``image`` feature (PNG/JPEG bytes, read
  as RGB) or a ``video`` one (the mp4 frame nearest ``from_timestamp + timestamp``, within
  half a frame). Frames must be square unless `image_size` is given: then they are
  centre-cropped to the short side and resized to S × S (area averaging). Export writes
  lossless PNG ``image`` features.
* ``proprio`` (T, P) float32 ← ``--proprio-key`` (default ``observation.state`` if present, else
  one zero column: the store needs P ≥ 1); ``state`` (T, D) float64 ← ``--state-key`` (default
  ``observation.environment_state`` if present, else the proprio). Export writes both back.
* ``failure`` (T,) bool ← a bool/int column ``--failure-key`` (non-zero: failure) or
  ``--failure-fn MODULE:FN``, called per episode with {feature: (T, ...) array, LeRobot's row
  order, images left out} and returning (T,) bools; unshifted (it labels o_t's state).
  ``margin`` is its sign only: −1 in failure, +1 elsewhere. Export writes a bool ``failure``.
* Actions must lie in [−1, 1] in the store: otherwise the import is refused with the observed
  range, unless `normalize_actions` maps each dimension's [min, max] onto [−1, 1], recording
  centre and half-range in the store's attrs (``lerobot``) so that export restores the units.

Refused (`LeRobotError`, a ``ValueError``): a ``codebase_version`` other than v3.x, a missing key
(listing the available ones), data rows that do not match an episode's ``length``, non-square
frames, actions out of range, an export into a non-empty folder.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["LAST_ACTION", "LeRobotError", "export_lerobot", "import_lerobot", "load_failure_fn",
           "read_info"]

CODEBASE_VERSION = "v3.0"
LAST_ACTION = "repeat"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNKS_SIZE, DATA_FILE_MB = 1000, 100


class LeRobotError(ValueError):
    """A LeRobot dataset that cannot be read as asked, or an export that would overwrite."""


def _need(module: str):
    """Import an optional dependency (pyarrow, PyAV) or say how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        name = {"av": "PyAV (video features)"}.get(module, module.split(".")[0])
        raise ImportError(f"LeRobot needs {name}: pip install 'latentshield[lerobot]'") from None


# ---------------------------------------------------------------------- reading
def read_info(root: str | Path) -> dict[str, Any]:
    """``meta/info.json`` of the dataset at `root`, refused unless its version is v3.x."""
    path = Path(root) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise LeRobotError(f"{root}: not a LeRobot dataset ({path}: {e})") from None
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if not isinstance(version, str) or not version.startswith("v3."):
        raise LeRobotError(f"{root}: codebase_version {version!r}; only LeRobot format v3.x is "
                           "read (convert older datasets with lerobot's v2.1 → v3.0 script)")
    if not isinstance(info.get("features"), dict) or not info.get("fps"):
        raise LeRobotError(f"{path}: 'features' and 'fps' are required")
    return info


def _columns(col) -> np.ndarray:
    """A pyarrow column of T scalars → (T,), of T fixed-length lists → (T, n)."""
    pa = _need("pyarrow")
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if col.null_count:
        raise LeRobotError("a column holds nulls")
    n, t = len(col), pa.types
    while t.is_list(col.type) or t.is_large_list(col.type) or t.is_fixed_size_list(col.type):
        col = col.flatten()
    values = col.to_numpy(zero_copy_only=False)
    return values if len(values) == n else values.reshape(n, -1)


def _square(frame: np.ndarray, size: int | None, what: str) -> np.ndarray:
    """(H, W, 3) uint8 → (S, S, 3): unchanged when square and `size` is None or H, else
    centre-cropped to the short side and resized to `size` (area averaging)."""
    h, w = frame.shape[:2]
    if size is None or (h == w == size):
        if h != w:
            raise LeRobotError(f"{what}: frames are {h}×{w}, not square; pass --image-size S "
                               "to centre-crop them to a square and resize to S×S")
        return frame
    from PIL import Image

    s, top, left = min(h, w), (h - min(h, w)) // 2, (w - min(h, w)) // 2
    img = Image.fromarray(frame[top:top + s, left:left + s])
    return np.asarray(img.resize((size, size), Image.Resampling.BOX))


def _png(frame: np.ndarray) -> bytes:
    """(S, S, 3) uint8 → PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _decode_images(col, root: Path, size: int | None, what: str) -> np.ndarray:
    """An image-struct column {bytes, path} of T frames → (T, S, S, 3) uint8 RGB."""
    from PIL import Image

    frames = []
    for cell in col.to_pylist():
        data, rel = (cell.get("bytes"), cell.get("path")) if cell else (None, None)
        if data is None and not rel:
            raise LeRobotError(f"{what}: an image cell holds neither bytes nor a path")
        with Image.open(io.BytesIO(data) if data is not None else root / rel) as img:
            frames.append(_square(np.asarray(img.convert("RGB")), size, what))
    return np.stack(frames)


def _decode_video(path: Path, times: np.ndarray, fps: float, size: int | None,
                  what: str) -> np.ndarray:
    """The frames of the video at `path` nearest to `times` (T,) seconds, within half a frame
    → (T, S, S, 3) uint8."""
    av, tol, got_t, got = _need("av"), 0.5 / fps, [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if times[0] > tol:
                container.seek(int((times[0] - tol) / stream.time_base), stream=stream,
                               backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else frame.time
                if t > times[-1] + tol:
                    break
                if t >= times[0] - tol:
                    got_t.append(t)
                    got.append(frame.to_ndarray(format="rgb24"))
    except (OSError, av.FFmpegError) as e:
        raise LeRobotError(f"{what}: cannot decode {path} ({e})") from None
    got_times = np.asarray(got_t + [np.inf])
    nearest = np.abs(got_times[None, :] - times[:, None]).argmin(axis=1)
    off = np.abs(got_times[nearest] - times)
    if not got or (off > tol).any():
        t = float(times[int(off.argmax())])
        raise LeRobotError(f"{what}: {path} has no frame within {tol:.4f} s of {t:.4f} s")
    return np.stack([_square(got[j], size, what) for j in nearest])


def load_failure_fn(spec: str) -> Callable[[dict[str, np.ndarray]], Any]:
    """``MODULE:FN`` → the function FN of the importable module MODULE."""
    module, _, name = spec.partition(":")
    try:
        fn = getattr(importlib.import_module(module), name) if module and name else None
    except (ImportError, AttributeError) as e:
        raise LeRobotError(f"--failure-fn {spec}: {e}") from None
    if not callable(fn):
        raise LeRobotError(f"--failure-fn must name a function as MODULE:FN, got {spec!r}")
    return fn


class _Dataset:
    """The episodes of the v3 dataset at `root`: metadata, and where each one's rows are."""

    def __init__(self, root: Path) -> None:
        pq = _need("pyarrow.parquet")
        self.root, self.info = root, read_info(root)
        self.features: dict[str, dict] = self.info["features"]
        self.fps = float(self.info["fps"])
        metas = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        self.files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
        if not metas or not self.files:
            raise LeRobotError(f"{root}: no meta/episodes/ or data/ parquet files")
        self.episodes = sorted((r for f in metas for r in pq.read_table(f).to_pylist()),
                               key=lambda r: int(r["episode_index"]))
        self.where, frames = {}, {}
        for f in self.files:
            t = pq.read_table(f, columns=["episode_index", "frame_index"])
            eps, idx = _columns(t[0]), _columns(t[1])
            for e in np.unique(eps).tolist():
                self.where[e], frames[e] = f, np.sort(idx[eps == e])
        for meta in self.episodes:  # data rows must match meta/episodes before anything is read
            e = int(meta["episode_index"])
            got = frames.get(e, np.zeros(0, np.int64))
            n = int(meta.get("length", len(got)))
            if len(got) != n or not np.array_equal(got, np.arange(n)):
                raise LeRobotError(f"{root}: episode {e} has length {n} in meta/episodes but "
                                   f"{len(got)} data rows (frame_index "
                                   f"{got.min(initial=0)}..{got.max(initial=-1)})")
        self._cached: tuple[Path, Any] | None = None

    def check_key(self, key: str, what: str) -> None:
        if key not in self.features:
            raise LeRobotError(f"{self.root}: no feature {key!r} ({what}); the dataset has "
                               f"{sorted(self.features)}")

    def rows(self, e: int):
        """The data rows (a pyarrow table) of episode `e` in frame order."""
        pa, pq = _need("pyarrow"), _need("pyarrow.parquet")
        if self._cached is None or self._cached[0] != self.where[e]:
            self._cached = (self.where[e], pq.read_table(self.where[e]))
        rows = self._cached[1].filter(pa.array(_columns(self._cached[1]["episode_index"]) == e))
        return rows.take(pa.array(np.argsort(_columns(rows["frame_index"]), kind="stable")))

    def images(self, key: str, meta: dict[str, Any], rows, size: int | None) -> np.ndarray:
        """The frames of feature `key` for episode `meta` → (T, S, S, 3) uint8."""
        what = f"episode {meta['episode_index']} {key!r}"
        if self.features[key].get("dtype") != "video":
            return _decode_images(rows[key], self.root, size, what)
        loc = [meta.get(f"videos/{key}/{k}") for k in ("chunk_index", "file_index",
                                                         "from_timestamp")]
        if None in loc:
            raise LeRobotError(f"{what}: meta/episodes lacks videos/{key}/* columns")
        rel = str(self.info.get("video_path") or VIDEO_PATH).format(
            video_key=key, chunk_index=int(loc[0]), file_index=int(loc[1]))
        times = float(loc[2]) + _columns(rows["timestamp"]).astype(np.float64)
        return _decode_video(self.root / rel, times, self.fps, size, what)


def _action_scale(ds: _Dataset, normalize: bool) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """(A,) min and max of the dataset's actions, and the scale mapping them onto [−1, 1]
    (None without `normalize`, where a range outside [−1, 1] is refused)."""
    pq = _need("pyarrow.parquet")
    actions = np.concatenate([_columns(pq.read_table(f, columns=["action"])[0])
                              for f in ds.files]).astype(np.float64)
    actions = actions.reshape(len(actions), -1)
    lo, hi = actions.min(axis=0), actions.max(axis=0)
    if normalize:
        half = np.where(hi > lo, (hi - lo) / 2, 1.0)
        return lo, hi, {"centre": ((hi + lo) / 2).tolist(), "half_range": half.tolist()}
    if lo.min() < -1 or hi.max() > 1:
        raise LeRobotError(f"{ds.root}: actions range over [{lo.min():.4g}, {hi.max():.4g}] "
                           f"(per dimension min {lo.round(4).tolist()}, max "
                           f"{hi.round(4).tolist()}); the store needs [-1, 1]: pass "
                           "--normalize-actions to map each dimension's [min, max] onto it")
    return lo, hi, None


def _episode(cols: dict[str, np.ndarray], image: np.ndarray, keys: dict[str, str | None],
             scale: dict | None, failure_fn: Callable | None) -> dict[str, np.ndarray]:
    """One episode's LeRobot columns {feature: (T, ...)} and frames → the store's arrays."""
    n = len(image)
    act = cols["action"].astype(np.float64).reshape(n, -1)
    if scale is not None:
        act = (act - np.asarray(scale["centre"])) / np.asarray(scale["half_range"])
    action = np.zeros(act.shape, np.float32)
    action[1:] = act[:-1]  # store row t holds a_{t-1}; LeRobot's last action is dropped
    pk, sk, fk = keys["proprio"], keys["state"], keys["failure"]
    proprio = (np.zeros((n, 1)) if pk is None else cols[pk].reshape(n, -1)).astype(np.float32)
    state = (proprio if sk is None else cols[sk].reshape(n, -1)).astype(np.float64)
    failure = (cols[fk].reshape(n, -1)[:, 0] != 0 if fk is not None
               else np.asarray(failure_fn(dict(cols))).astype(bool))
    if failure.shape != (n,):
        raise LeRobotError(f"--failure-fn returned shape {failure.shape} for an episode of "
                           f"{n} frames; expected ({n},)")
    reward, terminal = np.zeros(n, np.float32), np.zeros(n, bool)
    reward[1:] = cols["next.reward"].reshape(n)[:-1] if "next.reward" in cols else 0
    terminal[-1] = "next.done" in cols and bool(cols["next.done"].reshape(n)[-1])
    return {"image": image, "proprio": proprio, "action": action, "state": state,
            "failure": failure, "margin": np.where(failure, -1.0, 1.0), "reward": reward,
            "is_terminal": terminal}


def import_lerobot(root: str | Path, out: str | Path, *, image_key: str,
                   failure_key: str | None = None, failure_fn: str | Callable | None = None,
                   proprio_key: str | None = None, state_key: str | None = None,
                   image_size: int | None = None, normalize_actions: bool = False,
                   overwrite: bool = False, progress: Callable[[int], None] | None = None
                   ) -> dict[str, Any]:
    """Read the LeRobot v3 dataset at `root` into a new episode store at `out` (the mapping is
    the module docstring's); returns a JSON summary. Exactly one of `failure_key` and
    `failure_fn` (a callable or ``"MODULE:FN"``) labels failures. `progress(n)` counts
    episodes. Keys, lengths and the action range are checked before the store is created; a
    later failure (an undecodable frame) removes the new store."""
    from latentshield.data import format as fmt
    from latentshield.data.store import EpisodeStore

    root, out = Path(root), Path(out)
    if (failure_key is None) == (failure_fn is None):
        raise LeRobotError("give exactly one of --failure-key and --failure-fn")
    ds = _Dataset(root)
    ds.check_key(image_key, "--image-key")
    if (dtype := ds.features[image_key].get("dtype")) not in ("image", "video"):
        raise LeRobotError(f"--image-key {image_key!r} has dtype {dtype!r}, not image/video")
    ds.check_key("action", "the actions")
    if proprio_key is None and "observation.state" in ds.features:
        proprio_key = "observation.state"
    if state_key is None and "observation.environment_state" in ds.features:
        state_key = "observation.environment_state"
    keys = {"proprio": proprio_key, "state": state_key, "failure": failure_key}
    for what, key in keys.items():
        if key is not None:
            ds.check_key(key, f"--{what}-key")
    fn_name = failure_fn if not callable(failure_fn) else getattr(failure_fn, "__qualname__", "?")
    failure_fn = load_failure_fn(failure_fn) if isinstance(failure_fn, str) else failure_fn
    lo, hi, scale = _action_scale(ds, normalize_actions)
    attrs = {"lerobot": {
        "source": str(root.resolve()), "codebase_version": ds.info["codebase_version"],
        "fps": ds.fps, "robot_type": ds.info.get("robot_type"), "image_key": image_key,
        **{f"{k}_key": v for k, v in keys.items()}, "failure_fn": fn_name,
        "action_scale": scale, "last_action": "dropped on import"}}
    store, buffer, steps, failures = None, [], 0, 0
    try:
        for i, meta in enumerate(ds.episodes):
            e = int(meta["episode_index"])
            rows = ds.rows(e)
            cols = {k: _columns(rows[k]) for k in rows.column_names
                    if ds.features.get(k, {}).get("dtype") not in ("image", "video")}
            ep = _episode(cols, ds.images(image_key, meta, rows, image_size), keys, scale,
                          failure_fn)
            tasks = list(meta.get("tasks") or [])
            buffer.append((ep, {"lerobot_episode_index": e, "tasks": tasks}))
            steps, failures = steps + len(ep["image"]), failures + int(ep["failure"].sum())
            dims = {f"{k}_dim": ep[k].shape[1] for k in ("proprio", "action", "state")}
            if store is None:  # an empty store is falsy
                store = EpisodeStore.create(out, image_size=ep["image"].shape[1], **dims,
                                            attrs=attrs, overwrite=overwrite)
            if sum(e["image"].nbytes for e, _ in buffer) >= 64 << 20 or i == len(ds.episodes) - 1:
                store.append_many([e for e, _ in buffer], [m for _, m in buffer])
                if progress is not None:
                    progress(len(buffer))
                buffer = []
    except BaseException:
        if store is not None:
            store.close()
            with contextlib.suppress(Exception):  # the original error is the one to report
                fmt.remove_store_dir(out)
        raise
    store.close()
    return {"source": str(root), "out": str(out), "episodes": len(ds.episodes), "steps": steps,
            "failure_steps": failures, "image_size": store.image_size, "proprio_key": proprio_key,
            "state_key": state_key, "action_range": [lo.tolist(), hi.tolist()],
            "normalized_actions": scale is not None, "fps": ds.fps}


# ---------------------------------------------------------------------- writing
def _stats(x: np.ndarray, image: bool = False) -> dict[str, Any]:
    """{min, max, mean, std, count} of (T, ...) values per dimension; of (T, S, S, 3) images
    per channel in [0, 1], shaped (3, 1, 1) as LeRobot writes them."""
    count, shape = len(x), ((3, 1, 1) if image else (-1,))
    x = x.reshape(-1, 3) / 255.0 if image else x.reshape(count, -1).astype(np.float64)
    out = {k: f(x, 0).reshape(shape).tolist() for k, f in
           (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std))}
    return {**out, "count": [count]}


def _merge_stats(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Dataset statistics from per-episode ones (pooled mean and variance)."""
    w = np.asarray([p["count"][0] for p in parts], np.float64)[:, None]
    shape = np.asarray(parts[0]["mean"]).shape
    a = {k: np.stack([np.asarray(p[k], np.float64).reshape(-1) for p in parts])
         for k in ("min", "max", "mean", "std")}
    mean = (a["mean"] * w).sum(0) / w.sum()
    std = np.sqrt(((a["std"] ** 2 + (a["mean"] - mean) ** 2) * w).sum(0) / w.sum())
    out = {"min": a["min"].min(0), "max": a["max"].max(0), "mean": mean, "std": std}
    return {**{k: v.reshape(shape).tolist() for k, v in out.items()}, "count": [int(w.sum())]}


def _features(image_key: str, S: int, P: int, A: int, D: int) -> dict[str, dict[str, Any]]:
    """info.json's ``features`` of an export; S the image side, P / A / D the widths."""
    kinds = {"observation.state": ("float32", P), "observation.environment_state": ("float32", D),
             "action": ("float32", A), "failure": ("bool", 1), "next.reward": ("float32", 1),
             "next.done": ("bool", 1), "timestamp": ("float32", 1),
             **dict.fromkeys(("frame_index", "episode_index", "index", "task_index"), ("int64", 1))}
    return {image_key: {"dtype": "image", "shape": [S, S, 3],
                        "names": ["height", "width", "channel"]},
            **{k: {"dtype": t, "shape": [n], "names": None} for k, (t, n) in kinds.items()}}


def _arrow_column(pa, values: Any, feature: dict[str, Any]):
    """(T, ...) values of a LeRobot feature → its arrow column: image structs {bytes, path},
    a scalar for shape [1] (as HF datasets stores ``Value``), else a fixed-size list."""
    if feature["dtype"] == "image":
        return pa.array([{"bytes": b, "path": None} for b in values],
                        pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    kind = {"float32": pa.float32(), "bool": pa.bool_(), "int64": pa.int64()}[feature["dtype"]]
    n = feature["shape"][0]
    flat = pa.array(np.asarray(values).reshape(-1), kind)
    return flat if n == 1 else pa.FixedSizeListArray.from_arrays(flat, n)


def export_lerobot(store_path: str | Path, out: str | Path, *, fps: int | None = None,
                   task: str | None = None, robot_type: str | None = None,
                   image_key: str = "observation.image",
                   progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write the episode store at `store_path` as a LeRobot v3.0 dataset at `out` (a new or
    empty folder; mapping in the module docstring); returns a JSON summary. `fps` defaults to
    the store's LeRobot fps, else 1 / the benchmark spec's ``dt``, else 10; `task` (every
    episode's task) to the spec's name. `progress(n)` counts episodes."""
    from latentshield.data.store import EpisodeStore

    pa, pq = _need("pyarrow"), _need("pyarrow.parquet")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LeRobotError(f"{out} exists and is not an empty folder; choose another --out")
    with EpisodeStore.open(store_path) as store:
        if not len(store):
            raise LeRobotError(f"{store_path}: the store holds no episodes")
        spec, lerobot = store.spec or {}, store.attrs.get("lerobot") or {}
        if fps is None:
            fps = int(round(lerobot.get("fps") or (1 / spec["dt"] if spec.get("dt") else 10)))
        task = task or spec.get("name") or "latentshield episode"
        scale = lerobot.get("action_scale")
        features = _features(image_key, store.image_size, store.shape("proprio")[0],
                             store.shape("action")[0], store.shape("state")[0])
        schema = pa.schema([(k, _arrow_column(pa, [b""] if f["dtype"] == "image" else
                                              np.zeros(f["shape"][0]), f).type)
                            for k, f in features.items()])
        out.mkdir(parents=True, exist_ok=True)
        episodes, all_stats, writer = [], [], None
        chunk = file = size = total = 0
        try:
            for e in range(len(store)):
                ep = store.episode(e)
                n = len(ep["image"])
                act = np.concatenate([ep["action"][1:], ep["action"][-1:]]).astype(np.float64)
                if scale is not None:
                    act = act * np.asarray(scale["half_range"]) + np.asarray(scale["centre"])
                cols = {"observation.state": ep["proprio"], "action": act.astype(np.float32),
                        "observation.environment_state": ep["state"].astype(np.float32),
                        "failure": ep["failure"], "next.done": ep["is_terminal"],
                        "next.reward": np.append(ep["reward"][1:], np.float32(0)),
                        "timestamp": (np.arange(n) / fps).astype(np.float32),
                        "frame_index": np.arange(n), "episode_index": np.full(n, e),
                        "index": total + np.arange(n), "task_index": np.zeros(n, np.int64)}
                pngs = [_png(f) for f in ep["image"]]  # lossless
                table = pa.Table.from_arrays(
                    [_arrow_column(pa, pngs if k == image_key else cols[k], f)
                     for k, f in features.items()], schema=schema)
                if writer is not None and size >= DATA_FILE_MB << 20:  # start the next file
                    writer.close()
                    writer, size = None, 0
                    chunk, file = (chunk + 1, 0) if file + 1 >= CHUNKS_SIZE else (chunk, file + 1)
                if writer is None:
                    path = out / DATA_PATH.format(chunk_index=chunk, file_index=file)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(path, schema)
                writer.write_table(table)
                size += table.nbytes
                all_stats.append(stats := {image_key: _stats(ep["image"], image=True),
                                           **{k: _stats(v) for k, v in cols.items()}})
                episodes.append({"episode_index": e, "tasks": [task], "length": n,
                                 "data/chunk_index": chunk, "data/file_index": file,
                                 "dataset_from_index": total, "dataset_to_index": total + n,
                                 "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                                 **{f"stats/{k}/{s}": v for k, st in stats.items()
                                    for s, v in st.items()}})
                total += n
                if progress is not None:
                    progress(1)
        finally:
            if writer is not None:
                writer.close()
    (out / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), out / EPISODES_PATH)
    # lerobot reads tasks.parquet with pandas, the task strings as the index
    pandas = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": k, "field_name": k, "pandas_type": t, "numpy_type": t, "metadata": None}
        for k, t in (("task_index", "int64"), ("task", "object"))]}
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": [task]}
                            ).replace_schema_metadata({"pandas": json.dumps(pandas)}),
                   out / "meta" / "tasks.parquet")
    stats = {k: _merge_stats([st[k] for st in all_stats]) for k in all_stats[0]}
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or
            lerobot.get("robot_type"), "total_episodes": len(episodes), "total_frames": total,
            "total_tasks": 1, "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": None, "features": features}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return {"store": str(store_path), "out": str(out), "episodes": len(episodes),
            "frames": total, "fps": fps, "task": task, "last_action": LAST_ACTION,
            "data_files": len(list((out / "data").glob("chunk-*/file-*.parquet")))}
