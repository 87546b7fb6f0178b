"""The simulator's parameters: one validated, immutable object (docs/design.md §5).

Citations [1]–[5] are the numbered references of docs/design.md (References).

Defaults reproduce the thesis's standard process ([1] Tables 7.2–7.5): the deflection law
is :data:`THESIS_SGP_FIT` (a stiff cell with gravity-preloaded backlash), which puts every
SGP row within 20 % (an uncompensated straight 450 µm pass leaves ≈ 0.07 mm at Fn ≈ 21 N,
straight 300 µm ≈ 0.016 mm). A linear law cannot give the low-force rows: K_z = 290 N/mm
with no backlash, the former default, matches straight 450 µm but leaves 0.048 mm on
straight 300 µm against the thesis's 0.0139 (docs/design.md §5).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from lfd_deburr._validation import finite_float, nonnegative_float, positive_float, positive_int
from lfd_deburr.errors import InputError

__all__ = ["SimConfig", "cutting_stiffness", "THESIS_SGP_FIT", "learning_cell"]

#: The default deflection law (:class:`SimConfig`'s ``stiffness`` and ``backlash*``
#: defaults are read from here), fitted (least squares on the log ratio, then minimax) to the
#: SGP mean linear errors of [1] Tables 7.2–7.5 (straight 450: 0.0701 mm, ramped 450:
#: 0.0256, trapezoidal 450: 0.0319, straight 300: 0.0139): the default cell gives 0.0683, 0.0220, 0.0372, 0.0164 mm (−3 %, −14 %, +17 %, +18 %). A force-only law
#: cannot do much better: a ramp and a trapezoid of the same depth see the same forces, so
#: trapezoid = straight/3 + 2·ramp/3 for any such law, and the thesis rows miss that
#: identity by 21 %.
THESIS_SGP_FIT: Mapping[str, float] = MappingProxyType(
    {
        "stiffness": 1090.0,
        "backlash": 0.049,
        "backlash_force": 16.7,
        "backlash_width": 0.7,
    }
)


def cutting_stiffness(feed: float, width: float, removal_parameter: float) -> float:
    """Force per mm of engaged depth, k_c (N/mm), from the grinding force model.

    Source 000 eq. 2.21 (Hahn–Lindsay, after Hong): ``Fn = [v_t + (0.285 D/d + 1) v_n] d b / Λ_m``.
    Along a pass the tool moves tangentially (v_n = 0), so ``Fn = v_t d b / Λ_m``: the normal
    force is the material-removal rate Z_w = v_t d b over the removal parameter, linear in
    the depth d with slope ``k_c = v_t b / Λ_m``.

    Parameters
    ----------
    feed : float
        Tangential (feed) speed v_t (mm/s), > 0.
    width : float
        Width of cut b (mm), > 0.
    removal_parameter : float
        Metal-removal parameter Λ_m (mm³/(s·N)), > 0. The default k_c = 55 N/mm at
        0.5 mm/s and 8 mm corresponds to Λ_m ≈ 0.0727 mm³/(s·N) (7.3e-11 m³/(s·N)),
        between [2]'s DTG (1.23e-10) and the hardest M4 values it quotes.

    Returns
    -------
    float
        k_c (N/mm).
    """
    feed = positive_float(feed, "feed")
    width = positive_float(width, "width")
    removal_parameter = positive_float(removal_parameter, "removal_parameter")
    return feed * width / removal_parameter


@dataclass(frozen=True)
class SimConfig:
    """Every parameter of the simulated cell. Invalid values raise :class:`InputError`.

    Attributes
    ----------
    feed : float
        Feed speed along y (mm/s), > 0. Thesis: 0.5 mm/s.
    dt : float
        Control period (s), > 0; must be shorter than one pass (checked per pass).
    k_c : float
        Cutting stiffness (N/mm): Fn = k_c · mean engaged depth ([2] eq. 2.21).
        Ignored when ``removal_parameter`` is given.
    removal_parameter : float or None
        Λ_m (mm³/(s·N)); when set, k_c = feed · width / Λ_m (:func:`cutting_stiffness`).
    friction : float
        Grinding friction coefficient μ, Ft = μ Fn, >= 0. Default 0.35, the ratio of the
        the example measurement of docs/design.md §6.1 (Fn 20 N, Ft 7 N); [2] uses 0.7 dry.
    stiffness : float
        Normal stiffness K_z of the robot + tool (N/mm), > 0: deflection δ = Fn / K_z
        (plus the backlash below). Default (:data:`THESIS_SGP_FIT`): 1090 N/mm, with
        0.049 mm of backlash at 16.7 ± 0.7 N; 290 N/mm with ``backlash=0`` is a linear cell
        that matches the thesis's straight 450 µm row only.
    stiffness_quadratic : float
        Optional non-linearity q (mm/N²), >= 0: δ = Fn / K_z + q Fn² (off by default).
    backlash : float
        Gravity-preloaded gear backlash g (mm), >= 0 (0 = a linear cell), crossed when Fn
        passes ``backlash_force`` (the law: :class:`lfd_deburr.sim.plant.DeflectionLaw`).
    backlash_force : float
        F_b (N), >= 0: the force that overcomes the preload.
    backlash_width : float
        w (N), > 0: the force range over which the backlash is crossed.
    angular_compliance : float
        c_θ (deg/N): angular deviation θ = c_θ Fn, a tilt in the x–z plane (docs/design.md §3).
    force_noise : float
        Standard deviation of the force sensor's noise on Fn and Ft (N), >= 0.
    sensor_lag : float
        Time constant of a first-order force-sensor lag (s), >= 0 (0 = off).
    wear_rate : float
        Tool-wear drift of k_c (1/s): k_c(t) = k_c (1 + wear_rate · t); a dulling wheel
        needs more force for the same removal (Λ_m falls). >= 0, 0 = off.
    stiffness_variation : float
        Pose-dependent stiffness (fraction, 0 <= a < 0.5): K_z(y) = K_z (1 + a sin(2π y / P)),
        the robot's stiffness changing with its pose along the path (0 = off).
    stiffness_period : float
        Period P (mm) of that variation along y, > 0.
    fixture_stiffness : float
        Stiffness of the fixture at its softest point (N/mm), >= 0 (0 = rigid fixture).
        The part is held at y = 0 and y = span and gives most half-way (a beam on two
        supports): its compliance sin(π y / span) / K_f (0 outside the span) adds to the
        robot's, δ(Fn) = Fn / K_z(y) + Fn sin(π y / span) / K_f + q Fn².
    fixture_span : float
        Distance (mm) between the supports, > 0.
    wear_per_pass : float
        Tool wear between passes (fraction per pass, >= 0): pass k (0-based) runs with
        k_c (1 + wear_per_pass)^k (:meth:`for_pass`).
    n_x : int
        Points across the width the plant resolves (>= 3; odd keeps x = 0 on the grid).
    lead_in : float
        Air travel before the tool reaches the material at y = 0 (mm), >= 0.
    tool_offset_x, tool_offset_z : float
        Tool-tip offset (d_x, d_z) from the robot's rotation origin (mm). A commanded tilt
        dv rotates the robot about its origin and so moves the tip (docs/design.md §4.4); zero by
        default, so a tilt then turns the tool about its own tip.
    roughness : float
        Standard deviation of the surface roughness the scanner sees (mm), >= 0.
    scanner_noise : float
        Standard deviation of the laser scanner's own noise (mm), >= 0.
    scan_line_spacing : float
        Distance between scan lines along y (mm), > 0.
    scan_point_spacing : float
        Distance between points on a scan line, along x (mm), > 0.
    fixed_point_tol : float
        Convergence tolerance of the per-cycle force/deflection fixed point (N), > 0.
    """

    feed: float = 0.5
    dt: float = 0.004
    k_c: float = 55.0
    removal_parameter: float | None = None
    friction: float = 0.35
    stiffness: float = THESIS_SGP_FIT["stiffness"]
    stiffness_quadratic: float = 0.0
    backlash: float = THESIS_SGP_FIT["backlash"]
    backlash_force: float = THESIS_SGP_FIT["backlash_force"]
    backlash_width: float = THESIS_SGP_FIT["backlash_width"]
    angular_compliance: float = 0.01
    force_noise: float = 0.2
    sensor_lag: float = 0.0
    wear_rate: float = 0.0
    stiffness_variation: float = 0.0
    stiffness_period: float = 40.0
    fixture_stiffness: float = 0.0
    fixture_span: float = 40.0
    wear_per_pass: float = 0.0
    n_x: int = 81
    lead_in: float = 1.0
    tool_offset_x: float = 0.0
    tool_offset_z: float = 0.0
    roughness: float = 0.008
    scanner_noise: float = 0.002
    scan_line_spacing: float = 0.2
    scan_point_spacing: float = 0.1
    fixed_point_tol: float = 1e-9

    def __post_init__(self) -> None:
        checks = {
            "feed": positive_float,
            "dt": positive_float,
            "k_c": positive_float,
            "friction": nonnegative_float,
            "stiffness": positive_float,
            "stiffness_quadratic": nonnegative_float,
            "backlash": nonnegative_float,
            "backlash_force": nonnegative_float,
            "backlash_width": positive_float,
            "angular_compliance": finite_float,
            "force_noise": nonnegative_float,
            "sensor_lag": nonnegative_float,
            "wear_rate": nonnegative_float,
            "stiffness_variation": nonnegative_float,
            "stiffness_period": positive_float,
            "fixture_stiffness": nonnegative_float,
            "fixture_span": positive_float,
            "wear_per_pass": nonnegative_float,
            "lead_in": nonnegative_float,
            "tool_offset_x": finite_float,
            "tool_offset_z": finite_float,
            "roughness": nonnegative_float,
            "scanner_noise": nonnegative_float,
            "scan_line_spacing": positive_float,
            "scan_point_spacing": positive_float,
            "fixed_point_tol": positive_float,
        }
        for name, check in checks.items():
            object.__setattr__(self, name, check(getattr(self, name), name))
        object.__setattr__(self, "n_x", positive_int(self.n_x, "n_x", minimum=3))
        if self.removal_parameter is not None:
            object.__setattr__(
                self,
                "removal_parameter",
                positive_float(self.removal_parameter, "removal_parameter"),
            )
        if self.stiffness_variation >= 0.5:
            raise InputError(
                "stiffness_variation", f"must be < 0.5 (a fraction), got {self.stiffness_variation}"
            )
        if abs(self.angular_compliance) * 1000.0 >= 45.0:
            # 1 kN would tilt the tool by 45°: not a compliance, a typo (rad vs deg?)
            raise InputError(
                "angular_compliance", f"{self.angular_compliance} deg/N is implausibly large"
            )

    # -- derived -----------------------------------------------------------------------
    def cutting_stiffness(self, width: float) -> float:
        """k_c (N/mm) for a cut ``width`` mm wide: the explicit ``k_c`` or eq. 2.21."""
        if self.removal_parameter is None:
            return self.k_c
        return cutting_stiffness(self.feed, width, self.removal_parameter)

    @property
    def pose_dependent(self) -> bool:
        """Whether the deflection law changes along y (stiffness variation or a fixture)."""
        return self.stiffness_variation != 0.0 or self.fixture_stiffness != 0.0

    def stiffness_at(self, y):
        """K_z (N/mm) of robot and fixture in series at feed position ``y`` (mm); scalar or
        array alike."""
        y = np.asarray(y, dtype=np.float64)
        k_robot = self.stiffness * (
            1.0 + self.stiffness_variation * np.sin(2.0 * np.pi * y / self.stiffness_period)
        )
        if self.fixture_stiffness == 0.0:
            return k_robot
        bend = np.sin(np.pi * np.clip(y / self.fixture_span, 0.0, 1.0))
        return 1.0 / (1.0 / k_robot + bend / self.fixture_stiffness)

    def for_pass(self, k: int) -> SimConfig:
        """The cell in pass ``k`` (0-based) of a series on one tool: k_c worn by
        ``(1 + wear_per_pass)^k``."""
        k = int(k)
        if k < 0:
            raise InputError("pass", f"must be >= 0, got {k}")
        if self.wear_per_pass == 0.0 or k == 0:
            return self
        return self.replace(k_c=self.k_c * (1.0 + self.wear_per_pass) ** k)

    def check_pass(self, length: float) -> None:
        """Raise unless a pass of ``length`` mm (plus lead-in) lasts more than one cycle."""
        duration = (length + self.lead_in) / self.feed
        if self.dt >= duration:
            raise InputError(
                "dt",
                f"must be shorter than one pass: dt = {self.dt} s but "
                f"(length + lead_in) / feed = {duration:g} s",
            )

    def n_cycles(self, length: float) -> int:
        """Control cycles of one pass over ``length`` mm after the lead-in."""
        self.check_pass(length)
        return int(math.floor((length + self.lead_in) / (self.feed * self.dt) + 1e-9)) + 1

    # -- conversions -------------------------------------------------------------------
    def to_dict(self) -> dict:
        """All parameters as a JSON-serialisable dict (units as in the attribute docs)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> SimConfig:
        """Build from a dict; an unknown key raises :class:`InputError` naming it."""
        known = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in known:
                raise InputError(str(key), "unknown simulator parameter")
        return cls(**values)

    def replace(self, **changes) -> SimConfig:
        """A copy with ``changes`` applied (validated again)."""
        return SimConfig.from_dict({**self.to_dict(), **changes})


def learning_cell(**changes) -> SimConfig:
    """The cell of learning across passes (docs/design.md §10): a linear robot of 290 N/mm
    (no backlash) plus what a force-only model cannot see — the robot's stiffness varying
    ±15 % along the path (one period over a 40 mm part), a part on two supports 40 mm apart
    that gives 1000 N/mm half-way, and tool wear raising k_c 3 % per pass. Not the default
    cell."""
    # The linear 290 N/mm robot, not the default's stiff one with backlash: on the default
    # (1090 N/mm) ±15 % of K_z moves the tool by only ±0.003 mm at 21 N and pass 1 is
    # already within 1.6× the noise floor, leaving the passes too little to learn
    base = {
        "stiffness": 290.0,
        "backlash": 0.0,
        "stiffness_variation": 0.15,
        "stiffness_period": 40.0,
        "fixture_stiffness": 1000.0,
        "fixture_span": 40.0,
        "wear_per_pass": 0.03,
    }
    return SimConfig(**{**base, **changes})
