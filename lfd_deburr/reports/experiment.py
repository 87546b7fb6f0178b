"""The closed-loop experiment's summary: our figures beside the thesis's (Tables 7.2–7.8).

For each workpiece, one row per process with the MEAN / STD / RMS of the linear (mm) and
angular (deg) error, the thesis's value for the same workpiece and process where it has
one, and the reduction of each process against SGP and against the best baseline
(the force-control baseline with the lowest linear RMS on that workpiece). The page also
draws, as PNGs embedded like the batch report's: the δ(y)/θ(y) profiles of SGP, DMP-L and
DMP-AL overlaid per workpiece, and a bar chart of the reductions against SGP.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass

from lfd_deburr.reports.tables import reduction_percent
from lfd_deburr.reports.thesis import THESIS_BASELINES, thesis_figures

__all__ = [
    "BASELINE_LABELS",
    "ExperimentRow",
    "experiment_rows",
    "overlay_png",
    "quoted_baselines_note",
    "reductions_png",
    "render_experiment_html",
]

#: process labels counted as baselines when picking the best one
BASELINE_LABELS = ("PID", "ADRC", "Switching", "Admittance")
#: one colour per process on every figure of the page (matplotlib's tab palette)
COLOURS = {
    "SGP": "0.45",
    "DMP-L": "tab:blue",
    "DMP-AL": "tab:orange",
    "PID": "tab:green",
    "ADRC": "tab:purple",
    "Switching": "tab:brown",
    "Admittance": "tab:pink",
}
#: the reductions chart's lower limit (%): a baseline that is 3× worse than SGP would
#: otherwise squash the bars that matter; clipped bars are hatched and carry their value
REDUCTION_FLOOR = -100.0
_STATS = (
    ("linear", "mean"),
    ("linear", "std"),
    ("linear", "rms"),
    ("angular", "mean"),
    ("angular", "std"),
    ("angular", "rms"),
)


@dataclass
class ExperimentRow:
    """One process on one workpiece.

    Attributes
    ----------
    workpiece, label : str
    ours : dict
        ``{"linear": {mean, std, rms}, "angular": {...}}`` (mm, deg).
    thesis : dict or None
        The thesis's figures for the same workpiece and process.
    mean_fn : float or None
        Mean normal force (N).
    vs_sgp : dict
        % reduction of |linear mean|, linear RMS and |angular mean| against SGP.
    vs_best_baseline : dict
        The same against the best baseline, and its label.
    """

    workpiece: str
    label: str
    ours: dict
    thesis: dict | None
    mean_fn: float | None
    vs_sgp: dict
    vs_best_baseline: dict

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _reductions(base: dict | None, ours: dict) -> dict:
    if base is None:
        return {}
    return {
        "linear_mean_pct": reduction_percent(base["linear"]["mean"], ours["linear"]["mean"]),
        "linear_rms_pct": reduction_percent(base["linear"]["rms"], ours["linear"]["rms"]),
        "angular_mean_pct": reduction_percent(base["angular"]["mean"], ours["angular"]["mean"]),
    }


def experiment_rows(results: dict[str, dict[str, dict]]) -> list[ExperimentRow]:
    """Rows of the summary.

    Parameters
    ----------
    results : dict
        ``{workpiece: {label: {"linear": {...}, "angular": {...}, "mean_fn": N}}}``, labels
        in table order, SGP among them.
    """
    rows = []
    for name, by_label in results.items():
        sgp = by_label.get("SGP")
        baselines = [
            (m["linear"]["rms"], label) for label, m in by_label.items() if label in BASELINE_LABELS
        ]
        best_label = min(baselines)[1] if baselines else None
        best = by_label.get(best_label) if best_label else None
        for label, metrics in by_label.items():
            vs_best = _reductions(best, metrics) if label != best_label else {}
            if vs_best:
                vs_best["baseline"] = best_label
            rows.append(
                ExperimentRow(
                    workpiece=name,
                    label=label,
                    ours={
                        g: {s: metrics[g][s] for s in ("mean", "std", "rms")}
                        for g in ("linear", "angular")
                    },
                    # the PID / ADRC figures are one cell's, not this workpiece's: they are
                    # stated once (quoted_baselines_note), not beside every workpiece
                    thesis=None if label in THESIS_BASELINES else thesis_figures(name, label),
                    mean_fn=metrics.get("mean_fn"),
                    vs_sgp=_reductions(sgp, metrics) if label != "SGP" else {},
                    vs_best_baseline=vs_best,
                )
            )
    return rows


def quoted_baselines_note() -> str:
    """One paragraph: the thesis's published PID / ADRC figures with their source and cell.

    They are Tables 7.7–7.8's, measured on Donder's hexapod cell at Fn = 7.5 N, one cell
    and no profile; the tables here show them nowhere else."""
    figures = "; ".join(
        f"{label} linear RMS {f['linear']['rms']:.3f} mm, angular mean "
        f"{f['angular']['mean']:+.3f}° (STD {f['angular']['std']:.3f}°)"
        for label, f in THESIS_BASELINES.items()
    )
    return (
        "Published PID and ADRC figures (thesis Tables 7.7–7.8, measured by Donder on a "
        f"hexapod cell at Fn = 7.5 N, one cell, no workpiece profile): {figures}. They are "
        "not this cell's or these workpieces' and are not a reproduction target: a constant "
        "force setpoint removes a constant depth, which no single setpoint turns into the "
        "ramped or trapezoidal profiles' shape."
    )


def _legend_label(label: str, where: dict[str, str]) -> str:
    return f"{label} ({where[label]})" if label in where else label


def overlay_png(
    name: str, profiles: list[tuple[str, dict]], where: dict[str, str] | None = None
) -> bytes:
    """δ(y) (mm) and θ(y) (deg) of one workpiece's processes overlaid, as PNG bytes.

    Parameters
    ----------
    name : str
        Workpiece, for the title.
    profiles : list of (label, profile dict)
        ``profile`` as in the batch report's scans (``metrics.profile``: y (mm), delta
        (mm), theta (deg) per y bin).
    where : dict, optional
        Label → where it ran (``"service"``, ``"in-process"``), shown in the legend.
    """
    from lfd_deburr.reports.plots import _png, _subplots  # matplotlib only when drawing

    where = where or {}
    fig, (ax_d, ax_t) = _subplots((6.0, 4.4), 2, 1, sharex=True)
    for label, prof in profiles:
        style = {"color": COLOURS.get(label), "lw": 1.4, "label": _legend_label(label, where)}
        ax_d.plot(prof["y"], prof["delta"], **style)
        ax_t.plot(prof["y"], prof["theta"], **style)
    for ax in (ax_d, ax_t):
        ax.axhline(0.0, color="0.4", lw=0.8)
        ax.grid(alpha=0.3)
    ax_d.set_ylabel("δ(y) [mm]")
    ax_t.set_ylabel("θ(y) [deg]")
    ax_t.set_xlabel("y (feed) [mm]")
    ax_d.set_title(f"{name}: linear error δ(y) and angular error θ(y)")
    ax_d.legend(loc="best", fontsize="small")
    return _png(fig)


def reductions_png(rows: list[ExperimentRow], where: dict[str, str] | None = None) -> bytes:
    """Bar chart of every process's reduction against SGP (%) per workpiece, as PNG bytes:
    |linear mean| above, |angular mean| below; positive is better. Bars below
    :data:`REDUCTION_FLOOR` are cut there, hatched, and labelled with their value."""
    from matplotlib.patches import Patch

    from lfd_deburr.reports.plots import _png, _subplots  # matplotlib only when drawing

    where = where or {}
    pieces = list(dict.fromkeys(r.workpiece for r in rows))
    labels = [lb for lb in dict.fromkeys(r.label for r in rows) if lb != "SGP"]
    by_key = {(r.workpiece, r.label): r for r in rows}
    width = 0.8 / max(len(labels), 1)
    fig, axes = _subplots((9.0, 5.6), 2, 1, sharex=True)
    for ax, key, title in zip(
        axes, ("linear_mean_pct", "angular_mean_pct"), ("|linear mean|", "|angular mean|")
    ):
        for j, label in enumerate(labels):
            xs, heights, clipped = [], [], []
            for i, piece in enumerate(pieces):
                value = by_key.get((piece, label))
                value = None if value is None else value.vs_sgp.get(key)
                if value is None:
                    continue
                xs.append(i - 0.4 + (j + 0.5) * width)
                heights.append(max(value, REDUCTION_FLOOR))
                clipped.append(value if value < REDUCTION_FLOOR else None)
            bars = ax.bar(xs, heights, width, color=COLOURS.get(label))
            for bar, value in zip(bars, clipped):
                if value is not None:
                    bar.set_hatch("//")
                    ax.annotate(
                        f"{value:.0f} %",
                        (bar.get_x() + bar.get_width() / 2, REDUCTION_FLOOR),
                        xytext=(0, 3),
                        textcoords="offset points",
                        ha="center",
                        va="bottom",
                        fontsize=7,
                        rotation=90,
                        bbox={
                            "boxstyle": "round,pad=0.15",
                            "fc": "white",
                            "ec": "none",
                            "alpha": 0.85,
                        },
                    )
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_ylim(REDUCTION_FLOOR * 1.05, 105)
        ax.set_ylabel("reduction [%]")
        ax.set_title(f"Reduction of {title} against SGP (positive is better)")
        ax.grid(axis="y", alpha=0.3)
    axes[1].set_xticks(range(len(pieces)), pieces)
    # plain patches: the first bar of a process may be a hatched (cut) one
    handles = [
        Patch(facecolor=COLOURS.get(label), label=_legend_label(label, where)) for label in labels
    ]
    axes[0].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small")
    return _png(fig)


def _num(value, digits=4) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def _pct(value) -> str:
    return "" if value is None else f"{value:+.0f} %"


def _img(png: bytes, alt: str, ident: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f"<img id='{html.escape(ident)}' alt='{html.escape(alt)}' "
        f"src='data:image/png;base64,{data}'>"
    )


def render_experiment_html(
    rows: list[ExperimentRow],
    links: dict[str, str] | None = None,
    title: str = "lfd-deburr closed-loop demo",
    notes: list[str] | None = None,
    profiles: dict[str, list[tuple[str, dict]]] | None = None,
    where: dict[str, str] | None = None,
) -> str:
    """A self-contained HTML page of the summary (figures embedded as data: URIs).

    Parameters
    ----------
    rows : list of ExperimentRow
    links : dict, optional
        Workpiece → URL of its full report.
    title : str
    notes : list of str, optional
        Paragraphs under the introduction.
    profiles : dict, optional
        Workpiece → ``[(label, profile)]`` to overlay beside its table (:func:`overlay_png`).
    where : dict, optional
        Label → where its passes ran (``"service"``, ``"in-process"``): a column of the
        tables and the figures' legends.
    """
    links = links or {}
    profiles = profiles or {}
    where = where or {}
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
        "</title><style>body{font-family:sans-serif;margin:2em;max-width:125em}"
        "table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px "
        "solid #bbb;padding:3px 6px;text-align:right}th{background:#eee}"
        "td.l{text-align:left}.t{color:#777;font-size:85%}"
        "td.local{color:#777;font-style:italic}"
        # the table and its overlay side by side when the window is wide enough
        ".side{display:flex;flex-wrap:wrap;column-gap:2em;align-items:flex-start}"
        "figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}"
        ".side figure img{width:34em}"
        "figcaption{font-size:85%;color:#555;max-width:45em}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<p>Form error of the simulated cell's workpieces (straight, ramped, trapezoidal "
        "and sinusoidal excess-material profiles) under each process; <span class='t'>"
        "[grey: published reference values measured on the original cell with the same "
        "processes and profiles]</span>. Linear error in mm, angular error in deg "
        "(population STD; RMS). "
        "Reductions are 100·(|base| − |ours|)/|base|: positive is better.</p>",
    ]
    parts.append(
        "<p>Columns: <b>vs SGP</b> — the reduction of |linear mean| and |angular mean| "
        "against the standard grinding process on the same workpiece; <b>vs best "
        "baseline</b> — the reduction of the linear RMS against the force-control "
        "baseline with the lowest linear RMS on that workpiece (named in brackets). A "
        "large negative value means the process leaves far more than the base, whose "
        "figure may be near zero.</p>"
    )
    if any(r.label in THESIS_BASELINES for r in rows):
        parts.append(f"<p class='t'>{html.escape(quoted_baselines_note())}</p>")
    for note in notes or []:
        parts.append(f"<p>{html.escape(note)}</p>")
    if any(r.vs_sgp for r in rows):
        parts.append(
            "<figure>"
            + _img(
                reductions_png(rows, where),
                "reductions against SGP per workpiece and process",
                "reductions",
            )
            + "<figcaption>Reduction of |linear mean| and |angular mean| against "
            f"SGP, per workpiece; bars below {REDUCTION_FLOOR:.0f} % are cut and "
            "hatched, their value written on them.</figcaption></figure>"
        )
    by_piece: dict[str, list[ExperimentRow]] = {}
    for r in rows:
        by_piece.setdefault(r.workpiece, []).append(r)
    for name, piece_rows in by_piece.items():
        link = links.get(name)
        head = html.escape(name) + (
            f" — <a href='{html.escape(link)}'>full report</a>" if link else ""
        )
        run_head = "<th>run</th>" if where else ""
        parts.append(
            f"<h2>{head}</h2><div class='side'><table><tr><th>process</th>"
            f"{run_head}<th>linear<br>MEAN</th><th>STD</th><th>RMS</th>"
            "<th>angular<br>MEAN</th><th>STD</th><th>RMS</th><th>mean<br>Fn (N)</th>"
            "<th>vs SGP:<br>lin. mean</th><th><br>ang. mean</th>"
            "<th>vs best baseline:<br>lin. RMS</th></tr>"
        )
        for r in piece_rows:
            cells = [f"<td class='l'>{html.escape(r.label)}</td>"]
            if where:
                ran = where.get(r.label, "")
                css = "l local" if ran == "in-process" else "l"
                cells.append(f"<td class='{css}'>{html.escape(ran)}</td>")
            for group, stat in _STATS:
                theirs = (r.thesis or {}).get(group, {}).get(stat)
                extra = f"<br><span class='t'>[{_num(theirs)}]</span>" if theirs is not None else ""
                cells.append(f"<td>{_num(r.ours[group][stat])}{extra}</td>")
            cells.append(f"<td>{_num(r.mean_fn, 2)}</td>")
            cells.append(f"<td>{_pct(r.vs_sgp.get('linear_mean_pct'))}</td>")
            cells.append(f"<td>{_pct(r.vs_sgp.get('angular_mean_pct'))}</td>")
            best = r.vs_best_baseline
            cells.append(
                f"<td>{_pct(best.get('linear_rms_pct'))}"
                f"{' (' + html.escape(best['baseline']) + ')' if best else ''}</td>"
            )
            parts.append("<tr>" + "".join(cells) + "</tr>")
        parts.append("</table>")
        if profiles.get(name):
            shown = ", ".join(html.escape(label) for label, _ in profiles[name])
            bin_width = profiles[name][0][1].get("bin_width")
            per = f"per {bin_width:g} mm y bin" if bin_width else "per y bin"
            parts.append(
                "<figure>"
                + _img(
                    overlay_png(name, profiles[name], where),
                    f"{name}: delta and theta of {shown}",
                    f"overlay-{name}",
                )
                + f"<figcaption>δ(y) and θ(y) of {shown} {per}, from the "
                "service's batch report.</figcaption></figure>"
            )
        parts.append("</div>")
    parts.append("</body></html>")
    return "\n".join(parts)
