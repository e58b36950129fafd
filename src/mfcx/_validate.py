"""Input checks shared by every config and model: each raises ``ValueError`` naming the field."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def finite_scalar(name: str, value: object) -> float:
    """Return ``value`` as a float, refusing booleans, non-numbers and non-finite values."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return out


def nonnegative(name: str, value: object) -> float:
    out = finite_scalar(name, value)
    if out < 0:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return out


def positive(name: str, value: object) -> float:
    out = finite_scalar(name, value)
    if out <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return out


def positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def finite_vector(name: str, value: object, length: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 vector, optionally of a given length."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a vector of numbers, got {value!r}") from None
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D vector, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name}: expected length {length}, got length {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def finite_array(name: str, value: object, shape: Sequence[int | None]) -> np.ndarray:
    """Return ``value`` as a finite float64 array whose shape matches ``shape`` (None = any)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an array of numbers") from None
    expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)):
        raise ValueError(f"{name}: expected shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values")
    return arr


def spd_matrix(name: str, value: object, size: int | None = None) -> np.ndarray:
    """Return ``value`` as a symmetric positive-definite float64 matrix."""
    arr = finite_array(name, value, (size, size))
    if arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, got shape {arr.shape}")
    scale = max(1.0, float(np.max(np.abs(arr))))
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * scale):
        raise ValueError(f"{name}: expected a symmetric positive-definite matrix, got a non-symmetric one")
    try:
        np.linalg.cholesky(arr)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"{name}: expected a symmetric positive-definite matrix, got one that is not positive definite"
        ) from None
    return arr


def box(name: str, lower: object, upper: object, dim: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    lo = finite_vector(f"{name}.lower", lower, dim)
    hi = finite_vector(f"{name}.upper", upper, lo.shape[0])
    if np.any(hi <= lo):
        raise ValueError(
            f"{name}: expected upper > lower in every coordinate, got lower={lo.tolist()} upper={hi.tolist()}"
        )
    return lo, hi
