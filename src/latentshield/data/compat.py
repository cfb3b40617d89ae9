"""Does an episode store fit a model config? One check for every stage that trains on a store."""

from __future__ import annotations

from typing import Any

from latentshield.data.store import EpisodeStore


class DataMismatchError(ValueError):
    """The episode store does not fit the model config (the message names what differs)."""


def check_store_matches(store: EpisodeStore, config: Any) -> None:
    """Raise `DataMismatchError` naming every mismatch of image size, action or proprio size.

    `config` is any config with ``image_size``, ``action_dim`` and ``proprio_dim`` fields.
    """
    problems = []
    if store.image_size != config.image_size:
        problems.append(f"image size {store.image_size} in the store vs {config.image_size} in "
                        f"the config (collect with --size {config.image_size}, or choose a "
                        "preset / image_size that matches)")
    for key, want in (("action", config.action_dim), ("proprio", config.proprio_dim)):
        have = store.shape(key)[0]
        if have != want:
            problems.append(f"{key} dimension {have} in the store vs {want} in the config")
    if problems:
        raise DataMismatchError(f"{store.path}: " + "; ".join(problems))
