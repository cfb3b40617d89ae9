"""The episode store's files: its zarr v3 layout, the readers of its records, the checksums, and
the atomic writes of the commit protocol.

On-disk layout of a store directory::

    zarr.json        root zarr group; attributes["latentshield"] is the manifest: format tag
                     "latentshield.episodes", format version, every array's shape/dtype/chunking,
                     image_size / proprio_dim / action_dim / state_dim, the benchmark spec dict
                     and free-form attrs (`schema.manifest_record`)
    <array>/         one zarr array per key of `schema.KEYS`, (capacity, ...) chunked along steps
                     only, zstd-compressed; capacity ≥ the committed number of steps N; chunk j
                     of an array of per-step rank r is the file ``<array>/c/<j>`` + "/0" × r
    episodes.jsonl   one JSON object per episode: {"start", "length", "meta": {...}}
    index.json       the commit record (`schema.Commit`): episodes, steps, the byte length and
                     CRC-32 of the committed prefix of episodes.jsonl and (format version ≥ 2)
                     the CRC-32 of every chunk's committed rows; replaced atomically
    .lock            held (flock) by the single writer

Crash safety (against the writing process being killed, not against power loss; nothing is
fsynced) comes from the commit protocol, written out in one place in `commit_append` and
`discard_uncommitted`: rows, then metadata, then the commit record, and the next writer drops
whatever lies beyond the commit. Readers see only committed episodes.

Integrity (format version ≥ 2): the commit record holds, for every array and every chunk j, the
CRC-32 of the raw bytes (stored dtype, C order) of the committed rows chunk j holds, extended at
each commit (`extend_checksums`). Stores of format version 1 carry no checksums.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from latentshield.data.schema import (
    DIM_NAMES,
    FORMAT,
    FORMAT_VERSION,
    KEYS,
    MANIFEST_ATTR,
    Commit,
    Schema,
    StoreError,
    check_array,
    check_checksums,
    check_index,
    json_dumps,
    parse_metadata,
    store_error,
)

INDEX_FILE = "index.json"
METADATA_FILE = "episodes.jsonl"
LOCK_FILE = ".lock"


def write_atomic(path: Path, text: str) -> None:
    """Replace the file `path` by `text` in one rename (a killed writer leaves the old file and
    at most a ``.<name>.<pid>.tmp`` beside it)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def chunk_path(path: Path, key: str, j: int, ndim: int) -> Path:
    """The file of chunk j of array `key` (of `ndim` dimensions, steps included)."""
    return path / key / "c" / f"{j}{'/0' * (ndim - 1)}"


# ---------------------------------------------------------------------- creating
def create_layout(path: Path, manifest: dict[str, Any], schema: Schema,
                  chunks: Mapping[str, int], compression_level: int) -> None:
    """Write an empty store into the existing empty directory `path`: the root group holding
    `manifest`, one empty array per key of `schema` chunked by `chunks[key]` steps, an empty
    metadata file and, last, the commit record of no episodes (a half-created store has none
    and is reported as such)."""
    import zarr
    from zarr.codecs import ZstdCodec

    zstore = zarr.storage.LocalStore(path)
    group = zarr.create_group(zstore, attributes={MANIFEST_ATTR: manifest})
    for k, (shape, dtype) in schema.items():
        dims = DIM_NAMES.get(k, ("step",) + tuple(f"{k}_{i}" for i in range(len(shape))))
        group.create_array(name=k, shape=(0, *shape), dtype=dtype, chunks=(chunks[k], *shape),
                           compressors=ZstdCodec(level=compression_level), fill_value=0,
                           chunk_key_encoding={"name": "default", "separator": "/"},
                           dimension_names=dims, config={"write_empty_chunks": True})
    (path / METADATA_FILE).write_bytes(b"")
    write_commit(path, Commit(0, 0, 0, 0, FORMAT_VERSION, {k: [] for k in schema}))


# ---------------------------------------------------------------------- reading
def _read_json(path: Path, name: str, missing: str) -> Any:
    file = path / name
    if not file.is_file():
        raise store_error(path, missing)
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise store_error(path, f"corrupted {name} ({err})") from None


def read_root(path: Path) -> Any:
    """The decoded root ``zarr.json`` of the store directory `path` (checked by
    `schema.check_manifest`)."""
    if not path.exists():
        raise store_error(path, "no such directory")
    if not path.is_dir():
        raise store_error(path, "not a directory")
    return _read_json(path, "zarr.json",
                      "not an episode store (no zarr.json: not a zarr store at all)")


def open_arrays(path: Path, schema: Schema, mode: str) -> dict[str, Any]:
    """The zarr arrays of `schema`, opened read-only (mode "r") or for writing (mode "a"),
    each checked against its per-step shape, dtype and chunking."""
    import zarr

    zstore = zarr.storage.LocalStore(path, read_only=mode == "r")
    absent = [k for k in schema if not (path / k / "zarr.json").is_file()]
    if absent:
        raise store_error(path, f"missing array(s) {absent}")
    arrays: dict[str, Any] = {}
    for k, (shape, dtype) in schema.items():
        try:
            arr = zarr.open_array(zstore, path=k, mode="r" if mode == "r" else "r+")
        except Exception as err:  # zarr raises many kinds here
            raise store_error(path, f"array {k!r} cannot be opened ({err})") from None
        check_array(path, k, arr, shape, dtype)
        if mode == "a":
            arr = arr.with_config({"write_empty_chunks": True})
        arrays[k] = arr
    return arrays


def read_commit(path: Path, arrays: Mapping[str, Any], version: int
                ) -> tuple[Commit, np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """The commit record of the store at `path`, checked against its metadata file and its
    `arrays` → (commit, (E,) starts, (E,) lengths, metadata dicts of the E episodes)."""
    index = _read_json(path, INDEX_FILE, f"missing {INDEX_FILE} (the commit record)")
    n_episodes, n_steps, n_bytes, crc = check_index(path, index, INDEX_FILE)
    meta_path = path / METADATA_FILE
    if not meta_path.is_file():
        raise store_error(path, f"missing {METADATA_FILE}")
    with open(meta_path, "rb") as f:
        blob = f.read(n_bytes)
    if len(blob) < n_bytes:
        raise store_error(path, f"{METADATA_FILE} is truncated: it holds {len(blob)} bytes "
                                f"but {INDEX_FILE} commits {n_bytes}")
    starts, lengths, metas = parse_metadata(path, blob, crc, n_episodes, n_steps,
                                            (METADATA_FILE, INDEX_FILE))
    for k, arr in arrays.items():
        if arr.shape[0] < n_steps:
            raise store_error(path, f"array {k!r} holds {arr.shape[0]} steps but {INDEX_FILE} "
                                    f"commits {n_steps} (truncated store?)")
    chunk_crc = (check_checksums(path, index, {k: a.chunks[0] for k, a in arrays.items()},
                                 n_steps, INDEX_FILE) if version >= 2 else None)
    return Commit(n_episodes, n_steps, n_bytes, crc, version, chunk_crc), starts, lengths, metas


def check_chunk_files(path: Path, arrays: Mapping[str, Any], start: int, stop: int) -> None:
    """Every chunk covering steps [start, stop) must exist on disk."""
    for k, arr in arrays.items():
        c = arr.chunks[0]
        for j in range(start // c, -(-stop // c)):
            file = chunk_path(path, k, j, arr.ndim)
            if not file.is_file():
                raise store_error(path, f"array {k!r} is missing the chunk file for steps "
                                        f"[{j * c}, {min((j + 1) * c, stop)}) "
                                        f"({file.relative_to(path)}); the store is damaged")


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


def episodes_in(starts: np.ndarray, start: int, stop: int) -> tuple[int, ...]:
    """The episodes (first global rows `starts`, (E,)) holding any of the rows [start, stop)."""
    if stop <= start or not len(starts):
        return ()
    first = int(np.searchsorted(starts, start, side="right")) - 1
    last = int(np.searchsorted(starts, stop - 1, side="right")) - 1
    return tuple(range(max(first, 0), last + 1))


def damage_error(path: Path, damage: ChunkDamage, ndim: int) -> StoreError:
    """The `StoreError` a read raises for a damaged chunk of an array of `ndim` dimensions."""
    eps = list(damage.episodes)
    shown = f"{eps[:10]}{' …' if len(eps) > 10 else ''}"
    chunk = chunk_path(path, damage.array, damage.chunk, ndim).relative_to(path)
    return store_error(
        path,
        f"array {damage.array!r} of episode(s) {shown} is damaged: chunk "
        f"{chunk} (steps [{damage.start}, {damage.stop})) "
        f"{damage.problem}; `latentshield check-store {path}` lists every damaged episode")


class UndecodableChunk(Exception):
    """Chunk `chunk` of an array cannot be decoded (None: its rows fail only as a whole)."""

    def __init__(self, chunk: int | None, problem: str) -> None:
        super().__init__(chunk, problem)
        self.chunk, self.problem = chunk, problem


def decode_rows(arr: Any, start: int, stop: int, steps: int) -> np.ndarray:
    """Rows [start, stop) of the zarr array `arr` (of `steps` committed rows); a failure raises
    `UndecodableChunk` naming the first chunk that cannot be decoded on its own."""
    try:
        return np.asarray(arr[start:stop])
    except Exception as err:  # zstd / zarr raise many kinds for a damaged chunk
        first_err = err
    c = arr.chunks[0]
    for j in range(start // c, -(-stop // c)):
        try:
            arr[j * c:min((j + 1) * c, steps)]
        except Exception as err:
            raise UndecodableChunk(j, f"cannot be decoded ({type(err).__name__}: {err})"
                                   ) from None
    raise UndecodableChunk(None, f"{type(first_err).__name__}: {first_err}") from None


def chunk_problem(rows: np.ndarray, crc: int | None) -> str | None:
    """What is wrong with a chunk whose committed rows decode to `rows`, given the CRC-32
    recorded at commit (None: no checksum); None when nothing is."""
    if crc is not None and rows_crc(rows) != crc:
        return ("does not match the checksum recorded when it was committed (corrupted, or a "
                "chunk from another store)")
    return None


def check_chunk(path: Path, key: str, arr: Any, j: int, steps: int, crc: int | None
                ) -> str | None:
    """What is wrong with chunk j of array `key` on disk (missing, undecodable, or its
    committed rows not matching `crc`); None when it is intact."""
    if not chunk_path(path, key, j, arr.ndim).is_file():
        return "is missing"
    c = arr.chunks[0]
    try:
        rows = np.asarray(arr[j * c:min((j + 1) * c, steps)])
    except Exception as err:
        return f"cannot be decoded ({type(err).__name__}: {err})"
    return chunk_problem(rows, crc)


# ---------------------------------------------------------------------- checksums
def rows_crc(rows: np.ndarray) -> int:
    """The CRC-32 of rows' raw bytes (their dtype, C order)."""
    return zlib.crc32(np.ascontiguousarray(rows).view(np.uint8).reshape(-1))


def extend_checksums(crcs: list[int], rows: np.ndarray, start: int, chunk: int) -> list[int]:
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


# ---------------------------------------------------------------------- the commit protocol
def commit_append(path: Path, arrays: Mapping[str, Any], meta_file: IO[bytes],
                  committed: Commit, episodes: Sequence[Mapping[str, np.ndarray]],
                  lines: Sequence[str]) -> Commit:
    """Append validated `episodes` (their metadata `lines`) to the store and commit them;
    returns the new commit. The writer holds the lock (`lock_writer`).

    The commit protocol, in four steps; a kill after any of them leaves a store that opens
    with exactly the episodes committed before or after this call:

    1. Rows: each array grows (to whole chunks, at least 50 % or 64 chunks) and the new rows
       are written beyond the committed steps (zarr writes each chunk file atomically, by a
       rename of its ``.partial`` file). Readers read only committed rows and check only their
       checksums, so the store is as it was.
    2. Metadata: the new lines are written beyond the committed byte length of
       episodes.jsonl, and the file is truncated after them.
    3. Commit: index.json is replaced atomically (`write_atomic`) by the record of the new
       episode and step counts, the metadata's byte length and CRC-32 extended over the new
       lines and (version ≥ 2) every chunk's CRC-32 extended over the new rows. This rename is
       the moment the episodes exist.
    4. Recovery: the next writer, under the lock, re-reads the commit and drops what a killed
       writer left beyond it (`discard_uncommitted`): the temporary files of atomic writes,
       zarr's ``.partial`` chunk writes and the metadata bytes past the committed length. Rows
       beyond the committed steps are overwritten by the next append and trimmed at close.
    """
    steps = committed.steps
    stop = steps + sum(len(ep["image"]) for ep in episodes)
    # 1. rows (beyond the commit; a kill here leaves the store as it was)
    chunk_crc: dict[str, list[int]] | None = None if committed.chunk_crc32 is None else {}
    for k, arr in arrays.items():
        rows = (episodes[0][k] if len(episodes) == 1
                else np.concatenate([ep[k] for ep in episodes], axis=0))
        if chunk_crc is not None:
            chunk_crc[k] = extend_checksums(committed.chunk_crc32[k], rows, steps,
                                            arr.chunks[0])
        if arr.shape[0] < stop:
            c = arr.chunks[0]
            grow = max(stop, arr.shape[0] + max(arr.shape[0] // 2, 64 * c))
            arr.resize((-(-grow // c) * c, *arr.shape[1:]))
        arr[steps:stop] = rows
    # 2. metadata lines (beyond the committed byte length)
    blob = "".join(lines).encode("utf-8")
    meta_file.seek(committed.metadata_bytes)
    meta_file.write(blob)
    meta_file.truncate()
    meta_file.flush()
    # 3. the commit
    commit = Commit(committed.episodes + len(episodes), stop,
                    committed.metadata_bytes + len(blob),
                    zlib.crc32(blob, committed.metadata_crc32), committed.version, chunk_crc)
    write_commit(path, commit)
    return commit


def write_commit(path: Path, commit: Commit) -> None:
    """Step 3 of the commit protocol: replace index.json atomically."""
    write_atomic(path / INDEX_FILE, json_dumps(commit.to_record()))


def discard_uncommitted(path: Path, arrays: Mapping[str, Any], metadata_bytes: int
                        ) -> IO[bytes]:
    """Step 4 of the commit protocol, for a writer holding the lock that has just re-read the
    commit: delete the temporary files of unfinished atomic writes and truncate the metadata
    file to its committed `metadata_bytes`; returns that file, open and positioned there."""
    for debris in [*path.glob(f".{INDEX_FILE}.*.tmp"),
                   *(p for k in arrays for p in (path / k).rglob("*.partial"))]:
        with contextlib.suppress(OSError):
            debris.unlink()
    meta = open(path / METADATA_FILE, "r+b")  # kept open while writing
    meta.truncate(metadata_bytes)
    meta.seek(metadata_bytes)
    return meta


def lock_writer(path: Path) -> int:
    """Take the store's exclusive writer lock; returns its file descriptor."""
    fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise store_error(path, "it is open for writing by another process") from None
    return fd


def unlock_writer(fd: int) -> None:
    with contextlib.suppress(OSError):
        fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


# ---------------------------------------------------------------------- what a store owns
_CHUNK_FILE = re.compile(r"\d+(/\d+)*(\.[0-9A-Za-z_-]+\.partial)?")
_INDEX_TMP = re.compile(r"\.index\.json\.\d+\.tmp")


def store_files(path: Path) -> tuple[list[Path], list[str]]:
    """(the files of the episode store at `path` its manifest accounts for, every other entry).

    A store's own files are ``zarr.json`` (holding the manifest), index.json, episodes.jsonl,
    .lock, the temporary files of their atomic writes, and, for each array the manifest lists,
    ``<array>/zarr.json`` and its chunk files ``<array>/c/<j>/…`` (and zarr's ``.partial``
    writes). Without a manifest nothing is the store's own.
    """
    manifest = None
    with contextlib.suppress(OSError, ValueError, AttributeError):
        root = json.loads((path / "zarr.json").read_text(encoding="utf-8"))
        manifest = (root.get("attributes") or {}).get(MANIFEST_ATTR)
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
            ok = parts[0] in arrays and (len(parts) == 1 or (
                parts[1] == "c" and all(x.isdigit() for x in parts[2:])))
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


def remove_store_dir(path: Path) -> None:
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
