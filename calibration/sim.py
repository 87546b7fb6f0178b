"""A calibration profile applied to the simulated cell, so a demo uses one set of numbers.

The simulator (``lfd_deburr.sim``) knows nothing of calibration files (the library does not
depend on ``calibration``); this module maps a profile onto a :class:`SimConfig`.
"""

from __future__ import annotations

from calibration.profile import CalibrationProfile
from lfd_deburr.sim.config import SimConfig

__all__ = ["sim_config_from_profile"]


def sim_config_from_profile(
    profile: CalibrationProfile, base: SimConfig | None = None
) -> SimConfig:
    """The simulated cell with the profile's geometry.

    Parameters
    ----------
    profile : CalibrationProfile
        Tool-tip offset (d_x, d_z, mm) and scan line spacing (mm) are taken from it.
    base : SimConfig, optional
        Every other parameter (plant, noise, feed, dt); the defaults when omitted.

    Returns
    -------
    SimConfig
    """
    return (base or SimConfig()).replace(
        tool_offset_x=profile.d_x,
        tool_offset_z=profile.d_z,
        scan_line_spacing=profile.scanner.line_spacing,
    )
