"""A run-time library of named constraints: an image, its world-model embedding and its δ.

anysafe specifies a failure at run time by an image of what must not happen. The library
encodes each registered image once (`encode_observations`: the image seen as the first frame of
an episode) and keeps its embedding z_c (F,) — the constraint input of the similarity margin and
of constraint-conditioned critics — together with its calibrated threshold δ.

On disk (no pickle)::

    DIR/constraints.json          format, version, feature_dim, image_size, the world-model
                                  run and its `provenance.run_digest` (if known), and per
                                  constraint: name, δ, has image
    DIR/constraints.safetensors   embedding.<i> (F,) float32 and image.<i> (S, S, 3) uint8
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from latentshield import __version__
from latentshield.checkpoint import read_record
from latentshield.margins.encode import check_images, encode_observations

FORMAT = "latentshield.constraints"
VERSION = 1


@dataclass(frozen=True)
class Constraint:
    """One registered constraint: embedding (F,) float32 CPU, δ, and its image (S, S, 3)."""

    name: str
    embedding: torch.Tensor
    delta: float
    image: np.ndarray | None = None


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"a constraint name must be a non-empty string, got {name!r}")
    return name


def _check_delta(delta: Any) -> float:
    if isinstance(delta, bool) or not isinstance(delta, int | float) or not math.isfinite(delta):
        raise ValueError(f"delta must be a finite number, got {delta!r}")
    return float(delta)


class ConstraintLibrary:
    """Named constraints for one world model's feature space (F = `feature_dim`)."""

    def __init__(self, feature_dim: int, image_size: int, *, world_model=None,
                 world_model_run: str | None = None) -> None:
        self.feature_dim = int(feature_dim)
        self.image_size = int(image_size)
        self.world_model = world_model
        self.world_model_run = world_model_run
        #: `provenance.run_digest` of `world_model_run` when the library was made (or None)
        self.world_model_digest: str | None = None
        self._items: dict[str, Constraint] = {}
        if world_model is not None:
            self._check_world_model(world_model)

    @classmethod
    def for_world_model(cls, world_model, run: str | Path | None = None) -> ConstraintLibrary:
        """An empty library that encodes images with `world_model` (trained in run `run`)."""
        lib = cls(world_model.feature_dim, world_model.image_size, world_model=world_model,
                  world_model_run=None if run is None else str(Path(run).resolve()))
        if run is not None:
            from latentshield.provenance import run_digest

            lib.world_model_digest = run_digest(run)
        return lib

    def _check_world_model(self, wm) -> None:
        if wm.feature_dim != self.feature_dim or wm.image_size != self.image_size:
            raise ValueError(f"world model (F = {wm.feature_dim}, {wm.image_size}² images) does "
                             f"not match the library (F = {self.feature_dim}, "
                             f"{self.image_size}² images)")

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    @property
    def names(self) -> list[str]:
        """Registered names, in registration order."""
        return list(self._items)

    def get(self, name: str) -> Constraint:
        """The constraint `name`; an unknown name is a KeyError listing the registered ones."""
        try:
            return self._items[name]
        except (KeyError, TypeError):
            raise KeyError(f"unknown constraint {name!r}; registered: {self.names}") from None

    def embedding(self, name: str) -> torch.Tensor:
        """z_c (F,) of constraint `name`."""
        return self.get(name).embedding

    def delta(self, name: str) -> float:
        return self.get(name).delta

    def stack(self, names: list[str] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings (K, F) and deltas (K,) of `names` (default: all, in order)."""
        items = [self.get(n) for n in (self.names if names is None else names)]
        if not items:
            return torch.zeros(0, self.feature_dim), torch.zeros(0)
        return (torch.stack([c.embedding for c in items]),
                torch.tensor([c.delta for c in items], dtype=torch.float32))

    # ------------------------------------------------------------------ editing
    def register(self, name: str, image, *, delta: float = 0.0, proprio=None,
                 replace: bool = False) -> torch.Tensor:
        """Encode `image` (S, S, 3) uint8 once and keep it under `name` with threshold `delta`.

        `proprio` (P,) is what the robot would sense with that image (None: zeros). Returns the
        embedding (F,). Refuses a wrong image size or dtype, and an existing name unless
        `replace`.
        """
        name = _check_name(name)
        delta = _check_delta(delta)
        if self.world_model is None:
            raise ValueError("this library has no world model to encode images with; create it "
                             "with ConstraintLibrary.for_world_model or pass world_model= to "
                             "load, or use add() with a precomputed embedding")
        arr = np.asarray(image.detach().cpu() if isinstance(image, torch.Tensor) else image)
        if arr.ndim != 3:
            raise ValueError(f"a constraint image must be ({self.image_size}, "
                             f"{self.image_size}, 3) uint8, got shape {arr.shape}")
        arr = check_images(self.world_model, arr)[0]
        if name in self._items and not replace:
            raise ValueError(f"constraint {name!r} is already registered; pass replace=True")
        emb = encode_observations(self.world_model, arr, proprio)[0]
        self._items[name] = Constraint(name, emb, delta, arr.copy())
        return emb

    def add(self, name: str, embedding: torch.Tensor, *, delta: float = 0.0,
            image: np.ndarray | None = None, replace: bool = False) -> None:
        """Keep a precomputed embedding (F,) under `name` (e.g. features of a dataset frame)."""
        name = _check_name(name)
        delta = _check_delta(delta)
        emb = torch.as_tensor(embedding).detach().float().cpu()
        if emb.shape != (self.feature_dim,) or not torch.isfinite(emb).all():
            raise ValueError(f"embedding must be finite ({self.feature_dim},), got "
                             f"{tuple(emb.shape)}")
        if image is not None:
            image = np.asarray(image)
            if image.dtype != np.uint8 or image.shape != (self.image_size, self.image_size, 3):
                raise ValueError(f"image must be ({self.image_size}, {self.image_size}, 3) "
                                 f"uint8, got {image.shape} {image.dtype}")
        if name in self._items and not replace:
            raise ValueError(f"constraint {name!r} is already registered; pass replace=True")
        self._items[name] = Constraint(name, emb.clone(), delta,
                                       None if image is None else image.copy())

    def set_delta(self, name: str, delta: float) -> None:
        """Change the threshold of constraint `name` (e.g. after re-calibration)."""
        c = self.get(name)
        self._items[name] = Constraint(c.name, c.embedding, _check_delta(delta), c.image)

    def remove(self, name: str) -> None:
        self.get(name)
        del self._items[name]

    # ------------------------------------------------------------------ disk
    def save(self, folder: str | Path) -> Path:
        """Write ``constraints.json`` and ``constraints.safetensors`` to `folder`."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tensors: dict[str, torch.Tensor] = {}
        entries = []
        for i, c in enumerate(self._items.values()):
            tensors[f"embedding.{i}"] = c.embedding.contiguous()
            if c.image is not None:
                tensors[f"image.{i}"] = torch.from_numpy(np.ascontiguousarray(c.image))
            entries.append({"name": c.name, "delta": c.delta, "image": c.image is not None})
        meta = {"format": FORMAT, "version": VERSION, "library_version": __version__,
                "feature_dim": self.feature_dim, "image_size": self.image_size,
                "world_model_run": self.world_model_run,
                "world_model_digest": self.world_model_digest, "constraints": entries}
        tmp = folder / "constraints.safetensors.tmp"
        save_file(tensors, str(tmp))
        os.replace(tmp, folder / "constraints.safetensors")
        (folder / "constraints.json").write_text(json.dumps(meta, indent=2))
        return folder

    @classmethod
    def load(cls, folder: str | Path, *, world_model=None) -> ConstraintLibrary:
        """Read a library written by `save`; `world_model` (optional) lets it register more.

        When the world-model run it names still exists, it must be the one the embeddings were
        made with (`provenance.check_upstream`: `UpstreamMismatchError` otherwise; a library
        written before digests were recorded warns)."""
        folder = Path(folder)
        meta = read_record(folder / "constraints.json", fmt=FORMAT, max_version=VERSION,
                           what="constraint library")
        lib = cls(meta["feature_dim"], meta["image_size"], world_model=world_model,
                  world_model_run=meta.get("world_model_run"))
        lib.world_model_digest = meta.get("world_model_digest")
        run = lib.world_model_run
        if run is not None and (Path(run) / "config.json").is_file():
            from latentshield.provenance import check_upstream

            check_upstream(lib.world_model_digest, run, what="world-model",
                           downstream=f"constraint library {folder}")
        weights = folder / "constraints.safetensors"
        if not weights.is_file():
            raise ValueError(f"{folder}: constraints.safetensors missing")
        tensors = load_file(str(weights))
        for i, entry in enumerate(meta["constraints"]):
            image = tensors[f"image.{i}"].numpy() if entry.get("image") else None
            lib.add(entry["name"], tensors[f"embedding.{i}"], delta=entry["delta"], image=image)
        return lib
