"""The experiment runner: one pass of a profile under a policy → force log and scan.

Timing of one control cycle k (t_k = k·dt, tool at y_k = −lead_in + feed·t_k):

1. the correction the policy returned in cycle k−1 (zero in cycle 0) is applied;
2. the plant solves force and deflection and cuts (:class:`~lfd_deburr.sim.plant.Plant`);
3. the sensor measures the force; the log row k records t_k, y_k, the measured forces and
   the correction *in force during* cycle k (the one that produced this force);
4. the policy steps on the measurement; its output takes effect in cycle k+1.

The policy is any :class:`lfd_deburr.control.Policy` — the same objects the service runs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfd_deburr.control.base import Measurement, NullPolicy, Policy
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.plant import ForceSensor, Plant, SimulationError, machined_height
from lfd_deburr.sim.profiles import Profile
from lfd_deburr.sim.scanner import Scan, scan_surface

__all__ = ["ForceLog", "PassResult", "run_pass", "FORCE_COLUMNS", "TRUTH_COLUMNS"]

#: Columns of a deflection dataset's ``forces.csv`` (docs/design.md §7: it starts with t,y,fn,ft).
FORCE_COLUMNS = ("t", "y", "fn", "ft", "dz", "dv", "dx")
#: The simulator's ground truth, logged beside the measurement (for tests and plots).
TRUTH_COLUMNS = ("fn_true", "ft_true", "deflection", "deviation", "line_offset", "line_slope")


@dataclass(frozen=True)
class ForceLog:
    """Per-cycle record of a pass; every attribute is an array of shape (n_cycles,).

    Attributes
    ----------
    t : time since the start of the pass (s)
    y : tool position along the feed (mm); < 0 during the lead-in
    fn, ft : measured normal and tangential force (N), with the sensor's lag and noise
    dz, dv, dx : correction in force during the cycle (mm, deg, mm)
    flags : the correction's :class:`~lfd_deburr.control.Flag` bits (int)
    fn_true, ft_true : true forces (N)
    deflection : true normal deflection δ (mm, along +z)
    deviation : true angular deviation θ (deg)
    line_offset, line_slope : the tool line z = offset + slope·x of the cycle (mm, mm/mm)
    """

    t: np.ndarray
    y: np.ndarray
    fn: np.ndarray
    ft: np.ndarray
    dz: np.ndarray
    dv: np.ndarray
    dx: np.ndarray
    flags: np.ndarray
    fn_true: np.ndarray
    ft_true: np.ndarray
    deflection: np.ndarray
    deviation: np.ndarray
    line_offset: np.ndarray
    line_slope: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)

    def table(self, columns=FORCE_COLUMNS, every: int = 1) -> np.ndarray:
        """The named columns as an array, shape (ceil(n / every), len(columns))."""
        return np.column_stack([getattr(self, c)[::every] for c in columns])

    def to_csv(self, path: str | os.PathLike, every: int = 1, truth: bool = False) -> Path:
        """Write ``forces.csv``: header ``t,y,fn,ft,dz,dv,dx`` (+ truth columns if asked).

        Parameters
        ----------
        path : path-like
            Destination file.
        every : int
            Keep one cycle in ``every`` (>= 1), to keep sample files small.
        truth : bool
            Append :data:`TRUTH_COLUMNS` (a real cell cannot log them).
        """
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            from lfd_deburr.errors import InputError

            raise InputError("every", f"must be an integer >= 1, got {every!r}")
        columns = FORCE_COLUMNS + (TRUTH_COLUMNS if truth else ())
        # 7 significant digits: well below the sensor noise and the scanner's resolution
        np.savetxt(
            path,
            self.table(columns, every),
            delimiter=",",
            header=",".join(columns),
            comments="",
            fmt="%.7g",
        )
        return Path(path)


@dataclass(frozen=True)
class PassResult:
    """Everything one pass produced.

    Attributes
    ----------
    profile : Profile
    config : SimConfig
    seed : int
    policy_name : str
    log : ForceLog
    scan : Scan or None
        The machined surface, if scanned.
    pre_scan : Scan or None
        The surface before machining, if scanned.
    """

    profile: Profile
    config: SimConfig
    seed: int
    policy_name: str
    log: ForceLog
    scan: Scan | None = None
    pre_scan: Scan | None = field(default=None, repr=False)

    def machined_height(self, x, y) -> np.ndarray:
        """Noise-free machined surface z (mm) at ``(x, y)`` (mm); see :func:`machined_height`."""
        return machined_height(
            x, y, self.profile, self.log.y, self.log.line_offset, self.log.line_slope
        )

    def on_material(self) -> np.ndarray:
        """Boolean mask (n_cycles,) of the cycles with the tool over the workpiece."""
        return (self.log.y >= 0.0) & (self.log.y <= self.profile.length)


def run_pass(
    profile: Profile,
    policy: Policy | None = None,
    config: SimConfig | None = None,
    seed: int = 0,
    scan: bool = True,
    pre_scan: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> PassResult:
    """Machine ``profile`` once under ``policy`` and (optionally) scan the result.

    Parameters
    ----------
    profile : Profile
        The workpiece (:mod:`lfd_deburr.sim.profiles`).
    policy : Policy, optional
        The control law (default: :class:`NullPolicy`, the standard process). It is reset
        first.
    config : SimConfig, optional
        Cell and process parameters (default: ``SimConfig()``).
    seed : int
        Seed of the force noise and the scanner's roughness/noise: the same seed gives the
        same pass, bit for bit.
    scan, pre_scan : bool
        Scan the surface after (default) and before machining.
    progress : callable, optional
        ``progress(done, total)`` in cycles, called every 1000 cycles and at the end.

    Returns
    -------
    PassResult

    Raises
    ------
    InputError
        ``dt`` not shorter than the pass.
    SimulationError
        The policy returned a non-finite correction.
    """
    config = SimConfig() if config is None else config
    policy = NullPolicy(config.dt) if policy is None else policy
    n = config.n_cycles(profile.length)
    seeds = np.random.SeedSequence(seed).spawn(3)
    sensor_rng, scan_rng, pre_scan_rng = (np.random.default_rng(s) for s in seeds)
    noise = (
        sensor_rng.normal(0.0, config.force_noise, size=(n, 2))
        if config.force_noise
        else np.zeros((n, 2))
    )

    plant = Plant(config, profile)
    sensor = ForceSensor(config.dt, config.sensor_lag, noise)
    t_all = np.arange(n) * config.dt
    y_all = -config.lead_in + config.feed * t_all
    heights = profile.height(y_all).tolist()
    policy.reset()

    out = {
        name: [0.0] * n
        for name in (
            "fn",
            "ft",
            "dz",
            "dv",
            "dx",
            "fn_true",
            "ft_true",
            "deflection",
            "deviation",
            "line_offset",
            "line_slope",
        )
    }
    flags = [0] * n
    fn_log, ft_log, dz_log, dv_log, dx_log = (out[c] for c in ("fn", "ft", "dz", "dv", "dx"))
    fnt_log, ftt_log, dl_log, dev_log, off_log, slp_log = (
        out[c]
        for c in ("fn_true", "ft_true", "deflection", "deviation", "line_offset", "line_slope")
    )
    times = t_all.tolist()
    cycle, read, step = plant.cycle, sensor.read, policy.step
    # a policy that takes the path coordinate (a feedforward u(y), docs/design.md §10) is
    # told the y of each measurement, as a controller sending ``y`` would
    step_at = getattr(policy, "step_at", None)
    ys = y_all.tolist()
    isfinite = math.isfinite
    dz = dv = dx = 0.0
    flag = 0
    for k in range(n):
        t = times[k]
        st = cycle(t, heights[k], dz, dv, dx, ys[k])
        fn, ft = read(k, st.fn, st.ft)
        fn_log[k] = fn
        ft_log[k] = ft
        dz_log[k] = dz
        dv_log[k] = dv
        dx_log[k] = dx
        flags[k] = flag
        fnt_log[k] = st.fn
        ftt_log[k] = st.ft
        dl_log[k] = st.deflection
        dev_log[k] = st.deviation
        off_log[k] = st.line_offset
        slp_log[k] = st.line_slope
        c = (
            step(Measurement(t, fn, ft))
            if step_at is None
            else step_at(Measurement(t, fn, ft), ys[k])
        )
        dz, dv, dx, flag = c
        if not (isfinite(dz) and isfinite(dv) and isfinite(dx)):
            raise SimulationError(
                f"policy {policy.name!r} returned a non-finite correction "
                f"({dz}, {dv}, {dx}) at t = {t:g} s"
            )
        if progress is not None and (k + 1) % 1000 == 0:
            progress(k + 1, n)
    if progress is not None:
        progress(n, n)

    arrays = {name: np.asarray(values, dtype=float) for name, values in out.items()}
    log = ForceLog(t=t_all, y=y_all, flags=np.asarray(flags, dtype=np.int64), **arrays)
    result = PassResult(profile, config, seed, policy.name, log)
    post = pre = None
    if scan:
        post = _scan(result.machined_height, profile, config, scan_rng)
    if pre_scan:
        pre = _scan(profile.surface, profile, config, pre_scan_rng)
    return PassResult(profile, config, seed, policy.name, log, post, pre)


def _scan(surface, profile: Profile, config: SimConfig, rng: np.random.Generator) -> Scan:
    return scan_surface(
        surface,
        profile.length,
        profile.width,
        config.scan_line_spacing,
        config.scan_point_spacing,
        config.roughness,
        config.scanner_noise,
        rng,
    )
