"""Batch form-error reports (docs/design.md §2.3): the thesis's Tables 7.2–7.6, plots, JSON/CSV.

Typical use (process pools spawn workers: call it under ``if __name__ == "__main__":``
in a script)::

    from lfd_deburr.reports import AnalysisConfig, build_report
    build_report([("SGP", "sgp.ply"), ("DMP-L", "dmpl.ply")], "out/report",
                 AnalysisConfig(reference={"type": "plane", "z": 0.0}), workers=2)

Names are imported on first use, so a worker process that only needs
:mod:`lfd_deburr.reports.analysis` does not pay for matplotlib.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "AnalysisConfig": "lfd_deburr.reports.analysis",
    "ScanSummary": "lfd_deburr.reports.analysis",
    "analyse_scan": "lfd_deburr.reports.analysis",
    "analyse_points": "lfd_deburr.reports.analysis",
    "TOLERANCES": "lfd_deburr.reports.analysis",
    "validate_reference_spec": "lfd_deburr.reports.analysis",
    "REPORT_FORMAT": "lfd_deburr.reports.batch",
    "Report": "lfd_deburr.reports.batch",
    "build_report": "lfd_deburr.reports.batch",
    "write_report": "lfd_deburr.reports.batch",
    "ReportScales": "lfd_deburr.reports.batch",
    "report_scales": "lfd_deburr.reports.batch",
    "ScanPlots": "lfd_deburr.reports.batch",
    "render_scan_plots": "lfd_deburr.reports.batch",
    "plots_to_bytes": "lfd_deburr.reports.batch",
    "plots_from_bytes": "lfd_deburr.reports.batch",
    "ReportOverlays": "lfd_deburr.reports.batch",
    "render_overlays": "lfd_deburr.reports.batch",
    "figures_to_bytes": "lfd_deburr.reports.batch",
    "figures_from_bytes": "lfd_deburr.reports.batch",
    "summary_to_bytes": "lfd_deburr.reports.analysis",
    "summary_from_bytes": "lfd_deburr.reports.analysis",
    "default_label": "lfd_deburr.reports.batch",
    "ComparisonTable": "lfd_deburr.reports.tables",
    "comparison_table": "lfd_deburr.reports.tables",
    "reduction_percent": "lfd_deburr.reports.tables",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'lfd_deburr.reports' has no attribute {name!r}")


def __dir__():
    return __all__
