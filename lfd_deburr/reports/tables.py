"""The comparison table in the layout of the thesis's Tables 7.2–7.6.

Rows: MEAN, STD, RMS of the linear error (mm), of the angular error across the feed (deg)
— the thesis's six rows — and of the angle along the feed (deg); one column per labelled
process, in the order given; then, only when a baseline process is named, the % reduction
of every other column against it: 100·(|v_base| − |v|)/|v_base| (positive = better). The absolute values
matter because a MEAN error may be signed. Extra rows: extremes and percentiles of e,
flatness, Sa/Sq, counts; with tolerances, PASS/FAIL per tolerance and overall.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

#: (key, group label, statistic, unit) of the thesis rows, then of the extra rows.
THESIS_ROWS = (
    ("linear.mean", "Linear Error", "MEAN", "mm"),
    ("linear.std", "Linear Error", "STD", "mm"),
    ("linear.rms", "Linear Error", "RMS", "mm"),
    ("angular.mean", "Angular Error", "MEAN", "deg"),
    ("angular.std", "Angular Error", "STD", "deg"),
    ("angular.rms", "Angular Error", "RMS", "deg"),
)
ALONG_ROWS = (
    ("angular_along.mean", "Angular Error along feed", "MEAN", "deg"),
    ("angular_along.std", "Angular Error along feed", "STD", "deg"),
    ("angular_along.rms", "Angular Error along feed", "RMS", "deg"),
)
EXTRA_ROWS = (
    ("linear.max", "Linear Error", "max (signed)", "mm"),
    ("linear.min", "Linear Error", "min (signed)", "mm"),
    ("linear.p0_1", "Linear Error", "P0.1", "mm"),
    ("linear.p1", "Linear Error", "P1", "mm"),
    ("linear.p99", "Linear Error", "P99", "mm"),
    ("linear.p99_9", "Linear Error", "P99.9", "mm"),
    ("flatness.least_squares", "Flatness", "least squares", "mm"),
    ("flatness.minimum_zone", "Flatness", "minimum zone", "mm"),
    ("flatness.filtered", "Flatness", "filtered (minimum zone)", "mm"),
    ("sa", "Areal", "Sa", "mm"),
    ("sq", "Areal", "Sq", "mm"),
    ("n_points", "Points", "used", ""),
    ("n_lines", "Lines", "fitted", ""),
    ("n_columns", "Columns", "fitted", ""),
    ("material_removed.mean", "Material removed", "MEAN", "mm"),
    ("material_removed.std", "Material removed", "STD", "mm"),
    ("material_removed.rms", "Material removed", "RMS", "mm"),
    ("material_removed.max", "Material removed", "max (signed)", "mm"),
    ("material_removed.min", "Material removed", "min (signed)", "mm"),
    ("material_removed.p1", "Material removed", "P1", "mm"),
    ("material_removed.p99", "Material removed", "P99", "mm"),
)
#: Extra rows shown only when some scan has a value (a before/after comparison).
_OPTIONAL_GROUPS = ("Material removed",)


def reduction_percent(first: float | None, value: float | None) -> float | None:
    """100·(|first| − |value|)/|first|; None when undefined (first is 0 or missing)."""
    if first is None or value is None or not math.isfinite(first) or not math.isfinite(value):
        return None
    if first == 0.0:
        return None
    return 100.0 * (abs(first) - abs(value)) / abs(first)


def _lookup(metrics: dict, key: str):
    value = metrics
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return None if value is None else float(value)


@dataclass(frozen=True)
class TableRow:
    """One row: a metric over the processes, and reductions vs the baseline process."""

    key: str
    group: str
    statistic: str
    unit: str
    values: list
    reductions: list  # same length as values; None at the baseline and without one

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "group": self.group,
            "statistic": self.statistic,
            "unit": self.unit,
            "values": self.values,
            "reduction_pct": self.reductions,
        }


@dataclass(frozen=True)
class ToleranceRow:
    """One tolerance over the processes: its limit, the measured values and PASS/FAIL."""

    key: str
    description: str
    unit: str
    limit: float | None  # None for the overall row
    values: list
    passes: list

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "description": self.description,
            "unit": self.unit,
            "limit": self.limit,
            "values": self.values,
            "pass": self.passes,
        }


@dataclass(frozen=True)
class ComparisonTable:
    """Tables 7.2–7.6 for a set of labelled scans.

    Attributes
    ----------
    labels : list of str
        Column labels (processes).
    rows : list of TableRow
        The six thesis rows, then MEAN/STD/RMS of the angle along the feed.
    extra_rows : list of TableRow
        Extremes and percentiles of e, flatness, Sa, Sq, counts.
    tolerance_rows : list of ToleranceRow
        One per tolerance, then the overall result (empty without tolerances).
    """

    title: str
    labels: list
    rows: list
    extra_rows: list
    tolerance_rows: list = ()
    baseline: str | None = None

    def to_dict(self) -> dict:
        return {
            "title": self.title,
            "labels": self.labels,
            "baseline": self.baseline,
            "rows": [r.to_dict() for r in self.rows],
            "extra_rows": [r.to_dict() for r in self.extra_rows],
            "tolerance_rows": [r.to_dict() for r in self.tolerance_rows],
        }

    def to_csv(self) -> str:
        """CSV text: ``group,statistic,unit,<label>...`` and, with a baseline,
        ``reduction_<label>_vs_<baseline>_pct`` for every other label (the wide layout;
        :func:`lfd_deburr.reports.spc.long_csv` is the long one)."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        others = [i for i, label in enumerate(self.labels) if label != self.baseline]
        if self.baseline is None:
            others = []
        writer.writerow(
            ["group", "statistic", "unit", *self.labels]
            + [f"reduction_{self.labels[i]}_vs_{self.baseline}_pct" for i in others]
        )
        for row in (*self.rows, *self.extra_rows):
            writer.writerow(
                [row.group, row.statistic, row.unit]
                + ["" if v is None else repr(float(v)) for v in row.values]
                + ["" if row.reductions[i] is None else f"{row.reductions[i]:.6g}" for i in others]
            )
        for row in self.tolerance_rows:
            what = "overall" if row.limit is None else f"{row.key} <= {row.limit:g}"
            writer.writerow(
                ["Tolerance", what, row.unit] + ["PASS" if ok else "FAIL" for ok in row.passes]
            )
        return buf.getvalue()


def _make_row(spec, metrics_by_label: list[dict], base: int | None) -> TableRow:
    key, group, stat, unit = spec
    values = [_lookup(m, key) for m in metrics_by_label]
    reductions = [None] * len(values)
    if base is not None:
        reductions = [
            None if i == base else reduction_percent(values[base], v) for i, v in enumerate(values)
        ]
    return TableRow(key, group, stat, unit, values, reductions)


def _tolerance_rows(tolerances: list) -> list:
    if not tolerances or any(t is None for t in tolerances):
        return []
    from lfd_deburr.reports.analysis import TOLERANCES

    rows = []
    for key in tolerances[0]["checks"]:
        checks = [t["checks"][key] for t in tolerances]
        rows.append(
            ToleranceRow(
                key,
                TOLERANCES[key][0],
                checks[0]["unit"],
                checks[0]["limit"],
                [c["value"] for c in checks],
                [c["pass"] for c in checks],
            )
        )
    rows.append(
        ToleranceRow(
            "overall",
            "every tolerance met",
            "",
            None,
            [None] * len(tolerances),
            [t["pass"] for t in tolerances],
        )
    )
    return rows


def comparison_table(
    labels: list[str],
    metrics: list[dict],
    title: str = "",
    tolerances: list | None = None,
    baseline: str | None = None,
) -> ComparisonTable:
    """Build the comparison table.

    Parameters
    ----------
    labels : list of str, length P
        Process labels, in column order.
    metrics : list of dict, length P
        :meth:`FormError.to_dict` of each process's scan.
    title : str
        Profile name for the first column (e.g. "Straight 450 µm").
    tolerances : list of dict, optional
        :func:`~lfd_deburr.reports.analysis.check_tolerances` of each process's scan.
    baseline : str, optional
        The label the reductions are against; no reductions without one.

    Returns
    -------
    ComparisonTable

    Raises
    ------
    InputError
        ``baseline`` is not one of ``labels``.
    """
    base = None
    if baseline is not None:
        if baseline not in labels:
            from lfd_deburr.errors import InputError

            raise InputError("baseline", f"{baseline!r} is not the label of a scan in this report")
        base = list(labels).index(baseline)
    rows = [_make_row(s, metrics, base) for s in THESIS_ROWS + ALONG_ROWS]
    extra = [_make_row(s, metrics, base if s[3] != "" else None) for s in EXTRA_ROWS]
    extra = [
        r for r in extra if r.group not in _OPTIONAL_GROUPS or any(v is not None for v in r.values)
    ]
    return ComparisonTable(
        title=title,
        labels=list(labels),
        rows=rows,
        extra_rows=extra,
        tolerance_rows=_tolerance_rows(tolerances or []),
        baseline=baseline,
    )
