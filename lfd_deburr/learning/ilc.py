"""Iterative learning control for repeated parts (docs/design.md §10).

A feedforward u(y) (mm) on a uniform grid of the path coordinate y is added to the
compensator's dz, and learnt from pass to pass:

    u_{k+1}(y) = Q[ u_k(y) − L · e_k(y) ]

with e_k(y) the mean surface error of pass k in y bins (the metrology pipeline's δ profile
of the scan, docs/design.md §4.7), 0 < L ≤ 1 the learning gain (default 0.5) and Q a moving
average over ``smooth_mm`` (it keeps the update from chasing scan noise, and the u(y) sent
smooth along the path). Beside it, for a law that corrects the tool angle (DMP-AL), the
tilt feedforward u_v(y) (deg) learns the scan's line angle θ_e(y) the same way,
u_v ← Q[u_v − L·θ_e], and is added to dv. The update contracts the error while |1 − L·g| < 1, g the gain from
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
    "ITERATE_BEYOND_RANGE",
    "BEYOND_WARN_SHARE",
    "beyond_range_report",
    "MAX_FEEDFORWARD_MM",
    "MAX_FEEDFORWARD_DEG",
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
#: largest |u_v| stored (deg)
MAX_FEEDFORWARD_DEG = 2.0
#: the rule above the model's force range of a session that iterates, unless it names one
#: (docs/design.md §10: measured against "hold" and "extrapolate")
ITERATE_BEYOND_RANGE = "slope"
#: share of a pass's cycles beyond the model's force range above which it is warned of
BEYOND_WARN_SHARE = 0.10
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
    v : numpy.ndarray, shape (n,), or None
        Tilt feedforward u_v added to dv (deg) on the same grid; None: not learnt (a
        feedforward written before it, or updates without the scan's angle).
    """

    y0: float
    dy: float
    u: np.ndarray
    version: int = 0
    gain: float = DEFAULT_GAIN
    smooth_mm: float = DEFAULT_SMOOTH_MM
    history: list = field(default_factory=list)
    v: np.ndarray | None = None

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

    def tilt(self, y) -> np.ndarray:
        """u_v (deg) at ``y`` (mm), linear between grid points; 0 without a tilt."""
        if self.v is None:
            return np.zeros_like(np.asarray(y, dtype=np.float64))
        return np.interp(y, self.y, self.v)

    def evaluator(self, tilt: bool = False):
        """``u_at(y) -> float`` (mm): :meth:`value` for one scalar, O(1), no allocation;
        ``tilt``: of u_v (deg) instead (0 everywhere without one)."""
        if tilt and self.v is None:
            return lambda y: 0.0
        u = (self.v if tilt else self.u).tolist()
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
        out = {
            "format": FEEDFORWARD_FORMAT,
            "units": {"y": "mm", "u": "mm", "v": "deg"},
            "version": self.version,
            "gain": self.gain,
            "smooth_mm": self.smooth_mm,
            "y0": self.y0,
            "dy": self.dy,
            "u": [round(float(v), 9) for v in self.u],
            "history": list(self.history),
        }
        if self.v is not None:
            out["v"] = [round(float(v), 9) for v in self.v]
        return out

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
        tilt = d.get("v")
        if tilt is not None:
            if not isinstance(tilt, list) or len(tilt) != arr.size:
                raise InputError("v", f"must be a list of {arr.size} numbers, as u")
            try:
                tilt = np.asarray(tilt, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError("v", "must be numbers") from None
            if (
                tilt.ndim != 1
                or not np.isfinite(tilt).all()
                or np.abs(tilt).max() > MAX_FEEDFORWARD_DEG
            ):
                raise InputError("v", f"must be finite numbers within ±{MAX_FEEDFORWARD_DEG} deg")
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
            tilt,
        )


def beyond_range_report(extrapolating: int, cycles: int, rule: str | None) -> dict:
    """How much of a pass ran beyond the model's force range, with a warning above
    :data:`BEYOND_WARN_SHARE` (the one wording of the session summary, the scan's answer
    and the pass log).

    Parameters
    ----------
    extrapolating : int
        Cycles flagged ``extrapolating``.
    cycles : int
        Cycles of the pass.
    rule : str or None
        The rule used there (``hold``, ``extrapolate``, ``slope``).

    Returns
    -------
    dict
        ``rule``, ``cycles`` (the flagged count), ``share`` (0 .. 1), ``warning`` (str or
        None).
    """
    share = extrapolating / cycles if cycles > 0 else 0.0
    warning = None
    if share > BEYOND_WARN_SHARE:
        what = {
            "hold": "the correction held at its value at the top (wear and a higher force "
            "are then not followed)",
            "slope": "the correction continued at a bounded slope",
            "extrapolate": "the correction followed the fitted curve",
        }.get(rule or "", "the model was used outside its data")
        warning = (
            f"{share:.0%} of the cycles ran above the model's training force range: {what}; "
            "calibrate up to the production force (or refine on a pass without a "
            "feedforward) to bring the model there"
        )
    return {"rule": rule, "cycles": int(extrapolating), "share": share, "warning": warning}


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
    tilt=None,
) -> Feedforward:
    """One learning step u_{k+1} = Q[u_k − L·e_k] (see the module doc), and
    u_v ← Q[u_v − L·θ_e] when ``tilt`` is given.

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
    tilt : array_like, shape (B,), optional
        θ_e(y): the scan's line angle in each bin (deg; the sign of the correction dv).
        None: u_v is carried over unchanged (or stays absent).

    Returns
    -------
    Feedforward
        u_{k+1}, version k+1, |u| <= :data:`MAX_FEEDFORWARD_MM`, |u_v| <=
        :data:`MAX_FEEDFORWARD_DEG`.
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
    v = previous.v
    if tilt is not None:
        th = np.asarray(tilt, dtype=np.float64)
        if th.shape != y.shape or not np.isfinite(th).all():
            raise InputError("tilt", "needs one finite angle (deg) per bin of y")
        v0 = previous.v if previous.v is not None else np.zeros_like(previous.u)
        v = _smooth(v0 - gain * np.interp(previous.y, y, th), points)
        v = np.clip(v, -MAX_FEEDFORWARD_DEG, MAX_FEEDFORWARD_DEG)
        entry["angle_mean_deg"] = float(th.mean())
    return Feedforward(
        previous.y0,
        previous.dy,
        u,
        previous.version + 1,
        gain,
        smooth_mm,
        [*previous.history, entry],
        v,
    )


class IteratePolicy(Policy):
    """A policy plus the feedforward: ``dz = law's dz + u(y)`` and, for a law that
    corrects the angle, ``dv = law's dv + u_v(y)``, then the one clamp.

    Parameters
    ----------
    inner : Policy
        The control law (DMP-L/DMP-AL, ...); its ``_step`` is called, its own clamp is not:
        this wrapper's :class:`~lfd_deburr.control.limits.OutputClamp` (the inner's limits
        and period) bounds the sum.
    feedforward : Feedforward
    tilt : bool or None
        Add u_v to dv; None (default): when the law corrects the angle (``dmp-al``).

    Use :meth:`step_at` (a measurement and its path coordinate y, mm); :meth:`step` without
    y holds u at its value of the last y given (0 before any).
    """

    #: a session using it must send ``y`` in every step
    needs_y = True

    def __init__(self, inner: Policy, feedforward: Feedforward, tilt: bool | None = None):
        super().__init__(inner.dt, inner.limits)
        if isinstance(inner, IteratePolicy):
            raise InputError("learning", "the policy iterates already")
        self.inner = inner
        self.name = inner.name
        self.feedforward = feedforward
        self.tilt = (inner.name == "dmp-al") if tilt is None else bool(tilt)
        self._u_at = feedforward.evaluator()
        self._v_at = feedforward.evaluator(tilt=True) if self.tilt else None
        self._u = 0.0
        self._v = 0.0
        self._inner_step = inner._step_law

    def step_at(self, m, y: float) -> Correction:
        """:meth:`step` with the feedforward at path coordinate ``y`` (mm, finite)."""
        if y - y == 0.0:
            self._u = self._u_at(y)
            if self._v_at is not None:
                self._v = self._v_at(y)
        return self.step(m)

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        dz, dv, dx, flags = self._inner_step(elapsed, fn, ft)
        if flags & _FORCE_LIMIT:  # at the force limit the correction goes to zero, u too
            return _new_correction((dz, dv, dx, flags))
        return _new_correction((dz + self._u, dv + self._v, dx, flags))

    def _reset(self) -> None:
        self.inner.reset()
        self._inner_step = self.inner._step_law  # a compensator recompiles its law on reset
        self._u = 0.0
        self._v = 0.0
