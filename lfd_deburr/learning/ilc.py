"""Iterative learning control for repeated parts (docs/design.md §10).

A feedforward u(y) (mm) on a uniform grid of the path coordinate y is added to the
compensator's dz, and learnt from pass to pass:

    u_{k+1}(y) = Q[ u_k(y) − L · e_k(y) ]

with e_k(y) the mean surface error of pass k in y bins (the metrology pipeline's δ profile
of the scan, docs/design.md §4.7), 0 < L ≤ 1 the learning gain (default 0.5) and Q a moving
average over ``smooth_mm`` (it keeps the update from chasing scan noise, and the u(y) sent
smooth along the path). The update contracts the error while |1 − L·g| < 1, g the gain from
u to e: docs/design.md §10 gives g and why the default is safe.

:class:`IteratePolicy` wraps a policy: per cycle the law's correction plus u(y at the
measurement) passes the wrapper's one :class:`~lfd_deburr.control.limits.OutputClamp`, so
the session's limits and rate limit hold for the sum.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from lfd_deburr._validation import finite_float, positive_float
from lfd_deburr.control.base import Correction, Flag, Policy
from lfd_deburr.errors import InputError

__all__ = [
    "FEEDFORWARD_FORMAT",
    "DEFAULT_GAIN",
    "DEFAULT_SMOOTH_MM",
    "MAX_FEEDFORWARD_MM",
    "Feedforward",
    "update_feedforward",
    "IteratePolicy",
]

FEEDFORWARD_FORMAT = "lfd-deburr/feedforward@1"
#: learning gain L (docs/design.md §10: contraction ≈ 0.5 per pass for g ≈ 1)
DEFAULT_GAIN = 0.5
#: length (mm) of the moving average Q
DEFAULT_SMOOTH_MM = 2.0
#: largest |u| stored (mm): a runaway update cannot store more than the ceiling of max_dz
MAX_FEEDFORWARD_MM = 1.0
#: most grid points of a stored u(y)
MAX_POINTS = 100_000

_new_correction = functools.partial(tuple.__new__, Correction)
_FORCE_LIMIT = int(Flag.FORCE_LIMIT)


@dataclass(frozen=True)
class Feedforward:
    """u(y) on a uniform grid: ``u[i]`` at ``y0 + i·dy`` (mm); held at the end values
    beyond the grid.

    Attributes
    ----------
    y0, dy : float
        First grid point and spacing (mm), dy > 0.
    u : numpy.ndarray, shape (n,)
        Feedforward added to dz (mm).
    version : int
        Updates applied (0: all zeros, never learnt).
    gain, smooth_mm : float
        L and Q's length (mm) of the updates.
    history : list of dict
        One entry per update: its source (session, scan sha256, ...) and the error RMS (mm).
    """

    y0: float
    dy: float
    u: np.ndarray
    version: int = 0
    gain: float = DEFAULT_GAIN
    smooth_mm: float = DEFAULT_SMOOTH_MM
    history: list = field(default_factory=list)

    @classmethod
    def zeros(cls, y0: float, y1: float, dy: float = 0.5, **kw) -> Feedforward:
        """u = 0 over [y0, y1] (mm) every ``dy`` mm."""
        dy = positive_float(dy, "dy")
        n = int(math.floor((y1 - y0) / dy + 1e-9)) + 1
        if not 2 <= n <= MAX_POINTS:
            raise InputError("dy", f"gives {n} grid points, need 2 .. {MAX_POINTS}")
        return cls(float(y0), dy, np.zeros(n), **kw)

    @property
    def y(self) -> np.ndarray:
        """Grid (mm), shape (n,)."""
        return self.y0 + self.dy * np.arange(self.u.size)

    def value(self, y) -> np.ndarray:
        """u (mm) at ``y`` (mm), linear between grid points; array or scalar."""
        return np.interp(y, self.y, self.u)

    def evaluator(self):
        """``u_at(y) -> float`` (mm): :meth:`value` for one scalar, O(1), no allocation."""
        u = self.u.tolist()
        y0, inv, last = self.y0, 1.0 / self.dy, len(u) - 1
        first, end = u[0], u[-1]
        floor = math.floor

        def u_at(y: float) -> float:
            s = (y - y0) * inv
            if not s > 0.0:  # below the grid (or NaN: checked by the caller)
                return first
            i = floor(s)
            if i >= last:
                return end
            f = s - i
            return u[i] + (u[i + 1] - u[i]) * f

        return u_at

    def to_dict(self) -> dict:
        """The JSON artifact (format :data:`FEEDFORWARD_FORMAT`)."""
        return {
            "format": FEEDFORWARD_FORMAT,
            "units": {"y": "mm", "u": "mm"},
            "version": self.version,
            "gain": self.gain,
            "smooth_mm": self.smooth_mm,
            "y0": self.y0,
            "dy": self.dy,
            "u": [round(float(v), 9) for v in self.u],
            "history": list(self.history),
        }

    @classmethod
    def from_dict(cls, d) -> Feedforward:
        """Read :meth:`to_dict`'s output; :class:`InputError` naming the bad field."""
        if not isinstance(d, dict) or d.get("format") != FEEDFORWARD_FORMAT:
            raise InputError("format", f"not a {FEEDFORWARD_FORMAT} artifact")
        u = d.get("u")
        if not isinstance(u, list) or not 2 <= len(u) <= MAX_POINTS:
            raise InputError("u", f"must be a list of 2 .. {MAX_POINTS} numbers")
        try:
            arr = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("u", "must be numbers") from None
        if arr.ndim != 1 or not np.isfinite(arr).all() or np.abs(arr).max() > MAX_FEEDFORWARD_MM:
            raise InputError("u", f"must be finite numbers within ±{MAX_FEEDFORWARD_MM} mm")
        version = d.get("version", 0)
        if isinstance(version, bool) or not isinstance(version, int) or version < 0:
            raise InputError("version", "must be an integer >= 0")
        history = d.get("history", [])
        if not isinstance(history, list):
            raise InputError("history", "must be a list")
        return cls(
            finite_float(d.get("y0"), "y0"),
            positive_float(d.get("dy"), "dy"),
            arr,
            version,
            _gain(d.get("gain", DEFAULT_GAIN)),
            positive_float(d.get("smooth_mm", DEFAULT_SMOOTH_MM), "smooth_mm"),
            history,
        )


def _gain(value) -> float:
    gain = finite_float(value, "gain")
    if not 0.0 < gain <= 1.0:
        raise InputError("gain", f"must be in (0, 1], got {gain:g}")
    return gain


def _smooth(values: np.ndarray, points: int) -> np.ndarray:
    """Moving average over ``points`` (odd) grid points, the ends padded with their value."""
    if points <= 1:
        return values
    half = points // 2
    padded = np.concatenate([np.full(half, values[0]), values, np.full(half, values[-1])])
    kernel = np.full(points, 1.0 / points)
    return np.convolve(padded, kernel, mode="valid")


def update_feedforward(
    previous: Feedforward | None,
    y,
    error,
    gain: float = DEFAULT_GAIN,
    smooth_mm: float = DEFAULT_SMOOTH_MM,
    dy: float = 0.5,
    source: dict | None = None,
) -> Feedforward:
    """One learning step u_{k+1} = Q[u_k − L·e_k] (see the module doc).

    Parameters
    ----------
    previous : Feedforward or None
        u_k, the feedforward the pass ran with (None: u_k = 0 on a grid over ``y``).
    y : array_like, shape (B,)
        Bin centres of the error profile (mm), increasing.
    error : array_like, shape (B,)
        e_k(y): mean surface error of the pass in each bin (mm; > 0 is material left).
    gain : float
        L, 0 < L <= 1.
    smooth_mm : float
        Length of Q (mm), > 0; shorter than two grid steps means no smoothing.
    dy : float
        Grid spacing (mm) when ``previous`` is None.
    source : dict, optional
        Provenance of this update (session id, scan sha256, ...), kept in the history.

    Returns
    -------
    Feedforward
        u_{k+1}, version k+1, |u| <= :data:`MAX_FEEDFORWARD_MM`.
    """
    gain = _gain(gain)
    smooth_mm = positive_float(smooth_mm, "smooth_mm")
    y = np.asarray(y, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    if y.ndim != 1 or y.shape != e.shape or y.size < 2:
        raise InputError("error", "needs matching 1-D y and e with at least 2 bins")
    if not (np.isfinite(y).all() and np.isfinite(e).all()) or (np.diff(y) <= 0).any():
        raise InputError("error", "y must increase strictly and every value be finite")
    if previous is None:
        previous = Feedforward.zeros(float(y[0]), float(y[-1]), dy, gain=gain, smooth_mm=smooth_mm)
    e_grid = np.interp(previous.y, y, e)
    points = max(1, int(round(smooth_mm / previous.dy)))
    points += 1 - points % 2  # odd: centred
    u = _smooth(previous.u - gain * e_grid, points)
    u = np.clip(u, -MAX_FEEDFORWARD_MM, MAX_FEEDFORWARD_MM)
    entry = {
        "version": previous.version + 1,
        "error_rms_mm": float(np.sqrt(np.mean(e * e))),
        "error_mean_mm": float(e.mean()),
        **(source or {}),
    }
    return Feedforward(
        previous.y0,
        previous.dy,
        u,
        previous.version + 1,
        gain,
        smooth_mm,
        [*previous.history, entry],
    )


class IteratePolicy(Policy):
    """A policy plus the feedforward u(y): ``dz = law's dz + u(y)``, then the one clamp.

    Parameters
    ----------
    inner : Policy
        The control law (DMP-L/DMP-AL, ...); its ``_step`` is called, its own clamp is not:
        this wrapper's :class:`~lfd_deburr.control.limits.OutputClamp` (the inner's limits
        and period) bounds the sum.
    feedforward : Feedforward

    Use :meth:`step_at` (a measurement and its path coordinate y, mm); :meth:`step` without
    y holds u at its value of the last y given (0 before any).
    """

    #: a session using it must send ``y`` in every step
    needs_y = True

    def __init__(self, inner: Policy, feedforward: Feedforward):
        super().__init__(inner.dt, inner.limits)
        if isinstance(inner, IteratePolicy):
            raise InputError("learning", "the policy iterates already")
        self.inner = inner
        self.name = inner.name
        self.feedforward = feedforward
        self._u_at = feedforward.evaluator()
        self._u = 0.0
        self._inner_step = inner._step_law

    def step_at(self, m, y: float) -> Correction:
        """:meth:`step` with the feedforward at path coordinate ``y`` (mm, finite)."""
        if y - y == 0.0:
            self._u = self._u_at(y)
        return self.step(m)

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        dz, dv, dx, flags = self._inner_step(elapsed, fn, ft)
        if flags & _FORCE_LIMIT:  # at the force limit the correction goes to zero, u too
            return _new_correction((dz, dv, dx, flags))
        return _new_correction((dz + self._u, dv, dx, flags))

    def _reset(self) -> None:
        self.inner.reset()
        self._inner_step = self.inner._step_law  # a compensator recompiles its law on reset
        self._u = 0.0
