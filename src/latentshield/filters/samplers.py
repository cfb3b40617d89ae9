"""Action samplers for sampled filters: ``sampler(nominal (A,), safe (A,)) -> samples (N, A)``.

* `GridSampler`: the nominal, the safe action, then a uniform grid of `points` values per
  dimension over [-1, 1] (latent-cbf-paper §9.7: 25 + 2 samples for a 1-D action). The grid is
  the product over dimensions, so it suits low-dimensional actions only.
* `LocalSampler`: the nominal, the safe action, `interp` points on the segment between them,
  then the nominal moved by each of `radii` along each of `directions` unit vectors (clipped to
  [-1, 1]): candidates dense near the nominal, for a filter that should change it as little as
  possible, at a fraction of a full grid's size in 2-D (5 × 16 + 8 + 2 = 90 against 963).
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

from latentshield.filters.base import check_count


def _on_device(cache: dict, tensors: Mapping[str, torch.Tensor],
               device: torch.device) -> dict[str, torch.Tensor]:
    """`tensors` moved to `device`, once per device (`cache`: device → the moved tensors)."""
    if device not in cache:
        cache[device] = {k: v.to(device) for k, v in tensors.items()}
    return cache[device]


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
        self._cache: dict[torch.device, dict[str, torch.Tensor]] = {}

    @property
    def n_samples(self) -> int:
        return 2 + self.points ** self.action_dim

    @property
    def grid(self) -> torch.Tensor:
        """The grid points alone, (points**A, A) on the CPU: the samples without the nominal and
        safe rows."""
        return self._grid

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        _check_pair(nominal, safe, self.action_dim)
        grid = _on_device(self._cache, {"grid": self._grid}, nominal.device)["grid"]
        return torch.cat([nominal[None].float(), safe[None].float(), grid])


class LocalSampler:
    """[nominal, safe, nominal → safe (`interp` inner points), nominal + r·u ...] clipped to
    [-1, 1]: (2 + interp + len(radii) · D, A) for D directions u.

    Directions: A = 1: ±1; A = 2: `directions` angles 2πk / `directions`; A ≥ 3: ±e_i, then
    unit vectors drawn once from a generator seeded with `seed` up to `directions` in all.
    """

    def __init__(self, action_dim: int = 2, radii: Sequence[float] = (0.05, 0.1, 0.2, 0.4, 0.8),
                 directions: int = 16, interp: int = 8, *, seed: int = 0) -> None:
        check_count("action_dim", action_dim)
        radii = tuple(float(r) for r in radii)
        if not radii or not all(0.0 < r <= 2.0 for r in radii):
            raise ValueError(f"radii must be non-empty, each in (0, 2], got {radii}")
        check_count("directions", directions, 2)
        check_count("interp", interp, 0)
        if action_dim == 1:
            units = torch.tensor([[1.0], [-1.0]])
        elif action_dim == 2:
            angle = torch.arange(directions, dtype=torch.float64) * (2 * np.pi / directions)
            units = torch.stack([angle.cos(), angle.sin()], -1).float()
        else:
            eye = torch.eye(action_dim)
            units = torch.cat([eye, -eye])
            extra = directions - units.shape[0]
            if extra > 0:
                g = torch.Generator().manual_seed(int(seed))
                v = torch.randn(extra, action_dim, generator=g)
                units = torch.cat([units, v / v.norm(dim=-1, keepdim=True)])
        self.action_dim, self.radii, self.interp = action_dim, radii, interp
        self._offsets = (torch.tensor(radii)[:, None, None] * units[None]).reshape(-1, action_dim)
        self._t = torch.linspace(0.0, 1.0, interp + 2)[1:-1, None]
        self._cache: dict[torch.device, dict[str, torch.Tensor]] = {}

    @property
    def n_samples(self) -> int:
        return 2 + self.interp + self._offsets.shape[0]

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        _check_pair(nominal, safe, self.action_dim)
        c = _on_device(self._cache, {"offsets": self._offsets, "t": self._t}, nominal.device)
        nom, saf = nominal[None].float(), safe[None].float()
        rows = [nom, saf, nom + c["t"] * (saf - nom), nom + c["offsets"]]
        return torch.cat(rows).clamp_(-1.0, 1.0)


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
        self._plan = {
            "start": torch.tensor(start), "end": torch.tensor(end),
            "static": torch.tensor(static),
            "t": torch.tensor(np.concatenate(t), dtype=torch.float32)[:, None],
            "mask": torch.from_numpy(np.concatenate(mask)),
            "constants": torch.tensor(np.stack(list(constants.values())), dtype=torch.float32)
            if constants else torch.zeros(0, action_dim),
        }
        self._cache: dict[torch.device, dict[str, torch.Tensor]] = {}

    @property
    def n_samples(self) -> int:
        return sum(r.n for r in self.rows)

    def __call__(self, nominal: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
        _check_pair(nominal, safe, self.action_dim)
        p = _on_device(self._cache, self._plan, nominal.device)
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
