"""The laser line scanner: samples a surface on lines across x, with roughness and noise.

A scan is a set of lines perpendicular to the feed (docs/design.md §4.7, thesis Fig. 6.4): line j
at y_j, points at x_i across the width, z = surface(x_i, y_j) + roughness + sensor noise.
Points are in the process frame, mm. Files: PLY through Open3D (binary), or CSV with the
header ``x,y,z``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lfd_deburr._validation import nonnegative_float, positive_float
from lfd_deburr.errors import InputError

__all__ = ["Scan", "scan_surface", "plane_form_error"]


@dataclass(frozen=True)
class Scan:
    """A line scan.

    Attributes
    ----------
    points : numpy.ndarray, shape (n_lines * n_per_line, 3)
        x, y, z (mm), line after line, x increasing within a line.
    line_y : numpy.ndarray, shape (n_lines,)
        The y of each line (mm).
    n_per_line : int
        Points per line.
    """

    points: np.ndarray
    line_y: np.ndarray
    n_per_line: int

    def lines(self) -> np.ndarray:
        """The points as lines, shape (n_lines, n_per_line, 3) (a view)."""
        return self.points.reshape(len(self.line_y), self.n_per_line, 3)


def scan_surface(
    surface: Callable[[np.ndarray, np.ndarray], np.ndarray],
    length: float,
    width: float,
    line_spacing: float = 0.2,
    point_spacing: float = 0.1,
    roughness: float = 0.008,
    noise: float = 0.002,
    rng: np.random.Generator | None = None,
) -> Scan:
    """Scan ``surface`` over ``y ∈ [0, length]``, ``x ∈ [-width/2, width/2]``.

    Parameters
    ----------
    surface : callable
        ``surface(x, y) -> z`` (mm), vectorised over broadcast arrays.
    length, width : float
        Scanned extent along y and x (mm), > 0.
    line_spacing, point_spacing : float
        Spacing between lines (along y) and between points on a line (along x) (mm), > 0.
    roughness, noise : float
        Standard deviations (mm), >= 0, of the surface roughness and of the scanner's
        noise; independent and Gaussian, so they add in quadrature.
    rng : numpy.random.Generator, optional
        Source of the roughness and noise (default: seed 0).

    Returns
    -------
    Scan
    """
    length = positive_float(length, "length")
    width = positive_float(width, "width")
    line_spacing = positive_float(line_spacing, "scan_line_spacing")
    point_spacing = positive_float(point_spacing, "scan_point_spacing")
    roughness = nonnegative_float(roughness, "roughness")
    noise = nonnegative_float(noise, "scanner_noise")
    if line_spacing > length:
        raise InputError("scan_line_spacing", f"must be <= the length {length}, got {line_spacing}")
    if point_spacing > width:
        raise InputError("scan_point_spacing", f"must be <= the width {width}, got {point_spacing}")
    rng = np.random.default_rng(0) if rng is None else rng
    n_lines = int(np.floor(length / line_spacing + 1e-9)) + 1
    n_x = int(np.floor(width / point_spacing + 1e-9)) + 1
    line_y = np.linspace(0.0, (n_lines - 1) * line_spacing, n_lines)
    xs = np.linspace(-width / 2.0, width / 2.0, n_x)
    X, Y = np.meshgrid(xs, line_y)  # (n_lines, n_x): one row per line
    Z = np.asarray(surface(X, Y), dtype=float)
    if not np.isfinite(Z).all():
        raise InputError("surface", "is not finite over the scanned area")
    sigma = float(np.hypot(roughness, noise))
    if sigma > 0.0:
        Z = Z + rng.normal(0.0, sigma, size=Z.shape)
    points = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    return Scan(points, line_y, n_x)


def plane_form_error(scan: Scan, z_ref: float = 0.0, angle_ref: float = 0.0) -> dict:
    """Form error of a line scan against the plane ``z = z_ref`` (docs/design.md §4.7), as a dict.

    A thin summary over :func:`lfd_deburr.metrology.form_error` (the one implementation of
    the metrics), for the simulator's tests and the CLI table.

    Parameters
    ----------
    scan : Scan
        The scan (process frame, mm; lines across x, scanned along +y).
    z_ref : float
        Height of the reference plane (mm).
    angle_ref : float
        Desired surface angle across x (deg).

    Returns
    -------
    dict
        ``linear_mean``, ``linear_std``, ``linear_rms`` (mm) of e = z − z_ref over all
        points; ``angle_mean``, ``angle_std``, ``angle_rms`` (deg) of the per-line angle
        atan(a) − angle_ref of a least-squares fit z = a x + b (population statistics).
    """
    from lfd_deburr.metrology import PlaneReference, form_error

    fe = form_error(
        scan.points, PlaneReference.at_height(z_ref), desired_angle=angle_ref, minimum_zone=False
    )
    lin, ang = fe.linear, fe.angular
    return {
        "linear_mean": float(lin.mean),
        "linear_std": float(lin.std),
        "linear_rms": float(lin.rms),
        "angle_mean": float(ang.mean),
        "angle_std": float(ang.std),
        "angle_rms": float(ang.rms),
    }
