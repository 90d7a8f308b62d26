"""Small validation helpers shared by the parameter dataclasses (``__post_init__``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from controllers.errors import ParameterError


def finite(name: str, value: float) -> None:
    """Refuse NaN, infinities and non-numbers."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(name, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ParameterError(name, f"expected a finite number, got {value!r}")


def positive(name: str, value: float) -> None:
    """Refuse a value that is not finite and > 0."""
    finite(name, value)
    if value <= 0:
        raise ParameterError(name, f"expected a positive number, got {value!r}")


def nonnegative(name: str, value: float) -> None:
    """Refuse a value that is not finite and >= 0."""
    finite(name, value)
    if value < 0:
        raise ParameterError(name, f"expected a number >= 0, got {value!r}")


def positive_int(name: str, value: int) -> None:
    """Refuse anything but an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ParameterError(name, f"expected a whole number >= 1, got {value!r}")


def vector(name: str, value: Sequence[float], n: int) -> None:
    """Refuse a sequence that is not ``n`` finite numbers."""
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != n:
        raise ParameterError(name, f"expected a list of {n} numbers, got {value!r}")
    for j, v in enumerate(value):
        finite(f"{name}[{j}]", v)


def ordered(lo_name: str, lo: float, hi_name: str, hi: float, *, contains_zero: bool) -> None:
    """Refuse ``lo >= hi`` and, if asked, an interval without 0 in its interior."""
    finite(lo_name, lo)
    finite(hi_name, hi)
    if lo >= hi:
        raise ParameterError(lo_name, f"must be smaller than {hi_name} = {hi!r}, got {lo!r}")
    if contains_zero and not lo < 0 < hi:
        raise ParameterError(
            lo_name if lo >= 0 else hi_name,
            f"the interval [{lo_name}, {hi_name}] = [{lo!r}, {hi!r}] must contain 0 in its "
            "interior (the equilibrium must be admissible)",
        )
