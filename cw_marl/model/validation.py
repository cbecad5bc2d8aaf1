"""Input checks shared by every entry point: each error names the field and the allowed range.

Every check raises :class:`ConfigError`, the one type for "the user's input is wrong": the command line
prints it as one line and exits with code 2. Any other exception is a bug (exit code 1, with the traceback).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from numbers import Integral, Real

import numpy as np


class ConfigError(ValueError):
    """Bad user input (a flag, a config file, a path, a checkpoint): the message names the field and the
    allowed range. A ``ValueError``, so callers that catch ``ValueError`` keep working."""


def check_int(name: str, value: object, low: int, high: int | None = None) -> int:
    """An integer in ``[low, high]`` (``high=None``: no upper bound). Bools and floats are refused."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name} must be an integer >= {low}" + (f" and <= {high}" if high else "")
                             + f", got {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        rng = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"{name} must be an integer {rng}, got {value}")
    return value


def check_real(name: str, value: object, low: float, high: float, *, low_open: bool = False,
               high_open: bool = False) -> float:
    """A finite real number in the interval given by ``low``/``high`` (open ends where asked)."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(float(value)):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    bad = (v <= low if low_open else v < low) or (v >= high if high_open else v > high)
    if bad:
        lb = "(" if low_open else "["
        rb = ")" if high_open else "]"
        raise ConfigError(f"{name} must lie in {lb}{low:g}, {high:g}{rb}, got {v:g}")
    return v


def check_probability_vector(name: str, value: object, n_users: int) -> np.ndarray:
    """A probability (float in [0, 1]) or a sequence of ``n_users`` of them, as a float64 array."""
    if isinstance(value, str):
        raise ConfigError(f"{name} must be a number in [0, 1] or a list of {n_users} such numbers, "
                         f"got {value!r}")
    if isinstance(value, (Sequence, np.ndarray)):
        values = list(np.asarray(value, dtype=object).ravel())
        if len(values) != n_users:
            raise ConfigError(f"{name} has {len(values)} values but there are {n_users} users: "
                             f"give one number or a list of length {n_users}")
    else:
        values = [value] * n_users
    out = np.empty(n_users, dtype=np.float64)
    for j, v in enumerate(values):
        out[j] = check_real(f"{name}[{j}]" if n_users and isinstance(value, (Sequence, np.ndarray))
                            else name, v, 0.0, 1.0)
    return out


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return str(value)


def parse_settings(pairs: list[str], flag: str = "--set") -> dict:
    """``KEY=VALUE`` pairs (a script's repeatable ``--set``) as a dict, VALUE read as JSON where it is
    (``true``, ``0.5``, ``64``), else kept as the string; a pair without ``=`` is a ConfigError naming the
    flag. The caller checks the keys against its config class (``from_dict``)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"{flag}: expected KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out
