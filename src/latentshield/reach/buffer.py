"""A fixed-capacity replay buffer of latent transitions (z, a, ℓ, z′, a′[, c]) on one device.

Rows are stored in preallocated tensors and overwritten oldest-first once full; `sample` draws
uniformly with the buffer's own generator, so a run is reproducible under its seed. Each row
carries a ``nominal`` flag: True when the nominal policy drove its episode, False for the
safety policy (exploring actor); ``DDPGConfig.bootstrap="paper"`` picks a′ by it. A replay
without the flag loads with every row flagged False (`ReplayBuffer.load_tensors`).
"""

from __future__ import annotations

import torch

from latentshield.config import NON_NEGATIVE_INT, POSITIVE_INT

FIELDS = ("features", "action", "margin", "next_features", "next_action", "done", "nominal")
BOOL_FIELDS = ("done", "nominal")


class ReplayBuffer:
    """Capacity `capacity` rows of feature size F, action size A and constraint size C (0: none).

    Shapes: features (N, F), action (N, A), margin (N,), next_features (N, F), next_action (N, A),
    done (N,) bool, nominal (N,) bool (the nominal policy drove the row's episode), and
    constraint (N, C) when C > 0.
    """

    def __init__(self, capacity: int, feature_dim: int, action_dim: int, constraint_dim: int = 0,
                 *, device: str | torch.device = "cpu", seed: int = 0) -> None:
        capacity, feature_dim, action_dim = (POSITIVE_INT(name, value) for name, value in (
            ("capacity", capacity), ("feature_dim", feature_dim), ("action_dim", action_dim)))
        constraint_dim = NON_NEGATIVE_INT("constraint_dim", constraint_dim)
        self.capacity, self.device = capacity, torch.device(device)
        f, a = feature_dim, action_dim
        shapes = {"features": (f,), "action": (a,), "margin": (), "next_features": (f,),
                  "next_action": (a,), "done": (), "nominal": ()}
        if constraint_dim:
            shapes["constraint"] = (constraint_dim,)
        self._shapes = shapes
        self._data = {k: torch.zeros((capacity, *s), device=self.device,
                                     dtype=torch.bool if k in BOOL_FIELDS else torch.float32)
                      for k, s in shapes.items()}
        self._next = self._size = 0
        self._gen = torch.Generator(device="cpu").manual_seed(seed)

    def __len__(self) -> int:
        return self._size

    def add(self, **batch: torch.Tensor) -> None:
        """Append (B, …) rows; every field (and ``constraint`` when C > 0) must be given."""
        missing = sorted(set(self._shapes) - set(batch))
        extra = sorted(set(batch) - set(self._shapes))
        if missing or extra:
            raise ValueError(f"replay rows need exactly {sorted(self._shapes)}; missing {missing}, "
                             f"unexpected {extra}")
        n = batch["margin"].shape[0]
        for k, shape in self._shapes.items():
            v = batch[k]
            if tuple(v.shape) != (n, *shape):
                raise ValueError(f"{k} must have shape {(n, *shape)}, got {tuple(v.shape)}")
            if v.dtype.is_floating_point and not torch.isfinite(v).all():
                raise ValueError(f"non-finite value in replay field {k!r}")
        if n > self.capacity:
            batch = {k: v[-self.capacity:] for k, v in batch.items()}
            n = self.capacity
        idx = (self._next + torch.arange(n)) % self.capacity
        for k, v in batch.items():
            self._data[k][idx.to(self.device)] = v.to(self.device, self._data[k].dtype)
        self._next = int((self._next + n) % self.capacity)
        self._size = min(self.capacity, self._size + n)

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every stored field (the filled rows only) plus the generator state, for checkpoints."""
        out = {k: v[: self._size] for k, v in self._data.items()}
        out["_generator"] = self._gen.get_state()
        out["_next"] = torch.tensor([self._next, self._size])
        return out

    def load_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore what `tensors` returned (same capacity and sizes).

        A replay saved before rows carried the ``nominal`` flag loads with every row flagged
        False (a safety-policy transition).
        """
        nxt, size = (int(v) for v in tensors["_next"])
        if size > self.capacity:
            raise ValueError(f"saved replay holds {size} rows, capacity is {self.capacity}")
        if "nominal" not in tensors:
            tensors = {**tensors, "nominal": torch.zeros(size, dtype=torch.bool)}
        for k, v in self._data.items():
            if k not in tensors or tuple(tensors[k].shape[1:]) != tuple(v.shape[1:]):
                raise ValueError(f"saved replay field {k!r} is missing or has the wrong shape")
            v[:size] = tensors[k].to(v.device, v.dtype)
        self._gen.set_state(tensors["_generator"])
        self._next, self._size = nxt, size

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """`batch_size` rows drawn uniformly with replacement."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(0, self._size, (batch_size,), generator=self._gen).to(self.device)
        return {k: v[idx] for k, v in self._data.items()}
