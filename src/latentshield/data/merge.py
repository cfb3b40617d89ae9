"""Merging episode stores: random, nominal-policy and checkpoint-rollout data into one store.

The world model of latent-cbf-paper §9.2 trains on the union of random-action episodes, the
nominal policy's demonstrations and rollouts of intermediate policy checkpoints. `merge_stores`
builds that union as a new store; every source must hold the same benchmark (spec), image size
and array layout (their initial-state distributions ``init_*`` may differ; the merged store
keeps the first source's). Because world-model training holds out a store's *last* episodes,
the merged episodes are shuffled (under `seed`) unless `shuffle=False`, so the held-out part
mixes sources. Each merged episode's metadata records its source store and index.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from latentshield.data.schema import LAYOUT_FIELDS
from latentshield.data.store import EpisodeStore, StoreError


def _dynamics(spec: dict | None) -> dict | None:
    """The spec without its initial-state distribution (``init_*``), which sources may differ in
    (random data starts anywhere, demonstrations in the demonstrator's start box)."""
    return None if spec is None else {k: v for k, v in spec.items() if not k.startswith("init_")}


def merge_stores(sources: Sequence[str | os.PathLike], out: str | os.PathLike, *,
                 shuffle: bool = True, seed: int = 0, overwrite: bool = False,
                 batch: int = 64, progress=None) -> dict:
    """Write the episodes of all `sources` into a new store at `out`; return a summary dict.

    `progress(n)` (optional) is called with the number of episodes written after each batch.
    Raises `StoreError` when the sources hold different benchmarks or array layouts, and
    ValueError when a source is given twice (by any path) or `out` is a source.
    """
    if len(sources) < 1:
        raise ValueError("merge_stores needs at least one source store")
    seen: dict[Path, str | os.PathLike] = {}
    for p in sources:
        key = Path(p).resolve()
        if key in seen:
            raise ValueError(f"duplicate source: {p} is the same store as {seen[key]}; each "
                             "source may be merged once (its episodes would be counted twice)")
        seen[key] = p
    if Path(out).resolve() in seen:
        raise ValueError(f"the output {out} is one of the sources; write the merge elsewhere")
    stores = [EpisodeStore.open(p) for p in sources]
    try:
        first = stores[0]
        for path, store in zip(sources, stores, strict=True):
            for key in LAYOUT_FIELDS:
                if store.manifest[key] != first.manifest[key]:
                    raise StoreError(f"cannot merge {path}: its {key} is {store.manifest[key]}, "
                                     f"{sources[0]}'s is {first.manifest[key]}")
            if _dynamics(store.spec) != _dynamics(first.spec):
                raise StoreError(f"cannot merge {path}: it holds a different benchmark spec "
                                 f"than {sources[0]}")
        order = [(s, i) for s, store in enumerate(stores) for i in range(len(store))]
        if shuffle:
            perm = np.random.default_rng(seed).permutation(len(order))
            order = [order[j] for j in perm]
        attrs = {"merged_from": [{"path": str(Path(p).resolve()), "episodes": len(s),
                                  "attrs": s.attrs} for p, s in zip(sources, stores, strict=True)],
                 "shuffle": shuffle, "seed": seed}
        layout = {key: first.manifest[key] for key in LAYOUT_FIELDS}
        with EpisodeStore.create(out, **layout, spec=first.spec, attrs=attrs,
                                 overwrite=overwrite) as dst:
            for lo in range(0, len(order), batch):
                chunk = order[lo:lo + batch]
                episodes = [stores[s].episode(i) for s, i in chunk]
                metas = [{**stores[s].metadata(i), "source": s, "source_index": i}
                         for s, i in chunk]
                dst.append_many(episodes, metas)
                if progress is not None:
                    progress(len(chunk))
            summary = {"episodes": len(dst), "steps": dst.total_steps,
                       "sources": [len(s) for s in stores]}
    finally:
        for store in stores:
            store.close()
    return summary


__all__ = ["merge_stores"]
