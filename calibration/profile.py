"""Calibration profiles: every number the compensator and the metrology use about one cell.

A profile is a validated pydantic model stored as TOML (``calibration/profiles/*.toml``;
``default.toml`` documents every field). A model artifact or a session records which
profile it used by :meth:`CalibrationProfile.content_hash`, which depends on the values
only, never on the file's formatting or comments.

Frames and units follow docs/design.md §3: process frame y = feed, z = outward surface normal,
x = across the cut; length mm, angle deg, force N, torque N·m, mass kg.

    from calibration.profile import load_profile, save_profile
    profile = load_profile("calibration/profiles/default.toml")
    profile.tool_offset.dx, profile.tool_offset.dz          # mm (docs/design.md §4.4)
    profile.content_hash()                                  # "sha256:..."
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from lfd_deburr.errors import InputError, input_error_from

__all__ = [
    "SCHEMA_VERSION",
    "DEFAULT_PROFILE_PATH",
    "ToolOffset",
    "FTSensor",
    "Scanner",
    "CalibrationProfile",
    "default_profile",
    "load_profile",
    "save_profile",
    "profile_from_dict",
    "ORTHONORMAL_TOLERANCE",
]

#: Version of the profile schema written to and required in every profile file.
SCHEMA_VERSION: Final = 1

#: The documented default profile shipped with the package.
DEFAULT_PROFILE_PATH = Path(__file__).resolve().parent / "profiles" / "default.toml"

#: Largest entry of |RᵀR − I| (and |det R − 1|) accepted for a rotation matrix. Loose enough
#: for matrices printed with ~9 significant digits by other tools, tight enough to reject a
#: scaled or sheared matrix.
ORTHONORMAL_TOLERANCE = 1e-6

_IDENTITY_3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_IDENTITY_4 = (
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)


def _check_rotation(matrix: np.ndarray) -> None:
    """Raise ``ValueError`` unless ``matrix`` (3, 3) is orthonormal with det +1."""
    if not np.isfinite(matrix).all():
        raise ValueError("must contain finite numbers only")
    largest = float(np.max(np.abs(matrix)))
    if largest > 1.0 + ORTHONORMAL_TOLERANCE:  # no entry of a rotation exceeds 1
        raise ValueError(f"must be orthonormal (RᵀR = I); an entry is {largest:.3g}, above 1")
    error = float(np.max(np.abs(matrix.T @ matrix - np.eye(3))))
    if error > ORTHONORMAL_TOLERANCE:
        raise ValueError(
            f"must be orthonormal (RᵀR = I); largest deviation is {error:.3g} "
            f"> {ORTHONORMAL_TOLERANCE:g}"
        )
    det = float(np.linalg.det(matrix))
    if abs(det - 1.0) > ORTHONORMAL_TOLERANCE:
        raise ValueError(f"must be a proper rotation (det = +1), got det = {det:.6g}")


def _square(value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"must be a {n}×{n} matrix of numbers") from None
    if arr.shape != (n, n):
        raise ValueError(
            f"must be a {n}×{n} matrix (a list of {n} rows of {n}), got shape {arr.shape}"
        )
    return arr


class _Strict(BaseModel):
    # extra="forbid": a misspelt key in a hand-edited TOML file is an error, not ignored.
    # allow_inf_nan=False: TOML has nan/inf literals; no calibration value may be one.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ToolOffset(_Strict):
    """Tool-tip offset from the robot's rotation origin, at tilt v = 0 (docs/design.md §4.4).

    The tool tip is at ``p = O + R(v) · (dx, dz)`` in the process x–z plane, with R(v) from
    :func:`calibration.tool.tilt_rotation`.
    """

    dx: float = Field(0.0, description="offset across the cut, along process x (mm)")
    dz: float = Field(0.0, description="offset along the outward normal, process z (mm)")


class FTSensor(_Strict):
    """Force/torque sensor: its orientation in the process frame, bias and tool gravity."""

    rotation_to_process: tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
    ] = Field(
        _IDENTITY_3,
        description="R (3×3) mapping sensor-frame vectors into the process frame: "
        "v_process = R · v_sensor; orthonormal, det +1",
    )
    bias: tuple[float, float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        description="reading with no load and no gravity: fx, fy, fz (N), tx, ty, tz (N·m), "
        "sensor frame",
    )
    tool_mass: float = Field(0.0, ge=0.0, description="mass carried beyond the sensor (kg)")
    tool_com: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="centre of mass of that load, sensor frame (mm)"
    )

    @field_validator("rotation_to_process", mode="before")
    @classmethod
    def _rotation(cls, value: Any) -> Any:
        _check_rotation(_square(value, 3))
        return value

    @field_validator("bias", "tool_com", mode="before")
    @classmethod
    def _vector_length(cls, value: Any, info) -> Any:
        # Without this a short list reports "bias.3: Field required", which reads oddly.
        n = 6 if info.field_name == "bias" else 3
        if isinstance(value, (list, tuple)) and len(value) != n:
            raise ValueError(f"must have {n} values, got {len(value)}")
        return value


class Scanner(_Strict):
    """Laser scanner: where its points land in the process frame, and how densely it scans."""

    to_workpiece: tuple[
        tuple[float, float, float, float],
        tuple[float, float, float, float],
        tuple[float, float, float, float],
        tuple[float, float, float, float],
    ] = Field(
        _IDENTITY_4,
        description="T (4×4 rigid, translation in mm) mapping scanner/measuring-frame points "
        "into the workpiece process frame: [p_process; 1] = T · [p_scanner; 1]",
    )
    line_spacing: float = Field(
        0.1, gt=0.0, description="distance between neighbouring scan lines (mm)"
    )

    @field_validator("to_workpiece", mode="before")
    @classmethod
    def _rigid(cls, value: Any) -> Any:
        matrix = _square(value, 4)
        if not np.isfinite(matrix).all():
            raise ValueError("must contain finite numbers only")
        if np.max(np.abs(matrix[3] - (0.0, 0.0, 0.0, 1.0))) > 0.0:
            raise ValueError(f"last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
        try:
            _check_rotation(matrix[:3, :3])
        except ValueError as exc:
            raise ValueError(f"upper-left 3×3 block {exc}") from None
        return value


class CalibrationProfile(_Strict):
    """One cell's calibration (docs/design.md §3 frames, §4.4 tool offset). See ``default.toml``.

    Attributes
    ----------
    schema_version : int
        Profile schema version; this code reads version 1.
    cell_name : str
        Which cell (robot + spindle + sensors) the numbers belong to.
    notes : str
        Free text: who calibrated, when, with what.
    force_limit : float
        Normal force (N) at and above which the correction goes back to zero at the rate
        limit (flag ``force_limit``; 40 N in the thesis).
    tool_offset : ToolOffset
        (dx, dz) in mm.
    ft_sensor : FTSensor
        Sensor-to-process rotation, bias (N, N·m), tool mass (kg) and centre of mass (mm).
    scanner : Scanner
        Scanner-to-workpiece transform (4×4, mm) and scan line spacing (mm).
    """

    schema_version: Literal[1] = Field(SCHEMA_VERSION, description="profile schema version")
    cell_name: str = Field("default", min_length=1, description="name of the cell")
    notes: str = Field("", description="free text: who calibrated, when, how")
    force_limit: float = Field(
        40.0, gt=0.0, description="normal force at and above which the correction returns to 0 (N)"
    )
    tool_offset: ToolOffset = Field(default_factory=ToolOffset)
    ft_sensor: FTSensor = Field(default_factory=FTSensor)
    scanner: Scanner = Field(default_factory=Scanner)

    # -- convenient views -------------------------------------------------------------------
    @property
    def d_x(self) -> float:
        """Tool-tip offset along process x (mm)."""
        return self.tool_offset.dx

    @property
    def d_z(self) -> float:
        """Tool-tip offset along process z (mm)."""
        return self.tool_offset.dz

    def sensor_rotation(self) -> np.ndarray:
        """Sensor-to-process rotation, shape (3, 3): ``v_process = R @ v_sensor``."""
        return np.array(self.ft_sensor.rotation_to_process, dtype=float)

    def scanner_transform(self) -> np.ndarray:
        """Scanner-to-workpiece rigid transform, shape (4, 4), translation in mm."""
        return np.array(self.scanner.to_workpiece, dtype=float)

    # -- identity ---------------------------------------------------------------------------
    def canonical_json(self) -> str:
        """The profile as canonical JSON: sorted keys, no whitespace, floats as ``repr``.

        Two profiles with equal values give the same text whatever their TOML formatting
        (``1`` vs ``1.0``, key order, comments, ``-0.0`` vs ``0.0``).
        """
        return json.dumps(
            _normalise_zeros(self.model_dump(mode="json")),
            sort_keys=True,
            separators=(",", ":"),
            ensure_ascii=False,
            allow_nan=False,
        )

    def content_hash(self) -> str:
        """``"sha256:<hex>"`` of :meth:`canonical_json`; record it with artifacts/sessions."""
        digest = hashlib.sha256(self.canonical_json().encode("utf-8")).hexdigest()
        return f"sha256:{digest}"

    def updated(self, **changes: Any) -> CalibrationProfile:
        """A validated copy with top-level fields or whole sections replaced.

        Sections may be given as models or dicts; a dict is merged into the existing
        section, so ``updated(tool_offset={"dx": 1.5})`` keeps ``dz``.

        Raises
        ------
        InputError
            If the result is invalid; ``field`` is the dotted key (e.g. ``tool_offset.dx``).
        """
        data = self.model_dump()
        for key, value in changes.items():
            if isinstance(value, BaseModel):
                value = value.model_dump()
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return profile_from_dict(data)


def _normalise_zeros(value: Any) -> Any:
    """Replace -0.0 by 0.0 (equal values, different text) recursively."""
    if isinstance(value, float):
        return value + 0.0
    if isinstance(value, dict):
        return {k: _normalise_zeros(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_normalise_zeros(v) for v in value]
    return value


def profile_from_dict(data: dict, source: str = "") -> CalibrationProfile:
    """Validate a profile given as a mapping (e.g. parsed TOML or a JSON request body).

    Parameters
    ----------
    data : dict
        Keys as in ``default.toml``.
    source : str
        Where the data came from (a file name), prefixed to the error's field.

    Returns
    -------
    CalibrationProfile

    Raises
    ------
    InputError
        ``field`` is ``"<source>:<dotted.key>"`` of the first problem; the message lists all.
    """
    if not isinstance(data, dict):
        raise InputError(source or "profile", f"must be a table/object, got {type(data).__name__}")
    version = data.get("schema_version")
    if version is not None and version != SCHEMA_VERSION:
        where = f"{source}:schema_version" if source else "schema_version"
        raise InputError(
            where, f"this version reads schema_version {SCHEMA_VERSION}, got {version!r}"
        )
    try:
        return CalibrationProfile.model_validate(data)
    except ValidationError as exc:
        # the field names ``source`` and the first bad key; the message lists all problems
        raise input_error_from(
            exc, source, separator=":", empty="(top level)", all_problems=True
        ) from None


def default_profile() -> CalibrationProfile:
    """The default profile: zero offsets, identity rotations, zero bias, 40 N force limit.

    Equal to the contents of :data:`DEFAULT_PROFILE_PATH` (a test checks it), but built in
    code so it needs no data file at run time.
    """
    return CalibrationProfile(notes="Default profile: zero offsets, identity rotations, zero bias.")


def load_profile(path: str | os.PathLike) -> CalibrationProfile:
    """Read and validate a profile TOML file.

    Parameters
    ----------
    path : str or path-like
        The ``.toml`` file.

    Returns
    -------
    CalibrationProfile

    Raises
    ------
    InputError
        File missing or unreadable (``field`` = the path), not valid TOML (message has
        line and column), or a key invalid (``field`` = ``"<file>:<dotted.key>"``).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "profile file not found") from None
    except OSError as exc:
        raise InputError(str(path), f"cannot read profile: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(str(path), "profile is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(str(path), f"not valid TOML: {exc}") from None
    if "schema_version" not in data:
        raise InputError(
            f"{path}:schema_version", f"missing; expected schema_version = {SCHEMA_VERSION}"
        )
    return profile_from_dict(data, source=str(path))


_HEADER = """\
# lfd-deburr calibration profile (schema_version 1).
# Units: length mm, force N, torque N·m, mass kg. Frames: docs/design.md §3 (process frame
# y = feed, z = outward normal, x = across the cut). Every field is documented in
# calibration/profiles/default.toml.
# content hash: {hash}

"""


# An innermost array written one element per line by tomli-w: "[\n    1.0,\n    0.0,\n]".
_INNER_ARRAY = re.compile(r"\[\n((?:[ ]+[^\[\]\n]+,\n)+)[ ]*\]")


def _compact_number_arrays(text: str) -> str:
    """Put each innermost array on one line, so a 3×3 matrix reads as three rows."""

    def one_line(match: re.Match) -> str:
        items = [line.strip().rstrip(",") for line in match.group(1).splitlines()]
        return "[" + ", ".join(items) + "]"

    return _INNER_ARRAY.sub(one_line, text)


def save_profile(profile: CalibrationProfile, path: str | os.PathLike) -> Path:
    """Write ``profile`` as TOML, atomically (temp file + rename: never a half file).

    Parameters
    ----------
    profile : CalibrationProfile
    path : str or path-like
        Destination ``.toml``; its directory must exist. Overwritten if present.

    Returns
    -------
    Path
        The written path.

    Raises
    ------
    InputError
        If the file cannot be written (``field`` = the path).
    """
    path = Path(path)
    data = profile.model_dump(mode="json")
    # Plain scalars first, then tables, so the file reads top-down like default.toml.
    ordered = {k: v for k, v in data.items() if not isinstance(v, dict)}
    ordered.update({k: v for k, v in data.items() if isinstance(v, dict)})
    body = _compact_number_arrays(tomli_w.dumps(ordered))
    if tomllib.loads(body) != ordered:  # the compaction must never change a value
        raise AssertionError("profile TOML rendering does not round-trip")
    text = _HEADER.format(hash=profile.content_hash()) + body
    directory = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise InputError(str(path), f"cannot write profile: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp_name, path)
    except OSError as exc:
        Path(tmp_name).unlink(missing_ok=True)
        raise InputError(str(path), f"cannot write profile: {exc.strerror or exc}") from None
    return path
