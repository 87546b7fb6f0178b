"""The comparison table in the layout of the thesis's Tables 7.2–7.6.

Rows: MEAN, STD, RMS of the linear error (mm) and of the angular error (deg); one column
per labelled process, in the order given; then, for every column after the first, the
% reduction against the first: 100·(|v_first| − |v|)/|v_first| (positive = better). The
absolute values matter because a MEAN error may be signed.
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
EXTRA_ROWS = (
    ("flatness.least_squares", "Flatness", "least squares", "mm"),
    ("flatness.minimum_zone", "Flatness", "minimum zone", "mm"),
    ("sa", "Areal", "Sa", "mm"),
    ("sq", "Areal", "Sq", "mm"),
    ("n_points", "Points", "used", ""),
    ("n_lines", "Lines", "fitted", ""),
)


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
    """One row: a metric over the processes, and reductions vs the first process."""

    key: str
    group: str
    statistic: str
    unit: str
    values: list
    reductions: list  # same length as values; reductions[0] is None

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
class ComparisonTable:
    """Tables 7.2–7.6 for a set of labelled scans.

    Attributes
    ----------
    labels : list of str
        Column labels (processes), first = baseline of the reductions.
    rows : list of TableRow
        The six thesis rows.
    extra_rows : list of TableRow
        Flatness, Sa, Sq, counts.
    """

    title: str
    labels: list
    rows: list
    extra_rows: list

    def to_dict(self) -> dict:
        return {
            "title": self.title,
            "labels": self.labels,
            "rows": [r.to_dict() for r in self.rows],
            "extra_rows": [r.to_dict() for r in self.extra_rows],
        }

    def to_csv(self) -> str:
        """CSV text: ``group,statistic,unit,<label>...,reduction_vs_<first>_<label>_pct...``."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        first = self.labels[0]
        writer.writerow(
            ["group", "statistic", "unit", *self.labels]
            + [f"reduction_{label}_vs_{first}_pct" for label in self.labels[1:]]
        )
        for row in (*self.rows, *self.extra_rows):
            writer.writerow(
                [row.group, row.statistic, row.unit]
                + ["" if v is None else repr(float(v)) for v in row.values]
                + ["" if r is None else f"{r:.6g}" for r in row.reductions[1:]]
            )
        return buf.getvalue()


def _make_row(spec, metrics_by_label: list[dict], with_reduction: bool) -> TableRow:
    key, group, stat, unit = spec
    values = [_lookup(m, key) for m in metrics_by_label]
    if with_reduction:
        reductions = [None] + [reduction_percent(values[0], v) for v in values[1:]]
    else:
        reductions = [None] * len(values)
    return TableRow(key, group, stat, unit, values, reductions)


def comparison_table(labels: list[str], metrics: list[dict], title: str = "") -> ComparisonTable:
    """Build the comparison table.

    Parameters
    ----------
    labels : list of str, length P
        Process labels, in column order.
    metrics : list of dict, length P
        :meth:`FormError.to_dict` of each process's scan.
    title : str
        Profile name for the first column (e.g. "Straight 450 µm").

    Returns
    -------
    ComparisonTable
    """
    rows = [_make_row(s, metrics, True) for s in THESIS_ROWS]
    extra = [_make_row(s, metrics, s[3] != "") for s in EXTRA_ROWS]
    return ComparisonTable(title=title, labels=list(labels), rows=rows, extra_rows=extra)
