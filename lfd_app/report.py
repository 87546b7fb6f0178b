"""``lfd-deburr report``: batch form-error report of labelled scans (docs/design.md §2.3).

Bad input ends with one line ``error: <field>: <message>`` on stderr and exit code 2;
nothing is left behind in ``--out`` then.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from lfd_deburr.errors import InputError

REFERENCE_HELP = (
    "Desired surface: 'plane:z=0' (default), 'plane:a=A,b=B,c=C' (z = A·x + B·y + C), "
    "'fit:lsq' or 'fit:ransac[,region=X0:X1:Y0:Y1][,threshold=MM]' (plane fitted to a "
    "reference region of each scan), or 'mesh:PATH' (CAD mesh, STL/PLY)."
)


def _floats(text: str, field: str, count: int | None = None, sep: str = ",") -> list[float]:
    try:
        values = [float(v) for v in text.split(sep) if v.strip() != ""]
    except ValueError:
        raise InputError(field, f"expected numbers separated by '{sep}', got {text!r}") from None
    if count is not None and len(values) != count:
        raise InputError(field, f"expected {count} numbers, got {len(values)} in {text!r}")
    return values


def parse_reference(text: str, icp: bool = False) -> dict:
    """Turn a ``--reference`` string into a reference spec (see :data:`REFERENCE_HELP`)."""
    kind, _, rest = text.partition(":")
    kind = kind.strip().lower()
    if kind == "mesh":
        if not rest:
            raise InputError("--reference", "give the mesh file as mesh:PATH")
        return {"type": "mesh", "path": rest, "icp": icp}
    if icp:
        raise InputError("--icp", "ICP needs a mesh reference (--reference mesh:PATH)")
    spec: dict = {"type": kind}
    for i, item in enumerate(p for p in rest.split(",") if p.strip()):
        key, eq, value = item.partition("=")
        key = key.strip()
        if kind == "fit" and i == 0 and not eq:
            spec["method"] = key
        elif not eq:
            raise InputError("--reference", f"expected key=value, got {item!r}")
        elif key == "region":
            spec["region"] = _floats(value, "--reference region", 4, sep=":")
        else:
            spec[key] = _floats(value, f"--reference {key}", 1)[0]
    if kind not in ("plane", "fit"):
        raise InputError("--reference", f"must start with plane:, fit: or mesh:, got {text!r}")
    return spec


def parse_corners(text: str) -> list[list[float]]:
    """``'x,y,z;x,y,z;x,y,z;x,y,z'`` (mm, r1..r4; z may be left out) as a 4 x 3 list."""
    points = [p for p in text.split(";") if p.strip()]
    if len(points) != 4:
        raise InputError("--corners", f"needs 4 points r1..r4 separated by ';', got {len(points)}")
    out = []
    for p in points:
        values = _floats(p, "--corners")
        if len(values) not in (2, 3):
            raise InputError("--corners", f"each corner needs x,y or x,y,z, got {p!r}")
        out.append(values + [0.0] * (3 - len(values)))
    return out


TOLERANCE_HELP = (
    "A tolerance NAME=LIMIT (repeatable): mean (|MEAN| of e, mm), max_abs (largest |e|, mm), "
    "flatness (minimum zone, mm), angle_across, angle_along (|MEAN| angle, deg). Each scan "
    "gets PASS/FAIL per tolerance and overall; the exit code is 1 when a scan fails."
)


def parse_tolerances(items: list[str]) -> dict | None:
    """``["mean=0.02", "angle_across=0.1"]`` as ``{"mean": 0.02, "angle_across": 0.1}``."""
    out: dict = {}
    for item in items:
        for part in (p for p in item.split(",") if p.strip()):
            name, eq, value = part.partition("=")
            if not eq:
                raise InputError("--tolerance", f"expected NAME=LIMIT, got {part!r}")
            out[name.strip()] = _floats(value, f"--tolerance {name.strip()}", 1)[0]
    return out or None


def _labelled_scans(scans: list[Path], labels: list[str]) -> list[tuple[str, Path]]:
    from lfd_deburr.reports.batch import default_label

    pairs = [(default_label(p), p) for p in scans]
    for item in labels:
        name, eq, path = item.partition("=")
        if not eq or not name.strip() or not path.strip():
            raise InputError("--label", f"expected NAME=SCAN, got {item!r}")
        pairs.append((name.strip(), Path(path.strip())))
    if not pairs:
        raise InputError("SCAN", "give at least one scan (as SCAN or --label NAME=SCAN)")
    return pairs


#: `report`'s longer option declarations, named so the command's signature reads at once
_REPORT_SCANS = typer.Argument(
    None,
    help="Scan files (PLY, PCD, XYZ, CSV, NPY, E57, LAS/LAZ; mm; E57 in m is scaled). Label: the file stem, or the "
    "folder name for …/NAME/scan.ply. Listed before the --label scans.",
)
_REPORT_LABEL = typer.Option(
    [],
    "--label",
    "-l",
    help="A labelled scan NAME=SCAN (repeatable); scans are in production order "
    "(the order of the control charts).",
)
_REPORT_BASELINE = typer.Option(
    None,
    "--baseline",
    help="Label of the scan the % reductions are against (no reductions without one).",
)
_REPORT_BEFORE = typer.Option(
    [],
    "--before",
    help="LABEL=SCAN: the scan of LABEL's part before its pass "
    "(repeatable); the report adds the material removed (map and statistics).",
)
_REPORT_CORNERS = typer.Option(
    None,
    help="ROI corners r1..r4 (thesis 6.1.1) as 'x,y,z;x,y,z;x,y,z;x,y,z' in mm; "
    "r4 -> r2 is the scanning direction.",
)
_REPORT_SCAN_DIRECTION = typer.Option(
    None, help="Scanning direction 'x,y,z' (default: r4 -> r2, or +y without corners)."
)
_REPORT_Z_MARGIN = typer.Option(None, help="ROI half-height about the corners' plane (mm).")
_REPORT_OUTLIERS = typer.Option(
    None, help="Statistical outlier removal 'NEIGHBOURS,STD_RATIO', e.g. '20,2.0'."
)
_REPORT_LINE_WIDTH = typer.Option(
    None, help="y-bin width used as lines for the angular error (default: the scanner's lines)."
)
_REPORT_COLUMN_WIDTH = typer.Option(
    None,
    help="x-bin width used as columns for the angle along the feed (default: the "
    "scanner's columns, else --bin-width).",
)
_REPORT_MINIMUM_ZONE = typer.Option(
    True, help="Compute the minimum-zone flatness of the raw points."
)
_REPORT_FLATNESS = typer.Option(
    "filtered",
    "--flatness",
    help="What a flatness tolerance reads: 'filtered' (default: minimum zone of the "
    "surface averaged over cells of side --flatness-cutoff, so roughness does not fail "
    "a good part), 'minimum_zone' or 'least_squares' (raw points).",
)
_REPORT_STRICT = typer.Option(
    False,
    "--strict",
    help="Refuse a scan holding NaN/inf points (default: drop and count them).",
)
_REPORT_DEVIATIONS = typer.Option(
    True, help="Write deviation-NN-LABEL.ply per scan (scalar field 'deviation', mm)."
)
_REPORT_WORKERS = typer.Option(1, "--workers", "-w", help="Scans analysed in parallel (processes).")


def report(
    scans: list[Path] | None = _REPORT_SCANS,
    label: list[str] = _REPORT_LABEL,
    baseline: str | None = _REPORT_BASELINE,
    out: Path = typer.Option(..., "--out", "-o", help="Report directory (created)."),
    before: list[str] = _REPORT_BEFORE,
    reference: str = typer.Option("plane:z=0", "--reference", "-r", help=REFERENCE_HELP),
    icp: bool = typer.Option(False, "--icp", help="Register each scan to the mesh by ICP first."),
    corners: str | None = _REPORT_CORNERS,
    scan_direction: str | None = _REPORT_SCAN_DIRECTION,
    z_margin: float | None = _REPORT_Z_MARGIN,
    outliers: str | None = _REPORT_OUTLIERS,
    voxel: float | None = typer.Option(None, help="Voxel down-sampling edge (mm)."),
    bin_width: float = typer.Option(0.5, help="y-bin width of the δ(y), θ(y) profiles (mm)."),
    line_width: float | None = _REPORT_LINE_WIDTH,
    column_width: float | None = _REPORT_COLUMN_WIDTH,
    desired_angle: float = typer.Option(0.0, help="Desired surface angle across x (deg)."),
    minimum_zone: bool = _REPORT_MINIMUM_ZONE,
    flatness: str = _REPORT_FLATNESS,
    flatness_cutoff: float = typer.Option(1.0, help="Cell side of the filtered flatness (mm)."),
    units: str = typer.Option("mm", help="Units of the scan files (only mm)."),
    strict: bool = _REPORT_STRICT,
    tolerance: list[str] = typer.Option([], "--tolerance", "-t", help=TOLERANCE_HELP),
    deviations: bool = _REPORT_DEVIATIONS,
    title: str = typer.Option("", help="Profile name for the table, e.g. 'Straight 450 µm'."),
    workers: int = _REPORT_WORKERS,
    overwrite: bool = typer.Option(False, help="Replace an existing report directory."),
) -> None:
    """Form-error report of labelled scans: report.html, report.json, report.csv, report-long.csv (mm, deg)."""
    try:
        passed = _report(
            scans or [],
            label,
            baseline,
            flatness,
            flatness_cutoff,
            out,
            before,
            reference,
            icp,
            corners,
            scan_direction,
            z_margin,
            outliers,
            voxel,
            bin_width,
            line_width,
            column_width,
            desired_angle,
            minimum_zone,
            units,
            strict,
            tolerance,
            deviations,
            title,
            workers,
            overwrite,
        )
    except InputError as exc:
        print(f"error: {exc}".replace("\n", " "), file=sys.stderr)
        raise typer.Exit(2) from None
    if passed is False:
        raise typer.Exit(1)


def _report(
    scans,
    label,
    baseline,
    flatness,
    flatness_cutoff,
    out,
    before,
    reference,
    icp,
    corners,
    scan_direction,
    z_margin,
    outliers,
    voxel,
    bin_width,
    line_width,
    column_width,
    desired_angle,
    minimum_zone,
    units,
    strict,
    tolerance,
    deviations,
    title,
    workers,
    overwrite,
) -> bool | None:
    """Build the report; its overall PASS/FAIL (None without tolerances)."""
    from lfd_deburr.reports.analysis import AnalysisConfig
    from lfd_deburr.reports.batch import check_baseline, check_scans

    pairs = _labelled_scans(scans, label)
    neighbours, ratio = _outlier_filter(outliers)
    config = AnalysisConfig(
        reference=parse_reference(reference, icp),
        corners=None if corners is None else parse_corners(corners),
        scan_direction=None
        if scan_direction is None
        else _floats(scan_direction, "--scan-direction", 3),
        z_margin=z_margin,
        outlier_neighbours=neighbours,
        outlier_std_ratio=ratio,
        voxel_size=voxel,
        bin_width=bin_width,
        line_width=line_width,
        column_width=column_width,
        desired_angle=desired_angle,
        minimum_zone=minimum_zone,
        flatness_method=flatness,
        flatness_cutoff=flatness_cutoff,
        units=units,
        strict=strict,
        tolerances=parse_tolerances(tolerance),
        export_deviations=deviations,
    )
    befores = _before_scans(before)
    # Check everything before the progress bar starts, so bad input is one clean line.
    check_scans(pairs)
    check_baseline(baseline, [p[0] for p in pairs], "--baseline")
    try:
        config = config.validated()
    except InputError as exc:
        option = {"flatness_method": "--flatness", "flatness_cutoff": "--flatness-cutoff"}
        raise InputError(option.get(exc.field, exc.field), exc.message) from None
    result = _build_with_progress(pairs, out, config, title, workers, overwrite, befores, baseline)
    _print_report(result, title, deviations)
    return result.document["pass"]


def _outlier_filter(outliers: str | None) -> tuple[int | None, float]:
    """``--outliers 'NEIGHBOURS,STD_RATIO'`` as (neighbours, ratio); (None, 2.0) without it."""
    if outliers is None:
        return None, 2.0
    values = _floats(outliers, "--outliers", 2)
    if not float(values[0]).is_integer():
        raise InputError("--outliers", "NEIGHBOURS must be a whole number")
    return int(values[0]), values[1]


def _before_scans(before: list[str]) -> dict[str, Path]:
    """``["LABEL=SCAN", ...]`` (``--before``) as ``{LABEL: Path(SCAN)}``."""
    befores = {}
    for item in before:
        name, eq, path = item.partition("=")
        if not eq or not name.strip() or not path.strip():
            raise InputError("--before", f"expected LABEL=SCAN, got {item!r}")
        befores[name.strip()] = Path(path.strip())
    return befores


def _build_with_progress(pairs, out, config, title, workers, overwrite, befores, baseline):
    """:func:`build_report` under a progress bar on stderr, one step per scan analysed."""
    from concurrent.futures.process import BrokenProcessPool

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lfd_deburr.reports.batch import build_report

    err = Console(stderr=True)
    with Progress(
        TextColumn("[bold]analysing scans"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.description}"),
        console=err,
        transient=False,
    ) as progress:
        task = progress.add_task("", total=len(pairs))
        try:
            return build_report(
                pairs,
                out,
                config,
                title=title,
                workers=workers,
                overwrite=overwrite,
                before=befores,
                baseline=baseline,
                on_scan_done=lambda name: progress.update(task, advance=1, description=name),
            )
        except BrokenProcessPool:
            raise InputError(
                "--workers", "a worker process died (out of memory?); try fewer workers"
            ) from None


def _print_report(result, title: str, deviations: bool) -> None:
    """The warnings on stderr; the form-error table (mm, deg), the summary and where the
    report was written on stdout."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    for line in result.document["warnings"]:
        print(f"warning: {line}", file=sys.stderr)
    table = Table(title=f"form error{(' — ' + title) if title else ''}")
    table.add_column("error")
    for name in result.table.labels:
        table.add_column(name, justify="right")
    for row in result.table.rows:
        # escape(): rich would take "[mm]" for a style tag and print nothing.
        table.add_row(
            escape(f"{row.group} {row.statistic} [{row.unit}]"),
            *("—" if v is None else f"{v:.4g}" for v in row.values),
        )
    for row in result.table.extra_rows:
        if row.unit:
            table.add_row(
                escape(f"{row.group} {row.statistic} [{row.unit}]"),
                *("—" if v is None else f"{v:.4g}" for v in row.values),
            )
    for row in result.table.tolerance_rows:
        name = (
            "PASS/FAIL overall"
            if row.limit is None
            else f"tolerance {row.key} ≤ {row.limit:g} [{row.unit}]"
        )
        table.add_row(escape(name), *("PASS" if ok else "FAIL" for ok in row.passes))
    Console().print(table)
    print(result.document["summary"]["text"])
    print(
        f"report written to {result.out_dir}/ (report.html, report.json, report.csv, "
        f"report-long.csv{', deviation PLYs' if deviations else ''})"
    )
