"""A batch of synthetic ground parts for the batch-report tests (library, service, browser).

Each part is a plane scanned in lines across x (8 mm wide, 40 mm long) with an offset and
a tilt drawn from stated ranges, grinding roughness (Gaussian, σ in µm) and, when asked,
a real form error: a bow of amplitude ``bow`` (mm) along the feed, whose minimum-zone
flatness is ``bow`` exactly (a symmetric parabola through 0 at both ends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfd_deburr.metrology import write_scan

WIDTH, LENGTH = 8.0, 40.0


@dataclass(frozen=True)
class Part:
    label: str
    offset: float  # mm
    tilt: float  # deg, across the feed
    roughness: float  # mm (σ)
    bow: float  # mm
    n_lines: int
    per_line: int
    seed: int


def part_points(part: Part) -> np.ndarray:
    """(N, 3) points of ``part`` (mm)."""
    rng = np.random.default_rng(part.seed)
    y = np.repeat(np.linspace(0.0, LENGTH, part.n_lines), part.per_line)
    x = np.tile(np.linspace(0.0, WIDTH, part.per_line), part.n_lines)
    s = y / LENGTH
    z = (
        part.offset
        + math.tan(math.radians(part.tilt)) * (x - WIDTH / 2)
        + 4.0 * part.bow * s * (1.0 - s)
        + rng.normal(0.0, part.roughness, x.size)
    )
    return np.column_stack([x, y, z])


def draw_parts(n: int, seed: int, *, bow=(0.0, 0.0), roughness=(0.002, 0.010), small=False):
    """``n`` parts with offset ~ U(−0.02, 0.02) mm, tilt ~ U(−0.25, 0.25)°, roughness σ ~
    U(``roughness``) mm, bow ~ U(``bow``) mm, 60–160 lines of 30–80 points (``small``:
    40 lines of 25 points, for tests that need many parts fast), from ``seed``."""
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(n):
        parts.append(
            Part(
                label=f"part-{i + 1:02d}",
                offset=float(rng.uniform(-0.02, 0.02)),
                tilt=float(rng.uniform(-0.25, 0.25)),
                roughness=float(rng.uniform(*roughness)),
                bow=float(rng.uniform(*bow)),
                n_lines=40 if small else int(rng.integers(60, 161)),
                per_line=25 if small else int(rng.integers(30, 81)),
                seed=int(rng.integers(0, 2**31)),
            )
        )
    return parts


def write_parts(folder: Path, parts) -> list[tuple[str, Path]]:
    """Each part as ``folder/<label>.ply``; (label, path) pairs in order."""
    folder.mkdir(parents=True, exist_ok=True)
    return [(p.label, write_scan(folder / f"{p.label}.ply", part_points(p))) for p in parts]
