"""The thesis's published figures, for placing ours beside them.

Citations [1]–[5] are the numbered references of docs/design.md (References).

Source: the thesis [1] — Tables 7.1–7.6 (form error of the
standard process SGP and of DMP-L / DMP-AL on the profiles of Fig. 6.5; linear error in mm,
angular error in deg; population STD, eq. 7.1; RMS, eq. 7.2) and Tables 7.7–7.8 (Donder's
PID and ADRC force control on his cell, 7.5 N and 10 N references: RMS of form and the
surface angle over eight lines). Keys follow :data:`lfd_deburr.reports.tables.THESIS_ROWS`.

The thesis's cell is not ours: these are magnitudes to compare with, not targets to equal.
"""

from __future__ import annotations

__all__ = ["THESIS_TABLES", "THESIS_BASELINES", "ALMOST_FLAT", "thesis_figures"]


def _stats(lm, ls, lr, am, as_, ar):
    return {
        "linear": {"mean": lm, "std": ls, "rms": lr},
        "angular": {"mean": am, "std": as_, "rms": ar},
    }


#: Table 7.1: the best surface the thesis's setup achieves (many passes), the noise floor.
ALMOST_FLAT = _stats(0.0, 0.0096, 0.0096, 0.0, 0.0172, 0.0172)

#: Tables 7.2–7.6, by profile name (as the demo labels them) and process.
THESIS_TABLES: dict[str, dict[str, dict]] = {
    "straight-450": {  # Table 7.2
        "SGP": _stats(0.0701, 0.0231, 0.0738, 0.2005, 0.1089, 0.2292),
        "DMP-L": _stats(0.0091, 0.0122, 0.0152, 0.2120, 0.1375, 0.2521),
        "DMP-AL": _stats(0.0043, 0.0117, 0.0125, 0.0344, 0.0516, 0.0630),
    },
    "ramped-450": {  # Table 7.3
        "SGP": _stats(0.0256, 0.0180, 0.0313, 0.1516, 0.0802, 0.1675),
        "DMP-L": _stats(0.0037, 0.0117, 0.0123, 0.1776, 0.0974, 0.2005),
        "DMP-AL": _stats(0.0015, 0.0137, 0.0138, 0.0573, 0.0516, 0.0745),
    },
    "straight-300": {  # Table 7.4
        "SGP": _stats(0.0139, 0.0116, 0.0181, 0.2349, 0.1203, 0.2636),
        "DMP-L": _stats(0.0047, 0.0122, 0.0131, 0.0516, 0.0688, 0.0859),
    },
    "trapezoidal-450": {  # Table 7.5
        "SGP": _stats(0.0319, 0.0207, 0.0380, 0.0458, 0.0401, 0.0630),
        "DMP-L": _stats(0.0123, 0.0099, 0.0158, 0.0573, 0.0539, 0.0802),
    },
    "sinusoidal-400": {  # Table 7.6
        "DMP-L": _stats(0.0136, 0.0133, 0.0190, 0.1057, 0.1363, 0.0859),
        "DMP-AL": _stats(0.0033, 0.0088, 0.0094, 0.0516, 0.0458, 0.0688),
    },
}

#: Tables 7.7–7.8 (Donder's cell, not profile-specific): RMS of form (mm) and the surface
#: angle over eight lines, mean and STD (deg).
THESIS_BASELINES: dict[str, dict] = {
    "PID": {
        "linear": {"rms": 0.042},
        "angular": {"mean": -0.119, "std": 0.035},
        "note": "PID, Fn = 7.5 N (Tables 7.7-7.8)",
    },
    "ADRC": {
        "linear": {"rms": 0.065},
        "angular": {"mean": -0.131, "std": 0.031},
        "note": "ADRC, Fn = 7.5 N (Tables 7.7-7.8)",
    },
}


def thesis_figures(profile: str, process: str) -> dict | None:
    """The thesis's statistics for a profile (e.g. ``"straight-450"``) and process label
    (``"SGP"``, ``"DMP-L"``, ``"DMP-AL"``, ``"PID"``, ``"ADRC"``); None when it has none."""
    if process in THESIS_BASELINES:
        return THESIS_BASELINES[process]
    return THESIS_TABLES.get(profile, {}).get(process)
