"""A batch of scans as a quality engineer reads it: one value per scan and metric, the pass
count, batch statistics with process capability, individual-value and moving-range
(I-MR) control limits, and the long ("tidy") CSV an SPC tool reads.

Everything here works on the report document (``report.json``: its ``scans`` with their
``metrics`` and ``tolerance``), so the service can answer ``?layout=long`` from a stored
report without analysing a scan again.

Conventions (docs/design.md §4.7):

- σ is the sample standard deviation (n − 1) of the scans' values.
- Cp, Cpk use the within-batch σ̂ = MR̄ / d2 of the individuals (d2 = 1.128, AIAG SPC
  manual), as the I-MR chart does; Pp, Ppk use σ. A tolerance on a signed mean
  (``mean``, ``angle_across``, ``angle_along``: |MEAN| ≤ T) is two-sided on the signed
  value, LSL = −T, USL = +T; ``max_abs`` and ``flatness`` are one-sided (USL = T; Cp and
  Pp undefined, Cpk = (USL − mean) / 3σ̂).
- I chart: centre x̄, limits x̄ ± 2.66·MR̄; MR chart: centre MR̄, limits 0 and 3.267·MR̄
  (E2 = 3/d2, D4 = 3.267 for moving ranges of two).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

#: d2 of moving ranges of two (σ̂ = MR̄ / d2).
D2 = 1.128
#: D4 of moving ranges of two (upper limit of the MR chart = D4 · MR̄).
D4 = 3.267
#: Control charts are drawn from this many scans on.
MIN_CHART_SCANS = 8


@dataclass(frozen=True)
class BatchMetric:
    """One metric of the batch view.

    Attributes
    ----------
    key : str
        Name in the long CSV and the statistics (e.g. ``"linear.mean"``).
    name : str
        What it is, for a reader.
    unit : str
        ``"mm"`` or ``"deg"``.
    tolerance : str or None
        The tolerance (a key of :data:`~lfd_deburr.reports.analysis.TOLERANCES`) that
        limits it.
    two_sided : bool
        The tolerance limits |value| (LSL = −T, USL = +T), not value (USL = T).
    """

    key: str
    name: str
    unit: str
    tolerance: str | None = None
    two_sided: bool = False


#: The metrics of the batch table, statistics and long CSV, in order. Larger |value| is
#: worse for every one of them.
BATCH_METRICS = (
    BatchMetric("linear.mean", "MEAN of e", "mm", "mean", True),
    BatchMetric("linear.std", "STD of e", "mm"),
    BatchMetric("linear.rms", "RMS of e", "mm"),
    BatchMetric("max_abs", "largest |e|", "mm", "max_abs"),
    BatchMetric("angular.mean", "MEAN angle across the feed", "deg", "angle_across", True),
    BatchMetric("angular.std", "STD angle across the feed", "deg"),
    BatchMetric("angular_along.mean", "MEAN angle along the feed", "deg", "angle_along", True),
    BatchMetric("flatness", "flatness (the report's flatness method)", "mm", "flatness"),
    BatchMetric("sq", "Sq", "mm"),
)


def metric_value(metrics: dict, key: str) -> float | None:
    """The value of batch metric ``key`` in one scan's ``metrics`` (mm, deg); None when
    it could not be measured."""
    if key == "max_abs":
        lin = metrics["linear"]
        return max(abs(lin["max"]), abs(lin["min"]))
    if key == "flatness":
        f = metrics["flatness"]
        value = f.get(f.get("method", "minimum_zone"))
        return None if value is None else float(value)
    value = metrics
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return None if value is None else float(value)


def control_limits(values) -> dict | None:
    """I-MR control limits of individual values in production order.

    Parameters
    ----------
    values : array_like, shape (n,)
        Finite values, n ≥ 2.

    Returns
    -------
    dict or None
        ``centre``, ``ucl``, ``lcl`` of the I chart; ``mr`` (n − 1 moving ranges),
        ``mr_bar``, ``mr_ucl`` (``mr_lcl`` is 0); ``out_of_control``: 0-based indices of
        the values outside the I limits. None for fewer than 2 values.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2:
        return None
    mr = np.abs(np.diff(x))
    mr_bar = float(mr.mean())
    centre = float(x.mean())
    half = 3.0 * mr_bar / D2
    ucl, lcl = centre + half, centre - half
    return {
        "centre": centre,
        "ucl": ucl,
        "lcl": lcl,
        "mr": mr.tolist(),
        "mr_bar": mr_bar,
        "mr_ucl": D4 * mr_bar,
        "mr_lcl": 0.0,
        "out_of_control": np.flatnonzero((x > ucl) | (x < lcl)).tolist(),
    }


def _ratio(num: float, den: float | None) -> float | None:
    """num / den, None where it is undefined (no spread) or beyond a float."""
    if den is None or not den > 0 or not math.isfinite(num):
        return None
    q = num / den
    return q if math.isfinite(q) else None


def capability(values, limit: float, two_sided: bool) -> dict:
    """Cp, Cpk (σ̂ = MR̄/d2) and Pp, Ppk (sample σ) of ``values`` against a tolerance.

    Parameters
    ----------
    values : array_like, shape (n,)
        Finite values in production order.
    limit : float
        The tolerance T (> 0): LSL = −T, USL = T when ``two_sided``, else USL = T.
    two_sided : bool

    Returns
    -------
    dict
        ``lsl`` (None one-sided), ``usl``, ``sigma_within``, ``cp``, ``cpk``, ``pp``,
        ``ppk``; a value is None where it is undefined (one-sided Cp/Pp, fewer than 2
        values, zero spread).
    """
    x = np.asarray(values, dtype=np.float64)
    usl = float(limit)
    lsl = -usl if two_sided else None
    out = {"lsl": lsl, "usl": usl, "sigma_within": None}
    out.update(cp=None, cpk=None, pp=None, ppk=None)
    if x.size < 2:
        return out
    mean = float(x.mean())
    s_within = float(np.abs(np.diff(x)).mean()) / D2
    s_total = float(x.std(ddof=1))
    out["sigma_within"] = s_within
    for sig, p, pk in ((s_within, "cp", "cpk"), (s_total, "pp", "ppk")):
        upper = _ratio(usl - mean, 3.0 * sig)
        if two_sided:
            out[p] = _ratio(usl - lsl, 6.0 * sig)
            lower = _ratio(mean - lsl, 3.0 * sig)
            out[pk] = None if upper is None or lower is None else min(upper, lower)
        else:
            out[pk] = upper
    return out


def _tolerance_of(scan: dict, metric: BatchMetric):
    """(limit, pass) of ``metric`` in one scan, or (None, None) when nothing limits it."""
    tol = scan.get("tolerance")
    if metric.tolerance is None or not tol or metric.tolerance not in tol["checks"]:
        return None, None
    check = tol["checks"][metric.tolerance]
    return check["limit"], bool(check["pass"])


def batch_statistics(scans: list[dict]) -> list[dict]:
    """Batch statistics of every :data:`BATCH_METRICS` metric over the report's scans.

    Parameters
    ----------
    scans : list of dict
        The report document's ``scans`` (label, metrics, tolerance), in report order.

    Returns
    -------
    list of dict
        One per metric: ``metric``, ``name``, ``unit``, ``n`` (scans with a value),
        ``mean``, ``sigma`` (n − 1; None for n < 2), ``min``, ``min_label``, ``max``,
        ``max_label``, ``worst_label``, ``worst`` (largest |value|); with a tolerance also
        ``tolerance``, ``n_pass``, ``n_fail`` and :func:`capability`'s keys; and
        ``chart`` (:func:`control_limits`) from :data:`MIN_CHART_SCANS` values on.
    """
    out = []
    for m in BATCH_METRICS:
        pairs = [(s["label"], metric_value(s["metrics"], m.key)) for s in scans]
        have = [(lab, v) for lab, v in pairs if v is not None and math.isfinite(v)]
        row: dict = {"metric": m.key, "name": m.name, "unit": m.unit, "n": len(have)}
        if have:
            labels, vals = zip(*have)
            x = np.asarray(vals)
            i_min, i_max, i_worst = int(x.argmin()), int(x.argmax()), int(np.abs(x).argmax())
            row.update(
                mean=float(x.mean()),
                sigma=float(x.std(ddof=1)) if x.size > 1 else None,
                min=float(x[i_min]),
                min_label=labels[i_min],
                max=float(x[i_max]),
                max_label=labels[i_max],
                worst=float(x[i_worst]),
                worst_label=labels[i_worst],
            )
        limits = [_tolerance_of(s, m) for s in scans]
        if limits and limits[0][0] is not None:
            passes = [ok for _, ok in limits]
            row.update(tolerance=limits[0][0], n_pass=sum(passes), n_fail=len(passes) - sum(passes))
            row.update(capability([v for _, v in have], limits[0][0], m.two_sided))
        row["chart"] = (
            control_limits([v for _, v in have]) if len(have) >= MIN_CHART_SCANS else None
        )
        out.append(row)
    return out


def batch_summary(scans: list[dict], statistics: list[dict]) -> dict:
    """The summary line of a batch: how many scans pass, and the worst scan per metric.

    Returns
    -------
    dict
        ``n_scans``; with tolerances ``n_pass``, ``n_fail``, ``failing`` (labels), else
        those None; ``worst``: ``{metric: {"label", "value", "unit"}}`` for every metric
        with a tolerance (every metric without tolerances); ``text``, e.g.
        ``"16/20 pass"`` or ``"20 scans, no tolerances given"``.
    """
    n = len(scans)
    toleranced = [s for s in scans if s.get("tolerance") is not None]
    checked = bool(toleranced) and len(toleranced) == n
    n_pass = sum(bool(s["tolerance"]["pass"]) for s in scans) if checked else None
    failing = [s["label"] for s in scans if checked and not s["tolerance"]["pass"]]
    chosen = [r for r in statistics if "tolerance" in r] if checked else list(statistics)
    worst = {
        r["metric"]: {"label": r["worst_label"], "value": r["worst"], "unit": r["unit"]}
        for r in chosen
        if r["n"]
    }
    text = f"{n_pass}/{n} pass" if checked else f"{n} scan(s), no tolerances given"
    return {
        "n_scans": n,
        "n_pass": n_pass,
        "n_fail": None if n_pass is None else n - n_pass,
        "failing": failing,
        "worst": worst,
        "text": text,
    }


#: Columns of the long CSV, in order.
LONG_COLUMNS = ("scan", "label", "dataset_id", "metric", "value", "unit", "tolerance", "pass")


def long_rows(document: dict) -> list[dict]:
    """One row per scan × metric of a report document (the long, "tidy" layout).

    ``scan`` is the scan's 1-based position in the report, ``dataset_id`` its dataset
    (empty for a file), ``value`` in ``unit`` (empty when not measurable), ``tolerance``
    the limit T (empty without one) and ``pass`` ``PASS``/``FAIL`` (empty without one): a
    two-sided metric passes when |value| ≤ T, the others when value ≤ T. With tolerances,
    each scan ends with a row ``metric = "overall"``: every tolerance met.
    """
    rows = []
    for i, s in enumerate(document["scans"]):
        base = {"scan": i + 1, "label": s["label"], "dataset_id": s.get("dataset_id") or ""}
        for m in BATCH_METRICS:
            value = metric_value(s["metrics"], m.key)
            limit, ok = _tolerance_of(s, m)
            rows.append(
                base
                | {
                    "metric": m.key,
                    "value": "" if value is None else repr(float(value)),
                    "unit": m.unit,
                    "tolerance": "" if limit is None else repr(float(limit)),
                    "pass": "" if ok is None else ("PASS" if ok else "FAIL"),
                }
            )
        if s.get("tolerance") is not None:
            rows.append(
                base
                | {
                    "metric": "overall",
                    "value": "",
                    "unit": "",
                    "tolerance": "",
                    "pass": "PASS" if s["tolerance"]["pass"] else "FAIL",
                }
            )
    return rows


def long_csv(document: dict) -> str:
    """:func:`long_rows` as CSV text with the header :data:`LONG_COLUMNS`."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=LONG_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(long_rows(document))
    return buf.getvalue()
