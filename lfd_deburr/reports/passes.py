"""Error vs pass (docs/design.md §10): a figure and a page for learning across passes."""

from __future__ import annotations

import base64
import html

__all__ = ["passes_png", "render_passes_html"]

#: the rows' keys drawn (plane_form_error's names) → axis label
_PANELS = (
    ("linear_mean", "linear MEAN [mm]"),
    ("linear_rms", "linear RMS [mm]"),
    ("angle_mean", "angular MEAN [deg]"),
)


def passes_png(series: dict[str, list[dict]], floor: list[float] | None = None) -> bytes:
    """Mean, RMS and angle against the pass number, one line per series, as PNG bytes.

    Parameters
    ----------
    series : dict
        Label → rows ``{"pass", "linear_mean", "linear_rms", "angle_mean", ...}`` (mm, deg).
    floor : list of float, optional
        The noise floor's RMS per pass (mm), drawn dashed on the RMS panel.
    """
    from lfd_deburr.reports.plots import _png, _subplots  # matplotlib only when drawing

    fig, axes = _subplots((6.0, 6.6), 3, 1, sharex=True)
    for label, rows in series.items():
        k = [r["pass"] for r in rows]
        for ax, (key, _) in zip(axes, _PANELS):
            ax.plot(k, [r[key] for r in rows], marker="o", lw=1.4, label=label)
    if floor:
        axes[1].plot(range(1, len(floor) + 1), floor, "k--", lw=1.0, label="noise floor")
    for ax, (_, name) in zip(axes, _PANELS):
        ax.set_ylabel(name)
        ax.axhline(0.0, color="0.4", lw=0.8)
        ax.grid(alpha=0.3)
    n = max((len(rows) for rows in series.values()), default=0)
    axes[-1].set_xticks(range(1, n + 1))
    axes[-1].set_xlabel("pass")
    axes[0].set_title("form error vs pass")
    axes[1].legend(loc="best", fontsize="small")
    return _png(fig)


def render_passes_html(
    series: dict[str, list[dict]],
    title: str = "lfd-deburr: learning across passes",
    notes: list[str] | None = None,
    floor: list[float] | None = None,
) -> str:
    """A self-contained page: the error-vs-pass figure and one table per series."""
    png = base64.b64encode(passes_png(series, floor)).decode("ascii")
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
        "</title><style>body{font-family:sans-serif;margin:2em;max-width:80em}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
        "padding:3px 6px;text-align:right}th{background:#eee}img{max-width:100%}</style>"
        f"</head><body><h1>{html.escape(title)}</h1>",
    ]
    parts += [f"<p>{html.escape(n)}</p>" for n in notes or []]
    parts.append(
        f"<figure><img id='passes' alt='form error vs pass' src='data:image/png;base64,{png}'></figure>"
    )
    for label, rows in series.items():
        parts.append(
            f"<h2>{html.escape(label)}</h2><table><tr><th>pass</th><th>linear MEAN (mm)</th>"
            "<th>linear RMS (mm)</th><th>angular MEAN (deg)</th><th>mean Fn (N)</th></tr>"
        )
        for r in rows:
            parts.append(
                f"<tr><td>{r['pass']}</td><td>{r['linear_mean']:.4f}</td>"
                f"<td>{r['linear_rms']:.4f}</td><td>{r['angle_mean']:.4f}</td>"
                f"<td>{r.get('mean_fn', float('nan')):.2f}</td></tr>"
            )
        parts.append("</table>")
    parts.append("</body></html>")
    return "".join(parts)
