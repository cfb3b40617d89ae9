"""A chunked, compressed, lazily read, crash-safe store of episodes on a zarr v3 directory.

Step convention: row t of an episode holds the observation o_t together with a_{t−1}, the action
that produced it (zeros at t = 0, where ``is_first`` is True), the reward received on that
transition (0 at t = 0) and the privileged labels of the state s_t. An episode of L rows therefore
holds L observations and L − 1 actions. The arrays and the checks of everything read or appended
are in `latentshield.data.schema`; the files, checksums and commit protocol in `.format`.

Readers see only committed episodes: an append commits by atomically replacing ``index.json``
after writing the rows and metadata (`format.commit_append`). A read checks each chunk against
the CRC-32 recorded at commit (format version ≥ 2) the first time this `EpisodeStore` object
decodes it, and `EpisodeStore.verify` checks them all (the ``check-store`` command). Stores of
format version 1 carry no checksums: they open, read and append as before; only undecodable
chunks are detected. Every problem with a store on disk raises `StoreError` (a ``ValueError``)
naming the path and what is wrong; a bad argument to `append`, ``ValueError`` naming the key.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import latentshield.data.format as fmt
import latentshield.data.schema as schema
from latentshield.data.format import INDEX_FILE, LOCK_FILE, METADATA_FILE, ChunkDamage, store_files
from latentshield.data.schema import (
    FORMAT,
    FORMAT_VERSION,
    INDEX_FORMAT,
    KEYS,
    MANIFEST_ATTR,
    REQUIRED_KEYS,
    Commit,
    StoreError,
    default_image_chunk,
)

__all__ = [
    "FORMAT", "FORMAT_VERSION", "INDEX_FILE", "INDEX_FORMAT", "KEYS", "LOCK_FILE",
    "MANIFEST_ATTR", "METADATA_FILE", "REQUIRED_KEYS", "ChunkDamage", "EpisodeStore",
    "StoreError", "default_image_chunk", "store_context", "store_files",
]


class EpisodeStore:
    """Episodes of (image, proprio, action, labels) rows on disk; see the module docstring.
    Build one with `EpisodeStore.create` or `EpisodeStore.open`; use it as a context manager (or
    call `close`) so a writer releases its lock and trims spare capacity."""

    def __init__(self, path: Path, mode: str, _token: object = None) -> None:
        if _token is not _TOKEN:
            raise TypeError("use EpisodeStore.create(...) or EpisodeStore.open(...)")
        self.path = path
        self.mode = mode
        self._arrays: dict[str, Any] = {}
        self._lock_fd: int | None = None
        self._meta_file = None
        self._closed = False
        self._commit: Commit | None = None  # what index.json commits, as last read or written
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
        from latentshield import __version__

        path = Path(path)
        dims = tuple(schema.positive_int(name, value) for name, value in (
            ("image_size", image_size), ("proprio_dim", proprio_dim),
            ("action_dim", action_dim), ("state_dim", state_dim)))
        image_chunk = default_image_chunk(dims[0]) if image_chunk is None else image_chunk
        image_chunk = schema.positive_int("image_chunk", image_chunk)
        step_chunk = schema.positive_int("step_chunk", step_chunk)
        if spec is not None and hasattr(spec, "to_dict"):
            spec = spec.to_dict()
        spec = None if spec is None else dict(spec)
        attrs = {} if attrs is None else dict(attrs)
        schema.check_json("spec", spec)
        schema.check_json("attrs", attrs)

        if path.exists():
            if not path.is_dir():
                raise StoreError(f"cannot create an episode store at {path}: it is a file")
            if any(path.iterdir()):
                if not overwrite:
                    raise StoreError(
                        f"cannot create an episode store at {path}: the directory is not empty "
                        "(pass overwrite=True to replace an existing store)"
                    )
                fmt.remove_store_dir(path)
        path.mkdir(parents=True, exist_ok=True)

        arrays = schema.array_schema(*dims)
        chunks = {k: (image_chunk if k == "image" else step_chunk) for k in arrays}
        manifest = schema.manifest_record(f"latentshield {__version__}", dims, chunks, spec,
                                          attrs)
        fmt.create_layout(path, manifest, arrays, chunks, compression_level)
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
    def _load(self, *, check_chunks: bool) -> None:
        root = fmt.read_root(self.path)
        self._manifest, self._version, self._schema = schema.check_manifest(self.path, root)
        self._arrays = fmt.open_arrays(self.path, self._schema, self.mode)
        self._read_index()
        if check_chunks:
            fmt.check_chunk_files(self.path, self._arrays, 0, self._steps)

    def _read_index(self) -> None:
        commit, starts, lengths, metas = fmt.read_commit(self.path, self._arrays, self._version)
        old = None if self._commit is None else self._commit.chunk_crc32
        new = commit.chunk_crc32
        if old is not None and new is not None:  # refresh: forget chunks that changed
            for k, seen in self._verified.items():
                self._verified[k] = {j for j in seen
                                     if j < len(old[k]) and j < len(new[k])
                                     and old[k][j] == new[k][j]}
        else:
            self._verified = {k: set() for k in self._arrays}
        self._set_commit(commit, starts, lengths, metas)

    def _set_commit(self, commit: Commit, starts: np.ndarray, lengths: np.ndarray,
                    metas: list[dict[str, Any]]) -> None:
        self._commit = commit
        self._starts, self._lengths, self._metas = starts, lengths, metas
        starts.setflags(write=False)
        lengths.setflags(write=False)

    @property
    def _steps(self) -> int:
        return self._commit.steps

    @property
    def _crc(self) -> dict[str, list[int]] | None:
        """Per-chunk CRC-32 of the committed rows; None for a version-1 store."""
        return self._commit.chunk_crc32

    @property
    def has_checksums(self) -> bool:
        """Whether the store records per-chunk checksums (format version ≥ 2)."""
        return self._crc is not None

    @property
    def format_version(self) -> int:
        return int(self._version)

    def _damage(self, key: str, j: int, problem: str) -> ChunkDamage:
        start, stop = self._chunk_rows(key, j)
        return ChunkDamage(key, j, start, stop, fmt.episodes_in(self._starts, start, stop),
                           problem)

    def _chunk_rows(self, key: str, j: int) -> tuple[int, int]:
        c = self._arrays[key].chunks[0]
        return j * c, min((j + 1) * c, self._steps)

    def _damage_error(self, key: str, j: int, problem: str) -> StoreError:
        return fmt.damage_error(self.path, self._damage(key, j, problem), self._arrays[key].ndim)

    def _decode(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of `key` as zarr decodes them; an undecodable chunk raises a
        `StoreError` naming it and its episodes."""
        try:
            return fmt.decode_rows(self._arrays[key], start, stop, self._steps)
        except fmt.UndecodableChunk as e:
            if e.chunk is None:
                raise schema.store_error(self.path, f"array {key!r}: steps [{start}, {stop}) "
                                         f"cannot be read ({e.problem})") from None
            raise self._damage_error(key, e.chunk, e.problem) from None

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
            problem = fmt.chunk_problem(data[a - lo:b - lo], self._crc[key][j])
            if problem is not None:
                raise self._damage_error(key, j, problem)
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
            for j in range(-(-self._steps // arr.chunks[0])):
                crc = None if self._crc is None else self._crc[k][j]
                problem = fmt.check_chunk(self.path, k, arr, j, self._steps, crc)
                if problem is None:
                    self._verified[k].add(j)
                else:
                    found.append(self._damage(k, j, problem))
                if progress is not None:
                    progress(1)
        return found

    def _start_writing(self) -> None:
        self._lock_fd = fmt.lock_writer(self.path)
        # Re-read the commit under the lock, then drop whatever lies beyond it (step 4 of the
        # commit protocol, `format.commit_append`).
        self._read_index()
        self._meta_file = fmt.discard_uncommitted(self.path, self._arrays,
                                              self._commit.metadata_bytes)

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        """The number of committed episodes."""
        return self._commit.episodes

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
        return json.loads(json.dumps(self._manifest.get("spec")))  # null stays None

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
        return json.loads(json.dumps(self._metas[self._check_episode(i)]))

    def terminations(self) -> list[str | None]:
        """Each episode's metadata ``termination`` (e.g. "goal_reached"; None if absent)."""
        return [m.get("termination") for m in self._metas]

    # ------------------------------------------------------------------ reading
    def _check_key(self, key: str) -> str:
        if key not in self._schema:
            raise KeyError(f"unknown array {key!r}; the store holds {list(self._schema)}")
        return key

    def _check_episode(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise TypeError(f"episode index must be an integer, got {i!r}")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"episode {i} out of range for a store of {n} episodes")
        return int(i) % n

    def read(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Global rows [start, stop) of `key` → (stop − start, ...); reads only their chunks."""
        self._check_key(key)
        stop = self._steps if stop is None else stop
        if not 0 <= start <= stop <= self._steps:
            raise IndexError(f"rows [{start}, {stop}) out of range for {self._steps} steps")
        if start == stop:
            shape, dtype = self._schema[key]
            return np.zeros((0, *shape), dtype=dtype)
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
        chunks = np.unique(uniq // arr.chunks[0]).tolist()
        for j in chunks:
            if self._crc is not None and j not in self._verified[key]:
                self._read_verified(key, *self._chunk_rows(key, j))
        try:
            data = np.asarray(arr.oindex[uniq])
        except Exception:
            for j in chunks:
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
        many = len(episodes) > 1
        checked = [schema.validate_episode(self._schema, ep, f"episode {j}" if many else "episode")
                   for j, ep in enumerate(episodes)]
        lines = schema.metadata_lines(checked, metadata, self._steps)
        before = self._commit
        commit = fmt.commit_append(self.path, self._arrays, self._meta_file, before, checked,
                                   lines)
        if commit.chunk_crc32 is not None:  # chunks whose committed rows grew are checked again
            for k, arr in self._arrays.items():
                boundary = before.steps // arr.chunks[0]
                self._verified[k] = {j for j in self._verified[k] if j < boundary}
        lengths = np.array([len(ep["image"]) for ep in checked], dtype=np.int64)
        self._metas.extend(json.loads(line)["meta"] for line in lines)
        self._set_commit(
            commit,
            np.concatenate([self._starts, before.steps + np.cumsum(lengths) - lengths]),
            np.concatenate([self._lengths, lengths]),
            self._metas)
        return list(range(before.episodes, commit.episodes))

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
                fmt.unlock_writer(self._lock_fd)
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


def store_context(store: EpisodeStore | str | Path
                  ) -> contextlib.AbstractContextManager[EpisodeStore]:
    """`store` for a with-block: a path is opened there (and closed after it), a store lent."""
    if isinstance(store, EpisodeStore):
        return contextlib.nullcontext(store)
    return EpisodeStore.open(store)
