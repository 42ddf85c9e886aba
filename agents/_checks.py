"""Argument checks shared by the pure agent modules (clear ValueError naming the field)."""

from __future__ import annotations

import math
from numbers import Integral, Real


def number(value: object, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite real (not a bool), optionally > 0 or >= 0."""
    # Fast path first (values from the codec are plain floats): ABC checks are slow.
    if type(value) is not float and (isinstance(value, bool) or not isinstance(value, Real)):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    if positive and result <= 0.0:
        raise ValueError(f"{name}: must be > 0, got {value!r}")
    if nonneg and result < 0.0:
        raise ValueError(f"{name}: must be >= 0, got {value!r}")
    return result


def count(value: object, name: str) -> int:
    """An integer >= 0 (not a bool)."""
    if type(value) is int:
        if value < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    return int(value)
