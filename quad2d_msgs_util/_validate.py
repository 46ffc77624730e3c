"""Private input checks shared by the converters (no ROS imports at all)."""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from quad2d_sim.errors import InvalidInputError


def finite_scalar(value: object, what: str) -> float:
    """Return ``value`` as a float, or raise :class:`InvalidInputError`.

    Booleans are refused (``True`` is an ``int`` in Python but never a
    meaningful physical quantity here).
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Real, np.number)):
        raise InvalidInputError(f"{what}: expected a real number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise InvalidInputError(f"{what}: must be finite, got {result!r}")
    return result


def finite_vector(value: object, length: int, what: str) -> np.ndarray:
    """Return ``value`` as a finite float array of shape ``(length,)``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{what}: not convertible to a float array ({exc})") from exc
    if arr.shape != (length,):
        raise InvalidInputError(f"{what}: expected shape ({length},), got {arr.shape}")
    check_finite(arr, what)
    return arr


def check_finite(arr: np.ndarray, what: str, names: tuple[str, ...] | None = None) -> None:
    """Raise :class:`InvalidInputError` naming the first non-finite entries of ``arr``."""
    bad = ~np.isfinite(arr)
    if not bad.any():
        return
    flat = np.flatnonzero(bad)
    if names is not None and arr.ndim == 1:
        where = ", ".join(f"{names[i]}={arr[i]!r}" for i in flat)
    else:
        where = ", ".join(
            f"index {np.unravel_index(i, arr.shape)}={arr.flat[i]!r}" for i in flat[:5]
        )
        if flat.size > 5:
            where += f", ... ({flat.size} in all)"
    raise InvalidInputError(f"{what}: non-finite value(s): {where}")
