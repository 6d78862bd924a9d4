"""Validation of settings by name: each check returns the clean value or raises a ValueError
that names the field, what it must be and the value it got."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


class ConfigFieldError(Exception):
    """A LeRobot config field (policy or env) with a bad value; the message names it.

    Deliberately not a ValueError: draccus, which parses LeRobot's command lines, replaces a
    ValueError raised while building a config by a generic "couldn't instantiate" message and
    drops ours; any other exception keeps its text in the error it prints.
    """


def number(name: str, value, *, minimum: float | None = None, maximum: float | None = None,
           strict: bool = False) -> float:
    """A finite real number (not a bool) in [minimum, maximum], or (minimum, maximum] if `strict`."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)) \
        and math.isfinite(value)
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if ok and maximum is not None:
        ok = value <= maximum
    if not ok:
        bounds = []
        if minimum is not None:
            bounds.append(f"{'>' if strict else '>='} {minimum:g}")
        if maximum is not None:
            bounds.append(f"<= {maximum:g}")
        raise ValueError(f"{name} must be a finite number{' ' + ' and '.join(bounds) if bounds else ''}, "
                         f"got {value!r}")
    return float(value)


def positive(name: str, value) -> float:
    """A finite number > 0."""
    return number(name, value, minimum=0.0, strict=True)


def integer(name: str, value, *, minimum: int | None = None) -> int:
    """An int (not a bool, not a float) >= minimum."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or (
            minimum is not None and value < minimum):
        raise ValueError(f"{name} must be an integer{f' >= {minimum}' if minimum is not None else ''}, got {value!r}")
    return int(value)


def boolean(name: str, value) -> bool:
    """A real bool: the string "no" is not False."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false (a bool), got {value!r}")
    return bool(value)


def choice(name: str, value, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def numbers(name: str, value, size: int, *, minimum: float | None = None, strict: bool = False,
            broadcast: bool = False) -> np.ndarray:
    """`size` finite numbers (each >= minimum, or > if `strict`) as float64; a scalar is repeated
    if `broadcast`."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        arr = None
    if arr is not None and broadcast and arr.size == 1:
        arr = np.full(size, arr.item())
    ok = arr is not None and arr.shape == (size,) and bool(np.all(np.isfinite(arr))) and not isinstance(value, str)
    if ok and minimum is not None:
        ok = bool(np.all(arr > minimum if strict else arr >= minimum))
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        what = f"a finite scalar or {size} numbers" if broadcast else f"{size} finite numbers"
        raise ValueError(f"{name} must be {what}{bound and ' (each' + bound + ')'}, got {value!r}")
    return arr


def unit_quaternion(name: str, value) -> np.ndarray:
    q = numbers(name, value, 4)
    if abs(np.linalg.norm(q) - 1) > 1e-6:
        raise ValueError(f"{name} must be a unit quaternion (scalar first), got {value!r}")
    return q


def interval(name: str, value, *, minimum: float | None = None, maximum: float | None = None,
             strict: bool = False) -> tuple[float, float]:
    """A range (low, high) of two finite numbers with low <= high, both in [minimum, maximum]
    ((minimum, maximum] if `strict`)."""
    try:
        low, high = (number(name, v, minimum=minimum, maximum=maximum, strict=strict) for v in value)
        ok = low <= high and not isinstance(value, (str, dict))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        bounds = [f"{'>' if strict else '>='} {minimum:g}"] if minimum is not None else []
        bounds += [f"<= {maximum:g}"] if maximum is not None else []
        raise ValueError(f"{name} must be a range (low, high) of finite numbers with low <= high"
                         f"{', each ' + ' and '.join(bounds) if bounds else ''}, got {value!r}")
    return low, high
