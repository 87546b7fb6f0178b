"""Argument checks shared by the library. Each raises :class:`InputError` naming the field."""

from __future__ import annotations

import math

import numpy as np

from lfd_deburr.errors import InputError


def finite_float(value, field: str) -> float:
    """``value`` as a float; raise if it is not a finite real number."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(field, f"must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise InputError(field, f"must be finite, got {out}")
    return out


def positive_float(value, field: str) -> float:
    """``value`` as a float; raise unless it is finite and > 0."""
    out = finite_float(value, field)
    if out <= 0.0:
        raise InputError(field, f"must be > 0, got {out}")
    return out


def nonnegative_float(value, field: str) -> float:
    """``value`` as a float; raise unless it is finite and >= 0."""
    out = finite_float(value, field)
    if out < 0.0:
        raise InputError(field, f"must be >= 0, got {out}")
    return out


def positive_int(value, field: str, minimum: int = 1) -> int:
    """``value`` as an int; raise unless it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(field, f"must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(field, f"must be >= {minimum}, got {value}")
    return int(value)


def finite_array(values, field: str, ndim: int | None = None) -> np.ndarray:
    """``values`` as a float64 array; raise on non-numeric, NaN/inf or wrong rank.

    The first bad entry is named, e.g. ``Y[12, 1]``, so a user can find the row.
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(field, "must be an array of numbers") from None
    if ndim is not None and arr.ndim != ndim:
        raise InputError(field, f"must be {ndim}-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = ", ".join(map(str, idx))
        raise InputError(f"{field}[{where}]", f"must be finite, got {arr[idx]}")
    return arr


def increasing_times(t, field: str = "t", minimum_length: int = 2) -> np.ndarray:
    """A 1-D array of strictly increasing times (s); raise naming the first bad sample."""
    arr = finite_array(t, field, ndim=1)
    if arr.size < minimum_length:
        raise InputError(field, f"needs at least {minimum_length} samples, got {arr.size}")
    steps = np.diff(arr)
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0)) + 1
        raise InputError(
            f"{field}[{i}]",
            f"times must increase strictly; {arr[i]} follows {arr[i - 1]}",
        )
    return arr


def trajectory(t, Y, n_dims: int | None = None, minimum_length: int = 3):
    """Check a demonstration: times ``t`` (T,) increasing and positions ``Y`` (T, n_dims).

    A 1-D ``Y`` is taken as one degree of freedom.
    """
    t = increasing_times(t, "t", minimum_length)
    Y = finite_array(Y, "Y")
    if Y.ndim == 1:
        Y = Y[:, None]
    if Y.ndim != 2:
        raise InputError("Y", f"must have shape (T, n_dims), got {Y.shape}")
    if Y.shape[0] != t.shape[0]:
        raise InputError("Y", f"has {Y.shape[0]} samples but t has {t.shape[0]}")
    if n_dims is not None and Y.shape[1] != n_dims:
        raise InputError("Y", f"has {Y.shape[1]} columns, the DMP has n_dims={n_dims}")
    return t, Y
