"""Report figures as PNG bytes, drawn with matplotlib's Agg backend (no display needed)."""

from __future__ import annotations

import io

import matplotlib
import numpy as np

# Figures are made directly, not through pyplot: no global figure registry to close, no
# backend to select (savefig renders PNG with Agg), and ~0.3 s less start-up for the CLI.
from matplotlib.figure import Figure

DPI = 110


def _subplots(figsize, *args, **kwargs):
    """A new figure and its axes (as ``pyplot.subplots``, without pyplot)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


#: Colour map of the deviation maps: blue below the reference, white on it, red above.
DEVIATION_CMAP = "RdBu_r"


def _deviation_cmap():
    # Empty cells grey, as the caption says, not white like e = 0.
    return matplotlib.colormaps[DEVIATION_CMAP].with_extremes(bad="0.7")


def deviation_scale(grids) -> float:
    """One symmetric colour limit (mm) for every deviation map of a report: the largest
    |mean e| of any cell, so equal colours mean equal deviations across scans."""
    vmax = 0.0
    for grid in grids:
        finite = np.abs(grid[np.isfinite(grid)])
        if finite.size:
            vmax = max(vmax, float(finite.max()))
    return vmax if vmax > 0 else 1e-3


def height_map_png(
    grid: np.ndarray, extent, label: str, vmax: float | None = None, removal: bool = False
) -> bytes:
    """Deviation map: mean e(x, y) per cell of one scan (mm), y (feed) horizontal.

    Parameters
    ----------
    grid : numpy.ndarray, shape (nx, ny)
        Mean e per cell (mm), NaN where empty.
    extent : tuple
        (y_min, y_max, x_min, x_max) in mm.
    label : str
        Process label for the title.
    vmax : float, optional
        Colour limit (mm): the scale runs from −vmax (blue) through 0 (white) to +vmax
        (red); the map's own largest |e| by default.
    removal : bool
        The grid is material removed since a before scan (red: removed), not e.
    """
    fig, ax = _subplots((7.5, 2.6))
    if vmax is None:
        vmax = deviation_scale([grid])
    image = ax.imshow(
        grid,
        origin="lower",
        extent=extent,
        aspect="auto",
        cmap=_deviation_cmap(),
        vmin=-vmax,
        vmax=vmax,
        interpolation="nearest",
    )
    ax.set_xlabel("y (feed) [mm]")
    ax.set_ylabel("x [mm]")
    if removal:
        ax.set_title(f"{label}: material removed r = z_before − z_after")
        fig.colorbar(image, ax=ax, label="r [mm]", pad=0.01)
    else:
        ax.set_title(f"{label}: deviation e = z − z_ref")
        fig.colorbar(image, ax=ax, label="e [mm]", pad=0.01)
    return _png(fig)


def profiles_png(profiles: list[tuple[str, dict]]) -> bytes:
    """δ(y) (mm) and θ(y) (deg) of every scan, overlaid.

    Parameters
    ----------
    profiles : list of (label, profile dict)
        ``profile`` as in :meth:`Profile.to_dict` (keys y, delta, theta).
    """
    fig, (ax_d, ax_t) = _subplots((7.5, 5.2), 2, 1, sharex=True)
    for label, prof in profiles:
        ax_d.plot(prof["y"], prof["delta"], lw=1.3, label=label)
        ax_t.plot(prof["y"], prof["theta"], lw=1.3, label=label)
    for ax in (ax_d, ax_t):
        ax.axhline(0.0, color="0.4", lw=0.8)
        ax.grid(alpha=0.3)
    ax_d.set_ylabel("δ(y) [mm]")
    ax_t.set_ylabel("θ(y) [deg]")
    ax_t.set_xlabel("y (feed) [mm]")
    ax_d.set_title("Linear error δ(y) and angular error θ(y) per y bin")
    ax_d.legend(loc="best", fontsize="small")
    return _png(fig)


def histogram_png(histograms: list[tuple[str, np.ndarray, np.ndarray]]) -> bytes:
    """Error histograms (density) of every scan, overlaid.

    Parameters
    ----------
    histograms : list of (label, counts (B,), edges (B+1,))
        Counts and edges (mm).
    """
    fig, ax = _subplots((7.5, 3.2))
    for label, counts, edges in histograms:
        counts = np.asarray(counts, dtype=float)
        widths = np.diff(edges)
        density = counts / max(counts.sum(), 1.0) / widths
        ax.stairs(density, edges, label=label, lw=1.4)
    ax.axvline(0.0, color="0.4", lw=0.8)
    ax.set_xlabel("e [mm]")
    ax.set_ylabel("density [1/mm]")
    ax.set_title("Distribution of the per-point error e")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _png(fig)
