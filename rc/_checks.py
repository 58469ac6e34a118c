"""Small validation helpers shared by the ``rc`` modules (private)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rc.errors import RCParameterError


def finite_number(field: str, value: Any) -> float:
    """Return ``value`` as a float, or raise naming ``field`` if it is not a finite real number."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise RCParameterError(field, value, "a finite real number")
    out = float(value)
    if not math.isfinite(out):
        raise RCParameterError(field, value, "a finite real number")
    return out


def positive(field: str, value: Any) -> float:
    out = finite_number(field, value)
    if out <= 0.0:
        raise RCParameterError(field, value, "a finite number > 0")
    return out


def non_negative(field: str, value: Any) -> float:
    out = finite_number(field, value)
    if out < 0.0:
        raise RCParameterError(field, value, "a finite number >= 0")
    return out


def integer(field: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise RCParameterError(
            field, value, "an integer" + (f" >= {minimum}" if minimum is not None else "")
        )
    out = int(value)
    if minimum is not None and out < minimum:
        raise RCParameterError(field, value, f"an integer >= {minimum}")
    return out


def real_vector(field: str, value: Any, min_length: int = 1) -> np.ndarray:
    """A 1-D finite float array (a copy, read-only)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise RCParameterError(field, "<array>", "a 1-D array of finite real numbers") from None
    if arr.ndim != 1 or arr.size < min_length or not np.all(np.isfinite(arr)):
        raise RCParameterError(
            field, f"array of shape {arr.shape}", f"a 1-D array of >= {min_length} finite numbers"
        )
    arr.setflags(write=False)
    return arr


def complex_vector(field: str, value: Any, length: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=complex)
    except (TypeError, ValueError):
        raise RCParameterError(field, "<array>", "a 1-D array of finite complex numbers") from None
    if arr.shape != (length,) or not np.all(np.isfinite(arr)):
        raise RCParameterError(
            field, f"array of shape {arr.shape}", f"a 1-D array of {length} finite complex numbers"
        )
    arr.setflags(write=False)
    return arr


class ArrayValueEquality:
    """Mixin for frozen dataclasses holding numpy arrays: ``==`` compares every field exactly
    (arrays with :func:`numpy.array_equal`, same dtype and shape), so a value loaded from a file
    can be checked to equal the one saved."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        import dataclasses

        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if not values_equal(getattr(self, f.name), getattr(other, f.name)):
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # arrays are not hashable


def values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(values_equal, a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(values_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)
