"""What an episode store holds, and the pure checks of everything read from or appended to one.

A store (see `latentshield.data.format` for its files) holds the arrays of `KEYS`, N rows each
(N = total steps, concatenated over episodes in order):

    image (N, H, W, 3) uint8     proprio (N, P) float32      action (N, A) float32
    state (N, S) float64         failure (N,) bool           margin (N,) float32
    reward (N,) float32          is_first (N,) bool          is_last (N,) bool
    is_terminal (N,) bool        (is_last and the episode ended in a terminal state)

Row t of an episode holds o_t with a_{t−1}, the action that produced it (zeros at t = 0, where
``is_first`` is True). Its manifest (the ``latentshield`` attribute of the root ``zarr.json``)
names the format and version and each array's shape, dtype and chunking; its commit record
(``index.json``) counts the committed episodes and steps and carries the checksums.

Everything here is a pure function of decoded JSON or arrays: a problem with a store on disk
raises `StoreError` naming the store's path; a bad episode to append raises ``ValueError``
naming the episode and key.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "latentshield.episodes"
#: 2: index.json carries per-chunk CRC-32 checksums (version 1 stores still open and read)
FORMAT_VERSION = 2
INDEX_FORMAT = "latentshield.episodes.index"
MANIFEST_ATTR = "latentshield"

#: Key order of the stored arrays.
KEYS: tuple[str, ...] = (
    "image", "proprio", "action", "state", "failure", "margin", "reward",
    "is_first", "is_last", "is_terminal",
)
#: Keys an appended episode must provide; the others have defaults (see `validate_episode`).
REQUIRED_KEYS: tuple[str, ...] = ("image", "proprio", "action", "state", "failure", "margin")

DOCS = {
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
DIM_NAMES = {"image": ("step", "height", "width", "channel")}
#: the manifest's fields of the array widths (`array_schema`'s arguments, in order), which
#: stores must share to be merged
LAYOUT_FIELDS = ("image_size", "proprio_dim", "action_dim", "state_dim")

Schema = dict[str, tuple[tuple[int, ...], np.dtype]]


class StoreError(ValueError):
    """A store on disk is missing, foreign, corrupted, newer than this code, or busy."""


def store_error(path: Path, what: str) -> StoreError:
    """The `StoreError` for `what` is wrong with the store at `path`."""
    return StoreError(f"episode store {path}: {what}")


def array_schema(image_size: int, proprio_dim: int, action_dim: int, state_dim: int) -> Schema:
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


def positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def json_dumps(obj: Any) -> str:
    """The store's one JSON spelling: strict, sorted keys, no spaces."""
    return json.dumps(obj, allow_nan=False, sort_keys=True, separators=(",", ":"))


def check_json(what: str, obj: Any) -> None:
    """Raise ValueError naming the first entry of `obj` that is not strict JSON."""
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{what} keys must be strings, got {k!r}")
            check_json(f"{what}[{k!r}]", v)
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            check_json(f"{what}[{i}]", v)
        return
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"{what} must be finite to be stored as JSON, got {obj!r}")
    if obj is not None and not isinstance(obj, bool | int | float | str):
        raise ValueError(
            f"{what} is not JSON-serialisable (got {type(obj).__name__}); use numbers, strings, "
            "bools, None, lists and dicts (convert numpy values with .tolist() / float())"
        )


# ---------------------------------------------------------------------- the records
def manifest_record(created_by: str, dims: tuple[int, int, int, int], chunks: Mapping[str, int],
                    spec: dict[str, Any] | None, attrs: dict[str, Any]) -> dict[str, Any]:
    """The manifest of a new store; `dims` = (image_size, proprio_dim, action_dim, state_dim)
    and `chunks` the steps per chunk of each array."""
    return {
        "format": FORMAT, "version": FORMAT_VERSION, "created_by": created_by,
        **dict(zip(LAYOUT_FIELDS, dims, strict=True)),
        "arrays": {k: {"shape": list(shape), "dtype": dtype.name, "chunk_steps": chunks[k],
                       "doc": DOCS[k]} for k, (shape, dtype) in array_schema(*dims).items()},
        "spec": spec, "attrs": attrs,
    }


@dataclass(frozen=True)
class Commit:
    """What the commit record (``index.json``) commits: the episodes and steps readers see, the
    byte length and CRC-32 of the committed prefix of the metadata file, the store's format
    version and (version ≥ 2; None for version 1) the CRC-32 of each chunk's committed rows."""

    episodes: int
    steps: int
    metadata_bytes: int
    metadata_crc32: int
    version: int
    chunk_crc32: dict[str, list[int]] | None

    def to_record(self) -> dict[str, Any]:
        """The JSON object written as ``index.json``."""
        record = {"format": INDEX_FORMAT, "version": self.version, "episodes": self.episodes,
                  "steps": self.steps, "metadata_bytes": self.metadata_bytes,
                  "metadata_crc32": self.metadata_crc32}
        if self.chunk_crc32 is not None:
            record["chunk_crc32"] = self.chunk_crc32
        return record


# ---------------------------------------------------------------------- checks of a store read
def check_manifest(path: Path, root: Any) -> tuple[dict[str, Any], int, Schema]:
    """The decoded root ``zarr.json`` → (manifest, format version, array schema)."""
    err = lambda what: store_error(path, what)  # noqa: E731
    if not isinstance(root, dict) or root.get("zarr_format") != 3:
        fmt = root.get("zarr_format") if isinstance(root, dict) else None
        raise err(f"not an episode store: a foreign zarr store (zarr_format {fmt!r}, "
                  "expected a zarr v3 group)")
    if root.get("node_type") != "group":
        raise err(f"not an episode store: a foreign zarr store (its root is a "
                  f"{root.get('node_type')!r}, expected a group)")
    manifest = (root.get("attributes") or {}).get(MANIFEST_ATTR)
    if not isinstance(manifest, dict):
        raise err(f"not an episode store: a foreign zarr group (no {MANIFEST_ATTR!r} "
                  f"manifest in its attributes; expected format {FORMAT!r})")
    fmt = manifest.get("format")
    if fmt != FORMAT:
        raise err(f"not an episode store: foreign format {fmt!r}, expected {FORMAT!r}")
    version = manifest.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise err(f"corrupted manifest: format version {version!r} is not a positive "
                  "integer")
    if version > FORMAT_VERSION:
        raise err(f"format version {version} is newer than this latentshield "
                  f"supports ({FORMAT_VERSION}); upgrade latentshield to read it")
    try:
        dims = [int(manifest[k]) for k in LAYOUT_FIELDS]
        declared = manifest["arrays"]
        if not isinstance(declared, dict):
            raise TypeError("arrays is not a dict")
    except (KeyError, TypeError, ValueError) as e:
        raise err(f"corrupted manifest ({e!r})") from None
    schema = array_schema(*dims)
    missing = [k for k in schema if k not in declared]
    if missing:
        raise err(f"corrupted manifest: it lists no array(s) {missing}")
    return manifest, version, schema


def check_array(path: Path, key: str, arr: Any, shape: tuple[int, ...], dtype: np.dtype) -> None:
    """An opened zarr array `key` must have the per-step `shape` and `dtype`, chunked along the
    step axis only."""
    if tuple(arr.shape[1:]) != shape or np.dtype(arr.dtype) != dtype:
        raise store_error(path, f"array {key!r} has per-step shape {tuple(arr.shape[1:])} and "
                                f"dtype {arr.dtype}, expected {shape} and {dtype}")
    if arr.chunks[1:] != shape:
        raise store_error(path, f"array {key!r} is chunked {arr.chunks}; only the step axis "
                                "may be chunked")


def check_index(path: Path, index: Any, index_file: str) -> tuple[int, int, int, int]:
    """The decoded commit record → (episodes, steps, metadata bytes, metadata CRC-32)."""
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        fmt = index.get("format") if isinstance(index, dict) else None
        raise store_error(path, f"corrupted {index_file}: format {fmt!r}, expected "
                                f"{INDEX_FORMAT!r}")
    fields = ("episodes", "steps", "metadata_bytes", "metadata_crc32")
    values = [index.get(f) for f in fields]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
        raise store_error(path, f"corrupted {index_file}: "
                                f"{dict(zip(fields, values, strict=True))} must be "
                                "non-negative integers")
    return tuple(values)


def parse_metadata(path: Path, blob: bytes, crc: int, n_episodes: int, n_steps: int,
                   files: tuple[str, str]) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """The committed bytes of the metadata file → ((E,) starts, (E,) lengths, metadata dicts),
    checked against the commit's CRC-32 and counts; `files` = (metadata, index) file names."""
    meta_file, index_file = files
    err = lambda what: store_error(path, what)  # noqa: E731
    if zlib.crc32(blob) != crc:
        raise err(f"{meta_file} is corrupted: its committed bytes do not match the "
                  f"CRC-32 in {index_file}")
    lines = blob.decode("utf-8").splitlines() if blob else []
    if len(lines) != n_episodes:
        raise err(f"{index_file} commits {n_episodes} episodes but {meta_file} "
                  f"holds {len(lines)}")
    starts = np.zeros(n_episodes, dtype=np.int64)
    lengths = np.zeros(n_episodes, dtype=np.int64)
    metas: list[dict[str, Any]] = []
    expected_start = 0
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
            start, length, meta = int(rec["start"]), int(rec["length"]), rec["meta"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise err(f"{meta_file} line {i + 1} is corrupted ({e!r})") from None
        if start != expected_start or length < 1 or not isinstance(meta, dict):
            raise err(f"{meta_file} line {i + 1} is inconsistent: episode {i} has "
                      f"start {start} and length {length}, expected start "
                      f"{expected_start} and length ≥ 1")
        starts[i], lengths[i] = start, length
        metas.append(meta)
        expected_start += length
    if expected_start != n_steps:
        raise err(f"{index_file} commits {n_steps} steps but the episodes in "
                  f"{meta_file} sum to {expected_start}")
    return starts, lengths, metas


def check_checksums(path: Path, index: dict[str, Any], chunks: Mapping[str, int], n_steps: int,
                    index_file: str) -> dict[str, list[int]]:
    """The per-chunk CRC-32 table of a version ≥ 2 commit record: one value per chunk of
    `n_steps` rows for every array, `chunks` giving each array's steps per chunk."""
    table = index.get("chunk_crc32")
    if not isinstance(table, dict) or set(table) != set(chunks):
        raise store_error(path, f"corrupted {index_file}: 'chunk_crc32' must map every array "
                                f"{list(chunks)} to its chunks' checksums")
    out: dict[str, list[int]] = {}
    for k, c in chunks.items():
        values = table[k]
        n_chunks = -(-n_steps // c)
        if (not isinstance(values, list) or len(values) != n_chunks
                or not all(isinstance(v, int) and not isinstance(v, bool)
                           and 0 <= v < 2 ** 32 for v in values)):
            raise store_error(path, f"corrupted {index_file}: 'chunk_crc32'[{k!r}] must list "
                                    f"{n_chunks} CRC-32 values (one per chunk of {n_steps} "
                                    "steps)")
        out[k] = values
    return out


# ---------------------------------------------------------------------- checks of an append
def validate_episode(schema: Schema, episode: Mapping[str, Any], what: str
                     ) -> dict[str, np.ndarray]:
    """One episode to append → {key: (L, ...) array} of every key in the stored dtypes, the
    defaults filled in (see `EpisodeStore.append_many`); ``ValueError`` naming `what` and the
    key otherwise."""
    if not isinstance(episode, Mapping):
        raise ValueError(f"{what} must be a dict of arrays, got {type(episode).__name__}")
    unknown = sorted(set(episode) - set(schema))
    if unknown:
        raise ValueError(f"{what} has unknown key(s) {unknown}; valid keys are {list(KEYS)}")
    missing = [k for k in REQUIRED_KEYS if k not in episode]
    if missing:
        raise ValueError(f"{what} is missing key(s) {missing}")
    out: dict[str, np.ndarray] = {}
    n = None
    for k, (shape, dtype) in schema.items():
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
        if dtype.kind in "ub":
            if a.dtype != dtype:
                raise ValueError(f"{label} must have dtype {dtype.name}, got {a.dtype}")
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
    for k, at in (("is_first", 0), ("is_last", n - 1)):
        want = np.arange(n) == at
        if k in out and not np.array_equal(out[k], want):
            raise ValueError(f"{what}[{k!r}] must be True only at step {at}")
        out[k] = want
    if "is_terminal" in out and out["is_terminal"][:-1].any():
        raise ValueError(f"{what}['is_terminal'] may be True only at the last step")
    out.setdefault("is_terminal", np.zeros(n, dtype=bool))
    out.setdefault("reward", np.zeros(n, dtype=np.float32))
    return out


def metadata_lines(episodes: Sequence[Mapping[str, np.ndarray]],
                   metadata: Sequence[Mapping[str, Any] | None], start: int) -> list[str]:
    """The metadata file's lines ``{"start", "length", "meta"}`` of validated `episodes` whose
    first row is global row `start`; ``ValueError`` naming a metadata dict that is not strict
    JSON (None counts as ``{}``)."""
    lines = []
    for j, (ep, meta) in enumerate(zip(episodes, metadata, strict=True)):
        meta = {} if meta is None else meta
        if not isinstance(meta, Mapping):
            raise ValueError(f"metadata {j} must be a dict, got {type(meta).__name__}")
        meta = dict(meta)
        check_json(f"metadata {j}" if len(episodes) > 1 else "metadata", meta)
        n = len(ep["image"])
        lines.append(json_dumps({"start": start, "length": n, "meta": meta}) + "\n")
        start += n
    return lines
