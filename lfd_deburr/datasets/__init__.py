"""Datasets ``lfd-deburr/dataset@1`` and the one table reader: manifest, tables, bundles, loading.

A dataset is a folder (or a ``.zip`` of one) holding ``manifest.json`` and the files it
names (``data/README.md`` documents the format). Four kinds:

- ``deflection``: a force log (``forces``, CSV) and the scan of the machined surface
  (``scan``), optional ``pre_scan``, a reference surface, ROI corners, the scanning
  direction and the process parameters (docs/design.md §7);
- ``demonstration``: a haptic demonstration, one CSV (``trajectory``) with ``t, p, dc, fn,
  ft`` (s, mm, mm, N, N) for the human-skill DMP (docs/design.md §4.6);
- ``scan``: a point cloud only (``scan``, optional ``pre_scan``), for form-error reports;
- ``pass-log``: the per-cycle log of one production pass.

Units are fixed (docs/design.md §3) and the manifest must say so: ``{"length": "mm", "angle":
"deg", "force": "N", "time": "s"}``; anything else is refused, never converted.

Modules
-------
:mod:`~lfd_deburr.datasets.manifest`
    The manifest schema, :func:`read_manifest`, the JSON Schemas.
:mod:`~lfd_deburr.datasets.tables`
    :func:`read_table`, the one CSV table reader of the project (datasets, scans as CSV,
    calibration inputs): columns, finite and increasing checks, located errors.
:mod:`~lfd_deburr.datasets.text`
    The streamed numeric-row parser under tables and text scans.
:mod:`~lfd_deburr.datasets.bundle`
    :func:`safe_extract_zip`: path traversal, special files, sizes, zip bombs.
:mod:`~lfd_deburr.datasets.json_limits`
    Untrusted JSON with limits; canonical JSON bytes.
:mod:`~lfd_deburr.datasets.loading`
    :func:`read_dataset` and :class:`Dataset`.

Error locations
---------------
Every problem is an :class:`~lfd_deburr.errors.InputError` whose field names the file and
the place, in one format (:func:`~lfd_deburr.datasets.tables.location`)::

    <file>:row <R>:<column>    a cell: "forces.csv:row 12:t"
    <file>:row <R>             a whole line: "forces.csv:row 50" (blank, wrong value count)
    <file>:header              the header row: "forces.csv:header"
    <file>:<column>            a column as a whole: "forces.csv:fn" (kN? sign flipped?)
    manifest.json:<key.path>   a manifest field: "manifest.json:process.feed_mm_s"
    <bundle>.zip:<member>      a zip member: "bundle.zip:../x"

``R`` counts the lines of the file, 1-based, with the header as row 1 (comment and blank
lines count too), so it is the line number an editor shows.

Nothing in a dataset is executed: CSV is parsed as numbers, scans are read by Open3D or
numpy (never with pickle), and zip members are written only below the extraction folder.

    from lfd_deburr.datasets import read_dataset
    ds = read_dataset("data/samples/ramp-450")         # or "bundle.zip"
    ds.kind, ds.name, ds.sha256, ds.summary()
    ds.forces["fn"], ds.scan_points                    # (n,) N, (N, 3) mm
"""

from lfd_deburr.datasets.bundle import (
    MAX_MEMBER_BYTES,
    MAX_MEMBERS,
    MAX_RATIO,
    MAX_TOTAL_BYTES,
    RATIO_FLOOR_BYTES,
    over_ratio,
    safe_extract_zip,
)
from lfd_deburr.datasets.json_limits import canonical_json, check_json_value, parse_json
from lfd_deburr.datasets.loading import Dataset, check_force_plausibility, read_dataset
from lfd_deburr.datasets.manifest import (
    DATASET_FORMAT,
    FORCE_OPTIONAL,
    FORCE_REQUIRED,
    MANIFEST_NAME,
    PASS_LOG_REQUIRED,
    TRAJECTORY_REQUIRED,
    UNITS,
    DeflectionManifest,
    DemonstrationManifest,
    FitReferenceSpec,
    Manifest,
    MeshReferenceSpec,
    PassLogManifest,
    PlaneReferenceSpec,
    Process,
    ScanManifest,
    Units,
    export_json_schemas,
    manifest_json_schema,
    read_manifest,
)
from lfd_deburr.datasets.tables import Table, location, read_table

__all__ = [
    "DATASET_FORMAT",
    "MANIFEST_NAME",
    "UNITS",
    "FORCE_REQUIRED",
    "FORCE_OPTIONAL",
    "TRAJECTORY_REQUIRED",
    "PASS_LOG_REQUIRED",
    "MAX_MEMBER_BYTES",
    "MAX_TOTAL_BYTES",
    "MAX_MEMBERS",
    "MAX_RATIO",
    "RATIO_FLOOR_BYTES",
    "Units",
    "Process",
    "PlaneReferenceSpec",
    "FitReferenceSpec",
    "MeshReferenceSpec",
    "DeflectionManifest",
    "DemonstrationManifest",
    "ScanManifest",
    "PassLogManifest",
    "Manifest",
    "Dataset",
    "Table",
    "read_dataset",
    "read_manifest",
    "read_table",
    "location",
    "check_force_plausibility",
    "safe_extract_zip",
    "over_ratio",
    "manifest_json_schema",
    "export_json_schemas",
    "canonical_json",
    "parse_json",
    "check_json_value",
]
