"""Uniform random (B, T) windows of consecutive steps from an `EpisodeStore`, read lazily.

A window is T consecutive rows of one episode; windows never cross episode boundaries and
episodes shorter than T are skipped. Start positions are drawn uniformly over all valid
(episode, offset) pairs, so every valid window is equally likely.

Stored flags are kept as they are: ``is_first`` is True only where a window starts at an
episode's first step, and a window starting mid-episode has ``is_first[:, 0]`` False (the world
model decides how to initialise its state). Row t of a window holds a_{t−1}, as in the store.

Only the chunks holding the drawn windows are read, so stores larger than RAM work. Images are
read window by window. The small per-step arrays (everything but images) are read chunk by chunk
through a bounded LRU cache of decoded chunks (`cache_bytes`, default 128 MiB; 0 disables it),
since zarr's cost is per chunk touched rather than per byte; `in_memory` names arrays to load
whole instead. Memory use is bounded by the episode index, the cache and one batch.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from queue import Queue
from typing import Any

import numpy as np

from latentshield.config import POSITIVE_INT
from latentshield.data.store import EpisodeStore

__all__ = ["WindowSampler"]

# Arrays with rows of at least this many bytes are read window by window (one slice each);
# smaller ones with one gather over all windows (fewer, larger zarr calls).
_SLICE_ROW_BYTES = 1024


class WindowSampler:
    """Draw (B, T) windows from `store`, deterministically under `seed`.

    `keys` chooses the arrays returned (default all); `episodes` restricts sampling to those
    episode indices (e.g. a train or held-out split); `in_memory` lists arrays to read once into
    RAM (costs their full size); `cache_bytes` bounds the cache of decoded chunks of the small
    per-step arrays (see the module docstring).
    """

    def __init__(
        self,
        store: EpisodeStore,
        batch_size: int,
        length: int,
        *,
        seed: int = 0,
        keys: Iterable[str] | None = None,
        episodes: Sequence[int] | np.ndarray | None = None,
        in_memory: Iterable[str] = (),
        cache_bytes: int = 128 << 20,
    ) -> None:
        self.store = store
        self.batch_size = POSITIVE_INT("batch_size", batch_size)
        self.length = POSITIVE_INT("length", length)
        self.keys = tuple(store.keys if keys is None else keys)
        for k in self.keys:
            store.shape(k)  # raises KeyError naming the valid keys
        if not self.keys:
            raise ValueError("keys must name at least one array")
        if episodes is None:
            ep = np.arange(len(store), dtype=np.int64)
        else:
            ep = np.asarray(episodes)
            if ep.ndim != 1 or (ep.size and ep.dtype.kind not in "iu"):
                raise ValueError("episodes must be a 1-D sequence of episode indices")
            ep = ep.astype(np.int64)
            if ep.size and (ep.min() < 0 or ep.max() >= len(store)):
                raise IndexError(f"episode indices out of range for a store of {len(store)} "
                                 "episodes")
            ep = np.unique(ep)
        lengths = store.lengths[ep]
        keep = lengths >= self.length
        if not keep.any():
            longest = int(lengths.max()) if lengths.size else 0
            raise ValueError(
                f"no episode of {store.path} is long enough for windows of length {self.length} "
                f"(among {ep.size} episodes the longest has {longest} steps)"
            )
        self.episodes = ep[keep]  #: the episodes windows are drawn from
        self._starts = store.starts[self.episodes]
        counts = lengths[keep] - self.length + 1
        self._cum = np.cumsum(counts)
        self._cum0 = self._cum - counts
        self.num_windows = int(self._cum[-1])  #: how many distinct windows exist
        self._rng = np.random.default_rng(seed)
        self._whole = {k: store.read(k) for k in in_memory}
        self._chunks = _ChunkCache(store, int(cache_bytes))

    def get_state(self) -> dict[str, Any]:
        """The RNG state (JSON-serialisable), to resume sampling exactly where it stopped."""
        return self._rng.bit_generator.state

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore an RNG state from `get_state`."""
        self._rng.bit_generator.state = state

    def _draw(self) -> tuple[np.ndarray, np.ndarray]:
        flat = self._rng.integers(0, self.num_windows, self.batch_size)
        which = np.searchsorted(self._cum, flat, side="right")
        offset = flat - self._cum0[which]
        return which, offset

    def sample(self) -> dict[str, np.ndarray]:
        """One batch: {key: (B, T, ...)} plus ``episode`` (B,) and ``offset`` (B,) int64, the
        episode index and the step within it where each window starts."""
        which, offset = self._draw()
        return self._read(which, offset)

    def windows_at(self, episodes: np.ndarray, offsets: np.ndarray) -> dict[str, np.ndarray]:
        """The windows starting at step `offsets` (B,) of store episodes `episodes` (B,), as
        `sample` returns them; each episode must be one windows are drawn from (`episodes`
        attribute) and each window must fit in it. Draws nothing from the RNG."""
        ep = np.asarray(episodes, dtype=np.int64).ravel()
        offset = np.asarray(offsets, dtype=np.int64).ravel()
        if ep.shape != offset.shape:
            raise ValueError(f"episodes and offsets must have the same length, got {ep.size} "
                             f"and {offset.size}")
        which = np.searchsorted(self.episodes, ep)
        known = (which < self.episodes.size) & (
            self.episodes[np.minimum(which, self.episodes.size - 1)] == ep)
        if not known.all():
            raise ValueError(f"episodes {sorted(set(ep[~known].tolist()))[:5]} are not among "
                             "those this sampler draws from")
        room = self._cum[which] - self._cum0[which]  # valid start steps per episode
        if (offset < 0).any() or (offset >= room).any():
            raise ValueError(f"a window of {self.length} steps does not fit at these offsets")
        return self._read(which, offset)

    def _read(self, which: np.ndarray, offset: np.ndarray) -> dict[str, np.ndarray]:
        first_rows = self._starts[which] + offset
        rows = first_rows[:, None] + np.arange(self.length)
        out: dict[str, Any] = {}
        for k in self.keys:
            if k in self._whole:
                out[k] = self._whole[k][rows]
                continue
            shape, dtype = self.store.shape(k), self.store.dtype(k)
            row_bytes = dtype.itemsize * int(np.prod(shape, dtype=np.int64))
            if row_bytes >= _SLICE_ROW_BYTES:
                batch = np.empty((which.size, self.length, *shape), dtype=dtype)
                for b, r in enumerate(first_rows):
                    batch[b] = self.store.read(k, int(r), int(r) + self.length)
                out[k] = batch
            elif self._chunks.budget > 0:
                out[k] = self._chunks.gather(k, rows)
            else:
                out[k] = self.store.take(k, rows)
        out["episode"] = self.episodes[which]
        out["offset"] = offset.astype(np.int64)
        return out

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Batches forever."""
        return self.iter()

    def iter(self, num_batches: int | None = None, *, prefetch: int = 0
             ) -> Iterator[dict[str, np.ndarray]]:
        """`num_batches` batches (forever if None); with `prefetch` > 0 a background thread
        reads that many batches ahead. The batches are the same either way."""
        if prefetch <= 0:
            n = 0
            while num_batches is None or n < num_batches:
                yield self.sample()
                n += 1
            return
        queue: Queue = Queue(maxsize=prefetch)
        stop = threading.Event()
        done = object()

        def worker() -> None:
            try:
                n = 0
                while not stop.is_set() and (num_batches is None or n < num_batches):
                    queue.put(self.sample())
                    n += 1
                queue.put(done)
            except BaseException as err:  # handed to the consumer
                queue.put(err)

        thread = threading.Thread(target=worker, daemon=True)
        thread.start()
        try:
            while True:
                item = queue.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():
                while not queue.empty():
                    queue.get_nowait()
                thread.join(timeout=0.05)


class _ChunkCache:
    """A bounded LRU cache of decoded step-axis chunks of a store's arrays."""

    def __init__(self, store: EpisodeStore, budget: int) -> None:
        self.store = store
        self.budget = budget
        self._data: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._bytes = 0

    def chunk(self, key: str, j: int) -> np.ndarray:
        hit = self._data.get((key, j))
        if hit is not None:
            self._data.move_to_end((key, j))
            return hit
        c = self.store.chunk_steps(key)
        data = self.store.read(key, j * c, min((j + 1) * c, self.store.total_steps))
        self._data[(key, j)] = data
        self._bytes += data.nbytes
        while self._bytes > self.budget and len(self._data) > 1:
            _, old = self._data.popitem(last=False)
            self._bytes -= old.nbytes
        return data

    def gather(self, key: str, rows: np.ndarray) -> np.ndarray:
        """Rows (...) of `key` → (..., *shape), chunk by chunk."""
        c = self.store.chunk_steps(key)
        flat = rows.ravel()
        out = np.empty((flat.size, *self.store.shape(key)), dtype=self.store.dtype(key))
        chunk_ids = flat // c
        for j in np.unique(chunk_ids):
            sel = chunk_ids == j
            out[sel] = self.chunk(key, int(j))[flat[sel] - j * c]
        return out.reshape(*rows.shape, *out.shape[1:])
