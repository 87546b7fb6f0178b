"""The policy interface: one force measurement in, one pose correction out, per control cycle.

Every process the project runs — the DMP-L/DMP-AL compensators, the standard process and the
force-control baselines — is a :class:`Policy`. The simulator and the service drive the same
objects through :meth:`Policy.step`, so each control law is written once.

Sign convention (docs/design.md §3): a correction is an offset *added to the nominal pose*;
``dz < 0`` moves the tool into the material; ``dv`` is a tilt in the x–z plane, positive
from +x toward +z.
"""

from __future__ import annotations

import enum
import functools
import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:  # imported at run time inside __init__ (limits imports this module)
    from lfd_deburr.control.limits import Limits

__all__ = ["Flag", "Measurement", "Correction", "Policy", "NullPolicy", "flag_names"]


class Flag(enum.IntFlag):
    """Why a correction is not the plain output of the control law (a bit set)."""

    NONE = 0
    FORCE_LIMIT = 1  #: measured Fn at or above the cell's force limit: no compensation
    EXTRAPOLATING = 2  #: Fn outside the force range the model was trained on
    CLAMPED = 4  #: the correction was limited by the session's max offset or max rate
    STALE = 8  #: the measurement's time did not advance: previous correction repeated
    INVALID_INPUT = 16  #: NaN/inf or otherwise unusable measurement: previous correction held
    UNCERTAIN = 32  #: the model's predictive std is large (Bayesian model only)
    MODEL_ERROR = 64  #: the model failed to evaluate: previous correction held
    GAP = 128  #: a gap between measurements was longer than the limit: integrated over less


#: number of distinct flag sets (all bits of :class:`Flag`)
FLAG_SETS = 256
#: Flag values indexed by their bits, so the per-cycle path builds no enum member.
_FLAG_BY_BITS: tuple[Flag, ...] = tuple(Flag(bits) for bits in range(FLAG_SETS))


def flag_names(flags: int) -> list[str]:
    """Wire names (``"force_limit"``, ``"clamped"``, ...) of the bits set in ``flags``."""
    return [str(f.name).lower() for f in Flag if f and flags & f]  # members have names


class Measurement(NamedTuple):
    """What the robot controller measures in one control cycle.

    Attributes
    ----------
    t : float
        Controller time of the sample (s). Must increase from cycle to cycle.
    fn : float
        Normal grinding force (N), positive when the tool presses on the material.
    ft : float
        Tangential grinding force (N), along the feed direction.
    """

    t: float
    fn: float
    ft: float = 0.0


class Correction(NamedTuple):
    """The pose correction for one control cycle, added to the nominal pose.

    Attributes
    ----------
    dz : float
        Offset along the surface normal (mm); negative moves the tool into the material.
    dv : float
        Tilt in the x–z plane (deg), positive from +x toward +z.
    dx : float
        Offset across the cut (mm): the translation that keeps the tool tip in place while
        the robot tilts by ``dv`` about its own origin (docs/design.md §4.4).
    flags : Flag
        Why the correction differs from the plain control law (empty when it does not).
    """

    dz: float = 0.0
    dv: float = 0.0
    dx: float = 0.0
    flags: Flag = Flag.NONE


ZERO_CORRECTION = Correction()
# NamedTuple's generated __new__ costs ~0.5 µs; tuple.__new__ builds the same object.
_new_correction = functools.partial(tuple.__new__, Correction)
_INVALID = _FLAG_BY_BITS[Flag.INVALID_INPUT]
_STALE = _FLAG_BY_BITS[Flag.STALE]
_MODEL_ERROR = int(Flag.MODEL_ERROR)
_GAP = int(Flag.GAP)


class Policy(ABC):
    """A control law run once per control cycle.

    Subclasses implement :meth:`_step`; :meth:`step` adds the guarantees every policy
    shares:

    - a measurement with a non-finite value, or whose time does not advance, never reaches
      the control law and never raises — the previous correction is repeated with
      :attr:`Flag.INVALID_INPUT` or :attr:`Flag.STALE`;
    - a gap between measurements is integrated over at most ``limits.max_gap_cycles``
      nominal periods (flag :attr:`Flag.GAP` when it was longer);
    - a law that raises, or returns a non-finite value, is answered with the previous
      correction and :attr:`Flag.MODEL_ERROR`;
    - what is returned has passed the :class:`~lfd_deburr.control.limits.OutputClamp` of
      ``limits``: bounded in magnitude and in change per answer, whatever the law did.

    Parameters
    ----------
    dt : float
        Nominal control period (s), > 0. The elapsed time between measurements is used when
        it differs (a missed cycle is integrated over the gap).
    limits : Limits, optional
        Bounds of the corrections sent; :data:`~lfd_deburr.control.limits.DEFAULT_LIMITS`
        when None.
    """

    #: name used by :func:`lfd_deburr.control.make_policy` and on the wire
    name: str = "policy"

    def __init__(self, dt: float, limits: Limits | None = None) -> None:
        from lfd_deburr._validation import positive_float
        from lfd_deburr.control.limits import DEFAULT_LIMITS, Limits, OutputClamp

        self.dt = positive_float(dt, "dt")
        if limits is None:
            limits = DEFAULT_LIMITS
        elif not isinstance(limits, Limits):
            from lfd_deburr.errors import InputError

            raise InputError("limits", f"must be a Limits, got {type(limits).__name__}")
        self.limits = limits
        self._max_elapsed = limits.max_gap_cycles * self.dt
        self._output_clamp = OutputClamp(limits, self.dt)
        self._send = self._output_clamp.apply
        self._last = ZERO_CORRECTION
        self._t_prev = math.nan

    def reset(self) -> None:
        """Forget all state: the next step is the first of a new pass."""
        self._last = ZERO_CORRECTION
        self._t_prev = math.nan
        self._output_clamp.reset()
        self._reset()

    def step(self, m: Measurement) -> Correction:
        """Advance one control cycle and return the correction to apply now.

        Parameters
        ----------
        m : Measurement
            Time (s), normal and tangential force (N) of this cycle.

        Returns
        -------
        Correction
            ``dz`` (mm), ``dv`` (deg), ``dx`` (mm) and flags, within ``limits``.
        """
        t, fn, ft = m
        try:
            # x − x is 0.0 for a finite float and NaN for NaN/±inf: one test for all three.
            bad = (t - t) + (fn - fn) + (ft - ft) != 0.0
        except TypeError:  # not a number at all
            bad = True
        if bad:
            last = self._last
            return _new_correction((last.dz, last.dv, last.dx, _INVALID))
        t_prev = self._t_prev
        gap = 0
        if t_prev != t_prev:  # first cycle (NaN): integrate over one nominal period
            elapsed = self.dt
        else:
            elapsed = t - t_prev
            if elapsed <= 0.0:
                last = self._last
                return _new_correction((last.dz, last.dv, last.dx, _STALE))
            if elapsed > self._max_elapsed:
                elapsed, gap = self._max_elapsed, _GAP
        self._t_prev = t
        try:
            c = self._step(elapsed, fn, ft)
        except Exception:  # never kill the control loop
            last = self._last
            return _new_correction((last.dz, last.dv, last.dx, _FLAG_BY_BITS[_MODEL_ERROR | gap]))
        c = self._send(c, gap)
        self._last = c
        return c

    def hold(self) -> Correction:
        """A cycle without a usable measurement (e.g. the F/T sample is too old): the last
        correction again, flagged ``stale``; the control law does not step."""
        last = self._last
        return _new_correction((last.dz, last.dv, last.dx, _STALE))

    def release(self) -> Correction:
        """A cycle that takes the correction toward zero at the rate limit (the measurement
        is lost for longer), flagged ``stale``; through the same output clamp as
        :meth:`step`, so a later step resumes from what was sent, never with a jump."""
        c = self._send(ZERO_CORRECTION, int(Flag.STALE))
        self._last = c
        return c

    @abstractmethod
    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        """The control law: ``elapsed`` (s) since the last cycle, forces (N), finite."""

    def _reset(self) -> None:  # noqa: B027 (an optional hook: stateless laws keep it)
        """Reset subclass state (called by :meth:`reset`)."""


class NullPolicy(Policy):
    """The standard grinding process (SGP): no correction at all."""

    name = "none"

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        return ZERO_CORRECTION
