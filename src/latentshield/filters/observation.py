"""What a filter accepts as an observation: the one place the input contract is checked.

A filter decides on ``obs = {"image": (S, S, 3), "proprio": (P,), ...}``, one time step, as a
benchmark environment returns it. `check_observation` returns the same observation normalised
(numpy, image uint8, proprio float32) or raises an error naming the key:

* ``obs`` is a mapping with the keys "image" and "proprio" (`FilterInputTypeError` /
  `FilterInputError` otherwise).
* ``obs['image']`` (numpy array or tensor) is **uint8** of shape (S, S, 3), S the world model's
  image size (see below). Another integer dtype is accepted only when every value lies in
  [0, 255] (and is then cast to uint8). A bool, float, complex or non-numeric image is refused
  with its dtype and value range: the world model divides by 255 itself, so a float image in
  [0, 1] would be filtered as a nearly black frame without any error, and which scale a float
  image holds cannot be told from its values.
* ``obs['proprio']`` is a real-valued (P,) vector, P the world model's proprio size, finite
  after the cast to float32 (NaN, ±inf or a value beyond float32's range are refused).
* Any other key (e.g. the simulator's ``"state"`` an oracle filter reads) must be a finite
  real-valued array; floats become float32 and integers keep their dtype.

Errors: `FilterInputError` (a `ValueError`) for a wrong shape, range or non-finite value and
`FilterInputTypeError` (a `FilterInputError` and a `TypeError`) for a wrong type or dtype.
A size given as None checks only the rank: (H, W, 3) images with H, W ≥ 1, and 1-D proprio.
Latent filters check both against their world model (its ``image_size`` and ``proprio_dim``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

__all__ = ["FilterInputError", "FilterInputTypeError", "check_image", "check_observation",
           "check_proprio", "check_real_array", "tensor_to_numpy"]


class FilterInputError(ValueError):
    """An input a filter refuses to decide on; the message names the input."""


class FilterInputTypeError(FilterInputError, TypeError):
    """An input of the wrong type or dtype; the message names the input."""


def tensor_to_numpy(value: Any) -> Any:
    """A tensor as a CPU numpy array (bfloat16, which numpy lacks, widened); anything else as
    it is."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu()
        return (t.float() if t.dtype == torch.bfloat16 else t).numpy()
    return value


def _as_array(value: Any, key: str) -> np.ndarray:
    """A numpy view of a tensor or array-like (tensors are moved to the CPU, bfloat16 widened)."""
    value = tensor_to_numpy(value)
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, str | bytes):
        raise FilterInputTypeError(f"{key} must be a numeric array, got {type(value).__name__}")
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as err:
        raise FilterInputTypeError(f"{key} must be a numeric array, got "
                                   f"{type(value).__name__} ({err})") from None


def _value_range(a: np.ndarray) -> str:
    """'[lo, hi]' over the finite values, plus how many are not finite."""
    if a.size == 0:
        return "no values (empty)"
    if a.dtype.kind not in "iufb":
        return "non-numeric values"
    x = a.astype(np.float64) if a.dtype.kind == "b" else a
    finite = np.isfinite(x) if a.dtype.kind in "fc" else np.ones(a.shape, bool)
    n_bad = int(a.size - finite.sum())
    text = (f"values in [{np.min(x[finite]):.6g}, {np.max(x[finite]):.6g}]" if finite.any()
            else "no finite values")
    return text + (f" and {n_bad} NaN/inf" if n_bad else "")


def check_image(image: Any, size: int | None, key: str = "obs['image']") -> np.ndarray:
    """One image → (S, S, 3) uint8 (a copy only when cast), or `FilterInputError` naming `key`.

    size: S, or None to check only that the image is (H, W, 3) with H, W ≥ 1.
    """
    a = _as_array(image, key)
    want = f"uint8 of shape ({size}, {size}, 3)" if size is not None else "uint8 (S, S, 3)"
    kind = a.dtype.kind
    if kind not in "iu":
        hint = (" If it holds values in [0, 1], multiply by 255 and cast to uint8 "
                "(np.round(image * 255).astype(np.uint8)); if it holds [0, 255], cast it."
                if kind == "f" else "")
        raise FilterInputTypeError(
            f"{key} has dtype {a.dtype} with {_value_range(a)}; a filter takes images as the "
            f"environment renders them, {want} in [0, 255].{hint}")
    if a.ndim != 3 or a.shape[-1] != 3 or min(a.shape) < 1 \
            or (size is not None and a.shape != (size, size, 3)):
        extra = " (one observation, not a batch)" if a.ndim == 4 else ""
        raise FilterInputError(f"{key} must be {want}{extra}, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.size and (a.min() < 0 or a.max() > 255):
        raise FilterInputError(
            f"{key} has dtype {a.dtype} with {_value_range(a)}, outside [0, 255]; give {want}")
    return a.astype(np.uint8)


def check_real_array(value: Any, key: str) -> np.ndarray:
    """A finite real-valued array (floats → float32, integers kept), or `FilterInputError`."""
    a = _as_array(value, key)
    if a.dtype.kind not in "iuf":
        raise FilterInputTypeError(
            f"{key} must be a real-valued numeric array, got dtype {a.dtype}")
    if a.dtype.kind == "f":
        with np.errstate(over="ignore"):  # beyond float32's range → inf, refused below
            a = a.astype(np.float32, copy=False)
        if not np.all(np.isfinite(a)):
            raise FilterInputError(
                f"{key} must be finite (in float32), got {_value_range(a)}: "
                f"{a.reshape(-1)[:8].tolist()}")
    return a


def check_proprio(proprio: Any, dim: int | None, key: str = "obs['proprio']") -> np.ndarray:
    """One proprio vector → (P,) float32, finite, or `FilterInputError` naming `key`.

    dim: P, or None to check only that it is a vector.
    """
    a = check_real_array(proprio, key)
    if a.ndim != 1 or (dim is not None and a.shape != (dim,)):
        want = f"({dim},)" if dim is not None else "(P,)"
        raise FilterInputError(f"{key} must have shape {want}, got shape {a.shape}")
    return a.astype(np.float32, copy=False)


def check_observation(obs: Any, *, image_size: int | None = None,
                      proprio_dim: int | None = None) -> dict[str, np.ndarray]:
    """One observation ``{"image": (S, S, 3), "proprio": (P,), ...}`` → the same keys as numpy
    arrays (image uint8, proprio float32, other keys finite), or `FilterInputError` naming the
    input. See the module docstring for the contract."""
    if not isinstance(obs, Mapping):
        raise FilterInputTypeError(f"obs must be a mapping like {{'image': ..., 'proprio': ...}}"
                                   f", got {type(obs).__name__}")
    missing = [k for k in ("image", "proprio") if k not in obs]
    if missing:
        raise FilterInputError(f"obs has no {missing}; a filter needs {{'image': (S, S, 3) "
                               f"uint8, 'proprio': (P,)}}, got keys {sorted(map(str, obs))}")
    out: dict[str, np.ndarray] = {}
    for key, value in obs.items():
        name = f"obs[{key!r}]"
        if key == "image":
            out[key] = check_image(value, image_size, name)
        elif key == "proprio":
            out[key] = check_proprio(value, proprio_dim, name)
        else:
            out[key] = check_real_array(value, name)
    return out
