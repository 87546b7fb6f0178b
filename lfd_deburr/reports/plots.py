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


def _grid(n: int, cols: int = 4):
    """Rows and columns of small multiples for ``n`` panels."""
    cols = max(1, min(cols, n))
    return -(-n // cols), cols


def _hide_spare(axes, n: int) -> None:
    for ax in axes[n:]:
        ax.set_visible(False)


def profiles_png(profiles: list[tuple[str, dict]], cols: int = 4) -> bytes:
    """δ(y) (mm, left axis) and θ(y) (deg, right axis) of every scan as small multiples:
    one panel per scan on shared axes, titled with its label (no legend to cover data).

    Parameters
    ----------
    profiles : list of (label, profile dict)
        ``profile`` as in :meth:`Profile.to_dict` (keys y, delta, theta).
    cols : int
        Panels per row.
    """
    rows, cols = _grid(len(profiles), cols)
    fig, axes = _subplots(
        (2.6 * cols, 1.55 * rows + 0.5), rows, cols, sharex=True, sharey=True, squeeze=False
    )
    flat = axes.ravel()
    twins = []
    for ax, (label, prof) in zip(flat, profiles):
        ax.plot(prof["y"], prof["delta"], lw=1.0, color="C0")
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_title(label, fontsize="small")
        ax.tick_params(labelsize="x-small")
        ax.grid(alpha=0.3)
        tw = ax.twinx()
        tw.plot(prof["y"], prof["theta"], lw=0.9, color="C3")
        tw.tick_params(labelsize="x-small", colors="C3")
        twins.append(tw)
    if twins:  # one θ scale for every panel, as δ has through sharey
        lo = min(t.get_ylim()[0] for t in twins)
        hi = max(t.get_ylim()[1] for t in twins)
        for t in twins:
            t.set_ylim(lo, hi)
    _hide_spare(flat, len(profiles))
    fig.supxlabel("y (feed) [mm]", fontsize="small")
    fig.supylabel("δ(y) [mm] (blue)", fontsize="small")
    fig.suptitle(
        "Linear error δ(y) (blue, left axis, mm) and angular error θ(y) (red, right axis, "
        "deg) per y bin, one panel per scan",
        fontsize="small",
    )
    fig.tight_layout()
    return _png(fig)


def histogram_png(histograms: list[tuple[str, np.ndarray, np.ndarray]], cols: int = 4) -> bytes:
    """Error histograms (density) of every scan as small multiples on shared axes.

    Parameters
    ----------
    histograms : list of (label, counts (B,), edges (B+1,))
        Counts and edges (mm).
    cols : int
        Panels per row.
    """
    rows, cols = _grid(len(histograms), cols)
    fig, axes = _subplots(
        (2.6 * cols, 1.35 * rows + 0.5), rows, cols, sharex=True, sharey=True, squeeze=False
    )
    flat = axes.ravel()
    for ax, (label, counts, edges) in zip(flat, histograms):
        counts = np.asarray(counts, dtype=float)
        widths = np.diff(edges)
        density = counts / max(counts.sum(), 1.0) / widths
        ax.stairs(density, edges, lw=1.0, fill=True, alpha=0.6)
        ax.axvline(0.0, color="0.4", lw=0.6)
        ax.set_title(label, fontsize="small")
        ax.tick_params(labelsize="x-small")
        ax.grid(alpha=0.3)
    _hide_spare(flat, len(histograms))
    fig.supxlabel("e [mm]", fontsize="small")
    fig.supylabel("density [1/mm]", fontsize="small")
    fig.suptitle("Distribution of the per-point error e, one panel per scan", fontsize="small")
    fig.tight_layout()
    return _png(fig)


def control_chart_svg(
    labels: list[str], values, limits: dict, title: str, unit: str, gid: str = "chart"
) -> str:
    """Individual-value and moving-range chart of one metric as an SVG document.

    The legend sits to the right of the axes, outside the data; its group carries the SVG
    id ``<gid>-legend`` and the axes' backgrounds ``<gid>-data-0`` and ``<gid>-data-1``
    (for a browser test to check that they do not overlap).

    Parameters
    ----------
    labels : list of str, length n
        Scan labels in production order (x tick labels).
    values : array_like, shape (n,)
        The metric of each scan (``unit``).
    limits : dict
        :func:`lfd_deburr.reports.spc.control_limits` of ``values``.
    title : str
        Metric name.
    unit : str
        ``"mm"`` or ``"deg"``.
    gid : str
        Prefix of the SVG ids (unique per chart of a page).
    """
    x = np.arange(1, len(values) + 1)
    v = np.asarray(values, dtype=float)
    fig, (ax_i, ax_m) = _subplots((9.5, 3.6), 2, 1, sharex=True)
    ax_i.plot(x, v, "o-", ms=3, lw=1.0, color="C0", label="value")
    out = np.asarray(limits["out_of_control"], dtype=int)
    if out.size:
        ax_i.plot(x[out], v[out], "o", ms=6, mfc="none", color="C3", label="outside limits")
    ax_i.axhline(limits["centre"], color="0.2", lw=0.9, label="centre x̄")
    ax_i.axhline(limits["ucl"], color="C3", lw=0.9, ls="--", label="UCL, LCL (x̄ ± 2.66 MR̄)")
    ax_i.axhline(limits["lcl"], color="C3", lw=0.9, ls="--")
    ax_i.set_ylabel(f"value [{unit}]", fontsize="small")
    ax_i.set_title(f"I-MR chart: {title}", fontsize="small")
    mr = np.asarray(limits["mr"], dtype=float)
    ax_m.plot(x[1:], mr, "o-", ms=3, lw=1.0, color="C2", label="moving range")
    ax_m.axhline(limits["mr_bar"], color="0.2", lw=0.9, label="MR̄")
    ax_m.axhline(limits["mr_ucl"], color="C3", lw=0.9, ls=":", label="UCL (3.267 MR̄)")
    ax_m.set_ylabel(f"MR [{unit}]", fontsize="small")
    ax_m.set_xticks(x)
    ax_m.set_xticklabels(labels, rotation=60, ha="right", fontsize="x-small")
    for k, ax in enumerate((ax_i, ax_m)):
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize="x-small")
        ax.patch.set_gid(f"data-{k}")
    handles = [h for ax in (ax_i, ax_m) for h in ax.get_legend_handles_labels()[0]]
    names = [n for ax in (ax_i, ax_m) for n in ax.get_legend_handles_labels()[1]]
    legend = fig.legend(
        handles, names, loc="upper left", bbox_to_anchor=(0.81, 0.95), fontsize="x-small"
    )
    legend.set_gid("legend")
    fig.subplots_adjust(left=0.08, right=0.8, bottom=0.3, top=0.9, hspace=0.15)
    buf = io.StringIO()
    # no bbox_inches="tight": the legend's place beside the axes is kept as laid out. No
    # date and a fixed hash salt: the same chart is the same bytes (a fanned-out report
    # equals the one-process one); every id, and every reference to one, is prefixed with
    # ``gid`` so that several charts inline on one page never share an id.
    with matplotlib.rc_context({"svg.hashsalt": gid}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    text = buf.getvalue()
    text = text[text.index("<svg") :]
    for old, new in (
        (' id="', f' id="{gid}-'),
        ('href="#', f'href="#{gid}-'),
        ("url(#", f"url(#{gid}-"),
    ):
        text = text.replace(old, new)
    return text
