"""The simulated non-stiff grinding cell: force, deflection and material removal per cycle.

Citations [1]–[5] are the numbered references of docs/design.md (References).

Per control cycle (docs/design.md §5), with the tool at feed position y over unmachined height
s(x) and the commanded pose (z_cmd, v_cmd, x_cmd):

- the tool line across the cut is ``z_tool(x) = z_tip + δ(Fn) + (x − x_tip) tan(v_cmd + θ(Fn))``
  where δ is the normal deflection and θ the angular deviation (:class:`DeflectionLaw`);
- the engaged depth is ``d(x) = max(0, s(x) − z_tool(x))`` and the normal force
  ``Fn = k_c · mean_x d`` ([2] eq. 2.21: force ∝ removal rate), ``Ft = μ Fn``;
- Fn appears on both sides, so each cycle solves the fixed point ``Fn = k_c · mean d(Fn)``
  (:meth:`Plant.solve_force`);
- the tool leaves the surface at ``min(s(x), z_tool(x))``.

The tool touches each feed position once (one cycle advances it by feed·dt ≈ 2 µm), so the
machined surface is fully described by each cycle's tool line: an offset and a slope
(:func:`machined_height`), and nothing per cycle is an array operation on the fast path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lfd_deburr.control.compensator import tip_compensation
from lfd_deburr.errors import LfdDeburrError
from lfd_deburr.sim.config import THESIS_SGP_FIT, SimConfig
from lfd_deburr.sim.profiles import Profile

__all__ = [
    "DeflectionLaw",
    "ToolState",
    "Plant",
    "ForceSensor",
    "tool_tip",
    "machined_height",
    "SimulationError",
]

_DEG = math.pi / 180.0


class SimulationError(LfdDeburrError):
    """The simulation cannot continue (a policy commanded a non-finite pose, ...)."""


@dataclass(frozen=True)
class DeflectionLaw:
    """How far the force pushes the tool: the one place the deflection law is written.

    ``δ(Fn) = Fn / K_z + q Fn² + g · [S(Fn) − S(0)]``, ``S(F) = ½ (1 + tanh((F − F_b) / w))``
    (mm, along +z, away from the material) and ``θ(Fn) = c_θ Fn`` (deg, a tilt in the x–z
    plane, positive from +x toward +z, so the surface left behind slopes by +θ:
    docs/design.md §3). The plant uses it to deflect the tool; the ideal compensator
    (:mod:`lfd_deburr.sim.oracle`) uses it to cancel the deflection.

    The g-term is gear backlash preloaded by gravity: below F_b the weight of the arm
    holds each gear on one flank and the cell is stiff (K_z); when the process force
    overcomes that preload the joints cross their backlash, moving the tool by g within a
    few newtons (w: the joints do not all reverse at once). It is what makes the real
    cell's deflection so non-linear at low force ([1] Tables 7.2–7.5: 0.014 mm at 300 µm,
    0.070 mm at 450 µm; :data:`lfd_deburr.sim.config.THESIS_SGP_FIT`, the default). g = 0
    gives a linear cell. δ(0) = 0 and δ rises monotonically, so each cycle's force is unique.

    Attributes
    ----------
    stiffness : float
        K_z (N/mm), > 0.
    angular_compliance : float
        c_θ (deg/N).
    quadratic : float
        q (mm/N²), >= 0; 0 and ``backlash`` 0 make the law linear.
    backlash : float
        g (mm), >= 0; 0 = no backlash.
    backlash_force : float
        F_b (N): the force at which half the backlash is crossed.
    backlash_width : float
        w (N), > 0: how gradually it is crossed.
    """

    # the defaults are the simulator's default cell (:class:`SimConfig`)
    stiffness: float = THESIS_SGP_FIT["stiffness"]
    angular_compliance: float = 0.01
    quadratic: float = 0.0
    backlash: float = THESIS_SGP_FIT["backlash"]
    backlash_force: float = THESIS_SGP_FIT["backlash_force"]
    backlash_width: float = THESIS_SGP_FIT["backlash_width"]

    def __post_init__(self):
        s0 = 0.5 * (1.0 + math.tanh(-self.backlash_force / self.backlash_width))
        object.__setattr__(self, "_s0", s0)

    @classmethod
    def from_config(cls, config: SimConfig) -> DeflectionLaw:
        """The law of a :class:`SimConfig` (stiffness, stiffness_quadratic, backlash, c_θ)."""
        return cls(
            config.stiffness,
            config.angular_compliance,
            config.stiffness_quadratic,
            config.backlash,
            config.backlash_force,
            config.backlash_width,
        )

    @property
    def linear(self) -> bool:
        """True when δ is Fn / K_z alone."""
        return self.quadratic == 0.0 and self.backlash == 0.0

    @classmethod
    def at(cls, config: SimConfig, y: float) -> DeflectionLaw:
        """The law at feed position ``y`` (mm) of a pose-dependent cell: K_z(y) of robot
        and fixture in series (:meth:`SimConfig.stiffness_at`)."""
        return cls(
            float(config.stiffness_at(y)),
            config.angular_compliance,
            config.stiffness_quadratic,
            config.backlash,
            config.backlash_force,
            config.backlash_width,
        )

    def deflection(self, fn):
        """Normal deflection δ (mm) at normal force ``fn`` (N); scalar or array alike."""
        out = fn / self.stiffness + self.quadratic * fn * fn
        if self.backlash:
            u = (fn - self.backlash_force) / self.backlash_width
            tanh = math.tanh if isinstance(u, float) else np.tanh  # a scalar: 10× faster
            out = out + self.backlash * (0.5 * (1.0 + tanh(u)) - self._s0)
        return out

    def deviation(self, fn):
        """Angular deviation θ (deg) at normal force ``fn`` (N); scalar or array alike."""
        return self.angular_compliance * fn

    def deflection_slope(self, fn):
        """dδ/dFn (mm/N) at ``fn`` (N)."""
        out = 1.0 / self.stiffness + 2.0 * self.quadratic * fn
        if self.backlash:
            u = (fn - self.backlash_force) / self.backlash_width
            c = (
                math.cosh(min(abs(u), 300.0))
                if isinstance(u, float)
                else np.cosh(np.clip(u, -300, 300))
            )
            out = out + 0.5 * self.backlash / (self.backlash_width * c * c)
        return out


def tool_tip(
    dz: float, dv: float, dx: float, offset_x: float, offset_z: float
) -> tuple[float, float]:
    """Where a commanded correction puts the tool tip, (x_tip, z_tip) in mm.

    The robot translates by (dx, dz) and rotates by dv about its own origin; the tip sits
    at (offset_x, offset_z) from that origin. The rotation is positive from +x toward +z
    (docs/design.md §3): ``(x, z) → (x cos v − z sin v, x sin v + z cos v)``, i.e. a right-hand
    rotation about +y by −v. The rotation moves the tip by ``R(v) d − d``.

    Parameters
    ----------
    dz, dx : float
        Commanded translation offsets (mm).
    dv : float
        Commanded tilt (deg).
    offset_x, offset_z : float
        Tool-tip offset (d_x, d_z) from the rotation origin (mm).

    Returns
    -------
    (float, float)
        x_tip, z_tip (mm) relative to the nominal tip.
    """
    if offset_x == 0.0 and offset_z == 0.0:
        return dx, dz
    # The rotation moves the tip by R(v) d − d, the opposite of the translation that
    # would keep it in place (one implementation of the kinematics: control.compensator).
    keep_x, keep_z = tip_compensation(dv, offset_x, offset_z)
    return dx - keep_x, dz - keep_z


class ToolState(NamedTuple):
    """What one cycle did. Lengths in mm, angles in deg, forces in N.

    Attributes
    ----------
    fn, ft : float
        True normal and tangential force (N).
    deflection : float
        δ (mm) at ``fn``.
    deviation : float
        θ (deg) at ``fn``.
    line_offset, line_slope : float
        The tool line ``z_tool(x) = line_offset + line_slope · x`` (mm, mm/mm).
    depth : float
        Mean engaged depth across the width (mm).
    """

    fn: float
    ft: float
    deflection: float
    deviation: float
    line_offset: float
    line_slope: float
    depth: float


class Plant:
    """The cell's force/deflection/removal law for one workpiece (see the module doc).

    Parameters
    ----------
    config : SimConfig
        Process and cell parameters.
    profile : Profile
        The workpiece; its width is the width of cut.
    """

    def __init__(self, config: SimConfig, profile: Profile):
        self.config = config
        self.profile = profile
        self.law = DeflectionLaw.from_config(config)
        self.k_c = config.cutting_stiffness(profile.width)
        self.x = np.linspace(-profile.width / 2.0, profile.width / 2.0, config.n_x)
        self.half_width = profile.width / 2.0
        self._linear = self.law.linear
        self._pose_dependent = config.pose_dependent

    def law_at(self, y: float) -> DeflectionLaw:
        """The deflection law at feed position ``y`` (mm): K_z(y) of a pose-dependent cell
        (:meth:`SimConfig.stiffness_at`), else :attr:`law`."""
        if not self._pose_dependent:
            return self.law
        return DeflectionLaw.at(self.config, y)

    def cutting_stiffness(self, t: float) -> float:
        """k_c (N/mm) at time ``t`` (s), with the tool-wear drift if enabled."""
        return self.k_c * (1.0 + self.config.wear_rate * t)

    def cycle(
        self, t: float, height: float, dz: float, dv: float, dx: float, y: float = 0.0
    ) -> ToolState:
        """Solve one control cycle.

        Parameters
        ----------
        t : float
            Time since the start of the pass (s) (for the wear drift).
        height : float
            Unmachined surface height under the tool (mm); ``-inf`` in air.
        dz, dv, dx : float
            The correction in force this cycle (mm, deg, mm), added to the nominal pose.
        y : float
            Feed position of the tool (mm), for a pose-dependent stiffness.

        Returns
        -------
        ToolState
        """
        cfg = self.config
        x_tip, z_tip = tool_tip(dz, dv, dx, cfg.tool_offset_x, cfg.tool_offset_z)
        k_c = self.cutting_stiffness(t)
        law = self.law_at(y) if self._pose_dependent else self.law
        fn = self.solve_force(height, z_tip, dv, x_tip, k_c, law)
        delta = law.deflection(fn)
        theta = law.deviation(fn)
        slope = math.tan((dv + theta) * _DEG)
        offset = z_tip + delta - x_tip * slope
        return ToolState(fn, cfg.friction * fn, delta, theta, offset, slope, fn / k_c)

    def solve_force(
        self,
        height: float,
        z_tip: float,
        v_cmd: float,
        x_tip: float,
        k_c: float,
        law: DeflectionLaw | None = None,
    ) -> float:
        """The normal force Fn (N) consistent with the deflection it causes.

        Solves ``g(F) = F − k_c · mean_x max(0, h − z_tip − δ(F) − (x − x_tip) tan(v + θ(F))) = 0``.
        g(0) <= 0 and g rises with slope >= 1 − (tiny tilt terms), so the root is unique.
        Fast path: with a linear law, the tip on the axis and every x engaged, the tilt
        averages out over the symmetric x grid and the root is closed-form. Otherwise a
        safeguarded Newton iteration on the x grid.

        Parameters
        ----------
        height : float
            Unmachined height under the tool (mm); ``-inf`` for air.
        z_tip, x_tip : float
            Tool-tip position (mm).
        v_cmd : float
            Commanded tilt (deg).
        k_c : float
            Cutting stiffness this cycle (N/mm).
        law : DeflectionLaw, optional
            The deflection law this cycle (:meth:`law_at`); :attr:`law` by default.

        Returns
        -------
        float
            Fn >= 0 (N).
        """
        if height == -math.inf:  # air: off the workpiece
            return 0.0
        reach = height - z_tip
        if reach != reach:
            raise SimulationError("non-finite tool position")
        law = self.law if law is None else law
        if x_tip == 0.0 and reach > 0.0:
            # every x engaged: the tilt averages out over the symmetric grid and the fixed
            # point is scalar, F = k_c (reach − δ(F))
            if self._linear:
                fn = k_c * reach / (1.0 + k_c / law.stiffness)
            else:
                fn = self._solve_scalar(reach, k_c, law)
            slope = math.tan((v_cmd + law.angular_compliance * fn) * _DEG)
            if reach - law.deflection(fn) - self.half_width * abs(slope) >= 0.0:
                return fn
        return self._solve_newton(reach, v_cmd, x_tip, k_c, law)

    def _solve_scalar(self, reach: float, k_c: float, law: DeflectionLaw) -> float:
        """Root of g(F) = F − k_c (reach − δ(F)) on [0, k_c·reach] (g rises: δ does),
        safeguarded Newton."""

        def g_and_slope(fn: float) -> tuple[float, float]:
            return fn - k_c * (reach - law.deflection(fn)), 1.0 + k_c * law.deflection_slope(fn)

        hi = k_c * reach
        start = hi / (1.0 + k_c / law.stiffness)  # the linear part's root: a close start
        return _safeguarded_newton(g_and_slope, 0.0, hi, start, self.config.fixed_point_tol)

    def _solve_newton(
        self, reach: float, v_cmd: float, x_tip: float, k_c: float, law: DeflectionLaw
    ) -> float:
        xr = self.x - x_tip
        n = xr.size
        c_rad = law.angular_compliance * _DEG

        def g_and_slope(fn: float) -> tuple[float, float]:
            ang = (v_cmd + law.deviation(fn)) * _DEG
            tan_a = math.tan(ang)
            d = reach - law.deflection(fn) - xr * tan_a
            engaged = d > 0.0
            n_eng = int(np.count_nonzero(engaged))
            if n_eng == 0:
                return fn, 1.0
            mean_d = float(d[engaged].sum()) / n
            sum_x = float(xr[engaged].sum())
            sec2 = 1.0 + tan_a * tan_a
            ddepth = -(law.deflection_slope(fn) * n_eng + sum_x * sec2 * c_rad) / n
            return fn - k_c * mean_d, 1.0 - k_c * ddepth

        tol = self.config.fixed_point_tol
        lo, hi = 0.0, None
        g_lo, _ = g_and_slope(0.0)
        if g_lo >= 0.0:
            return 0.0
        # the force can never exceed that of the deepest point with no deflection
        upper = k_c * (reach + float(np.max(np.abs(xr))) * abs(math.tan(v_cmd * _DEG)) + 1.0)
        hi = max(upper, 1.0)
        while g_and_slope(hi)[0] < 0.0:  # the tilt grows with F: widen until bracketed
            hi *= 2.0
        return _safeguarded_newton(g_and_slope, lo, hi, 0.5 * (lo + hi), tol)


def _safeguarded_newton(g_and_slope, lo: float, hi: float, x: float, tol: float) -> float:
    """Root (N) of a rising g on the bracket [lo, hi] (g(lo) < 0 <= g(hi)) from ``x``.

    Newton steps, but bisection when a step leaves the bracket or does not halve the step
    before the last (rtsafe's rule): on a steep backlash plain Newton can cycle between two
    points an ulp inside the bracket.
    """
    before = last = hi  # the last two steps
    for _ in range(100):
        g, dg = g_and_slope(x)
        if g < 0.0:
            lo = x
        else:
            hi = x
        step = g / dg if dg > 0.0 else 0.0
        new = x - step
        if not (lo < new < hi) or abs(step) > 0.5 * abs(before):
            new = 0.5 * (lo + hi)
        if abs(new - x) <= tol or hi - lo <= tol:
            return new
        before, last = last, new - x
        x = new
    return x  # pragma: no cover - 100 safeguarded steps always reach the tolerance


class ForceSensor:
    """The force/torque sensor: an optional first-order lag, then additive Gaussian noise.

    Parameters
    ----------
    dt : float
        Sample period (s).
    lag : float
        Time constant τ_s (s); 0 = no lag. Integrated exactly (``exp(−dt/τ_s)``).
    noise : numpy.ndarray, shape (n, 2)
        Pre-drawn noise (N) for Fn and Ft, one row per cycle (drawn up front so the pass is
        deterministic for a seed whatever the policy does).
    """

    def __init__(self, dt: float, lag: float, noise: np.ndarray):
        self._keep = math.exp(-dt / lag) if lag > 0.0 else 0.0
        self._noise = noise
        self._fn = 0.0
        self._ft = 0.0

    def read(self, k: int, fn: float, ft: float) -> tuple[float, float]:
        """Measured (Fn, Ft) (N) in cycle ``k`` given the true forces (N)."""
        keep = self._keep
        self._fn = keep * self._fn + (1.0 - keep) * fn
        self._ft = keep * self._ft + (1.0 - keep) * ft
        noise = self._noise[k]
        return self._fn + noise[0], self._ft + noise[1]


def machined_height(
    x, y, profile: Profile, cycle_y: np.ndarray, line_offset: np.ndarray, line_slope: np.ndarray
) -> np.ndarray:
    """The machined surface z (mm) at ``(x, y)`` after a pass, noise-free.

    Each feed position y was cut by the cycle whose tool passed it; the tool lines of the
    neighbouring cycles are interpolated linearly in y. The surface is the lower of the
    unmachined height and that tool line.

    Parameters
    ----------
    x, y : array_like
        Positions across and along the cut (mm), broadcast together.
    profile : Profile
        The workpiece.
    cycle_y : numpy.ndarray, shape (n,)
        Tool position along y of each cycle (mm), increasing.
    line_offset, line_slope : numpy.ndarray, shape (n,)
        Each cycle's tool line ``z = offset + slope · x`` (mm, mm/mm).

    Returns
    -------
    numpy.ndarray
        z (mm), shape of the broadcast of x and y; ``-inf`` off the workpiece.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    offset = np.interp(y, cycle_y, line_offset)
    slope = np.interp(y, cycle_y, line_slope)
    return np.minimum(profile.surface(x, y), offset + slope * x)
