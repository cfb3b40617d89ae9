"""Action samplers for sampled filters: ``sampler(nominal (A,), safe (A,)) -> samples (N, A)``.

* `GridSampler`: the nominal, the safe action, then a uniform grid of `points` values per
  dimension over [-1, 1] (latent-cbf-paper §9.7: 25 + 2 samples for a 1-D action). The grid is
  the product over dimensions, so it suits low-dimensional actions only.
* `InterpolationSampler`: latent-cbf-paper Table 10. Each `InterpolationRow` linearly
  interpolates a chosen subset of dimensions from one key action to another in `n` evenly
  spaced steps (both ends included) while the other dimensions are held at a third ("static")
  key action. Key actions are ``"nominal"``, ``"safe"``, ``"zero"`` and any named constant
  vectors (e.g. μ ± σ of the dataset actions). `InterpolationSampler.table10` builds the
  paper's 19 rows × 400 = 7,600 samples for a 7-D arm action.

Both are deterministic and return float32 samples on the nominal's device, inside [-1, 1].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch


def _check_pair(nominal: torch.Tensor, safe: torch.Tensor, action_dim: int) -> None:
    if nominal.shape != (action_dim,) or safe.shape != (action_dim,):
        raise ValueError(f"nominal and safe must have shape ({action_dim},), got "
                         f"{tuple(nominal.shape)} and {tuple(safe.shape)}")


class GridSampler:
    """[nominal, safe, grid...]: (2 + points**A, A)."""

    def __init__(self, action_dim: int = 1, points: int = 25, *,
                 max_samples: int = 100_000) -> None:
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}")
        if not isinstance(points, int) or points < 2:
            raise ValueError(f"points must be an integer ≥ 2, got {points!r}")
        if points ** action_dim > max_samples:
            raise ValueError(
                f"a {points}-point grid over {action_dim} action dims has "
                f"{points ** action_dim} samples (> max_samples={max_samples}); use "
                "InterpolationSampler for high-dimensional actions")
        self.action_dim = action_dim
        self.points = points
        axis = torch.linspace(-1.0, 1.0, points)
        mesh = torch.meshgrid(*([axis] * action_dim), indexing="ij")
        self._grid = torch.stack([m.reshape(-1) for m in mesh], dim=-1)  # (points**A, A)
        self._cache: dict[torch.device, torch.Tensor] = {}

    @property
    def n_samples(self) -> int:
        return 2 + self.points ** self.action_dim

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        _check_pair(nominal, safe, self.action_dim)
        grid = self._cache.get(nominal.device)
        if grid is None:
            grid = self._cache[nominal.device] = self._grid.to(nominal.device)
        return torch.cat([nominal[None].float(), safe[None].float(), grid])


BUILTIN_KEYS = ("nominal", "safe", "zero")


@dataclass(frozen=True)
class InterpolationRow:
    """`n` samples interpolating `dims` from key `start` to key `end`; the rest held at
    `static`. ``dims=()`` with n = 1 gives the static key action itself."""

    dims: tuple[int, ...]
    start: str
    end: str
    static: str
    n: int

    def __post_init__(self) -> None:
        dims = tuple(self.dims)
        if not all(isinstance(d, int) and d >= 0 for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"InterpolationRow.dims must be distinct non-negative integers, "
                             f"got {self.dims!r}")
        object.__setattr__(self, "dims", dims)
        for name in ("start", "end", "static"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"InterpolationRow.{name} must be a key-action name, got "
                                 f"{getattr(self, name)!r}")
        if not isinstance(self.n, int) or self.n < 1:
            raise ValueError(f"InterpolationRow.n must be a positive integer, got {self.n!r}")


class InterpolationSampler:
    """Rows of linear interpolations between key actions (latent-cbf-paper Table 10)."""

    def __init__(self, action_dim: int, rows: Sequence[InterpolationRow],
                 key_actions: Mapping[str, Sequence[float]] | None = None) -> None:
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}")
        rows = tuple(rows)
        if not rows or not all(isinstance(r, InterpolationRow) for r in rows):
            raise ValueError("rows must be a non-empty sequence of InterpolationRow")
        constants: dict[str, np.ndarray] = {}
        for name, vec in dict(key_actions or {}).items():
            if name in BUILTIN_KEYS:
                raise ValueError(f"key action {name!r} is built in; choose another name")
            v = np.asarray(vec, dtype=np.float64)
            if v.shape != (action_dim,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > 1):
                raise ValueError(f"key action {name!r} must be finite, of shape ({action_dim},) "
                                 f"and inside [-1, 1], got {v.tolist()}")
            constants[name] = v
        keys = [*BUILTIN_KEYS, *constants]
        index = {k: i for i, k in enumerate(keys)}
        start, end, static, t, mask = [], [], [], [], []
        for r in rows:
            for name in (r.start, r.end, r.static):
                if name not in index:
                    raise ValueError(f"unknown key action {name!r}; valid: {keys}")
            if any(d >= action_dim for d in r.dims):
                raise ValueError(f"row dims {r.dims} out of range for {action_dim} action dims")
            start += [index[r.start]] * r.n
            end += [index[r.end]] * r.n
            static += [index[r.static]] * r.n
            t.append(np.linspace(0.0, 1.0, r.n))
            m = np.zeros((r.n, action_dim), dtype=bool)
            m[:, list(r.dims)] = True
            mask.append(m)
        self.action_dim = action_dim
        self.rows = rows
        self.keys = tuple(keys)
        self._constants = torch.tensor(np.stack(list(constants.values())), dtype=torch.float32) \
            if constants else torch.zeros(0, action_dim)
        self._plan = {
            "start": torch.tensor(start), "end": torch.tensor(end),
            "static": torch.tensor(static),
            "t": torch.tensor(np.concatenate(t), dtype=torch.float32)[:, None],
            "mask": torch.from_numpy(np.concatenate(mask)),
        }
        self._cache: dict[torch.device, dict[str, torch.Tensor]] = {}

    @property
    def n_samples(self) -> int:
        return sum(r.n for r in self.rows)

    def _plan_on(self, device: torch.device) -> dict[str, torch.Tensor]:
        plan = self._cache.get(device)
        if plan is None:
            plan = {k: v.to(device) for k, v in self._plan.items()}
            plan["constants"] = self._constants.to(device)
            self._cache[device] = plan
        return plan

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        _check_pair(nominal, safe, self.action_dim)
        p = self._plan_on(nominal.device)
        zero = torch.zeros(1, self.action_dim, device=nominal.device)
        keys = torch.cat([nominal[None].float(), safe[None].float(), zero, p["constants"]])
        a, b = keys[p["start"]], keys[p["end"]]
        interp = a + p["t"] * (b - a)
        return torch.where(p["mask"], interp, keys[p["static"]]).clamp_(-1.0, 1.0)

    @classmethod
    def table10(cls, n_per_row: int = 400, *, low: float | Sequence[float] = -1.0,
                high: float | Sequence[float] = 1.0, action_dim: int = 7,
                translation: tuple[int, int, int] = (0, 1, 2),
                rotation: tuple[int, int, int] = (3, 4, 5)) -> InterpolationSampler:
        """latent-cbf-paper Table 10: 19 rows of `n_per_row` samples (7,600 at 400).

        Dimensions not in `translation` or `rotation` (the gripper) are always held static.
        `low` / `high` are μ − σ and μ + σ of the dataset actions in normalised units
        (scalars broadcast); the paper's actor range [-1, 1] is about ±1 σ, the default.
        Row order: (1–6) nominal → safe over xyz+rot, xyz, rot, x, y, z, static nominal;
        (7–10) nominal → 0 over xyz+rot, x, y, z, static nominal; (11–13) safe → nominal over
        x, y, z, static safe; (14–16) safe → 0 over x, y, z, static safe; (17–19) low → high
        over x, y, z, static nominal. Row 1 starts at the nominal and row 11 at the safe action.
        """
        x, y, z = translation
        xyz, rot = tuple(translation), tuple(rotation)
        spec = [
            *[(d, "nominal", "safe", "nominal") for d in (xyz + rot, xyz, rot, (x,), (y,), (z,))],
            *[(d, "nominal", "zero", "nominal") for d in (xyz + rot, (x,), (y,), (z,))],
            *[(d, "safe", "nominal", "safe") for d in ((x,), (y,), (z,))],
            *[(d, "safe", "zero", "safe") for d in ((x,), (y,), (z,))],
            *[(d, "low", "high", "nominal") for d in ((x,), (y,), (z,))],
        ]
        rows = [InterpolationRow(d, s, e, st, n_per_row) for d, s, e, st in spec]
        lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (action_dim,))
        hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (action_dim,))
        return cls(action_dim, rows, {"low": lo, "high": hi})
