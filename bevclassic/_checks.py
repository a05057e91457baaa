"""One answer to "is this a number": a finite int or float (numpy's too), never a bool (``True`` is 1 in
Python, not in a user's file) and never a string (``"0.5"`` is text, whatever it spells)."""
from __future__ import annotations

import math
import numbers

from .errors import InputError

__all__ = ["is_finite_number", "finite_number"]


def is_finite_number(v, *, positive: bool = False) -> bool:
    """Whether ``v`` is a finite number (``positive``: and > 0): an int, a float or a numpy number, not a bool,
    a string, NaN or an infinity (nor an int past float range)."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    try:
        f = float(v)
    except (OverflowError, TypeError, ValueError):
        return False
    return math.isfinite(f) and (f > 0 or not positive)


def finite_number(v, *, positive: bool = False, key: str | None = None, file=None, line: int | None = None,
                  error: type[InputError] = InputError) -> float:
    """``v`` as a float when :func:`is_finite_number` (``positive``: and > 0), else ``error`` naming ``file``,
    ``line`` and ``key``: "must be a finite number, got ..." / "must be positive, got ..."."""
    if not is_finite_number(v):
        raise error(f"must be a finite number, got {v!r}", file=file, line=line, key=key)
    if positive and v <= 0:
        raise error(f"must be positive, got {v!r}", file=file, line=line, key=key)
    return float(v)
