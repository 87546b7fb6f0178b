"""Batch form-error reports: many scans in, report.json / report.csv (wide: one column per
scan) / report-long.csv (one row per scan × metric, :mod:`lfd_deburr.reports.spc`) /
report.html out, and one per-point deviation PLY per scan (scalar field ``deviation``, mm).

Scans are analysed in a process pool (``workers`` > 1) or in-process. The report is written
into a temporary directory next to ``out`` and renamed into place at the end, so a failed
run never leaves a partial report under the real name.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from lfd_deburr import __version__
from lfd_deburr._validation import positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.reports.analysis import (
    AnalysisConfig,
    ScanSummary,
    analyse_scan_safely,
    display_name,
)
from lfd_deburr.reports.html import render_html
from lfd_deburr.reports.plots import (
    control_chart_svg,
    deviation_scale,
    height_map_png,
    histogram_png,
    profiles_png,
)
from lfd_deburr.reports.spc import batch_statistics, batch_summary, long_csv, metric_value
from lfd_deburr.reports.tables import ComparisonTable, comparison_table

REPORT_FORMAT = "lfd-deburr/report@1"
_LABEL_OK = re.compile(r"^[^\x00-\x1f\x7f]{1,64}$")
_SOURCE_OK = re.compile(r"^[^\x00-\x1f\x7f]{1,300}$")
_SLUG_BAD = re.compile(r"[^A-Za-z0-9._-]+")


def deviation_file_name(index: int, label: str) -> str:
    """``deviation-<n>-<label>.ply``: a safe file name for scan ``index`` (0-based)."""
    slug = _SLUG_BAD.sub("_", label).strip("._") or "scan"
    return f"deviation-{index + 1:02d}-{slug[:40]}.ply"


def default_label(path: Path) -> str:
    """A label from a scan path: the file's stem, or its folder's name for ``…/name/scan.*``."""
    return path.parent.name if path.stem == "scan" and path.parent.name else path.stem


def check_scans(scans) -> list[tuple[str, Path, str]]:
    """Validate (label, path[, source]) entries: unique printable labels, existing files.

    Parameters
    ----------
    scans : iterable of (str, path-like) or (str, path-like, str)
        ``source`` names the scan for a reader (e.g. ``"dataset 'run-3' (ds_12ab)"``);
        the file's own name by default, never its directory.

    Returns
    -------
    list of (label, Path, source)
    """
    out, seen = [], set()
    for entry in scans:
        if not isinstance(entry, (tuple, list)) or len(entry) not in (2, 3):
            raise InputError("scans", "each scan is (label, path) or (label, path, source)")
        label, path = entry[0], entry[1]
        p = Path(path)
        source = str(entry[2]) if len(entry) == 3 and entry[2] else display_name(p)
        if not _SOURCE_OK.match(source):
            raise InputError("source", f"must be 1-300 printable characters, got {source!r}")
        if not isinstance(label, str) or not _LABEL_OK.match(label) or not label.strip():
            raise InputError("label", f"must be 1-64 printable characters, got {label!r}")
        if label in seen:
            raise InputError("label", f"{label!r} is used twice; each process needs its own label")
        if not p.is_file():
            raise InputError(source if len(entry) == 3 else str(p), "no such scan file")
        seen.add(label)
        out.append((label, p, source))
    if not out:
        raise InputError("scans", "give at least one scan")
    return out


@dataclass
class Report:
    """A finished report: where it is and what it says."""

    out_dir: Path
    table: ComparisonTable
    scans: list[ScanSummary]
    document: dict


def _check_before(before, labels) -> dict:
    """``{label: path | (path, source)}`` as ``{label: (Path, source)}``, checked."""
    out = {}
    for label, item in (before or {}).items():
        path, source = item if isinstance(item, (tuple, list)) else (item, None)
        p = Path(path)
        if label not in labels:
            raise InputError("before", f"{label!r} is not the label of a scan in this report")
        if not p.is_file():
            raise InputError(source or str(p), "no such scan file (before scan)")
        out[label] = (p, source or display_name(p))
    return out


def _run(
    scans,
    config: AnalysisConfig,
    workers: int,
    on_done: Callable[[str], None] | None,
    before: dict | None = None,
):
    before = before or {}
    results: dict[str, ScanSummary] = {}
    errors: list[tuple[str, str]] = []

    def take(label, outcome):
        status, value = outcome
        if status == "ok":
            results[label] = value
        else:
            errors.append(value)
        if on_done is not None:
            on_done(label)

    if workers == 1 or len(scans) == 1:
        for label, path, source in scans:
            b, bs = before.get(label, (None, None))
            take(label, analyse_scan_safely(str(path), label, config, source, b, bs))
    else:
        # spawn, not fork: Open3D and BLAS start threads that a forked child would inherit
        # in an undefined state.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(scans)), mp_context=ctx) as pool:
            futures = {
                pool.submit(
                    analyse_scan_safely,
                    str(path),
                    label,
                    config,
                    source,
                    *before.get(label, (None, None)),
                ): label
                for label, path, source in scans
            }
            for future in as_completed(futures):
                take(futures[future], future.result())
    if errors:
        field, message = errors[0]
        more = f" (and {len(errors) - 1} more scan(s) failed)" if len(errors) > 1 else ""
        raise InputError(field, message + more)
    return [results[label] for label, _, _ in scans]


def _atomic_write_dir(out: Path, files: dict[str, bytes], overwrite: bool) -> None:
    out = out.absolute()
    if out.exists() and not out.is_dir():
        raise InputError(str(out), "exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(str(out), "already exists and is not empty (use --overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        # mkdtemp makes the directory private (0700); a report is an ordinary directory.
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@dataclass(frozen=True)
class ReportScales:
    """The colour limits every map of one report shares (mm): equal colours mean equal
    values across its scans.

    Attributes
    ----------
    deviation : float
        Symmetric limit of the deviation maps e (mm).
    removal : float
        Symmetric limit of the material-removed maps r (mm).
    """

    deviation: float
    removal: float

    def to_dict(self) -> dict:
        return {"deviation": self.deviation, "removal": self.removal}


def report_scales(summaries: list[ScanSummary]) -> ReportScales:
    """The common colour scales of a report's maps (what its per-scan plots share)."""
    return ReportScales(
        deviation=deviation_scale([s.height_map for s in summaries]),
        removal=deviation_scale([s.removal_map[0] for s in summaries if s.removal_map]),
    )


@dataclass(frozen=True)
class ScanPlots:
    """One scan's figures in a report (PNG bytes): its deviation map and, with a before
    scan, its material-removed map."""

    height_map: bytes
    removal_map: bytes | None = None


def render_scan_plots(summary: ScanSummary, scales: ReportScales) -> ScanPlots:
    """Draw one scan's maps on the report's common ``scales`` (:func:`report_scales`); the
    costly part of a report, one scan at a time, so it can run wherever the scan does."""
    s = summary
    removal = None
    if s.removal_map:
        grid, extent = s.removal_map
        removal = height_map_png(grid, extent, s.label, scales.removal, removal=True)
    return ScanPlots(
        height_map=height_map_png(s.height_map, s.height_map_extent, s.label, scales.deviation),
        removal_map=removal,
    )


@dataclass(frozen=True)
class ReportOverlays:
    """The report's two figures of every scan at once (PNG bytes): δ(y), θ(y) profiles and
    the error histograms, overlaid."""

    profiles: bytes
    histogram: bytes


def render_overlays(summaries: list[ScanSummary]) -> ReportOverlays:
    """Draw the figures that overlay every scan of a report (independent of the maps, so
    they can be drawn alongside them)."""
    return ReportOverlays(
        profiles=profiles_png([(s.label, s.metrics["profile"]) for s in summaries]),
        histogram=histogram_png(
            [(s.label, s.histogram_counts, s.histogram_edges) for s in summaries]
        ),
    )


def figures_to_bytes(figures: dict[str, bytes], tag: str = "") -> bytes:
    """Named PNGs as ``.npz`` bytes (no pickle), as :func:`summary_to_bytes` does for a
    summary, for figures drawn on one machine and put in a report on another; ``tag`` is
    stored along and ignored when read."""
    arrays = {f"f_{name}": np.frombuffer(png, dtype=np.uint8) for name, png in figures.items()}
    arrays["tag"] = np.frombuffer(tag.encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def figures_from_bytes(data: bytes) -> dict[str, bytes]:
    """The named PNGs :func:`figures_to_bytes` wrote."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k[2:]: bytes(z[k]) for k in z.files if k.startswith("f_")}


def plots_to_bytes(plots: list[ScanPlots], tag: str = "") -> bytes:
    """Scans' plots, in order, as :func:`figures_to_bytes`."""
    figures = {"n": str(len(plots)).encode()}
    for i, p in enumerate(plots):
        figures[f"h{i}"] = p.height_map
        if p.removal_map is not None:
            figures[f"r{i}"] = p.removal_map
    return figures_to_bytes(figures, tag)


def plots_from_bytes(data: bytes) -> list[ScanPlots]:
    """The plots :func:`plots_to_bytes` wrote, in order."""
    f = figures_from_bytes(data)
    return [
        ScanPlots(height_map=f[f"h{i}"], removal_map=f.get(f"r{i}"))
        for i in range(int(f["n"].decode()))
    ]


def build_report(
    scans,
    out_dir,
    config: AnalysisConfig | None = None,
    *,
    title: str = "",
    workers: int = 1,
    overwrite: bool = False,
    on_scan_done: Callable[[str], None] | None = None,
    before: dict | None = None,
    baseline: str | None = None,
    dataset_ids: list | None = None,
) -> Report:
    """Analyse labelled scans and write the report directory.

    Parameters
    ----------
    scans : iterable of (label, path) or (label, path, source)
        One scan per part or process, in production order (the order of the control
        charts). ``source`` names the scan in the report (default: the file's own name).
    out_dir : path-like
        Report directory; gets ``report.json``, ``report.csv``, ``report-long.csv``,
        ``report.html`` and, with ``config.export_deviations``,
        ``deviation-NN-<label>.ply`` per scan.
    config : AnalysisConfig, optional
        Pipeline settings (plane z = 0 reference, whole scan, by default).
    title : str
        Profile name shown in the table (e.g. "Straight 450 µm").
    workers : int
        Processes analysing scans in parallel (1 = in this process).
    overwrite : bool
        Replace an existing non-empty ``out_dir``.
    on_scan_done : callable(label), optional
        Called as each scan finishes (for progress bars).
    before : dict, optional
        ``{label: path}`` or ``{label: (path, source)}``: the scan of that label's part
        before its pass; the report adds the material removed (map and statistics).
    baseline : str, optional
        The label the % reductions are against; no reductions without one.
    dataset_ids : list of str, optional
        Each scan's dataset id (the service's), shown and in the long CSV.

    Returns
    -------
    Report

    Raises
    ------
    InputError
        Any bad scan or setting; nothing is written then.
    """
    checked = check_scans(scans)
    check_baseline(baseline, [c[0] for c in checked])
    cfg = (config or AnalysisConfig()).validated()
    workers = positive_int(workers, "workers")
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(str(out), "already exists and is not empty (use --overwrite)")
    if len(title) > 200:
        raise InputError("title", "must be at most 200 characters")

    befores = _check_before(before, [c[0] for c in checked])
    summaries = _run(checked, cfg, workers, on_scan_done, befores)
    return write_report(
        summaries,
        out,
        cfg,
        title=title,
        overwrite=overwrite,
        baseline=baseline,
        dataset_ids=dataset_ids,
    )


def check_baseline(baseline, labels, field: str = "baseline") -> str | None:
    """``baseline`` (a label of ``labels``, or None) checked; raises :class:`InputError`
    naming ``field``."""
    if baseline is None:
        return None
    if not isinstance(baseline, str) or baseline not in labels:
        raise InputError(field, f"{baseline!r} is not the label of a scan in this report")
    return baseline


def control_charts(summaries: list[ScanSummary], statistics: list[dict]) -> list[tuple]:
    """The I-MR charts of a report (``(metric, svg)``): every metric with a tolerance, or
    the MEAN of e, the MEAN angle across and the flatness without tolerances; none below
    :data:`~lfd_deburr.reports.spc.MIN_CHART_SCANS` scans."""
    toleranced = [r for r in statistics if "tolerance" in r]
    chosen = toleranced or [
        r for r in statistics if r["metric"] in ("linear.mean", "angular.mean", "flatness")
    ]
    charts = []
    for k, row in enumerate(r for r in chosen if r["chart"] is not None):
        pairs = [(s.label, metric_value(s.metrics, row["metric"])) for s in summaries]
        pairs = [(lab, v) for lab, v in pairs if v is not None]
        labels, values = [p[0] for p in pairs], [p[1] for p in pairs]
        charts.append(
            (
                row["metric"],
                control_chart_svg(
                    labels, values, row["chart"], row["name"], row["unit"], gid=f"chart{k}"
                ),
            )
        )
    return charts


def write_report(
    summaries: list[ScanSummary],
    out_dir,
    config: AnalysisConfig,
    *,
    title: str = "",
    overwrite: bool = False,
    scales: ReportScales | None = None,
    plots: list[ScanPlots] | None = None,
    overlays: ReportOverlays | None = None,
    baseline: str | None = None,
    dataset_ids: list | None = None,
) -> Report:
    """Write the report directory of scans analysed already (the second half of
    :func:`build_report`; a service that analyses each scan on another machine calls it
    with the summaries it gathered, and may render each scan's plots there too:
    :func:`report_scales`, then :func:`render_scan_plots` per scan).

    Parameters
    ----------
    summaries : list of ScanSummary
        One per scan, in report (production) order.
    out_dir : path-like
        Report directory (see :func:`build_report`).
    config : AnalysisConfig
        The validated settings the scans were analysed with.
    title : str
        Profile name shown in the table.
    overwrite : bool
        Replace an existing non-empty ``out_dir``.
    scales : ReportScales, optional
        The common colour scales; :func:`report_scales` of ``summaries`` by default.
    plots : list of ScanPlots, optional
        Each scan's maps (in ``summaries`` order), rendered with ``scales``; rendered here
        when not given.
    overlays : ReportOverlays, optional
        :func:`render_overlays` of ``summaries``; rendered here when not given.
    baseline : str, optional
        The label the % reductions are against; no reductions without one.
    dataset_ids : list of str, optional
        Each scan's dataset id, in ``summaries`` order.

    Returns
    -------
    Report
    """
    out, cfg = Path(out_dir), config
    labels = [s.label for s in summaries]
    check_baseline(baseline, labels)
    if dataset_ids is not None and len(dataset_ids) != len(summaries):
        raise ValueError(f"{len(dataset_ids)} dataset ids for {len(summaries)} scans")
    table = comparison_table(
        labels, [s.metrics for s in summaries], title, [s.tolerance for s in summaries], baseline
    )
    scan_docs = []
    for i, s in enumerate(summaries):
        d = {"scan": i + 1, **s.to_dict()}
        d["dataset_id"] = None if dataset_ids is None else dataset_ids[i]
        d["deviation_file"] = deviation_file_name(i, s.label) if s.deviation_ply else None
        scan_docs.append(d)
    statistics = batch_statistics(scan_docs)
    created = datetime.now(UTC).isoformat(timespec="seconds")
    document = {
        "format": REPORT_FORMAT,
        "title": title,
        "created": created,
        "library_version": __version__,
        "units": {"length": "mm", "angle": "deg"},
        "settings": cfg.to_dict(),
        "tolerances": cfg.tolerances,
        "pass": None if cfg.tolerances is None else all(s.tolerance["pass"] for s in summaries),
        "baseline": baseline,
        "summary": batch_summary(scan_docs, statistics),
        "statistics": statistics,
        "table": table.to_dict(),
        "scans": scan_docs,
        "warnings": [f"{s.label}: {w}" for s in summaries for w in s.warnings],
    }
    scales = scales or report_scales(summaries)
    if plots is None:
        plots = [render_scan_plots(s, scales) for s in summaries]
    elif len(plots) != len(summaries):
        raise ValueError(f"{len(plots)} scans' plots for {len(summaries)} scans")
    overlays = overlays or render_overlays(summaries)
    images = {
        "deviation_scale": scales.deviation,
        "height_maps": [(s.label, p.height_map) for s, p in zip(summaries, plots)],
        "removal_scale": scales.removal,
        "removal_maps": [
            (s.label, s.before_source, p.removal_map)
            for s, p in zip(summaries, plots)
            if p.removal_map is not None
        ],
        "profiles": overlays.profiles,
        "histogram": overlays.histogram,
    }
    images["control_charts"] = control_charts(summaries, statistics)
    page = render_html(table, document, images, __version__)
    files = {
        "report.json": (json.dumps(document, indent=2, allow_nan=False) + "\n").encode(),
        "report.csv": table.to_csv().encode(),
        "report-long.csv": long_csv(document).encode(),
        "report.html": page.encode(),
    }
    for doc, s in zip(scan_docs, summaries):
        if doc["deviation_file"]:
            files[doc["deviation_file"]] = s.deviation_ply
    _atomic_write_dir(out, files, overwrite)
    return Report(out_dir=out, table=table, scans=summaries, document=document)
