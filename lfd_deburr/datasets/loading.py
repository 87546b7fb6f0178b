"""Reading a dataset: folder or ``.zip`` → a validated :class:`Dataset` with its arrays.

:func:`read_dataset` unpacks a bundle (:func:`~lfd_deburr.datasets.bundle.safe_extract_zip`),
validates the manifest (:func:`~lfd_deburr.datasets.manifest.read_manifest`: kind, units,
file names), reads every named table (:func:`~lfd_deburr.datasets.tables.read_table`) and
scan (:func:`lfd_deburr.metrology.io.read_scan`), checks the forces' unit and sign and the
overlap of force log and scan, and hashes the content.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from lfd_deburr.datasets.bundle import safe_extract_zip
from lfd_deburr.datasets.json_limits import canonical_json
from lfd_deburr.datasets.manifest import (
    DATASET_FORMAT,
    FORCE_REQUIRED,
    MANIFEST_NAME,
    PASS_LOG_REQUIRED,
    TRAJECTORY_REQUIRED,
    read_manifest,
)
from lfd_deburr.datasets.tables import location, read_table
from lfd_deburr.errors import InputError

__all__ = [
    "KILONEWTON_HINT_N",
    "NEGATIVE_FN_SHARE",
    "NEGATIVE_FN_NOISE_N",
    "Dataset",
    "check_force_plausibility",
    "read_dataset",
]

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
            location(label, None, "fn"),
            f"fn never exceeds {KILONEWTON_HINT_N:g} N (largest "
            f"|fn| = {peak:.4g}): is it in kN? Forces are in N",
        )
    negative = float(np.mean(fn < -NEGATIVE_FN_NOISE_N)) if fn.size else 0.0
    if negative >= NEGATIVE_FN_SHARE:
        raise InputError(
            location(label, None, "fn"),
            f"fn is negative in {100 * negative:.0f} % of rows: "
            "is the sign flipped? fn is positive (N) while the tool presses on "
            "the material",
        )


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
        # name the file as the manifest does, not by its temporary absolute path (a row
        # and column after it stay)
        full = str(path)
        field = label + exc.field[len(full) :] if exc.field.startswith(full) else label
        raise InputError(field, exc.message) from None


def _check_overlap(
    forces: dict, points: np.ndarray, along: np.ndarray, forces_name: str, scan_name: str
) -> None:
    y_f = forces["y"]
    y_s = points @ along
    lo, hi = max(y_f.min(), y_s.min()), min(y_f.max(), y_s.max())
    if not hi > lo:
        raise InputError(
            location(forces_name, None, "y"),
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
    """Manifest, named files, their arrays, the hash: the stages of :func:`read_dataset`."""

    def reading(name: str) -> None:
        if on_read is not None:
            on_read(name)

    root = _find_root(folder)
    reading(MANIFEST_NAME)
    manifest = read_manifest(root / MANIFEST_NAME)
    files = _named_files(root, manifest.file_fields())
    arrays = {**_read_tables(manifest, files, reading), **_read_scans(manifest, files, reading)}
    ds = Dataset(
        manifest,
        root,
        files,
        _content_hash(manifest.model_dump(mode="json"), files),
        owned_dir=owned,
        **arrays,
    )
    if ds.forces is not None:
        _, along, _ = ds.scan_frame()
        _check_overlap(ds.forces, ds.scan_points, along, manifest.forces, manifest.scan)
    return ds


def _named_files(root: Path, names: dict[str, str]) -> dict[str, Path]:
    """File name → path of every file the manifest names (present, inside ``root``)."""
    files: dict[str, Path] = {}
    resolved_root = root.resolve()
    for role, name in names.items():
        p = root / name
        if not p.is_file():
            raise InputError(
                name, f"missing: the manifest's {role!r} names it but the dataset has no such file"
            )
        if resolved_root not in p.resolve().parents:  # a symlink inside a plain folder
            raise InputError(name, "refused: resolves outside the dataset folder")
        files[name] = p
    return files


def _read_tables(manifest, files: dict[str, Path], reading) -> dict[str, Any]:
    """The kind's table: ``forces``, ``trajectory`` or ``log`` (checked for unit and sign)."""
    if manifest.kind == "deflection":
        role, name, required, extra = "forces", manifest.forces, FORCE_REQUIRED, {}
    elif manifest.kind == "demonstration":
        role, name, required, extra = (
            "trajectory",
            manifest.trajectory,
            TRAJECTORY_REQUIRED,
            {"min_rows": 3},
        )
    elif manifest.kind == "pass-log":
        role, name = "log", manifest.log
        required, extra = PASS_LOG_REQUIRED, {"increasing": None, "min_rows": 1}
    else:
        return {}
    reading(name)
    table = read_table(files[name], required, label=name, **extra)
    if role != "log":
        check_force_plausibility(table, name)
    return {role: table}


def _read_scans(manifest, files: dict[str, Path], reading) -> dict[str, Any]:
    """``scan_points`` (and ``pre_scan_points``) of a deflection or scan dataset."""
    if manifest.kind not in ("deflection", "scan"):
        return {}
    reading(manifest.scan)
    # a scanner's no-return points (NaN/inf) are kept in a report-only scan: the report
    # drops and counts them (or refuses the scan when asked to be strict); training
    # data must be finite
    out = {
        "scan_points": _read_points(
            files[manifest.scan], manifest.scan, allow_nonfinite=manifest.kind == "scan"
        )
    }
    if manifest.pre_scan:
        reading(manifest.pre_scan)
        out["pre_scan_points"] = _read_points(files[manifest.pre_scan], manifest.pre_scan)
    return out
