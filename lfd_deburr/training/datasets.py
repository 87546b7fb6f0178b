"""Datasets ``lfd-deburr/dataset@1``: manifest schemas, safe unpacking, validated loading.

A dataset is a folder (or a ``.zip`` of one) holding ``manifest.json`` and the files it
names (``data/README.md`` documents the format). Three kinds:

- ``deflection``: a force log (``forces``, CSV) and the scan of the machined surface
  (``scan``), optional ``pre_scan``, a reference surface, ROI corners, the scanning
  direction and the process parameters (docs/design.md §7);
- ``demonstration``: a haptic demonstration, one CSV (``trajectory``) with ``t, p, dc, fn,
  ft`` (s, mm, mm, N, N) for the human-skill DMP (docs/design.md §4.6);
- ``scan``: a point cloud only (``scan``, optional ``pre_scan``), for form-error reports.

Units are fixed (docs/design.md §3) and the manifest must say so: ``{"length": "mm", "angle":
"deg", "force": "N", "time": "s"}``; anything else is refused, never converted.

Every problem is an :class:`~lfd_deburr.errors.InputError` whose field names the file and
the place: ``"manifest.json:process.feed_mm_s"``, ``"forces.csv:header"``,
``"forces.csv:row 12:t"`` (rows count the file's lines, the header is row 1, so the number
is the line an editor shows), ``"scan.ply"``, ``"bundle.zip:../x"``.

Nothing in a dataset is executed: CSV is parsed as numbers, scans are read by Open3D or
numpy (never with pickle), and zip members are written only below the extraction folder.

    from lfd_deburr.training.datasets import read_dataset
    ds = read_dataset("data/samples/ramp-450")         # or "bundle.zip"
    ds.kind, ds.name, ds.sha256, ds.summary()
    ds.forces["fn"], ds.scan_points                    # (n,) N, (N, 3) mm
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import shutil
import stat
import tempfile
import zipfile
from abc import abstractmethod
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from lfd_deburr.errors import InputError

__all__ = [
    "DATASET_FORMAT",
    "MANIFEST_NAME",
    "FORCE_REQUIRED",
    "FORCE_OPTIONAL",
    "TRAJECTORY_REQUIRED",
    "Units",
    "Process",
    "PlaneReferenceSpec",
    "FitReferenceSpec",
    "MeshReferenceSpec",
    "DeflectionManifest",
    "DemonstrationManifest",
    "ScanManifest",
    "Manifest",
    "Dataset",
    "read_dataset",
    "read_manifest",
    "read_table",
    "safe_extract_zip",
    "manifest_json_schema",
    "export_json_schemas",
    "canonical_json",
    "parse_json",
    "check_json_value",
]

DATASET_FORMAT = "lfd-deburr/dataset@1"
MANIFEST_NAME = "manifest.json"
#: Columns every force log has: time (s), feed position (mm), normal and tangential force (N).
FORCE_REQUIRED = ("t", "y", "fn", "ft")
#: Known optional columns: the raw wrench (N, N·m), pose (mm, deg), correction in force
#: (mm, deg, mm) and, for demonstrations, depth and position (mm).
FORCE_OPTIONAL = ("fx", "fy", "fz", "tx", "ty", "tz", "z", "v", "dz", "dv", "dx")
#: Columns of a demonstration trajectory: s, mm (tangential position), mm (depth of cut), N, N.
TRAJECTORY_REQUIRED = ("t", "p", "dc", "fn", "ft")
PASS_LOG_REQUIRED = ("counter", "t", "fn", "ft", "dz", "dv", "dx", "flags")

#: Default limits of :func:`safe_extract_zip` (bytes, count).
MAX_MEMBER_BYTES = 512 * 1024 * 1024
MAX_TOTAL_BYTES = 1024 * 1024 * 1024
MAX_MEMBERS = 64
#: Largest manifest.json accepted (bytes): a manifest is a few kB.
MAX_MANIFEST_BYTES = 1024 * 1024
#: Largest compression ratio of a zip member (uncompressed / compressed bytes) bigger than
#: :data:`RATIO_FLOOR_BYTES`: numeric data deflates 2-10:1, a zip bomb 1000:1.
MAX_RATIO = 200.0
RATIO_FLOOR_BYTES = 1024 * 1024
#: Most values (rows x columns) a table may hold: 40 M float64 are 320 MB.
MAX_TABLE_CELLS = 40_000_000
#: JSON limits of a manifest: nesting depth, digits of an integer.
MAX_JSON_DEPTH = 32
MAX_JSON_INT_DIGITS = 30

SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts", ".csv", ".npy")
TABLE_SUFFIXES = (".csv", ".parquet")
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


# -- manifest schema -------------------------------------------------------------------------
def _check_member_name(value: str, suffixes: tuple[str, ...]) -> str:
    """A file name inside the dataset: relative, POSIX, no ``..``, a known suffix."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError("must be a non-empty file name")
    if "\\" in value or value.startswith("/") or (len(value) > 1 and value[1] == ":"):
        raise ValueError(f"must be a relative path with '/' separators, got {value!r}")
    parts = PurePosixPath(value).parts
    if any(p in ("..", ".") for p in parts) or not parts:
        raise ValueError(f"must stay inside the dataset folder, got {value!r}")
    if value == MANIFEST_NAME:
        raise ValueError("cannot be the manifest itself")
    if not value.lower().endswith(suffixes):
        raise ValueError(f"must end with one of {', '.join(suffixes)}, got {value!r}")
    return value


class Units(BaseModel):
    """The units the files are in; only those of docs/design.md §3 are accepted (no conversion)."""

    model_config = ConfigDict(extra="forbid")

    length: Literal["mm"] = Field(description="length unit: mm")
    angle: Literal["deg"] = Field(description="angle unit: deg")
    force: Literal["N"] = Field(description="force unit: N")
    time: Literal["s"] = Field(description="time unit: s")


class Process(BaseModel):
    """Process parameters of the run (documentation and provenance; the fit does not use them)."""

    model_config = ConfigDict(extra="allow")

    feed_mm_s: float | None = Field(None, gt=0, description="feed speed (mm/s)")
    set_depth_mm: float | None = Field(None, ge=0, description="set depth of cut (mm)")
    spindle_rpm: float | None = Field(None, ge=0, description="spindle speed (1/min)")
    tool: str = Field("", description="tool description")
    material: str = Field("", description="workpiece material")


class PlaneReferenceSpec(BaseModel):
    """The desired surface is a plane: ``z = c`` given as ``z``, or ``z = a·x + b·y + c`` (mm).

    The same description :func:`lfd_deburr.metrology.reference.build_reference` builds.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["plane"] = "plane"
    z: float | None = Field(None, allow_inf_nan=False, description="height of z = const (mm)")
    a: float | None = Field(None, allow_inf_nan=False, description="slope dz/dx (mm/mm)")
    b: float | None = Field(None, allow_inf_nan=False, description="slope dz/dy (mm/mm)")
    c: float | None = Field(None, allow_inf_nan=False, description="height at x = y = 0 (mm)")

    @model_validator(mode="after")
    def _z_or_abc(self):
        if self.z is not None and any(v is not None for v in (self.a, self.b, self.c)):
            raise ValueError("give either z or a, b, c for a plane, not both")
        if self.z is None and all(v is None for v in (self.a, self.b, self.c)):
            self.z = 0.0
        return self


class FitReferenceSpec(BaseModel):
    """The desired surface is the plane fitted to the scan (optionally to a region of it)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["fit"]
    method: Literal["lsq", "ransac"] = "lsq"
    region: tuple[float, float, float, float] | None = Field(
        None, description="[x_min, x_max, y_min, y_max] (mm) of the points to fit"
    )
    threshold: float = Field(0.02, gt=0, description="RANSAC inlier distance (mm)")


class MeshReferenceSpec(BaseModel):
    """The desired surface is a CAD mesh (STL/PLY/OBJ/OFF, mm) shipped in the dataset."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["mesh"]
    path: str = Field(description="mesh file inside the dataset")
    icp: bool = Field(False, description="register the scan to the mesh by ICP first")
    icp_max_distance: float = Field(1.0, gt=0, description="ICP correspondence distance (mm)")
    icp_method: Literal["point-to-point", "point-to-plane"] = "point-to-point"
    flip_normals: bool = False

    @field_validator("path")
    @classmethod
    def _file(cls, v):
        return _check_member_name(v, MESH_SUFFIXES)


ReferenceSpec = Annotated[
    PlaneReferenceSpec | FitReferenceSpec | MeshReferenceSpec, Field(discriminator="type")
]


class _ManifestBase(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: Literal["lfd-deburr/dataset@1"] = Field(description="format tag and version")
    name: str = Field(min_length=1, max_length=200, description="human-readable name")
    units: Units
    description: str = Field("", max_length=10_000)
    meta: dict[str, Any] = Field(default_factory=dict, description="free-form metadata")
    simulator: dict[str, Any] | None = Field(
        None, description="simulator parameters and seed, when the data is simulated"
    )

    @abstractmethod
    def file_fields(self) -> dict[str, str]:
        """Role → file name of every file the manifest names."""


class _ScanFields(BaseModel):
    scan: str = Field(description="point cloud of the (machined) surface, process frame, mm")
    pre_scan: str | None = Field(None, description="point cloud before machining")
    scan_direction: tuple[float, float, float] = Field(
        (0.0, 1.0, 0.0), description="process y (feed/scanning direction) in scan coordinates"
    )
    normal: tuple[float, float, float] = Field(
        (0.0, 0.0, 1.0), description="process z (outward normal) in scan coordinates"
    )
    reference: ReferenceSpec = Field(
        default_factory=PlaneReferenceSpec, description="desired surface"
    )
    roi: list[tuple[float, float, float]] | None = Field(
        None,
        min_length=4,
        max_length=4,
        description="corners r1..r4 (mm) of the region to evaluate (thesis 6.1.1)",
    )

    @field_validator("scan", "pre_scan")
    @classmethod
    def _scan_name(cls, v):
        return None if v is None else _check_member_name(v, SCAN_SUFFIXES)

    @field_validator("scan_direction", "normal")
    @classmethod
    def _direction(cls, v):
        if not all(math.isfinite(c) for c in v) or math.hypot(*v) < 1e-9:
            raise ValueError("must be a finite, non-zero 3-vector")
        return v

    def _scan_files(self) -> dict[str, str]:
        out = {"scan": self.scan}
        if self.pre_scan:
            out["pre_scan"] = self.pre_scan
        if isinstance(self.reference, MeshReferenceSpec):
            out["reference"] = self.reference.path
        return out


class DeflectionManifest(_ManifestBase, _ScanFields):
    """A calibration run machined without (or with a logged) compensation: forces + scan."""

    kind: Literal["deflection"]
    process: Process = Field(default_factory=Process)
    forces: str = Field(description="force log, CSV with t,y,fn,ft (+ optional columns)")

    @field_validator("forces")
    @classmethod
    def _forces_name(cls, v):
        return _check_member_name(v, TABLE_SUFFIXES)

    def file_fields(self) -> dict[str, str]:
        return {"forces": self.forces, **self._scan_files()}


class DemonstrationManifest(_ManifestBase):
    """A haptic human demonstration: one table with t, p, dc, fn, ft (s, mm, mm, N, N)."""

    kind: Literal["demonstration"]
    process: Process = Field(default_factory=Process)
    trajectory: str = Field(description="CSV with t,p,dc,fn,ft (+ optional columns)")

    @field_validator("trajectory")
    @classmethod
    def _trajectory_name(cls, v):
        return _check_member_name(v, TABLE_SUFFIXES)

    def file_fields(self) -> dict[str, str]:
        return {"trajectory": self.trajectory}


class ScanManifest(_ManifestBase, _ScanFields):
    """Point clouds only (form-error reports)."""

    kind: Literal["scan"]
    process: Process | None = None

    def file_fields(self) -> dict[str, str]:
        return self._scan_files()


class PassLogManifest(_ManifestBase):
    """The per-cycle log of one production pass (``lfd-deburr bridge``): counter (the
    controller's IPOC or seqno), t (s), fn, ft (N), dz, dv, dx (mm, deg, mm) as sent, flags
    (bits), answer time (µs); kept for learning across passes (with the part's scan)."""

    kind: Literal["pass-log"]
    process: Process | None = None
    log: str = Field(description="CSV with counter,t,fn,ft,dz,dv,dx,flags (+ answer_us, ...)")
    columns: list[str] | None = Field(
        None, max_length=64, description="the log's columns, as written (informative)"
    )

    @field_validator("log")
    @classmethod
    def _log_name(cls, v):
        return _check_member_name(v, TABLE_SUFFIXES)

    def file_fields(self) -> dict[str, str]:
        return {"log": self.log}


Manifest = Annotated[
    DeflectionManifest | DemonstrationManifest | ScanManifest | PassLogManifest,
    Field(discriminator="kind"),
]
_MANIFEST_ADAPTER = TypeAdapter(Manifest)
_KINDS = {
    "deflection": DeflectionManifest,
    "demonstration": DemonstrationManifest,
    "scan": ScanManifest,
    "pass-log": PassLogManifest,
}


def manifest_json_schema(kind: str | None = None) -> dict:
    """JSON Schema of a manifest of ``kind`` (or of any kind, a ``oneOf``)."""
    if kind is None:
        schema = _MANIFEST_ADAPTER.json_schema()
        schema["title"] = "lfd-deburr dataset manifest (lfd-deburr/dataset@1)"
    else:
        if kind not in _KINDS:
            raise InputError("kind", f"must be one of {sorted(_KINDS)}, got {kind!r}")
        schema = _KINDS[kind].model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def export_json_schemas(folder: str | os.PathLike) -> list[Path]:
    """Write ``manifest.schema.json`` and ``manifest-<kind>.schema.json`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for kind in (None, *_KINDS):
        name = "manifest.schema.json" if kind is None else f"manifest-{kind}.schema.json"
        path = folder / name
        path.write_text(json.dumps(manifest_json_schema(kind), indent=2, sort_keys=True) + "\n")
        out.append(path)
    return out


def canonical_json(data: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no spaces): equal content, equal bytes."""
    return json.dumps(
        data, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def _pydantic_field(exc: ValidationError, prefix: str) -> InputError:
    err = exc.errors()[0]
    loc = [str(p) for p in err["loc"]]
    # drop the discriminator tag pydantic puts in front ("deflection.process.feed_mm_s")
    if loc and loc[0] in _KINDS:
        loc = loc[1:]
    where = ".".join(loc) or "manifest"
    msg = err["msg"]
    if err["type"] == "literal_error" and loc and loc[0] == "units":
        msg = (
            f"{msg}, got {err.get('input')!r}: units are fixed to mm, deg, N, s "
            "(docs/design.md §3); convert the data, the library does not"
        )
    elif err["type"] == "extra_forbidden":
        msg = "unknown field (put free-form data under 'meta')"
    elif err["type"] == "union_tag_invalid" or (err["type"] == "union_tag_not_found"):
        msg = f"{msg} (one of {sorted(_KINDS)})"
    return InputError(f"{prefix}:{where}", msg)


def read_manifest(source) -> DeflectionManifest | DemonstrationManifest | ScanManifest:
    """Parse and validate a manifest from a path, JSON text/bytes or a dict.

    Raises
    ------
    InputError
        ``"manifest.json"`` for unreadable JSON, ``"manifest.json:<field>"`` for a bad field.
    """
    prefix = MANIFEST_NAME
    if isinstance(source, os.PathLike) or (
        isinstance(source, str) and not source.lstrip().startswith("{")
    ):
        path = Path(source)
        if not path.is_file():
            raise InputError(prefix, f"missing: no {MANIFEST_NAME} in the dataset ({path})")
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise InputError(prefix, f"larger than {MAX_MANIFEST_BYTES} bytes")
        source = path.read_bytes()
    if isinstance(source, (bytes, bytearray, str)):
        data = parse_json(source, prefix)
    else:
        check_json_value(source, prefix)
        data = source
    if not isinstance(data, dict):
        raise InputError(prefix, "must be a JSON object")
    if "kind" not in data:
        raise InputError(f"{prefix}:kind", f"missing (one of {sorted(_KINDS)})")
    try:
        return _MANIFEST_ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise _pydantic_field(exc, prefix) from None


# -- JSON with limits ------------------------------------------------------------------------
class _Bad:
    """A refused JSON literal, kept in place so its path can be named."""

    def __init__(self, message: str):
        self.message = message


def _bad_constant(name: str):
    return _Bad(f"{name} is not a number JSON allows (finite numbers only)")


def _checked_float(text: str):
    value = float(text)
    if not math.isfinite(value):
        return _Bad(f"{text[:40]} overflows to infinity (largest is about 1.8e308)")
    return value


def _checked_int(text: str):
    digits = len(text.lstrip("-"))
    if digits > MAX_JSON_INT_DIGITS:
        return _Bad(f"an integer of {digits} digits (at most {MAX_JSON_INT_DIGITS})")
    return int(text)


def _json_depth(text: str) -> int:
    """Deepest nesting of ``[`` / ``{`` outside strings (no recursion, so no RecursionError)."""
    import re

    depth = deepest = 0
    for m in re.finditer(r'"(?:[^"\\]|\\.)*"|[\[\]{}]', text):
        c = m.group()
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def _where(path: list) -> str:
    return ".".join(str(p) for p in path)


def check_json_value(data: Any, label: str, max_depth: int = MAX_JSON_DEPTH) -> None:
    """Refuse a parsed JSON-like value that nests deeper than ``max_depth``, holds a
    non-finite float, an integer of more than :data:`MAX_JSON_INT_DIGITS` digits or a
    refused literal.

    Raises
    ------
    InputError
        Field ``"<label>:<path.to.value>"``.
    """
    stack = [(data, [], 1)]
    while stack:
        value, path, depth = stack.pop()
        if isinstance(value, (dict, list)):
            if depth > max_depth:
                raise InputError(
                    f"{label}:{_where(path)}" if path else label,
                    f"nested deeper than {max_depth} levels",
                )
            items = value.items() if isinstance(value, dict) else enumerate(value)
            for k, v in items:
                stack.append((v, path + [k], depth + 1))
        elif isinstance(value, _Bad):
            raise InputError(f"{label}:{_where(path)}" if path else label, value.message)
        elif isinstance(value, float) and not math.isfinite(value):
            raise InputError(
                f"{label}:{_where(path)}" if path else label,
                f"must be a finite number, got {value}",
            )
        elif (
            isinstance(value, int)
            and not isinstance(value, bool)
            and abs(value) >= 10**MAX_JSON_INT_DIGITS
        ):
            raise InputError(
                f"{label}:{_where(path)}" if path else label,
                f"an integer of more than {MAX_JSON_INT_DIGITS} digits",
            )


def parse_json(source: str | bytes, label: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Parse untrusted JSON text with limits.

    Refused, naming the place (``"<label>:meta.a.b"``): nesting deeper than ``max_depth``,
    ``NaN`` / ``Infinity`` literals, numbers that overflow to infinity (``1e309``) and
    integers of more than :data:`MAX_JSON_INT_DIGITS` digits.

    Raises
    ------
    InputError
        Field ``label`` for text that is not JSON or nests too deep, else the value's path.
    """
    if isinstance(source, (bytes, bytearray)):
        try:
            source = bytes(source).decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputError(label, f"not valid JSON ({exc})") from None
    depth = _json_depth(source)
    if depth > max_depth:
        raise InputError(label, f"nested {depth} levels deep, at most {max_depth}")
    try:
        data = json.loads(
            source, parse_constant=_bad_constant, parse_float=_checked_float, parse_int=_checked_int
        )
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise InputError(label, f"not valid JSON ({exc})") from None
    check_json_value(data, label, max_depth)
    return data


# -- tables (forces, trajectories) ----------------------------------------------------------
def read_table(
    path: str | os.PathLike,
    required: tuple[str, ...] = FORCE_REQUIRED,
    label: str | None = None,
    increasing: str | None = "t",
    min_rows: int = 2,
) -> dict[str, np.ndarray]:
    """Read a numeric table with a header row (CSV; Parquet when pyarrow is installed).

    Parameters
    ----------
    path : path-like
        The file.
    required : tuple of str
        Columns that must be present (any order; more columns are allowed).
    label : str, optional
        Name used in errors (default: the file name).
    increasing : str or None
        A column that must increase strictly (time), or None.
    min_rows : int
        Fewest data rows accepted.

    Returns
    -------
    dict[str, numpy.ndarray]
        Column name → float64 array, shape (n_rows,), in the file's units.

    Raises
    ------
    InputError
        ``"<file>:header"`` for missing/duplicate columns, ``"<file>:row R:<column>"`` for
        a non-numeric, NaN/inf or non-increasing value (R counts file lines, header = 1).
    """
    path = Path(path)
    label = label or path.name
    if not path.is_file():
        raise InputError(label, "missing: the manifest names it but the dataset has no such file")
    if path.suffix.lower() == ".parquet":
        names, data, first_row = _read_parquet(path, label)
    else:
        names, data, first_row = _read_csv_table(path, label)
    missing = [c for c in required if c not in names]
    if missing:
        raise InputError(
            f"{label}:header",
            f"missing column(s) {', '.join(missing)}; "
            f"required: {','.join(required)}; found: {','.join(names)}",
        )
    if data.shape[0] < min_rows:
        raise InputError(label, f"needs at least {min_rows} data rows, got {data.shape[0]}")
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            f"{label}:row {r + first_row}:{names[c]}", f"must be a finite number, got {data[r, c]}"
        )
    cols = {n: np.ascontiguousarray(data[:, i]) for i, n in enumerate(names)}
    if increasing is not None and increasing in cols:
        steps = np.diff(cols[increasing])
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0)) + 1
            raise InputError(
                f"{label}:row {i + first_row}:{increasing}",
                f"must increase strictly; {cols[increasing][i]:.9g} follows "
                f"{cols[increasing][i - 1]:.9g}",
            )
    return cols


def _check_header(names: list[str], label: str) -> list[str]:
    names = [n.strip().lower() for n in names]
    if any(not n for n in names):
        raise InputError(f"{label}:header", "has an empty column name")
    seen = set()
    for n in names:
        if n in seen:
            raise InputError(f"{label}:header", f"column {n!r} appears twice")
        seen.add(n)
    return names


def _read_csv_table(path: Path, label: str):
    # streamed line by line: memory is bounded by the rows kept, not by the file
    from lfd_deburr.metrology.io import (
        MAX_COLUMNS,
        MAX_LINE_CHARS,
        RowProblem,
        open_data_file,
        read_line,
        read_rows,
    )

    try:
        with open_data_file(path, label) as fh:
            header = read_line(fh) or ""
            if len(header) > MAX_LINE_CHARS:
                raise InputError(f"{label}:header", f"longer than {MAX_LINE_CHARS} characters")
            if not header.strip():
                raise InputError(f"{label}:header", "the file is empty or has no header row")
            _check_separator(header, label)
            names = _check_header(header.split(","), label)
            if len(names) > MAX_COLUMNS:
                raise InputError(
                    f"{label}:header", f"has {len(names)} columns, at most {MAX_COLUMNS}"
                )
            try:
                float(names[0])
                numeric_header = True
            except ValueError:
                numeric_header = False
            if numeric_header:
                raise InputError(
                    f"{label}:header",
                    "the first row must name the columns "
                    f"(e.g. {','.join(FORCE_REQUIRED)}), got numbers",
                )
            # trailing blank lines are allowed; a blank line inside the data is an error
            # of its row
            try:
                data = read_rows(
                    fh,
                    first_line=2,
                    delimiter=",",
                    ncols=len(names),
                    max_rows=max(1, MAX_TABLE_CELLS // len(names)),
                    blank="trailing",
                )
            except RowProblem as exc:
                where = f"{label}:row {exc.line}"
                if exc.column is not None and exc.column >= 0:
                    raise InputError(f"{where}:{names[exc.column]}", exc.message) from None
                if exc.message.startswith("has "):
                    count = exc.message.split(", expected")[0]
                    hint = ""
                    if _value_count(count) > len(names):
                        hint = (
                            "; decimal commas (0,25) split a number in two: write decimals with '.'"
                        )
                    raise InputError(
                        where, f"{count}, the header has {len(names)} columns{hint}"
                    ) from None
                raise InputError(where, exc.message) from None
    except UnicodeDecodeError:
        raise InputError(label, "not a UTF-8 text CSV file") from None
    except OSError as exc:
        raise InputError(label, f"cannot read: {exc}") from None
    return names, data.reshape(-1, len(names)), 2


def _check_separator(header: str, label: str) -> None:
    """Name a ';'- or tab-separated export (a spreadsheet's "CSV" in many locales)."""
    if "," in header:
        return
    for sep, name in ((";", "';'"), ("\t", "tab")):
        if sep in header:
            raise InputError(
                f"{label}:header",
                f"the file is {name}-separated; lfd-deburr "
                "reads comma-separated CSV with '.' decimals (export as "
                "'CSV, comma-delimited')",
            )


def _value_count(text: str) -> int:
    """The N of a ``"has N values"`` row problem (0 when it cannot be read)."""
    try:
        return int(text.split()[1])
    except (IndexError, ValueError):
        return 0


#: Forces whose largest |fn| stays below this (N) were most likely logged in kN.
KILONEWTON_HINT_N = 1.0
#: Share of rows with fn below −NEGATIVE_FN_NOISE_N from which the sign is taken as flipped.
NEGATIVE_FN_SHARE = 0.8
NEGATIVE_FN_NOISE_N = 0.5


def check_force_plausibility(table: dict, label: str) -> None:
    """Refuse forces whose unit or sign is implausible, with the likely cause.

    The normal force ``fn`` (N) is positive while the tool presses on the material. A log
    whose |fn| never reaches :data:`KILONEWTON_HINT_N` was most likely written in kN; one
    whose fn is clearly negative in :data:`NEGATIVE_FN_SHARE` of its rows has its sign
    flipped (a sensor axis pointing the other way).

    Raises
    ------
    InputError
        ``"<file>:fn"`` with the hint.
    """
    fn = table["fn"]
    peak = float(np.abs(fn).max()) if fn.size else 0.0
    if 0.0 < peak < KILONEWTON_HINT_N:
        raise InputError(
            f"{label}:fn",
            f"fn never exceeds {KILONEWTON_HINT_N:g} N (largest "
            f"|fn| = {peak:.4g}): is it in kN? Forces are in N",
        )
    negative = float(np.mean(fn < -NEGATIVE_FN_NOISE_N)) if fn.size else 0.0
    if negative >= NEGATIVE_FN_SHARE:
        raise InputError(
            f"{label}:fn",
            f"fn is negative in {100 * negative:.0f} % of rows: "
            "is the sign flipped? fn is positive (N) while the tool presses on "
            "the material",
        )


def _read_parquet(path: Path, label: str):
    # Parquet is optional: the project does not depend on pyarrow; CSV is the format.
    if importlib.util.find_spec("pyarrow") is None:
        raise InputError(
            label,
            "Parquet needs the 'pyarrow' package, which is not installed; give the table as CSV",
        )
    import pyarrow.parquet as pq  # pragma: no cover - not installed in this project

    try:  # pragma: no cover
        table = pq.read_table(path)
    except Exception as exc:  # pragma: no cover
        raise InputError(label, f"not a readable Parquet file: {exc}") from None
    names = _check_header(list(table.column_names), label)  # pragma: no cover
    try:  # pragma: no cover
        data = np.column_stack(
            [
                np.asarray(table.column(i).to_numpy(), dtype=np.float64)
                for i in range(table.num_columns)
            ]
        )
    except (TypeError, ValueError) as exc:  # pragma: no cover
        raise InputError(label, f"has a non-numeric column: {exc}") from None
    return names, data, 2  # pragma: no cover


# -- zip bundles ---------------------------------------------------------------------------
def _member_problem(name: str) -> str | None:
    if not name:
        return "empty name"
    if "\\" in name:
        return "backslash in the path (use '/')"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return "absolute path"
    if any(p == ".." for p in PurePosixPath(name).parts):
        return "path escapes the folder ('..')"
    if "\x00" in name:
        return "NUL in the name"
    return None


def _over_ratio(size: int, packed: int, max_ratio: float | None) -> bool:
    return max_ratio is not None and size > RATIO_FLOOR_BYTES and size > max_ratio * max(packed, 1)


def _ratio_message(size: int, packed: int, max_ratio: float) -> str:
    return (
        f"refused: {size} bytes from {packed} compressed bytes is a ratio over "
        f"{max_ratio:g}:1 (a zip bomb?); at most {max_ratio:g}:1 per member"
    )


def safe_extract_zip(
    zip_path: str | os.PathLike,
    dest_dir: str | os.PathLike,
    max_member_bytes: int = MAX_MEMBER_BYTES,
    max_total_bytes: int = MAX_TOTAL_BYTES,
    max_members: int = MAX_MEMBERS,
    max_ratio: float | None = MAX_RATIO,
) -> list[Path]:
    """Extract a zip bundle into ``dest_dir`` without trusting anything in it.

    Refused: absolute paths, ``..`` components, backslashes, symlinks and other special
    files, encrypted members, duplicate names, more than ``max_members`` members, members
    (or a total) larger than the limits, and members over :data:`RATIO_FLOOR_BYTES` that
    inflate more than ``max_ratio`` times their compressed size — checked on the declared
    sizes first and again on the bytes actually decompressed (a zip bomb can lie in its
    header).

    Parameters
    ----------
    zip_path : path-like
        The ``.zip`` file.
    dest_dir : path-like
        Destination folder (created); members land only below it.
    max_member_bytes, max_total_bytes : int
        Largest uncompressed member and total (bytes).
    max_members : int
        Most entries (files and folders).
    max_ratio : float or None
        Largest uncompressed / compressed size of a member bigger than
        :data:`RATIO_FLOOR_BYTES` (None: no ratio limit).

    Returns
    -------
    list of Path
        The extracted files.

    Raises
    ------
    InputError
        Field ``"<zip name>"`` or ``"<zip name>:<member>"``; nothing is left half-written
        (a failed member is removed).
    """
    zip_path = Path(zip_path)
    label = zip_path.name
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    root = dest.resolve()
    try:
        zf = zipfile.ZipFile(zip_path)
    except FileNotFoundError:
        raise InputError(label, "no such file") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(label, f"not a readable zip file ({exc})") from None
    written: list[Path] = []
    with zf:
        infos = zf.infolist()
        if len(infos) > max_members:
            raise InputError(label, f"has {len(infos)} entries, at most {max_members} allowed")
        seen: set[str] = set()
        declared = 0
        for info in infos:
            name = info.filename
            problem = _member_problem(name)
            if problem:
                raise InputError(f"{label}:{name}", f"refused: {problem}")
            mode = (info.external_attr >> 16) & 0xFFFF
            if mode and stat.S_ISLNK(mode):
                raise InputError(f"{label}:{name}", "refused: symbolic link")
            # many writers store permission bits only (no file type): that is a plain file
            if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise InputError(f"{label}:{name}", "refused: not a regular file")
            if info.flag_bits & 0x1:
                raise InputError(f"{label}:{name}", "refused: encrypted member")
            key = str(PurePosixPath(name)).rstrip("/").lower()
            if key in seen:
                raise InputError(f"{label}:{name}", "refused: duplicate member name")
            seen.add(key)
            if info.file_size > max_member_bytes:
                raise InputError(
                    f"{label}:{name}",
                    f"refused: {info.file_size} bytes "
                    f"uncompressed, at most {max_member_bytes} per member",
                )
            declared += info.file_size
            if declared > max_total_bytes:
                raise InputError(
                    label, f"refused: more than {max_total_bytes} bytes uncompressed in total"
                )
            if _over_ratio(info.file_size, info.compress_size, max_ratio):
                raise InputError(
                    f"{label}:{name}", _ratio_message(info.file_size, info.compress_size, max_ratio)
                )
        total = 0
        for info in infos:
            target = (root / info.filename).resolve()
            if target != root and root not in target.parents:
                raise InputError(f"{label}:{info.filename}", "refused: path escapes the folder")
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            size = 0
            try:
                with zf.open(info) as src, open(target, "xb") as dst:
                    while True:
                        chunk = src.read(1 << 20)
                        if not chunk:
                            break
                        size += len(chunk)
                        total += len(chunk)
                        # the declared size may lie: count what actually comes out
                        if size > max_member_bytes or size > info.file_size:
                            raise InputError(
                                f"{label}:{info.filename}",
                                "refused: "
                                "decompresses to more bytes than declared or "
                                f"allowed ({max_member_bytes})",
                            )
                        if total > max_total_bytes:
                            raise InputError(
                                label,
                                f"refused: more than {max_total_bytes} bytes uncompressed in total",
                            )
                        if _over_ratio(size, info.compress_size, max_ratio):
                            raise InputError(
                                f"{label}:{info.filename}",
                                _ratio_message(size, info.compress_size, max_ratio),
                            )
                        dst.write(chunk)
            except InputError:
                target.unlink(missing_ok=True)
                raise
            except FileExistsError:
                raise InputError(
                    f"{label}:{info.filename}", "refused: the destination already has this file"
                ) from None
            except (
                zipfile.BadZipFile,
                OSError,
                EOFError,
                RuntimeError,
                NotImplementedError,
            ) as exc:
                target.unlink(missing_ok=True)
                raise InputError(f"{label}:{info.filename}", f"cannot extract: {exc}") from None
            written.append(target)
    return written


# -- the dataset -------------------------------------------------------------------------------
class Dataset:
    """A validated dataset: its manifest, files, content hash and loaded arrays.

    Attributes
    ----------
    manifest : DeflectionManifest | DemonstrationManifest | ScanManifest
        The validated manifest.
    root : Path
        The folder holding ``manifest.json``.
    files : dict[str, Path]
        Every file the manifest names: file name (as in the manifest) → path.
    sha256 : str
        Hex digest over the canonical manifest JSON and the named files' bytes: the same
        content (wherever it lives, zipped or not) gives the same hash.
    forces : dict[str, numpy.ndarray] or None
        ``deflection``: the force log, column → (n,) array (s, mm, N, ...).
    trajectory : dict[str, numpy.ndarray] or None
        ``demonstration``: t (s), p (mm), dc (mm), fn, ft (N), ...
    log : dict[str, numpy.ndarray] or None
        ``pass-log``: counter, t (s), fn, ft (N), dz, dv, dx (mm, deg, mm), flags, ...
    scan_points, pre_scan_points : numpy.ndarray, shape (N, 3), or None
        The scans (mm, scan coordinates).
    """

    def __init__(
        self,
        manifest,
        root: Path,
        files: dict[str, Path],
        sha256: str,
        forces=None,
        trajectory=None,
        scan_points=None,
        pre_scan_points=None,
        owned_dir: Path | None = None,
        log=None,
    ):
        self.manifest = manifest
        self.root = root
        self.files = files
        self.sha256 = sha256
        self.forces = forces
        self.trajectory = trajectory
        self.log = log
        self.scan_points = scan_points
        self.pre_scan_points = pre_scan_points
        self._owned_dir = owned_dir

    @property
    def kind(self) -> str:
        return self.manifest.kind

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def id(self) -> str:
        """Short content id: the first 16 hex digits of :attr:`sha256`."""
        return self.sha256[:16]

    def __repr__(self) -> str:
        return f"Dataset(kind={self.kind!r}, name={self.name!r}, sha256={self.sha256[:12]}…)"

    def close(self) -> None:
        """Remove the temporary folder a ``.zip`` was extracted into (no-op for folders)."""
        if self._owned_dir is not None:
            shutil.rmtree(self._owned_dir, ignore_errors=True)
            self._owned_dir = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def scan_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit vectors (across x, along y, normal z) of the process frame in scan coordinates."""
        along = np.asarray(self.manifest.scan_direction, dtype=np.float64)
        along /= np.linalg.norm(along)
        up = np.asarray(self.manifest.normal, dtype=np.float64)
        up = up - (up @ along) * along
        up /= np.linalg.norm(up)
        return np.cross(along, up), along, up

    def reference(self):
        """The desired surface (:class:`~lfd_deburr.metrology.Reference`) of a scan dataset.

        Built by :func:`lfd_deburr.metrology.reference.build_reference` from the manifest's
        ``reference`` (a mesh path is taken relative to :attr:`root`).
        """
        from lfd_deburr.metrology.reference import build_reference

        if self.scan_points is None:
            raise InputError("kind", f"a {self.kind!r} dataset has no scan")
        spec = self.manifest.reference.model_dump(exclude_none=True)
        return build_reference(spec, points=self.scan_points, base_dir=self.root)

    def summary(self) -> dict[str, Any]:
        """JSON-ready facts about the dataset (counts, ranges in mm, N, s; file sizes)."""
        out: dict[str, Any] = {
            "format": DATASET_FORMAT,
            "kind": self.kind,
            "name": self.name,
            "sha256": self.sha256,
            "id": self.id,
            "files": {n: {"bytes": p.stat().st_size} for n, p in self.files.items()},
        }
        proc = getattr(self.manifest, "process", None)
        if proc is not None:
            out["process"] = proc.model_dump(exclude_none=True)

        def rng(a):
            return [float(np.min(a)), float(np.max(a))]

        if self.forces is not None:
            f = self.forces
            out.update(
                {
                    "n_force_samples": int(f["t"].size),
                    "t_range_s": rng(f["t"]),
                    "y_range_mm": rng(f["y"]),
                    "fn_range_n": rng(f["fn"]),
                    "ft_range_n": rng(f["ft"]),
                    "force_columns": list(f),
                }
            )
        if self.trajectory is not None:
            f = self.trajectory
            out.update(
                {
                    "n_samples": int(f["t"].size),
                    "t_range_s": rng(f["t"]),
                    "p_range_mm": rng(f["p"]),
                    "dc_range_mm": rng(f["dc"]),
                    "fn_range_n": rng(f["fn"]),
                    "ft_range_n": rng(f["ft"]),
                    "columns": list(f),
                }
            )
        if self.log is not None:
            f = self.log
            out.update(
                {
                    "n_cycles": int(f["t"].size),
                    "t_range_s": rng(f["t"]),
                    "fn_range_n": rng(f["fn"]),
                    "dz_range_mm": rng(f["dz"]),
                    "dv_range_deg": rng(f["dv"]),
                    "columns": list(f),
                }
            )
        if self.scan_points is not None:
            across, along, _ = self.scan_frame()
            finite = np.isfinite(self.scan_points).all(axis=1)
            pts = self.scan_points[finite]
            out.update(
                {
                    "n_scan_points": int(self.scan_points.shape[0]),
                    "scan_y_range_mm": rng(pts @ along),
                    "scan_x_range_mm": rng(pts @ across),
                }
            )
            if not finite.all():
                out["n_nonfinite_points"] = int((~finite).sum())
        if self.pre_scan_points is not None:
            out["n_pre_scan_points"] = int(self.pre_scan_points.shape[0])
        derived = self.manifest.meta.get("derived_from")
        if isinstance(derived, dict):  # a pass-derived dataset's provenance (design §10)
            out["derived_from"] = derived
        return out


def _find_root(folder: Path) -> Path:
    """The folder holding manifest.json: ``folder`` itself or its single sub-folder."""
    if (folder / MANIFEST_NAME).is_file():
        return folder
    subs = [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("__MACOSX")]
    if len(subs) == 1 and (subs[0] / MANIFEST_NAME).is_file():
        return subs[0]
    raise InputError(
        MANIFEST_NAME,
        "missing: the dataset has no manifest.json at its top level (or in its only folder)",
    )


def _content_hash(manifest_data: dict, files: dict[str, Path]) -> str:
    h = hashlib.sha256()
    h.update(b"lfd-deburr/dataset@1\0manifest\0")
    h.update(canonical_json(manifest_data))
    for name in sorted(files):
        fh = hashlib.sha256()
        with open(files[name], "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                fh.update(chunk)
        h.update(b"\0file\0" + name.encode("utf-8") + b"\0" + fh.digest())
    return h.hexdigest()


def _read_points(path: Path, label: str, allow_nonfinite: bool = False) -> np.ndarray:
    from lfd_deburr.metrology.io import read_scan

    if not path.is_file():
        raise InputError(label, "missing: the manifest names it but the dataset has no such file")
    try:
        return read_scan(path, allow_nonfinite=allow_nonfinite)
    except InputError as exc:
        # name the file as the manifest does, not by its temporary absolute path
        raise InputError(label, exc.message) from None


def _check_overlap(
    forces: dict, points: np.ndarray, along: np.ndarray, forces_name: str, scan_name: str
) -> None:
    y_f = forces["y"]
    y_s = points @ along
    lo, hi = max(y_f.min(), y_s.min()), min(y_f.max(), y_s.max())
    if not hi > lo:
        raise InputError(
            f"{forces_name}:y",
            f"the force log (y {y_f.min():.6g} .. "
            f"{y_f.max():.6g} mm) and {scan_name} (y {y_s.min():.6g} .. "
            f"{y_s.max():.6g} mm along the scan direction) do not overlap in y",
        )


def read_dataset(
    path: str | os.PathLike, extract_to: str | os.PathLike | None = None, on_read=None, **zip_limits
) -> Dataset:
    """Read and validate a dataset folder or ``.zip`` bundle.

    Parameters
    ----------
    path : path-like
        A folder with ``manifest.json``, or a ``.zip`` holding one (at its top level or in
        its only folder).
    extract_to : path-like, optional
        Where to unpack a zip (must be empty or missing). By default a temporary folder
        that :meth:`Dataset.close` removes.
    on_read : callable, optional
        Called with each file's name (as in the manifest) before it is read, e.g. to say
        which file a crashed reader was reading.
    **zip_limits
        ``max_member_bytes``, ``max_total_bytes``, ``max_members``, ``max_ratio`` for
        :func:`safe_extract_zip`.

    Returns
    -------
    Dataset
        With every named file checked and its arrays loaded.

    Raises
    ------
    InputError
        Naming the file and field or row (see the module docstring).
    """
    path = Path(path)
    owned = None
    if path.is_file() and path.suffix.lower() == ".zip":
        if extract_to is None:
            owned = Path(tempfile.mkdtemp(prefix="lfd-dataset-"))
            dest = owned
        else:
            dest = Path(extract_to)
        try:
            safe_extract_zip(path, dest, **zip_limits)
            ds = _read_folder(dest, owned, on_read)
        except BaseException:
            if owned is not None:
                shutil.rmtree(owned, ignore_errors=True)
            raise
        return ds
    if path.is_dir():
        return _read_folder(path, None, on_read)
    if path.is_file() and path.name == MANIFEST_NAME:
        return _read_folder(path.parent, None, on_read)
    if not path.exists():
        raise InputError(str(path), "no such dataset folder or .zip file")
    raise InputError(str(path), "a dataset is a folder with manifest.json or a .zip bundle")


def _read_folder(folder: Path, owned: Path | None, on_read=None) -> Dataset:
    def reading(name: str) -> None:
        if on_read is not None:
            on_read(name)

    root = _find_root(folder)
    reading(MANIFEST_NAME)
    manifest = read_manifest(root / MANIFEST_NAME)
    names = manifest.file_fields()
    files: dict[str, Path] = {}
    resolved_root = root.resolve()
    for role, name in names.items():
        p = root / name
        if not p.is_file():
            raise InputError(
                name, f"missing: the manifest's {role!r} names it but the dataset has no such file"
            )
        rp = p.resolve()
        if resolved_root not in rp.parents:  # a symlink inside a plain folder
            raise InputError(name, "refused: resolves outside the dataset folder")
        files[name] = p
    forces = trajectory = scan_points = pre_points = log = None
    if manifest.kind == "deflection":
        reading(manifest.forces)
        forces = read_table(files[manifest.forces], FORCE_REQUIRED, label=manifest.forces)
        check_force_plausibility(forces, manifest.forces)
    elif manifest.kind == "demonstration":
        reading(manifest.trajectory)
        trajectory = read_table(
            files[manifest.trajectory], TRAJECTORY_REQUIRED, label=manifest.trajectory, min_rows=3
        )
        check_force_plausibility(trajectory, manifest.trajectory)
    elif manifest.kind == "pass-log":
        reading(manifest.log)
        log = read_table(
            files[manifest.log], PASS_LOG_REQUIRED, label=manifest.log, increasing=None, min_rows=1
        )
    if manifest.kind in ("deflection", "scan"):
        reading(manifest.scan)
        # a scanner's no-return points (NaN/inf) are kept in a report-only scan: the report
        # drops and counts them (or refuses the scan when asked to be strict); training
        # data must be finite
        scan_points = _read_points(
            files[manifest.scan], manifest.scan, allow_nonfinite=manifest.kind == "scan"
        )
        if manifest.pre_scan:
            reading(manifest.pre_scan)
            pre_points = _read_points(files[manifest.pre_scan], manifest.pre_scan)
    manifest_data = manifest.model_dump(mode="json")
    ds = Dataset(
        manifest,
        root,
        files,
        _content_hash(manifest_data, files),
        forces=forces,
        trajectory=trajectory,
        scan_points=scan_points,
        pre_scan_points=pre_points,
        owned_dir=owned,
        log=log,
    )
    if forces is not None:
        _, along, _ = ds.scan_frame()
        _check_overlap(forces, scan_points, along, manifest.forces, manifest.scan)
    return ds


def _main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin script entry
    """``python -m lfd_deburr.training.datasets [FOLDER]``: write the JSON Schemas."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    folder = Path(args[0]) if args else Path(__file__).resolve().parents[2] / "data" / "schema"
    for p in export_json_schemas(folder):
        print(p)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
