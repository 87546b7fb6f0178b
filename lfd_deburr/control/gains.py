"""The force-control laws' gains, declared once: default, plausible range, sign, scaling.

Every baseline of :mod:`~lfd_deburr.control.baselines` and
:mod:`~lfd_deburr.control.force_control` reads its parameters from its table here: the
constructor's defaults, the names :meth:`get_params` reports (in the table's order), the
range a value outside of which is refused by name, which must be > 0 and which may be
negative. The benchmark's tuning rule (benchmarks/bench_force_control.py) reads each gain's
``scaling`` from the same table. Why each default is what it is stays in its law's
docstring (units there too).

Each table is a frozen dataclass whose fields are made with :func:`gain`; its instance
(``PID``, ``ADRC``, ...) holds the defaults, :data:`GAINS` maps a law's wire name to it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = [
    "Gain",
    "gain",
    "gain_specs",
    "GAINS",
    "DEFAULT_PLANT_GAIN",
    "CONTACT",
    "PID",
    "ADRC",
    "SWITCHING",
    "ADMITTANCE",
    "IMPEDANCE",
    "HYBRID_IMPEDANCE",
    "MPO_IMPEDANCE",
    "STIFFNESS",
    "FORCE_INNER_VELOCITY",
    "FORCE_INNER_POSITION",
    "PARALLEL",
    "PARALLEL_INNER",
]

Sign = Literal["nonnegative", "positive", "signed"]


@dataclass(frozen=True)
class Gain:
    """What the table says of one parameter (units as in its law's doc).

    Attributes
    ----------
    name : str
        The constructor's keyword.
    default : float
        Its default.
    range : (float, float)
        Plausible values ``lo <= value <= hi``; outside, refused by name.
    sign : {"nonnegative", "positive", "signed"}
        ``positive``: must be > 0; ``signed``: may be negative; else must be >= 0.
    scaling : {1, 0, -1}
        How the gain follows the plant's force-per-offset gain k_eff (N/mm) to keep the
        loop's gain: +1 a force-loop gain, × k_design / k_eff; −1 an impedance's mass or
        damping (or an input-gain estimate), × k_eff / k_design; 0 not scaled.
    """

    name: str
    default: float
    range: tuple[float, float]
    sign: Sign
    scaling: int


def gain(
    default: float, lo: float, hi: float, *, sign: Sign = "nonnegative", scaling: int = 0
) -> Any:
    """A table's field: ``default`` within ``[lo, hi]`` (units as in the law's doc).

    Parameters
    ----------
    default : float
        The default value.
    lo, hi : float
        The plausible range (inclusive).
    sign : {"nonnegative", "positive", "signed"}
        See :class:`Gain`.
    scaling : {1, 0, -1}
        See :class:`Gain`.

    Returns
    -------
    dataclasses.Field
        Typed ``Any`` so that a ``float`` (or ``int``) field can be declared with it.
    """
    return field(default=default, metadata={"range": (lo, hi), "sign": sign, "scaling": scaling})


def gain_specs(table: DataclassInstance | type[DataclassInstance]) -> dict[str, Gain]:
    """The :class:`Gain` of every field of a table (a class or instance), in its order."""
    specs = {}
    for f in fields(table):
        if f.default is MISSING:  # every field of a table is made by gain()
            raise TypeError(f"{f.name} has no default: declare it with gain()")
        m = f.metadata
        specs[f.name] = Gain(f.name, f.default, m["range"], m["sign"], m["scaling"])
    return specs


@dataclass(frozen=True)
class ContactGains:
    """Every baseline's safeguards: ``contact_force`` (N), ``max_offset`` (mm)."""

    contact_force: float = gain(2.0, 0.0, 100.0)
    max_offset: float = gain(1.0, 0.0, 5.0, sign="positive")


@dataclass(frozen=True)
class PIDGains:
    """:class:`~lfd_deburr.control.baselines.PIDForceControl`."""

    kp: float = gain(0.002, 0.0, 1.0, scaling=1)
    ki: float = gain(0.54, 0.0, 100.0, scaling=1)
    kd: float = gain(0.0, 0.0, 1.0, scaling=1)
    tau_d: float = gain(0.02, 1e-4, 10.0, sign="positive")


#: Default force-per-offset gain of the plant (N/mm): k_c K_z / (k_c + K_z), 55 and 290 N/mm
#: (the gain the defaults are designed against; ADRC's b0 estimates it).
DEFAULT_PLANT_GAIN = 55.0 * 290.0 / (55.0 + 290.0)


@dataclass(frozen=True)
class ADRCGains:
    """:class:`~lfd_deburr.control.baselines.ADRCForceControl`."""

    omega_c: float = gain(15.0, 0.0, 1e3, sign="positive")
    omega_o: float = gain(60.0, 0.0, 1e4, sign="positive")
    b0: float = gain(-DEFAULT_PLANT_GAIN, -1e5, 1e5, sign="signed", scaling=-1)


@dataclass(frozen=True)
class SwitchingGains:
    """:class:`~lfd_deburr.control.baselines.SwitchingControl` (F_lim is ``force_limit``)."""

    kp: float = gain(400.0, 0.0, 1e6)
    kd: float = gain(40.0, 0.0, 1e4)
    kf: float = gain(8.0, 0.0, 1e4, scaling=1)
    kfi: float = gain(40.0, 0.0, 1e5, scaling=1)
    kv: float = gain(40.0, 0.0, 1e4)


@dataclass(frozen=True)
class AdmittanceGains:
    """:class:`~lfd_deburr.control.baselines.AdmittanceControl`."""

    mass: float = gain(0.02, 1e-6, 1e3, sign="positive", scaling=-1)
    damping: float = gain(2.0, 0.0, 1e4, scaling=-1)
    stiffness: float = gain(10.0, 0.0, 1e5)
    eta: float = gain(0.0, -100.0, 1.0, sign="signed")


@dataclass(frozen=True)
class ImpedanceGains:
    """:class:`~lfd_deburr.control.force_control.ImpedanceControl`."""

    mass: float = gain(0.02, 1e-6, 1e3, sign="positive", scaling=-1)
    damping: float = gain(2.0, 0.0, 1e4, scaling=-1)
    stiffness: float = gain(30.0, 0.0, 1e5)


@dataclass(frozen=True)
class HybridImpedanceGains:
    """:class:`~lfd_deburr.control.force_control.HybridImpedanceControl` (its damping must
    also be > 0, checked by the law with its own message)."""

    mass: float = gain(0.01, 1e-6, 1e3, sign="positive", scaling=-1)
    damping: float = gain(2.0, 0.0, 1e4, scaling=-1)
    stiffness: float = gain(30.0, 0.0, 1e5)


@dataclass(frozen=True)
class MPOImpedanceGains:
    """:class:`~lfd_deburr.control.force_control.MPOImpedanceControl` (its K_d starts at
    ``k_max``; its defaults ``dt`` = 0.01 s and ``force_ref`` = 20 N are [3]'s)."""

    mass: float = gain(0.005, 1e-6, 1e3, sign="positive", scaling=-1)
    damping: float = gain(0.6, 0.0, 1e4, scaling=-1)
    eta: float = gain(0.0, -100.0, 1.0, sign="signed")
    horizon: int = gain(20, 1, 200, sign="positive")
    k_env: float = gain(20.0, 1e-3, 1e6, sign="positive")
    k_min: float = gain(0.05, 0.0, 1e5, sign="positive")
    k_max: float = gain(5.0, 0.0, 1e5, sign="positive")
    candidates: int = gain(9, 3, 200, sign="positive")
    hold_time: float = gain(0.2, 0.0, 60.0)
    max_step: float = gain(0.03, 1e-4, 10.0, sign="positive")


@dataclass(frozen=True)
class StiffnessGains:
    """:class:`~lfd_deburr.control.force_control.StiffnessControl`."""

    k_p: float = gain(30.0, 1e-3, 1e5, sign="positive")
    tau: float = gain(0.01, 1e-4, 10.0, sign="positive")


@dataclass(frozen=True)
class ForceInnerVelocityGains:
    """:class:`~lfd_deburr.control.force_control.ForceInnerVelocityControl`."""

    kv: float = gain(60.0, 0.0, 1e4)
    kf: float = gain(27.0, 0.0, 1e4, scaling=1)


@dataclass(frozen=True)
class ForceInnerPositionGains:
    """:class:`~lfd_deburr.control.force_control.ForceInnerPositionControl`."""

    kv: float = gain(90.0, 0.0, 1e4)
    kp: float = gain(2500.0, 0.0, 1e6)
    kc: float = gain(0.01, 0.0, 10.0, scaling=1)
    kic: float = gain(1.0, 0.0, 1e3, scaling=1)


@dataclass(frozen=True)
class ParallelGains:
    """:class:`~lfd_deburr.control.force_control.ParallelControl`."""

    kf: float = gain(0.004, 0.0, 1.0, scaling=1)
    ki: float = gain(0.4, 0.0, 100.0, scaling=1)
    k_p: float = gain(0.0, 0.0, 1e4)


@dataclass(frozen=True)
class ParallelInnerGains:
    """:class:`~lfd_deburr.control.force_control.ParallelInnerControl`."""

    kp: float = gain(2500.0, 0.0, 1e6)
    kv: float = gain(90.0, 0.0, 1e4)
    kf: float = gain(27.0, 0.0, 1e4, scaling=1)
    kb: float = gain(60.0, 0.0, 1e4)


CONTACT = ContactGains()
PID = PIDGains()
ADRC = ADRCGains()
SWITCHING = SwitchingGains()
ADMITTANCE = AdmittanceGains()
IMPEDANCE = ImpedanceGains()
HYBRID_IMPEDANCE = HybridImpedanceGains()
MPO_IMPEDANCE = MPOImpedanceGains()
STIFFNESS = StiffnessGains()
FORCE_INNER_VELOCITY = ForceInnerVelocityGains()
FORCE_INNER_POSITION = ForceInnerPositionGains()
PARALLEL = ParallelGains()
PARALLEL_INNER = ParallelInnerGains()

#: Each law's table by its wire name (the policy factory's names).
GAINS: Mapping[str, DataclassInstance] = MappingProxyType(
    {
        "pid": PID,
        "adrc": ADRC,
        "switching": SWITCHING,
        "admittance": ADMITTANCE,
        "impedance": IMPEDANCE,
        "hybrid-impedance": HYBRID_IMPEDANCE,
        "mpo-impedance": MPO_IMPEDANCE,
        "stiffness": STIFFNESS,
        "force-inner-velocity": FORCE_INNER_VELOCITY,
        "force-inner-position": FORCE_INNER_POSITION,
        "parallel": PARALLEL,
        "parallel-inner": PARALLEL_INNER,
    }
)
