"""A synthetic human expert demonstrating a deburring pass (data for the skill DMP, thesis ch. 5).

The expert drags the tool along the feed from ``p0`` to ``g`` at depth of cut ``D_c`` on a
stock whose top lies ``D_c^set`` above the desired surface, with burrs (smooth bumps of
extra material) at random places. Per control cycle of ``dt``:

- the plant gives the force at the current depth (:meth:`Plant.solve_force`); the force
  grows with the removal rate, so with the feed too: ``k_c(v) = k_c · v / v_ref`` (source
  000 eq. 2.21, ``Fn = v_t d b / Λ_m``), floored at 20 % so a dwelling tool still grinds;
- the expert *feels* the measured force through a reaction lag (first order, τ_r) and,
  when it exceeds what she expects at the set depth (``F_ref``), slows the feed and eases
  the depth: ``v_cmd = v_plan (1 + ε_v) / (1 + k_v r⁺)``, ``D_cmd = D_set (1 + ε_d)(1 − k_d r⁺)``
  with ``r⁺ = max(0, F_felt / F_ref − 1)``;
- ``v_plan`` accelerates from rest and slows into the goal (``∝ √(distance)`` over the last
  ``decel_distance`` mm);
- the hand follows the commands through first-order lags (τ_h for the feed, τ_d for the
  depth), so the motion is smooth; ``ε_v, ε_d`` are smooth random variations (an
  Ornstein–Uhlenbeck process, correlation time ``variability_time``) — no two passes alike.

The recorded demonstration holds the sensed forces (with the sensor's noise) and the hand's
position with a little encoder noise. :func:`execute_skill` runs a learned skill through
the same plant instead of the expert (closed loop: the skill meets the force it causes).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import lfilter

from lfd_deburr._validation import nonnegative_float, positive_float
from lfd_deburr.errors import InputError
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.plant import ForceSensor, Plant
from lfd_deburr.sim.profiles import Profile
from lfd_deburr.skills.demonstration import Demonstration

__all__ = [
    "ExpertConfig",
    "bumpy_stock",
    "demonstrate",
    "demonstration_set",
    "execute_skill",
    "SAMPLE_SET",
]

#: Minimum fraction of the nominal removal rate's force at a standstill (see module doc).
_MIN_SPEED_FRACTION = 0.2


@dataclass(frozen=True)
class ExpertConfig:
    """How the synthetic expert behaves. Lengths in mm, times in s, speeds in mm/s.

    Attributes
    ----------
    feed : float
        Nominal feed speed v_ref (mm/s); the plant's k_c holds at ``SimConfig.feed``.
    set_depth : float
        D_c^set (mm): the stock's top is this far above the desired surface.
    decel_distance : float
        Distance before the goal over which the planned feed slows to 0 (mm).
    reaction_lag : float
        τ_r: how late the expert feels the force (s).
    hand_lag, depth_lag : float
        τ_h, τ_d: how the hand follows the feed command (one lag) and the depth command
        (two lags in series) (s).
    feed_sensitivity, depth_sensitivity : float
        k_v, k_d: slow-down and depth easing per unit of relative excess force r⁺.
    speed_variability, depth_variability : float
        Standard deviations of the relative random variations ε_v, ε_d.
    variability_time : float
        Correlation time of ε_v, ε_d (s).
    position_noise : float
        Std of the recorded position and depth (encoder) noise (mm).
    stop_tolerance : float
        The pass ends when the tool is within this distance of the goal (mm).
    """

    feed: float = 0.5
    set_depth: float = 0.3
    decel_distance: float = 2.0
    reaction_lag: float = 0.15
    hand_lag: float = 0.2
    depth_lag: float = 0.5
    feed_sensitivity: float = 3.0
    depth_sensitivity: float = 0.6
    speed_variability: float = 0.04
    depth_variability: float = 0.02
    variability_time: float = 2.0
    position_noise: float = 0.0005
    stop_tolerance: float = 0.005

    def __post_init__(self):
        for name in (
            "feed",
            "set_depth",
            "decel_distance",
            "reaction_lag",
            "hand_lag",
            "depth_lag",
            "variability_time",
            "stop_tolerance",
        ):
            positive_float(getattr(self, name), name)
        for name in (
            "feed_sensitivity",
            "depth_sensitivity",
            "speed_variability",
            "depth_variability",
            "position_noise",
        ):
            nonnegative_float(getattr(self, name), name)


def bumpy_stock(
    set_depth: float = 0.3,
    length: float = 20.0,
    width: float = 8.0,
    n_bumps: int = 3,
    bump_height=(0.04, 0.16),
    bump_width=(0.6, 1.6),
    seed: int = 0,
) -> Profile:
    """Stock of constant excess ``set_depth`` with ``n_bumps`` Gaussian burrs on top.

    Parameters
    ----------
    set_depth : float
        Excess of the flat stock over the desired surface (mm).
    length, width : float
        Workpiece size (mm).
    n_bumps : int
        Number of burrs, placed uniformly in ``[2, length − 2]`` mm.
    bump_height, bump_width : (float, float)
        Uniform ranges of each burr's height (mm) and standard deviation along y (mm).
    seed : int
        Seed of the burr draw.

    Returns
    -------
    Profile
        ``name="bumpy"``; ``params`` records every argument.
    """
    set_depth = positive_float(set_depth, "set_depth")
    length = positive_float(length, "length")
    width = positive_float(width, "width")
    rng = np.random.default_rng(seed)
    ys = np.linspace(0.0, length, int(round(length / 0.01)) + 1)
    h = np.full_like(ys, set_depth)
    for _ in range(int(n_bumps)):
        c = rng.uniform(2.0, max(2.0, length - 2.0))
        a = rng.uniform(*bump_height)
        s = rng.uniform(*bump_width)
        h += a * np.exp(-0.5 * ((ys - c) / s) ** 2)
    params = {
        "set_depth": set_depth,
        "length": length,
        "width": width,
        "n_bumps": int(n_bumps),
        "bump_height": list(bump_height),
        "bump_width": list(bump_width),
        "seed": seed,
    }
    return Profile("bumpy", float(h.max()), length, width, ys, h, params)


def _ou(rng: np.random.Generator, n: int, dt: float, sigma: float, corr_time: float):
    """Stationary Ornstein–Uhlenbeck samples (n,), exact discretisation."""
    a = math.exp(-dt / corr_time)
    kicks = rng.normal(0.0, sigma * math.sqrt(1.0 - a * a), n)
    # v_k = a v_{k-1} + kick_k from a stationary v_{-1}: a first-order recursive filter.
    v_init = rng.normal(0.0, sigma)
    out, _ = lfilter([1.0], [1.0, -a], kicks, zi=[a * v_init])
    return out


def _height_lookup(profile: Profile):
    """A scalar ``h(y)`` (mm) for the per-cycle loop: :meth:`Profile.height` without numpy."""
    ys, hs = profile.ys.tolist(), profile.heights.tolist()
    lo, hi, last = ys[0], ys[-1], len(ys) - 1

    def height(y: float) -> float:
        if y < lo or y > hi:
            return -math.inf
        i = min(bisect.bisect_right(ys, y) - 1, last - 1)
        w = (y - ys[i]) / (ys[i + 1] - ys[i])
        return hs[i] + (hs[i + 1] - hs[i]) * w

    return height


def _reference_force(plant: Plant, set_depth: float) -> float:
    """Fn (N) at depth ``set_depth`` on flat stock at the reference feed (the force expected)."""
    return plant.solve_force(set_depth, 0.0, 0.0, 0.0, plant.k_c)


def demonstrate(
    profile: Profile,
    start: float = 0.0,
    goal: float | None = None,
    expert: ExpertConfig | None = None,
    config: SimConfig | None = None,
    seed: int = 0,
    log_every: int = 5,
    name: str = "demo",
) -> Demonstration:
    """Simulate one expert pass over ``profile`` from ``start`` to ``goal`` (mm along y).

    Parameters
    ----------
    profile : Profile
        The workpiece (e.g. :func:`bumpy_stock`); its flat stock top is taken as
        ``expert.set_depth`` above the desired surface.
    start, goal : float
        Feed positions (mm); ``goal`` defaults to ``profile.length − 1``.
    expert : ExpertConfig, optional
        The expert's behaviour.
    config : SimConfig, optional
        The cell (force noise, stiffness, dt, ...).
    seed : int
        Seed of the expert's variability and of the sensor noise.
    log_every : int
        Record one control cycle in ``log_every``.
    name : str
        Demonstration name.

    Returns
    -------
    Demonstration
        t (s) from 0, p (mm), dc (mm), fn, ft (N, as sensed).
    """
    expert = expert or ExpertConfig()
    config = config or SimConfig()
    goal = profile.length - 1.0 if goal is None else float(goal)
    if not goal > start:
        raise InputError("goal", f"must be beyond start ({start} mm), got {goal}")
    rng = np.random.default_rng(seed)
    dt = config.dt
    plant = Plant(config, profile)
    f_ref = _reference_force(plant, expert.set_depth)
    nominal_time = (goal - start) / expert.feed
    n_max = int(math.ceil(4.0 * nominal_time / dt)) + 1
    eps_v = _ou(rng, n_max, dt, expert.speed_variability, expert.variability_time)
    eps_d = _ou(rng, n_max, dt, expert.depth_variability, expert.variability_time)
    sensor = ForceSensor(dt, config.sensor_lag, rng.normal(0.0, config.force_noise, (n_max, 2)))
    pos_noise = rng.normal(0.0, expert.position_noise, (n_max, 2))
    keep_r = math.exp(-dt / expert.reaction_lag)
    keep_h = math.exp(-dt / expert.hand_lag)
    keep_d = math.exp(-dt / expert.depth_lag)
    k_v, k_d = expert.feed_sensitivity, expert.depth_sensitivity
    top = expert.set_depth
    height_at = _height_lookup(profile)
    p, v, dc, dc_inner, felt = float(start), 0.0, 0.0, 0.0, 0.0
    rows = []
    for k in range(n_max):
        height = height_at(p)
        k_c = plant.cutting_stiffness(k * dt) * max(_MIN_SPEED_FRACTION, v / config.feed)
        fn = plant.solve_force(height, top - dc, 0.0, 0.0, k_c)
        fn_meas, ft_meas = sensor.read(k, fn, config.friction * fn)
        if k % log_every == 0:
            rows.append((k * dt, p + pos_noise[k, 0], dc + pos_noise[k, 1], fn_meas, ft_meas))
        remaining = goal - p
        if remaining <= expert.stop_tolerance:
            if k % log_every:
                rows.append((k * dt, p + pos_noise[k, 0], dc + pos_noise[k, 1], fn_meas, ft_meas))
            break
        felt = keep_r * felt + (1.0 - keep_r) * fn_meas
        excess = max(0.0, felt / f_ref - 1.0)
        plan = expert.feed * min(1.0, math.sqrt(remaining / expert.decel_distance))
        v_cmd = plan * (1.0 + eps_v[k]) / (1.0 + k_v * excess)
        d_cmd = expert.set_depth * (1.0 + eps_d[k]) * max(0.0, 1.0 - k_d * excess)
        v = keep_h * v + (1.0 - keep_h) * v_cmd
        # two lags in series: the depth starts at rest (a single lag would start the
        # plunge at full speed, which no hand and no second-order DMP can follow)
        dc_inner = keep_d * dc_inner + (1.0 - keep_d) * d_cmd
        dc = keep_d * dc + (1.0 - keep_d) * dc_inner
        p = min(goal, p + v * dt)
    else:
        raise InputError("expert", f"the pass did not reach the goal in {n_max * dt:.1f} s")
    t, ps, dcs, fns, fts = (np.array(c) for c in zip(*rows))
    meta = {
        "simulator": {
            "seed": seed,
            "start": start,
            "goal": goal,
            "profile": {"name": profile.name, **profile.params},
            "expert": asdict(expert),
            "config": config.to_dict(),
            "log_every": log_every,
            "reference_force": f_ref,
        }
    }
    return Demonstration(t, ps, dcs, fns, fts, name=name, meta=meta)


#: The committed sample set (``data/samples/demo-*``): name -> (profile seed, start, goal).
SAMPLE_SET: dict[str, tuple[int, float, float]] = {
    "demo-1": (101, 0.0, 19.0),
    "demo-2": (102, 0.5, 18.5),
    "demo-3": (103, 0.2, 19.2),
    "demo-4": (104, 0.0, 18.0),
}


def demonstration_set(
    n: int,
    seed: int = 0,
    expert: ExpertConfig | None = None,
    config: SimConfig | None = None,
    length: float = 20.0,
    log_every: int = 5,
) -> list[Demonstration]:
    """``n`` demonstrations on different bumpy stocks, starts and goals (deterministic).

    Parameters
    ----------
    n : int
        Number of demonstrations.
    seed : int
        Master seed; demonstration i uses profile seed ``seed·1000 + i`` and its own expert
        variability.
    expert, config
        As for :func:`demonstrate`.
    length : float
        Workpiece length (mm); goals lie in ``[length − 3, length − 1]``.
    log_every : int
        Record one cycle in ``log_every``.

    Returns
    -------
    list of Demonstration
        Named ``demo-<seed>-<i>``.
    """
    expert = expert or ExpertConfig()
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        start = float(rng.uniform(0.0, 0.8))
        goal = float(rng.uniform(length - 3.0, length - 1.0))
        profile = bumpy_stock(expert.set_depth, length, seed=seed * 1000 + i)
        demos.append(
            demonstrate(
                profile,
                start,
                goal,
                expert,
                config,
                seed=seed * 1000 + i,
                log_every=log_every,
                name=f"demo-{seed}-{i}",
            )
        )
    return demos


def execute_skill(
    policy,
    profile: Profile,
    expert: ExpertConfig | None = None,
    config: SimConfig | None = None,
    seed: int = 0,
    duration: float | None = None,
):
    """Run a skill policy through the plant in closed loop (the skill replaces the expert).

    Each cycle the plant's force at the skill's current reference (p, D_c) is sensed and
    passed to ``policy.step(t, fn, ft)``; the returned reference is where the tool is in
    the next cycle (an ideal position controller, as the haptic recording assumed).

    Parameters
    ----------
    policy : lfd_deburr.skills.SkillPolicy
        Reset and configured (start, goal, set depth, duration).
    profile : Profile
        Workpiece.
    expert : ExpertConfig, optional
        Only ``set_depth`` (the stock top) is used.
    config : SimConfig, optional
        The cell.
    seed : int
        Seed of the sensor noise.
    duration : float, optional
        Seconds to run; the policy's duration plus 20 % by default.

    Returns
    -------
    dict of ndarray
        ``t, p, dc, p_rate, dc_rate, fn, ft`` (s, mm, mm, mm/s, mm/s, N, N), one per cycle.
    """
    expert = expert or ExpertConfig()
    config = config or SimConfig()
    dt = config.dt
    plant = Plant(config, profile)
    duration = 1.2 * policy.duration if duration is None else positive_float(duration, "duration")
    n = int(round(duration / dt))
    rng = np.random.default_rng(seed)
    sensor = ForceSensor(dt, config.sensor_lag, rng.normal(0.0, config.force_noise, (n, 2)))
    out = {key: np.empty(n) for key in ("t", "p", "dc", "p_rate", "dc_rate", "fn", "ft")}
    p, dc = policy.position, policy.depth
    p_rate = dc_rate = 0.0
    top = expert.set_depth
    height_at = _height_lookup(profile)
    for k in range(n):
        t = (k + 1) * dt
        v = abs(p_rate)
        k_c = plant.cutting_stiffness(t) * max(_MIN_SPEED_FRACTION, v / config.feed)
        fn = plant.solve_force(height_at(p), top - dc, 0.0, 0.0, k_c)
        fn_meas, ft_meas = sensor.read(k, fn, config.friction * fn)
        ref = policy.step(t, fn_meas, ft_meas)
        p, dc, p_rate, dc_rate = ref.p, ref.dc, ref.p_rate, ref.dc_rate
        for key, value in (
            ("t", t),
            ("p", p),
            ("dc", dc),
            ("p_rate", p_rate),
            ("dc_rate", dc_rate),
            ("fn", fn_meas),
            ("ft", ft_meas),
        ):
            out[key][k] = value
    return out
