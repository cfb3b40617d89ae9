"""A chunked, compressed, lazily read, crash-safe store of episodes on a zarr v3 directory.

Step convention: row t of an episode holds the observation o_t together with a_{t−1}, the action
that produced it (zeros at t = 0, where ``is_first`` is True), the reward received on that
transition (0 at t = 0) and the privileged labels of the state s_t. An episode of L rows therefore
holds L observations and L − 1 actions.

On-disk layout of a store directory::

    zarr.json        root zarr group; attributes["latentshield"] is the manifest: format tag
                     "latentshield.episodes", format version, every array's shape/dtype/chunking,
                     image_size / proprio_dim / action_dim / state_dim, the benchmark spec dict
                     and free-form attrs
    <array>/         one zarr array per key below, (capacity, ...) chunked along steps only,
                     zstd-compressed; capacity ≥ the committed number of steps N
    episodes.jsonl   one JSON object per episode: {"start", "length", "meta": {...}}
    index.json       the commit record: episodes, steps, the byte length and CRC-32 of the
                     committed prefix of episodes.jsonl and (format version ≥ 2) the CRC-32 of
                     every chunk's committed rows; replaced atomically
    .lock            held (flock) by the single writer

Arrays (N = total steps, concatenated over episodes in order):

    image (N, H, W, 3) uint8     proprio (N, P) float32      action (N, A) float32
    state (N, S) float64         failure (N,) bool           margin (N,) float32
    reward (N,) float32          is_first (N,) bool          is_last (N,) bool
    is_terminal (N,) bool        (is_last and the episode ended in a terminal state)

Crash safety (against the writing process being killed, not against power loss): an append
writes the array rows first (zarr writes every chunk file atomically), then the metadata line,
and only then commits by atomically replacing ``index.json``. Readers see only committed episodes;
rows and metadata left beyond the commit by a killed writer are ignored and are overwritten or
truncated by the next append.

Integrity (format version ≥ 2): index.json records, for every array and every chunk j, the
CRC-32 of the raw bytes (stored dtype, C order) of the committed rows the chunk holds, extended
at each commit. A read verifies each chunk the first time this `EpisodeStore` object decodes it
(later reads of the same chunk cost nothing extra), so flipped bits, a truncated chunk or a chunk
copied from another store raise `StoreError` naming the array, the chunk and the episodes it
holds, and so does a chunk that cannot be decompressed at all. `EpisodeStore.verify` checks every
chunk (the ``check-store`` command). Stores of format version 1 carry no checksums: they open
and read as before, and appending to them records none; only undecodable chunks are detected.

Every problem with a store on disk raises `StoreError` (a ``ValueError``) naming the path and
what is wrong; a bad argument to `EpisodeStore.append` raises ``ValueError`` naming the key.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import shutil
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "latentshield.episodes"
#: 2: index.json carries per-chunk CRC-32 checksums (version 1 stores still open and read)
FORMAT_VERSION = 2
INDEX_FORMAT = "latentshield.episodes.index"
MANIFEST_ATTR = "latentshield"
INDEX_FILE = "index.json"
METADATA_FILE = "episodes.jsonl"
LOCK_FILE = ".lock"

#: Key order of the stored arrays.
KEYS: tuple[str, ...] = (
    "image", "proprio", "action", "state", "failure", "margin", "reward",
    "is_first", "is_last", "is_terminal",
)
#: Keys an appended episode must provide; the others have defaults (see `EpisodeStore.append`).
REQUIRED_KEYS: tuple[str, ...] = ("image", "proprio", "action", "state", "failure", "margin")

_DOCS = {
    "image": "o_t image, (H, W, 3) uint8",
    "proprio": "o_t proprioception",
    "action": "a_{t-1}, the action that produced o_t; zeros at t = 0",
    "state": "privileged state s_t",
    "failure": "s_t lies in the failure set",
    "margin": "signed distance of s_t to the failure set, negative inside",
    "reward": "reward of the transition into o_t; 0 at t = 0",
    "is_first": "t = 0",
    "is_last": "t = L - 1",
    "is_terminal": "t = L - 1 and the episode ended in a terminal state (not truncated)",
}
_DIM_NAMES = {"image": ("step", "height", "width", "channel")}


class StoreError(ValueError):
    """A store on disk is missing, foreign, corrupted, newer than this code, or busy."""


@dataclass(frozen=True)
class ChunkDamage:
    """One damaged chunk found by `EpisodeStore.verify`: array, chunk index, the committed
    global rows [start, stop) it holds, the episodes among them and what is wrong."""

    array: str
    chunk: int
    start: int
    stop: int
    episodes: tuple[int, ...]
    problem: str

    def to_dict(self) -> dict[str, Any]:
        return {"array": self.array, "chunk": self.chunk, "rows": [self.start, self.stop],
                "episodes": list(self.episodes), "problem": self.problem}


# ---------------------------------------------------------------------- schema
def _schema(image_size: int, proprio_dim: int, action_dim: int, state_dim: int):
    """key → (per-step shape, numpy dtype)."""
    return {
        "image": ((image_size, image_size, 3), np.dtype(np.uint8)),
        "proprio": ((proprio_dim,), np.dtype(np.float32)),
        "action": ((action_dim,), np.dtype(np.float32)),
        "state": ((state_dim,), np.dtype(np.float64)),
        "failure": ((), np.dtype(bool)),
        "margin": ((), np.dtype(np.float32)),
        "reward": ((), np.dtype(np.float32)),
        "is_first": ((), np.dtype(bool)),
        "is_last": ((), np.dtype(bool)),
        "is_terminal": ((), np.dtype(bool)),
    }


def default_image_chunk(image_size: int) -> int:
    """Steps per image chunk: the power of two giving ~1 MiB raw chunks, within [16, 1024]."""
    frame = image_size * image_size * 3
    return int(min(1024, max(16, 2 ** math.floor(math.log2(max(1, (1 << 20) // frame))))))


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, sort_keys=True, separators=(",", ":"))


def _check_json(what: str, obj: Any) -> None:
    """Raise ValueError naming the first entry of `obj` that is not strict JSON."""
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{what} keys must be strings, got {k!r}")
            _check_json(f"{what}[{k!r}]", v)
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_json(f"{what}[{i}]", v)
        return
    if obj is None or isinstance(obj, bool | int | str):
        return
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{what} must be finite to be stored as JSON, got {obj!r}")
        return
    raise ValueError(
        f"{what} is not JSON-serialisable (got {type(obj).__name__}); use numbers, strings, "
        "bools, None, lists and dicts (convert numpy values with .tolist() / float())"
    )


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------- the store
class EpisodeStore:
    """Episodes of (image, proprio, action, labels) rows on disk; see the module docstring.

    Build one with `EpisodeStore.create` or `EpisodeStore.open`; use it as a context manager (or
    call `close`) so a writer releases its lock and trims spare capacity.
    """

    def __init__(self, path: Path, mode: str, _token: object = None) -> None:
        if _token is not _TOKEN:
            raise TypeError("use EpisodeStore.create(...) or EpisodeStore.open(...)")
        self.path = path
        self.mode = mode
        self._arrays: dict[str, Any] = {}
        self._lock_fd: int | None = None
        self._meta_file = None
        self._closed = False
        self._crc: dict[str, list[int]] | None = None  # per-chunk CRC-32; None: version 1
        self._verified: dict[str, set[int]] = {}  # chunks this object has checked

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        image_size: int,
        proprio_dim: int,
        action_dim: int,
        state_dim: int = 3,
        spec: Mapping[str, Any] | Any | None = None,
        attrs: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        image_chunk: int | None = None,
        step_chunk: int = 4096,
        compression_level: int = 3,
    ) -> EpisodeStore:
        """Create an empty store at `path` and open it for appending (mode "a").

        `spec` is the benchmark spec (a dict, or an object with ``to_dict()`` such as
        `DubinsSpec`) and `attrs` free-form
        JSON attributes, both kept in the manifest. An existing non-empty directory is an error
        unless `overwrite`, which deletes it only when every entry under it is an episode
        store's own file per its manifest (`store_files`); a folder without a manifest, or with
        any other file in it, is refused and nothing is deleted. `image_chunk` (steps per image
        chunk, default `default_image_chunk`) and `step_chunk` (steps per chunk of the other
        arrays) trade random-access cost against file count.
        """
        import zarr
        from zarr.codecs import ZstdCodec

        from latentshield import __version__

        path = Path(path)
        image_size = _positive_int("image_size", image_size)
        proprio_dim = _positive_int("proprio_dim", proprio_dim)
        action_dim = _positive_int("action_dim", action_dim)
        state_dim = _positive_int("state_dim", state_dim)
        image_chunk = default_image_chunk(image_size) if image_chunk is None else image_chunk
        image_chunk = _positive_int("image_chunk", image_chunk)
        step_chunk = _positive_int("step_chunk", step_chunk)
        if spec is not None and hasattr(spec, "to_dict"):
            spec = spec.to_dict()
        spec = None if spec is None else dict(spec)
        attrs = {} if attrs is None else dict(attrs)
        _check_json("spec", spec)
        _check_json("attrs", attrs)

        if path.exists():
            if not path.is_dir():
                raise StoreError(f"cannot create an episode store at {path}: it is a file")
            if any(path.iterdir()):
                if not overwrite:
                    raise StoreError(
                        f"cannot create an episode store at {path}: the directory is not empty "
                        "(pass overwrite=True to replace an existing store)"
                    )
                _remove_store_dir(path)
        path.mkdir(parents=True, exist_ok=True)

        schema = _schema(image_size, proprio_dim, action_dim, state_dim)
        chunks = {k: (image_chunk if k == "image" else step_chunk) for k in schema}
        manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "created_by": f"latentshield {__version__}",
            "image_size": image_size,
            "proprio_dim": proprio_dim,
            "action_dim": action_dim,
            "state_dim": state_dim,
            "arrays": {
                k: {"shape": list(shape), "dtype": dtype.name, "chunk_steps": chunks[k],
                    "doc": _DOCS[k]}
                for k, (shape, dtype) in schema.items()
            },
            "spec": spec,
            "attrs": attrs,
        }
        zstore = zarr.storage.LocalStore(path)
        group = zarr.create_group(zstore, attributes={MANIFEST_ATTR: manifest})
        for k, (shape, dtype) in schema.items():
            dims = _DIM_NAMES.get(k, ("step",) + tuple(f"{k}_{i}" for i in range(len(shape))))
            group.create_array(
                name=k,
                shape=(0, *shape),
                dtype=dtype,
                chunks=(chunks[k], *shape),
                compressors=ZstdCodec(level=compression_level),
                fill_value=0,
                chunk_key_encoding={"name": "default", "separator": "/"},
                dimension_names=dims,
                config={"write_empty_chunks": True},
            )
        (path / METADATA_FILE).write_bytes(b"")
        # The commit record comes last: a half-created store has none and is reported as such.
        _write_atomic(path / INDEX_FILE, _json_dumps(_index_record(
            0, 0, 0, 0, FORMAT_VERSION, {k: [] for k in schema})))
        return cls.open(path, mode="a")

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r", *, check_chunks: bool = True
             ) -> EpisodeStore:
        """Open the store at `path` for reading (mode "r") or appending (mode "a").

        Everything is validated up front (manifest, arrays, index, metadata and, with
        `check_chunks`, that the chunk files of every committed step exist); any problem raises
        `StoreError`. Mode "a" takes an exclusive lock and discards what a killed writer left
        beyond the last commit.
        """
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        self = cls(Path(path), mode, _TOKEN)
        try:
            self._load(check_chunks=check_chunks)
            if mode == "a":
                self._start_writing()
        except BaseException:
            self.close()
            raise
        return self

    # ------------------------------------------------------------------ loading and checks
    def _err(self, what: str) -> StoreError:
        return StoreError(f"episode store {self.path}: {what}")

    def _load(self, *, check_chunks: bool) -> None:
        import zarr

        path = self.path
        if not path.exists():
            raise StoreError(f"episode store {path}: no such directory")
        if not path.is_dir():
            raise StoreError(f"episode store {path}: not a directory")
        root_meta = path / "zarr.json"
        if not root_meta.is_file():
            raise self._err("not an episode store (no zarr.json: not a zarr store at all)")
        try:
            root = json.loads(root_meta.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise self._err(f"corrupted zarr.json ({err})") from None
        if not isinstance(root, dict) or root.get("zarr_format") != 3:
            fmt = root.get("zarr_format") if isinstance(root, dict) else None
            raise self._err(f"not an episode store: a foreign zarr store (zarr_format {fmt!r}, "
                            "expected a zarr v3 group)")
        if root.get("node_type") != "group":
            raise self._err(f"not an episode store: a foreign zarr store (its root is a "
                            f"{root.get('node_type')!r}, expected a group)")
        manifest = (root.get("attributes") or {}).get(MANIFEST_ATTR)
        if not isinstance(manifest, dict):
            raise self._err(f"not an episode store: a foreign zarr group (no {MANIFEST_ATTR!r} "
                            f"manifest in its attributes; expected format {FORMAT!r})")
        fmt = manifest.get("format")
        if fmt != FORMAT:
            raise self._err(f"not an episode store: foreign format {fmt!r}, expected {FORMAT!r}")
        version = manifest.get("version")
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise self._err(f"corrupted manifest: format version {version!r} is not a positive "
                            "integer")
        if version > FORMAT_VERSION:
            raise self._err(f"format version {version} is newer than this latentshield "
                            f"supports ({FORMAT_VERSION}); upgrade latentshield to read it")
        try:
            dims = [int(manifest[k]) for k in
                    ("image_size", "proprio_dim", "action_dim", "state_dim")]
            declared = manifest["arrays"]
            if not isinstance(declared, dict):
                raise TypeError("arrays is not a dict")
        except (KeyError, TypeError, ValueError) as err:
            raise self._err(f"corrupted manifest ({err!r})") from None
        self._manifest = manifest
        self._version = version
        schema = _schema(*dims)
        missing = [k for k in schema if k not in declared]
        if missing:
            raise self._err(f"corrupted manifest: it lists no array(s) {missing}")
        self._schema = schema

        zstore = zarr.storage.LocalStore(path, read_only=self.mode == "r")
        absent = [k for k in schema if not (path / k / "zarr.json").is_file()]
        if absent:
            raise self._err(f"missing array(s) {absent}")
        for k, (shape, dtype) in schema.items():
            try:
                arr = zarr.open_array(zstore, path=k, mode="r" if self.mode == "r" else "r+")
            except Exception as err:  # zarr raises many kinds here
                raise self._err(f"array {k!r} cannot be opened ({err})") from None
            if tuple(arr.shape[1:]) != shape or np.dtype(arr.dtype) != dtype:
                raise self._err(f"array {k!r} has per-step shape {tuple(arr.shape[1:])} and dtype "
                                f"{arr.dtype}, expected {shape} and {dtype}")
            if arr.chunks[1:] != shape:
                raise self._err(f"array {k!r} is chunked {arr.chunks}; only the step axis may "
                                "be chunked")
            if self.mode == "a":
                arr = arr.with_config({"write_empty_chunks": True})
            self._arrays[k] = arr
        self._read_index()
        if check_chunks:
            self._check_chunk_files(0, self._steps)

    def _read_index(self) -> None:
        index_path = self.path / INDEX_FILE
        if not index_path.is_file():
            raise self._err(f"missing {INDEX_FILE} (the commit record)")
        try:
            index = json.loads(index_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise self._err(f"corrupted {INDEX_FILE} ({err})") from None
        if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
            fmt = index.get("format") if isinstance(index, dict) else None
            raise self._err(f"corrupted {INDEX_FILE}: format {fmt!r}, expected {INDEX_FORMAT!r}")
        fields = ("episodes", "steps", "metadata_bytes", "metadata_crc32")
        values = [index.get(f) for f in fields]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
            raise self._err(f"corrupted {INDEX_FILE}: {dict(zip(fields, values, strict=True))} "
                            "must be non-negative integers")
        n_episodes, n_steps, n_bytes, crc = values
        meta_path = self.path / METADATA_FILE
        if not meta_path.is_file():
            raise self._err(f"missing {METADATA_FILE}")
        with open(meta_path, "rb") as f:
            blob = f.read(n_bytes)
        if len(blob) < n_bytes:
            raise self._err(f"{METADATA_FILE} is truncated: it holds {len(blob)} bytes but "
                            f"{INDEX_FILE} commits {n_bytes}")
        if zlib.crc32(blob) != crc:
            raise self._err(f"{METADATA_FILE} is corrupted: its committed bytes do not match the "
                            f"CRC-32 in {INDEX_FILE}")
        lines = blob.decode("utf-8").splitlines() if blob else []
        if len(lines) != n_episodes:
            raise self._err(f"{INDEX_FILE} commits {n_episodes} episodes but {METADATA_FILE} "
                            f"holds {len(lines)}")
        starts = np.zeros(n_episodes, dtype=np.int64)
        lengths = np.zeros(n_episodes, dtype=np.int64)
        metas: list[dict[str, Any]] = []
        expected_start = 0
        for i, line in enumerate(lines):
            try:
                rec = json.loads(line)
                start, length, meta = int(rec["start"]), int(rec["length"]), rec["meta"]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise self._err(f"{METADATA_FILE} line {i + 1} is corrupted ({err!r})") from None
            if start != expected_start or length < 1 or not isinstance(meta, dict):
                raise self._err(f"{METADATA_FILE} line {i + 1} is inconsistent: episode {i} has "
                                f"start {start} and length {length}, expected start "
                                f"{expected_start} and length ≥ 1")
            starts[i], lengths[i] = start, length
            metas.append(meta)
            expected_start += length
        if expected_start != n_steps:
            raise self._err(f"{INDEX_FILE} commits {n_steps} steps but the episodes in "
                            f"{METADATA_FILE} sum to {expected_start}")
        for k, arr in self._arrays.items():
            if arr.shape[0] < n_steps:
                raise self._err(f"array {k!r} holds {arr.shape[0]} steps but {INDEX_FILE} "
                                f"commits {n_steps} (truncated store?)")
        crcs = self._read_checksums(index, n_steps)
        if self._crc is not None and crcs is not None:  # refresh: forget chunks that changed
            for k, seen in self._verified.items():
                old, new = self._crc[k], crcs[k]
                self._verified[k] = {j for j in seen
                                     if j < len(old) and j < len(new) and old[j] == new[j]}
        else:
            self._verified = {k: set() for k in self._arrays}
        self._crc = crcs
        self._episodes = n_episodes
        self._steps = n_steps
        self._meta_bytes = n_bytes
        self._meta_crc = crc
        self._starts = starts
        self._lengths = lengths
        self._metas = metas
        starts.setflags(write=False)
        lengths.setflags(write=False)

    def _read_checksums(self, index: dict[str, Any], n_steps: int
                        ) -> dict[str, list[int]] | None:
        """The per-chunk CRC-32 table of the commit record (None for a version-1 store)."""
        if self._version < 2:
            return None
        table = index.get("chunk_crc32")
        if not isinstance(table, dict) or set(table) != set(self._arrays):
            raise self._err(f"corrupted {INDEX_FILE}: 'chunk_crc32' must map every array "
                            f"{list(self._arrays)} to its chunks' checksums")
        out: dict[str, list[int]] = {}
        for k, arr in self._arrays.items():
            values = table[k]
            n_chunks = -(-n_steps // arr.chunks[0])
            if (not isinstance(values, list) or len(values) != n_chunks
                    or not all(isinstance(v, int) and not isinstance(v, bool)
                               and 0 <= v < 2 ** 32 for v in values)):
                raise self._err(f"corrupted {INDEX_FILE}: 'chunk_crc32'[{k!r}] must list "
                                f"{n_chunks} CRC-32 values (one per chunk of {n_steps} steps)")
            out[k] = values
        return out

    @property
    def has_checksums(self) -> bool:
        """Whether the store records per-chunk checksums (format version ≥ 2)."""
        return self._crc is not None

    @property
    def format_version(self) -> int:
        return int(self._version)

    def _episodes_in(self, start: int, stop: int) -> tuple[int, ...]:
        """The episodes holding any of the global rows [start, stop)."""
        if stop <= start or not self._episodes:
            return ()
        first = int(np.searchsorted(self._starts, start, side="right")) - 1
        last = int(np.searchsorted(self._starts, stop - 1, side="right")) - 1
        return tuple(range(max(first, 0), last + 1))

    def _chunk_rows(self, key: str, j: int) -> tuple[int, int]:
        c = self._arrays[key].chunks[0]
        return j * c, min((j + 1) * c, self._steps)

    def _damage(self, key: str, j: int, problem: str) -> ChunkDamage:
        start, stop = self._chunk_rows(key, j)
        return ChunkDamage(key, j, start, stop, self._episodes_in(start, stop), problem)

    def _damage_error(self, damage: ChunkDamage) -> StoreError:
        eps = list(damage.episodes)
        shown = f"{eps[:10]}{' …' if len(eps) > 10 else ''}"
        suffix = "/0" * (self._arrays[damage.array].ndim - 1)
        return self._err(
            f"array {damage.array!r} of episode(s) {shown} is damaged: chunk "
            f"{damage.array}/c/{damage.chunk}{suffix} (steps [{damage.start}, {damage.stop})) "
            f"{damage.problem}; `latentshield check-store {self.path}` lists every damaged "
            "episode")

    def _decode(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of `key` as zarr decodes them; an undecodable chunk raises a
        `StoreError` naming it and its episodes."""
        arr = self._arrays[key]
        try:
            return np.asarray(arr[start:stop])
        except Exception as err:  # zstd / zarr raise many kinds for a damaged chunk
            first_err = err
        c = arr.chunks[0]
        for j in range(start // c, -(-stop // c)):
            a, b = self._chunk_rows(key, j)
            try:
                arr[a:b]
            except Exception as err:
                raise self._damage_error(self._damage(
                    key, j, f"cannot be decoded ({type(err).__name__}: {err})")) from None
        raise self._err(f"array {key!r}: steps [{start}, {stop}) cannot be read "
                        f"({type(first_err).__name__}: {first_err})") from None

    def _check_crc(self, key: str, j: int, rows: np.ndarray) -> ChunkDamage | None:
        """Compare the committed rows of chunk j with the recorded CRC-32 (if any)."""
        if self._crc is None:
            return None
        got = zlib.crc32(np.ascontiguousarray(rows).view(np.uint8).reshape(-1))
        if got != self._crc[key][j]:
            return self._damage(key, j, "does not match the checksum recorded when it was "
                                        "committed (corrupted, or a chunk from another store)")
        return None

    def _read_verified(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of `key`, checking each chunk the first time it is decoded."""
        c = self._arrays[key].chunks[0]
        j0, j1 = start // c, -(-stop // c)
        seen = self._verified[key]
        if self._crc is None or all(j in seen for j in range(j0, j1)):
            return self._decode(key, start, stop)
        lo, hi = j0 * c, min(j1 * c, self._steps)
        data = self._decode(key, lo, hi)
        for j in range(j0, j1):
            if j in seen:
                continue
            a, b = self._chunk_rows(key, j)
            damage = self._check_crc(key, j, data[a - lo:b - lo])
            if damage is not None:
                raise self._damage_error(damage)
            seen.add(j)
        if lo == start and hi == stop:
            return data
        return data[start - lo:stop - lo].copy()

    def verify(self, progress: Callable[[int], None] | None = None) -> list[ChunkDamage]:
        """Check every committed chunk of every array; the damaged ones (empty: intact).

        A chunk is damaged when its file is missing, it cannot be decoded, or (format ≥ 2) its
        committed rows do not match the CRC-32 recorded at commit. Costs one read of the whole
        store. `progress(n)` is called with the number of chunks just checked.
        """
        found: list[ChunkDamage] = []
        for k, arr in self._arrays.items():
            c = arr.chunks[0]
            suffix = "/0" * (arr.ndim - 1)
            for j in range(-(-self._steps // c)):
                a, b = self._chunk_rows(k, j)
                if not (self.path / k / "c" / f"{j}{suffix}").is_file():
                    found.append(self._damage(k, j, "is missing"))
                else:
                    try:
                        rows = np.asarray(arr[a:b])
                    except Exception as err:
                        found.append(self._damage(
                            k, j, f"cannot be decoded ({type(err).__name__}: {err})"))
                    else:
                        damage = self._check_crc(k, j, rows)
                        if damage is None:
                            self._verified[k].add(j)
                        else:
                            found.append(damage)
                if progress is not None:
                    progress(1)
        return found

    def _check_chunk_files(self, start: int, stop: int) -> None:
        """Every chunk covering steps [start, stop) must exist on disk."""
        for k, arr in self._arrays.items():
            c = arr.chunks[0]
            suffix = "/0" * (arr.ndim - 1)
            for j in range(start // c, -(-stop // c)):
                if not (self.path / k / "c" / f"{j}{suffix}").is_file():
                    raise self._err(f"array {k!r} is missing the chunk file for steps "
                                    f"[{j * c}, {min((j + 1) * c, stop)}) "
                                    f"({k}/c/{j}{suffix}); the store is damaged")

    def _start_writing(self) -> None:
        fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise self._err("it is open for writing by another process") from None
        self._lock_fd = fd
        # Re-read the commit under the lock, then drop whatever lies beyond it, including the
        # temporary files of atomic writes a killed writer did not finish.
        self._read_index()
        for debris in [*self.path.glob(f".{INDEX_FILE}.*.tmp"),
                       *(p for k in self._arrays for p in (self.path / k).rglob("*.partial"))]:
            with contextlib.suppress(OSError):
                debris.unlink()
        meta = open(self.path / METADATA_FILE, "r+b")  # kept open while writing
        meta.truncate(self._meta_bytes)
        meta.seek(self._meta_bytes)
        self._meta_file = meta

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        """The number of committed episodes."""
        return self._episodes

    def __repr__(self) -> str:
        return (f"EpisodeStore({str(self.path)!r}, mode={self.mode!r}, episodes={len(self)}, "
                f"steps={self.total_steps})")

    @property
    def total_steps(self) -> int:
        """N, the number of committed steps (rows) over all episodes."""
        return self._steps

    @property
    def lengths(self) -> np.ndarray:
        """(E,) int64 episode lengths (rows per episode), read-only."""
        return self._lengths

    @property
    def starts(self) -> np.ndarray:
        """(E,) int64 global row of each episode's first step, read-only."""
        return self._starts

    @property
    def keys(self) -> tuple[str, ...]:
        """The stored array names."""
        return tuple(self._schema)

    @property
    def manifest(self) -> dict[str, Any]:
        """A copy of the manifest (format, version, arrays, spec, attrs, ...)."""
        return json.loads(json.dumps(self._manifest))

    @property
    def spec(self) -> dict[str, Any] | None:
        """The benchmark spec dict given at creation (a copy), or None."""
        spec = self._manifest.get("spec")
        return None if spec is None else json.loads(json.dumps(spec))

    @property
    def attrs(self) -> dict[str, Any]:
        """The free-form attributes given at creation (a copy)."""
        return json.loads(json.dumps(self._manifest.get("attrs") or {}))

    @property
    def image_size(self) -> int:
        return int(self._manifest["image_size"])

    def shape(self, key: str) -> tuple[int, ...]:
        """The per-step shape of array `key`."""
        return self._schema[self._check_key(key)][0]

    def dtype(self, key: str) -> np.dtype:
        return self._schema[self._check_key(key)][1]

    def chunk_steps(self, key: str) -> int:
        """Steps per chunk of array `key`."""
        return int(self._arrays[self._check_key(key)].chunks[0])

    def metadata(self, i: int) -> dict[str, Any]:
        """The JSON metadata given when episode `i` was appended (a copy)."""
        i = self._check_episode(i)
        return json.loads(json.dumps(self._metas[i]))

    # ------------------------------------------------------------------ reading
    def _check_key(self, key: str) -> str:
        if key not in self._schema:
            raise KeyError(f"unknown array {key!r}; the store holds {list(self._schema)}")
        return key

    def _check_episode(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise TypeError(f"episode index must be an integer, got {i!r}")
        n = self._episodes
        if not -n <= i < n:
            raise IndexError(f"episode {i} out of range for a store of {n} episodes")
        return int(i) % n

    def read(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Global rows [start, stop) of `key` → (stop − start, ...); reads only their chunks."""
        arr = self._arrays[self._check_key(key)]
        stop = self._steps if stop is None else stop
        if not 0 <= start <= stop <= self._steps:
            raise IndexError(f"rows [{start}, {stop}) out of range for {self._steps} steps")
        if start == stop:
            shape, dtype = self._schema[key]
            return np.zeros((0, *shape), dtype=dtype)
        del arr
        return self._read_verified(key, start, stop)

    def take(self, key: str, rows) -> np.ndarray:
        """Arbitrary global rows of array `key`: int array of any shape (...) → (..., *shape)."""
        arr = self._arrays[self._check_key(key)]
        rows = np.asarray(rows)
        if rows.dtype.kind not in "iu":
            raise TypeError(f"rows must be integers, got dtype {rows.dtype}")
        if rows.size and (rows.min() < 0 or rows.max() >= self._steps):
            raise IndexError(f"rows out of range for {self._steps} steps")
        shape, dtype = self._schema[key]
        if rows.size == 0:
            return np.zeros((*rows.shape, *shape), dtype=dtype)
        uniq, inverse = np.unique(rows.ravel(), return_inverse=True)
        c = arr.chunks[0]
        seen = self._verified[key]
        for j in np.unique(uniq // c).tolist():
            if self._crc is not None and j not in seen:
                self._read_verified(key, *self._chunk_rows(key, j))
        try:
            data = np.asarray(arr.oindex[uniq])
        except Exception:
            for j in np.unique(uniq // c).tolist():
                self._decode(key, *self._chunk_rows(key, j))  # names the damaged chunk
            raise
        return data[inverse].reshape(*rows.shape, *shape)

    def episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Episode `i` as {key: (L, ...)} for `keys` (default all); reads only its rows."""
        i = self._check_episode(i)
        start, stop = int(self._starts[i]), int(self._starts[i] + self._lengths[i])
        keys = self.keys if keys is None else tuple(keys)
        return {k: self.read(k, start, stop) for k in keys}

    def refresh(self) -> None:
        """Re-read the commit record, e.g. to see episodes a concurrent writer has committed."""
        if self.mode == "a":
            return
        import zarr

        for k in self._arrays:
            self._arrays[k] = zarr.open_array(self._arrays[k].store, path=k, mode="r")
        self._read_index()

    # ------------------------------------------------------------------ writing
    def append(self, episode: Mapping[str, Any], metadata: Mapping[str, Any] | None = None
               ) -> int:
        """Append one episode and commit it; returns its index. See `append_many`."""
        return self.append_many([episode], [metadata])[0]

    def append_many(
        self,
        episodes: Sequence[Mapping[str, Any]],
        metadata: Sequence[Mapping[str, Any] | None] | None = None,
    ) -> list[int]:
        """Append episodes and commit them together (one write per array); returns their indices.

        Each episode maps keys to (L, ...) arrays, L ≥ 1: required ``image`` (L, H, W, 3) uint8,
        ``proprio`` (L, P), ``action`` (L, A) whose row 0 is zeros (row t is a_{t−1}),
        ``state`` (L, S), ``failure`` (L,) bool and ``margin`` (L,); optional ``reward`` (L,)
        (default zeros), ``is_terminal`` (L,) bool, True at most at the last row (default all
        False), and ``is_first`` / ``is_last``, which must equal [True, False, …] and
        […, False, True] when given. Floats are cast to the stored dtype and must be finite
        (``margin`` may be ±inf, never NaN). `metadata[i]` is a JSON-serialisable dict.
        A bad input raises ``ValueError`` naming the episode and key, and nothing is written.
        """
        if self.mode != "a" or self._closed:
            raise StoreError(f"episode store {self.path}: not open for appending "
                             f"(mode {self.mode!r}{', closed' if self._closed else ''})")
        episodes = list(episodes)
        metadata = [None] * len(episodes) if metadata is None else list(metadata)
        if len(metadata) != len(episodes):
            raise ValueError(f"got {len(episodes)} episodes but {len(metadata)} metadata dicts")
        if not episodes:
            return []
        checked = [self._validate(ep, f"episode {j}" if len(episodes) > 1 else "episode")
                   for j, ep in enumerate(episodes)]
        lines = []
        start = self._steps
        for j, (ep, meta) in enumerate(zip(checked, metadata, strict=True)):
            meta = {} if meta is None else meta
            if not isinstance(meta, Mapping):
                raise ValueError(f"metadata {j} must be a dict, got {type(meta).__name__}")
            meta = dict(meta)
            _check_json(f"metadata {j}" if len(episodes) > 1 else "metadata", meta)
            n = len(ep["image"])
            lines.append(_json_dumps({"start": start, "length": n, "meta": meta}) + "\n")
            start += n
        stop = start
        new_crc: dict[str, list[int]] | None = None if self._crc is None else {}
        # 1. rows (beyond the commit; a kill here leaves the store as it was)
        for k, arr in self._arrays.items():
            rows = (checked[0][k] if len(checked) == 1
                    else np.concatenate([ep[k] for ep in checked], axis=0))
            if new_crc is not None:
                new_crc[k] = _extend_checksums(self._crc[k], rows, self._steps,
                                               arr.chunks[0])
            if arr.shape[0] < stop:
                c = arr.chunks[0]
                grow = max(stop, arr.shape[0] + max(arr.shape[0] // 2, 64 * c))
                arr.resize((-(-grow // c) * c, *arr.shape[1:]))
            arr[self._steps:stop] = rows
        # 2. metadata lines (beyond the committed byte length)
        blob = "".join(lines).encode("utf-8")
        self._meta_file.seek(self._meta_bytes)
        self._meta_file.write(blob)
        self._meta_file.truncate()
        self._meta_file.flush()
        # 3. the commit
        crc = zlib.crc32(blob, self._meta_crc)
        n_eps = self._episodes + len(checked)
        _write_atomic(self.path / INDEX_FILE,
                      _json_dumps(_index_record(n_eps, stop, self._meta_bytes + len(blob), crc,
                                                self._version, new_crc)))
        if new_crc is not None:  # chunks whose committed rows grew are checked again
            for k, arr in self._arrays.items():
                boundary = self._steps // arr.chunks[0]
                self._verified[k] = {j for j in self._verified[k] if j < boundary}
            self._crc = new_crc
        first = self._episodes
        lengths = np.array([len(ep["image"]) for ep in checked], dtype=np.int64)
        self._starts = np.concatenate([self._starts, self._steps + np.cumsum(lengths) - lengths])
        self._lengths = np.concatenate([self._lengths, lengths])
        self._starts.setflags(write=False)
        self._lengths.setflags(write=False)
        self._metas.extend(json.loads(line)["meta"] for line in lines)
        self._episodes, self._steps = n_eps, stop
        self._meta_bytes += len(blob)
        self._meta_crc = crc
        return list(range(first, n_eps))

    def _validate(self, episode: Mapping[str, Any], what: str) -> dict[str, np.ndarray]:
        if not isinstance(episode, Mapping):
            raise ValueError(f"{what} must be a dict of arrays, got {type(episode).__name__}")
        unknown = sorted(set(episode) - set(self._schema))
        if unknown:
            raise ValueError(f"{what} has unknown key(s) {unknown}; valid keys are {list(KEYS)}")
        missing = [k for k in REQUIRED_KEYS if k not in episode]
        if missing:
            raise ValueError(f"{what} is missing key(s) {missing}")
        out: dict[str, np.ndarray] = {}
        n = None
        for k, (shape, dtype) in self._schema.items():
            if k not in episode:
                continue
            a = np.asarray(episode[k])
            label = f"{what}[{k!r}]"
            if a.ndim != 1 + len(shape) or tuple(a.shape[1:]) != shape:
                want = ", ".join(["L", *map(str, shape)])
                raise ValueError(f"{label} must have shape ({want}), got {a.shape}")
            if n is None:
                n = a.shape[0]
                first_key = k
                if n < 1:
                    raise ValueError(f"{label} has no steps; an episode needs at least one")
            elif a.shape[0] != n:
                raise ValueError(f"{label} has {a.shape[0]} steps but {what}[{first_key!r}] "
                                 f"has {n}")
            if dtype.kind == "u":
                if a.dtype != dtype:
                    raise ValueError(f"{label} must have dtype uint8, got {a.dtype}")
            elif dtype.kind == "b":
                if a.dtype.kind != "b":
                    raise ValueError(f"{label} must have dtype bool, got {a.dtype}")
            else:
                if a.dtype.kind not in "fiu":
                    raise ValueError(f"{label} must be numeric, got dtype {a.dtype}")
                a = a.astype(dtype, copy=False)
                bad = np.isnan(a) if k == "margin" else ~np.isfinite(a)
                if bad.any():
                    row = int(np.argwhere(bad)[0][0])
                    raise ValueError(f"{label} has a non-finite value at step {row}")
            out[k] = np.ascontiguousarray(a)
        assert n is not None
        if np.any(out["action"][0] != 0):
            raise ValueError(f"{what}['action'] row 0 must be zeros: row t holds a_(t-1), the "
                             "action that produced o_t, and nothing precedes o_0")
        first = np.zeros(n, dtype=bool)
        first[0] = True
        last = first[::-1].copy()
        for k, want in (("is_first", first), ("is_last", last)):
            if k in out and not np.array_equal(out[k], want):
                raise ValueError(f"{what}[{k!r}] must be True only at step "
                                 f"{0 if k == 'is_first' else n - 1}")
            out[k] = want
        if "is_terminal" in out:
            if out["is_terminal"][:-1].any():
                raise ValueError(f"{what}['is_terminal'] may be True only at the last step")
        else:
            out["is_terminal"] = np.zeros(n, dtype=bool)
        if "reward" not in out:
            out["reward"] = np.zeros(n, dtype=np.float32)
        return out

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Release the writer lock and trim spare capacity; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.mode == "a" and self._lock_fd is not None:
                for arr in self._arrays.values():
                    if arr.shape[0] != self._steps:
                        arr.resize((self._steps, *arr.shape[1:]))
        finally:
            if self._meta_file is not None:
                self._meta_file.close()
                self._meta_file = None
            if self._lock_fd is not None:
                with contextlib.suppress(OSError):
                    fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
                os.close(self._lock_fd)
                self._lock_fd = None

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            if not self._closed and self._lock_fd is not None:
                os.close(self._lock_fd)


_TOKEN = object()


def _index_record(episodes: int, steps: int, n_bytes: int, crc: int, version: int,
                  chunk_crc: dict[str, list[int]] | None) -> dict[str, Any]:
    record = {"format": INDEX_FORMAT, "version": version, "episodes": episodes,
              "steps": steps, "metadata_bytes": n_bytes, "metadata_crc32": crc}
    if chunk_crc is not None:
        record["chunk_crc32"] = chunk_crc
    return record


def _extend_checksums(crcs: list[int], rows: np.ndarray, start: int, chunk: int) -> list[int]:
    """The per-chunk CRC-32 list after appending `rows` (global rows start, start + 1, …) to an
    array chunked by `chunk` steps whose committed rows' checksums are `crcs`."""
    out = list(crcs)
    rows = np.ascontiguousarray(rows)
    pos, stop = start, start + len(rows)
    while pos < stop:
        j = pos // chunk
        end = min((j + 1) * chunk, stop)
        piece = rows[pos - start:end - start].view(np.uint8).reshape(-1)
        if j < len(out):
            out[j] = zlib.crc32(piece, out[j])
        else:
            out.append(zlib.crc32(piece))
        pos = end
    return out


_CHUNK_FILE = re.compile(r"\d+(/\d+)*(\.[0-9A-Za-z_-]+\.partial)?")
_INDEX_TMP = re.compile(r"\.index\.json\.\d+\.tmp")


def store_files(path: Path) -> tuple[list[Path], list[str]]:
    """(the files of the episode store at `path` its manifest accounts for, every other entry).

    A store's own files are ``zarr.json`` (holding the manifest), index.json, episodes.jsonl,
    .lock, the temporary files of their atomic writes, and, for each array the manifest lists,
    ``<array>/zarr.json`` and its chunk files ``<array>/c/<j>/…`` (and zarr's ``.partial``
    writes). Without a manifest nothing is the store's own.
    """
    root = path / "zarr.json"
    manifest = None
    if root.is_file():
        try:
            attrs = json.loads(root.read_text(encoding="utf-8")).get("attributes") or {}
            manifest = attrs.get(MANIFEST_ATTR)
        except (OSError, ValueError, AttributeError):
            manifest = None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        return [], sorted(str(p.relative_to(path)) for p in path.rglob("*"))
    arrays = manifest.get("arrays")
    arrays = set(arrays) & set(KEYS) if isinstance(arrays, dict) else set()
    own: list[Path] = []
    foreign: list[str] = []
    for entry in sorted(path.rglob("*")):
        rel = entry.relative_to(path)
        parts = rel.parts
        if entry.is_dir() and not entry.is_symlink():
            ok = (len(parts) == 1 and parts[0] in arrays) or (
                len(parts) >= 2 and parts[0] in arrays and parts[1] == "c"
                and all(x.isdigit() for x in parts[2:]))
            if not ok:
                foreign.append(str(rel))
            continue
        if len(parts) == 1:
            ok = (parts[0] in ("zarr.json", INDEX_FILE, METADATA_FILE, LOCK_FILE)
                  or bool(_INDEX_TMP.fullmatch(parts[0])))
        else:
            ok = entry.is_file() and not entry.is_symlink() and parts[0] in arrays and (
                parts[1:] == ("zarr.json",)
                or (parts[1] == "c" and bool(_CHUNK_FILE.fullmatch("/".join(parts[2:])))))
        (own.append(entry) if ok else foreign.append(str(rel)))
    return own, foreign


def _remove_store_dir(path: Path) -> None:
    """Delete the episode store at `path`, only if every entry under it is the store's own
    (see `store_files`); otherwise refuse and delete nothing."""
    own, foreign = store_files(path)
    if foreign:
        listed = f"{foreign[:5]}{' …' if len(foreign) > 5 else ''}"
        what = ("it holds files that are not the store's own" if own else
                "it is not an episode store (no latentshield manifest in zarr.json)")
        raise StoreError(f"refusing to overwrite {path}: {what}: {listed}; --overwrite deletes "
                         "only an episode store's own files, so move these away or choose "
                         "another folder")
    lock = path / LOCK_FILE
    if lock.exists():
        fd = os.open(lock, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(f"refusing to overwrite {path}: it is open for writing by another "
                             "process") from None
        finally:
            os.close(fd)
    shutil.rmtree(path)
