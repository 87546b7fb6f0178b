"""A haptic demonstration of a deburring pass, its checks, and its dataset files.

A demonstration (thesis ch. 5) records, per sample, the time ``t`` (s), the tool position
along the feed ``p`` (mm, process y), the depth of cut ``dc`` (mm, how far the tool is below
the stock surface, so *into* the material along −z) and the grinding forces ``fn``, ``ft``
(N). Several demonstrations of one task train one skill.

On disk a demonstration is a dataset folder in the style of docs/design.md §7: ``manifest.json``
with ``"kind": "demonstration"`` naming a CSV (``"trajectory": "trajectory.csv"``) with the
columns ``t,p,dc,fn,ft`` (more columns allowed) — the schema of
:class:`lfd_deburr.training.datasets.DemonstrationManifest`, which validates what
:func:`write_demonstration` writes. :func:`as_demonstration` also takes a loaded
:class:`lfd_deburr.training.datasets.Dataset` (its ``trajectory`` arrays).
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfd_deburr.errors import InputError

__all__ = [
    "COLUMNS",
    "DATASET_FORMAT",
    "Demonstration",
    "as_demonstration",
    "read_demonstration",
    "write_demonstration",
    "MIN_SAMPLES",
]

#: Columns a demonstration's CSV must start with, in this order.
COLUMNS = ("t", "p", "dc", "fn", "ft")
DATASET_FORMAT = "lfd-deburr/dataset@1"
#: Fewest samples a demonstration may have: the forcing target needs second derivatives,
#: and fewer samples than basis functions leave kernels without data.
MIN_SAMPLES = 20
#: Smallest feed travel |p(end) − p(0)| (mm): below it the tangential system has no
#: movement to learn (its LWR regressor x (g − p0) is 0).
MIN_TRAVEL = 1e-3


@dataclass(frozen=True)
class Demonstration:
    """One demonstrated pass; every array has shape (T,).

    Attributes
    ----------
    t : ndarray
        Sample times (s), strictly increasing.
    p : ndarray
        Tool position along the feed (mm).
    dc : ndarray
        Depth of cut D_c (mm), > 0 into the material.
    fn, ft : ndarray
        Normal and tangential grinding force (N).
    name : str
        Label used in error messages and provenance.
    meta : dict
        Free-form provenance (simulator block of the manifest, ...), JSON-serialisable.
    """

    t: np.ndarray
    p: np.ndarray
    dc: np.ndarray
    fn: np.ndarray
    ft: np.ndarray
    name: str = "demo"
    meta: dict = field(default_factory=dict, compare=False)

    @property
    def duration(self) -> float:
        """t(end) − t(0) (s)."""
        return float(self.t[-1] - self.t[0])

    def validated(self) -> Demonstration:
        """This demonstration with float64 arrays, or :class:`InputError` naming the field.

        Checks: every column present, 1-D, finite and of one length; at least
        :data:`MIN_SAMPLES` samples; times strictly increasing; the position moves by at
        least :data:`MIN_TRAVEL` mm. The error's field is ``"<name>.<column>[<row>]"``.
        """
        name = self.name or "demo"
        arrays = {}
        for column in COLUMNS:
            values = getattr(self, column)
            if values is None:
                raise InputError(
                    f"{name}.{column}",
                    f"is missing: a demonstration needs the columns {', '.join(COLUMNS)}",
                )
            try:
                arr = np.asarray(values, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"{name}.{column}", "must be numbers") from None
            if arr.ndim != 1:
                raise InputError(f"{name}.{column}", f"must be 1-D, got shape {arr.shape}")
            bad = ~np.isfinite(arr)
            if bad.any():
                i = int(np.argmax(bad))
                what = "missing (NaN)" if np.isnan(arr[i]) else f"not finite ({arr[i]})"
                raise InputError(f"{name}.{column}[{i}]", f"is {what}")
            arrays[column] = arr
        n = arrays["t"].size
        for column in COLUMNS[1:]:
            if arrays[column].size != n:
                raise InputError(
                    f"{name}.{column}", f"has {arrays[column].size} samples but t has {n}"
                )
        if n < MIN_SAMPLES:
            raise InputError(
                f"{name}.t", f"too short: {n} samples, at least {MIN_SAMPLES} are needed"
            )
        steps = np.diff(arrays["t"])
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0)) + 1
            raise InputError(
                f"{name}.t[{i}]",
                f"times must increase strictly; {arrays['t'][i]} follows {arrays['t'][i - 1]}",
            )
        travel = abs(arrays["p"][-1] - arrays["p"][0])
        if travel < MIN_TRAVEL:
            raise InputError(
                f"{name}.p",
                f"the position does not move (travel {travel:.3g} mm "
                f"< {MIN_TRAVEL} mm): nothing to learn",
            )
        return Demonstration(**arrays, name=name, meta=dict(self.meta))


def as_demonstration(item, index: int = 0) -> Demonstration:
    """A :class:`Demonstration` from a demonstration, a mapping of columns, or a dataset folder.

    Parameters
    ----------
    item : Demonstration, dict, Dataset or path-like
        ``{"t", "p", "dc", "fn", "ft"}`` arrays (optional ``"name"``), a loaded
        ``demonstration`` :class:`~lfd_deburr.training.datasets.Dataset`, or a folder
        holding ``manifest.json``.
    index : int
        Position in the caller's list, for the default name ``demo[index]``.

    Returns
    -------
    Demonstration
        Validated.
    """
    if isinstance(item, Demonstration):
        demo = item
    elif isinstance(item, dict):
        name = str(item.get("name") or f"demo[{index}]")
        demo = Demonstration(
            *(item.get(c) for c in COLUMNS), name=name, meta=dict(item.get("meta") or {})
        )
    elif isinstance(item, (str, os.PathLike)):
        demo = read_demonstration(item)
    elif isinstance(getattr(item, "trajectory", None), dict):  # a training.datasets.Dataset
        columns = item.trajectory
        demo = Demonstration(
            *(columns.get(c) for c in COLUMNS),
            name=str(getattr(item.manifest, "name", "") or f"demo[{index}]"),
        )
    else:
        raise InputError(
            f"demos[{index}]",
            "must be a Demonstration, a mapping of columns or "
            f"a dataset folder, got {type(item).__name__}",
        )
    return demo.validated()


def write_demonstration(demo: Demonstration, folder, decimals: int = 6) -> Path:
    """Write ``manifest.json`` + ``trajectory.csv`` (atomically, via temp files and rename).

    Parameters
    ----------
    demo : Demonstration
        What to write (validated first).
    folder : path-like
        Target folder, created if needed.
    decimals : int
        Digits after the point in the CSV (6: 1 nm, 1 µN, 1 µs).

    Returns
    -------
    Path
        The folder.
    """
    demo = demo.validated()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    table = np.column_stack([getattr(demo, c) for c in COLUMNS])
    for row in table:
        writer.writerow([f"{v:.{decimals}f}" for v in row])
    manifest = {
        "format": DATASET_FORMAT,
        "kind": "demonstration",
        "name": demo.name,
        "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
        "description": "haptic demonstration: t (s), p = tool position along the feed y "
        "(mm), dc = depth of cut into the material (mm), fn, ft (N)",
        "trajectory": "trajectory.csv",
        **({"simulator": demo.meta["simulator"]} if "simulator" in demo.meta else {}),
    }
    for fname, text in (
        ("trajectory.csv", buf.getvalue()),
        ("manifest.json", json.dumps(manifest, indent=2) + "\n"),
    ):
        tmp = folder / f".{fname}.tmp"
        tmp.write_text(text)
        os.replace(tmp, folder / fname)
    return folder


def read_demonstration(folder) -> Demonstration:
    """Read a demonstration dataset folder (``manifest.json`` + its CSV).

    Parameters
    ----------
    folder : path-like
        Folder holding ``manifest.json`` with ``"kind": "demonstration"``.

    Returns
    -------
    Demonstration
        Not yet validated (:meth:`Demonstration.validated` names any bad field).
    """
    folder = Path(folder)
    path = folder / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(
            str(path), "not found: a demonstration dataset needs a manifest.json"
        ) from None
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"is not valid JSON ({exc})") from None
    if manifest.get("kind") != "demonstration":
        raise InputError(f"{path}:kind", f"must be 'demonstration', got {manifest.get('kind')!r}")
    name = str(manifest.get("name") or folder.name)
    csv_path = folder / str(manifest.get("trajectory", "trajectory.csv"))
    try:
        text = csv_path.read_text()
    except FileNotFoundError:
        raise InputError(
            str(csv_path), "not found (named by the manifest's 'trajectory')"
        ) from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise InputError(str(csv_path), "is empty")
    header = [h.strip() for h in rows[0]]
    columns = {}
    for column in COLUMNS:
        if column not in header:
            raise InputError(
                f"{name}.{column}",
                f"column missing from {csv_path.name} (header: {','.join(header)})",
            )
        columns[column] = header.index(column)
    data = {c: np.empty(len(rows) - 1) for c in COLUMNS}
    for r, row in enumerate(rows[1:]):
        for column, j in columns.items():
            try:
                data[column][r] = float(row[j]) if row[j].strip() else np.nan
            except (ValueError, IndexError):
                raise InputError(
                    f"{csv_path.name}:{r + 2}:{column}",
                    f"not a number: {row[j] if j < len(row) else ''!r}",
                ) from None
    meta = {"simulator": manifest["simulator"]} if "simulator" in manifest else {}
    return Demonstration(**data, name=name, meta=meta)
