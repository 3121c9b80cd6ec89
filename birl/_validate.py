"""The argument checks every layer shares: integers with a lower bound, positive numbers.

Each error names the argument, says what it must be and shows what was received. A value of
the wrong type (a string, a bool, a float where an integer is needed) raises
:class:`InvalidArgument`, which is both a ``TypeError`` and a ``ValueError``, so callers that
catch either keep working; a value of the right type out of range raises ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["InvalidArgument", "check_int", "check_positive"]


class InvalidArgument(TypeError, ValueError):
    """An argument of the wrong type (both a ``TypeError`` and a ``ValueError``)."""


def _shown(value) -> str:
    """``repr`` of a value, numpy scalars as their Python value (``3``, not ``np.int64(3)``)."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def check_int(name: str, value, low: int = 1) -> int:
    """``int(value)`` if it is an integer ``>= low`` (bools refused), else an error.

    Examples
    --------
    >>> check_int("num_chains", 4)
    4
    >>> check_int("seed", -1, 0)
    Traceback (most recent call last):
    ...
    ValueError: seed must be an integer >= 0; got -1
    >>> check_int("num_samples", 2.5)
    Traceback (most recent call last):
    ...
    birl._validate.InvalidArgument: num_samples must be an integer >= 1; got 2.5
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise InvalidArgument(f"{name} must be an integer >= {low}; got {_shown(value)}")
    if value < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {_shown(value)}")
    return int(value)


def check_positive(name: str, value, *, allow_inf: bool = False) -> float:
    """``float(value)`` if it is a finite number ``> 0`` (``inf`` too with ``allow_inf``).

    Examples
    --------
    >>> check_positive("alpha", 5)
    5.0
    >>> check_positive("r_max", 0.0)
    Traceback (most recent call last):
    ...
    ValueError: r_max must be a positive number; got 0.0
    >>> check_positive("sigma", "wide")
    Traceback (most recent call last):
    ...
    birl._validate.InvalidArgument: sigma must be a positive number; got 'wide'
    """
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise InvalidArgument(f"{name} must be a positive number; got {_shown(value)}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidArgument(f"{name} must be a positive number; got {_shown(value)}") from None
    if not (v > 0 and (allow_inf or math.isfinite(v))):
        raise ValueError(f"{name} must be a positive number; got {_shown(value)}")
    return v
