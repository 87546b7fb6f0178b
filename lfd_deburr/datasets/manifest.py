"""The manifest of a dataset ``lfd-deburr/dataset@1``: its schema, reading and JSON Schema export.

``manifest.json`` names the dataset's kind, its units (fixed, docs/design.md §3) and its
files. :func:`read_manifest` validates one; ``python -m lfd_deburr.datasets.manifest
[FOLDER]`` writes the JSON Schemas (``data/schema/``).
"""

from __future__ import annotations

import json
import math
import os
from abc import abstractmethod
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from lfd_deburr.datasets.json_limits import check_json_value, parse_json
from lfd_deburr.datasets.tables import TABLE_SUFFIXES
from lfd_deburr.errors import InputError, input_error_from

__all__ = [
    "DATASET_FORMAT",
    "MANIFEST_NAME",
    "MAX_MANIFEST_BYTES",
    "FORCE_REQUIRED",
    "FORCE_OPTIONAL",
    "TRAJECTORY_REQUIRED",
    "PASS_LOG_REQUIRED",
    "UNITS",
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
    "read_manifest",
    "manifest_json_schema",
    "export_json_schemas",
]

DATASET_FORMAT = "lfd-deburr/dataset@1"
MANIFEST_NAME = "manifest.json"
#: The only units a manifest may declare (docs/design.md §3): nothing is converted.
UNITS = {"length": "mm", "angle": "deg", "force": "N", "time": "s"}
#: Largest manifest.json accepted (bytes): a manifest is a few kB.
MAX_MANIFEST_BYTES = 1024 * 1024
#: Columns every force log has: time (s), feed position (mm), normal and tangential force (N).
FORCE_REQUIRED = ("t", "y", "fn", "ft")
#: Known optional columns: the raw wrench (N, N·m), pose (mm, deg), correction in force
#: (mm, deg, mm) and, for demonstrations, depth and position (mm).
FORCE_OPTIONAL = ("fx", "fy", "fz", "tx", "ty", "tz", "z", "v", "dz", "dv", "dx")
#: Columns of a demonstration trajectory: s, mm (tangential position), mm (depth of cut), N, N.
TRAJECTORY_REQUIRED = ("t", "p", "dc", "fn", "ft")
PASS_LOG_REQUIRED = ("counter", "t", "fn", "ft", "dz", "dv", "dx", "flags")

SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts", ".csv", ".npy")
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


def _manifest_message(err: dict, loc: list[str]) -> str:
    """Pydantic's message of a manifest problem, with the hint a user needs."""
    msg = err["msg"]
    if err["type"] == "literal_error" and loc and loc[0] == "units":
        return (
            f"{msg}, got {err.get('input')!r}: units are fixed to mm, deg, N, s "
            "(docs/design.md §3); convert the data, the library does not"
        )
    if err["type"] == "extra_forbidden":
        return "unknown field (put free-form data under 'meta')"
    if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
        return f"{msg} (one of {sorted(_KINDS)})"
    return msg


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
        raise input_error_from(
            exc, prefix, separator=":", skip_tags=_KINDS, message=_manifest_message
        ) from None


def _main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin script entry
    """``python -m lfd_deburr.datasets.manifest [FOLDER]``: write the JSON Schemas."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    folder = Path(args[0]) if args else Path(__file__).resolve().parents[2] / "data" / "schema"
    for p in export_json_schemas(folder):
        print(p)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
