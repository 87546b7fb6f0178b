"""A haptic demonstration of a deburring pass, its checks, and its dataset files.

A demonstration (thesis ch. 5) records, per sample, the time ``t`` (s), the tool position
along the feed ``p`` (mm, process y), the depth of cut ``dc`` (mm, how far the tool is below
the stock surface, so *into* the material along −z) and the grinding forces ``fn``, ``ft``
(N). Several demonstrations of one task train one skill.

On disk a demonstration is a dataset folder in the style of docs/design.md §7: ``manifest.json``
with ``"kind": "demonstration"`` naming a CSV (``"trajectory": "trajectory.csv"``) with the
columns ``t,p,dc,fn,ft`` (more columns allowed) — the schema of
:class:`lfd_deburr.datasets.DemonstrationManifest`, which validates what
:func:`write_demonstration` writes; :func:`read_demonstration` reads one through
:func:`lfd_deburr.datasets.read_dataset` (manifest, units and table checks included).
:func:`as_demonstration` also takes a loaded :class:`lfd_deburr.datasets.Dataset` (its
``trajectory`` arrays).
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfd_deburr.datasets import (
    DATASET_FORMAT,
    MANIFEST_NAME,
    TRAJECTORY_REQUIRED,
    UNITS,
    Dataset,
    read_dataset,
)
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

#: Columns a demonstration's CSV must hold (the dataset schema's), written in this order.
COLUMNS = TRAJECTORY_REQUIRED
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
        ``demonstration`` :class:`~lfd_deburr.datasets.Dataset`, or a folder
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
    elif isinstance(item, Dataset) and item.trajectory is not None:
        demo = _from_dataset(item, str(item.name or f"demo[{index}]"))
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
        "units": dict(UNITS),
        "description": "haptic demonstration: t (s), p = tool position along the feed y "
        "(mm), dc = depth of cut into the material (mm), fn, ft (N)",
        "trajectory": "trajectory.csv",
        **({"simulator": demo.meta["simulator"]} if "simulator" in demo.meta else {}),
    }
    for fname, text in (
        ("trajectory.csv", buf.getvalue()),
        (MANIFEST_NAME, json.dumps(manifest, indent=2) + "\n"),
    ):
        tmp = folder / f".{fname}.tmp"
        tmp.write_text(text)
        os.replace(tmp, folder / fname)
    return folder


def read_demonstration(folder) -> Demonstration:
    """Read a demonstration dataset (``manifest.json`` + its CSV) through :func:`read_dataset`.

    The manifest is validated (kind, fixed units, file names) and the trajectory read by
    the one table reader, so errors name the place as every dataset's do
    (``"trajectory.csv:row 12:t"``, ``"manifest.json:units.length"``).

    Parameters
    ----------
    folder : path-like
        Folder (or ``.zip``) holding ``manifest.json`` with ``"kind": "demonstration"``.

    Returns
    -------
    Demonstration
        Not yet validated (:meth:`Demonstration.validated` checks length and travel).

    Raises
    ------
    InputError
        Another kind of dataset, or any problem :func:`read_dataset` names.
    """
    with read_dataset(folder) as dataset:
        if dataset.kind != "demonstration":
            raise InputError(
                f"{MANIFEST_NAME}:kind", f"must be 'demonstration', got {dataset.kind!r}"
            )
        return _from_dataset(dataset, str(dataset.name or Path(folder).name))


def _from_dataset(dataset, name: str) -> Demonstration:
    """The demonstration of a loaded ``demonstration`` dataset (its trajectory columns)."""
    columns = dataset.trajectory
    simulator = dataset.manifest.simulator
    meta = {"simulator": simulator} if simulator is not None else {}
    return Demonstration(*(columns.get(c) for c in COLUMNS), name=name, meta=meta)
