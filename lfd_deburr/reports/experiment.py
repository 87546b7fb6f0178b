"""The closed-loop experiment's summary: our figures beside the thesis's (Tables 7.2–7.8).

For each workpiece, one row per process with the MEAN / STD / RMS of the linear (mm) and
angular (deg) error, the thesis's value for the same workpiece and process where it has
one, and the reduction of each process against SGP and against the best baseline
(the force-control baseline with the lowest linear RMS on that workpiece).
"""

from __future__ import annotations

import html
from dataclasses import dataclass

from lfd_deburr.reports.tables import reduction_percent
from lfd_deburr.reports.thesis import thesis_figures

__all__ = ["BASELINE_LABELS", "ExperimentRow", "experiment_rows", "render_experiment_html"]

#: process labels counted as baselines when picking the best one
BASELINE_LABELS = ("PID", "ADRC", "Switching", "Admittance")
_STATS = (("linear", "mean"), ("linear", "std"), ("linear", "rms"),
          ("angular", "mean"), ("angular", "std"), ("angular", "rms"))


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
    return {"linear_mean_pct": reduction_percent(base["linear"]["mean"], ours["linear"]["mean"]),
            "linear_rms_pct": reduction_percent(base["linear"]["rms"], ours["linear"]["rms"]),
            "angular_mean_pct": reduction_percent(base["angular"]["mean"],
                                                  ours["angular"]["mean"])}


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
        baselines = [(m["linear"]["rms"], label) for label, m in by_label.items()
                     if label in BASELINE_LABELS]
        best_label = min(baselines)[1] if baselines else None
        best = by_label.get(best_label) if best_label else None
        for label, metrics in by_label.items():
            vs_best = _reductions(best, metrics) if label != best_label else {}
            if vs_best:
                vs_best["baseline"] = best_label
            rows.append(ExperimentRow(
                workpiece=name, label=label,
                ours={g: {s: metrics[g][s] for s in ("mean", "std", "rms")}
                      for g in ("linear", "angular")},
                thesis=thesis_figures(name, label), mean_fn=metrics.get("mean_fn"),
                vs_sgp=_reductions(sgp, metrics) if label != "SGP" else {},
                vs_best_baseline=vs_best))
    return rows


def _num(value, digits=4) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def _pct(value) -> str:
    return "" if value is None else f"{value:+.0f} %"


def render_experiment_html(rows: list[ExperimentRow], links: dict[str, str] | None = None,
                           title: str = "lfd-deburr closed-loop demo",
                           notes: list[str] | None = None) -> str:
    """A self-contained HTML page of the summary; ``links`` maps workpiece → report URL."""
    links = links or {}
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
             "</title><style>body{font-family:sans-serif;margin:2em;max-width:80em}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
             "padding:3px 7px;text-align:right}th{background:#eee}td.l{text-align:left}"
             ".t{color:#777;font-size:85%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>",
             "<p>Form error of the simulated cell's workpieces (straight, ramped, trapezoidal "
             "and sinusoidal excess-material profiles) under each process; <span class='t'>"
             "[grey: published reference values measured on the original cell with the same "
             "processes and profiles]</span>. Linear error in mm, angular error in deg "
             "(population STD; RMS). "
             "Reductions are 100·(|base| − |ours|)/|base|: positive is better.</p>"]
    for note in notes or []:
        parts.append(f"<p>{html.escape(note)}</p>")
    by_piece: dict[str, list[ExperimentRow]] = {}
    for r in rows:
        by_piece.setdefault(r.workpiece, []).append(r)
    for name, piece_rows in by_piece.items():
        link = links.get(name)
        head = html.escape(name) + (f" — <a href='{html.escape(link)}'>full report</a>"
                                    if link else "")
        parts.append(f"<h2>{head}</h2><table><tr><th>process</th>"
                     "<th>linear MEAN</th><th>STD</th><th>RMS</th>"
                     "<th>angular MEAN</th><th>STD</th><th>RMS</th><th>mean Fn (N)</th>"
                     "<th>vs SGP: lin. mean</th><th>ang. mean</th>"
                     "<th>vs best baseline: lin. RMS</th></tr>")
        for r in piece_rows:
            cells = [f"<td class='l'>{html.escape(r.label)}</td>"]
            for group, stat in _STATS:
                theirs = (r.thesis or {}).get(group, {}).get(stat)
                extra = f"<br><span class='t'>[{_num(theirs)}]</span>" if theirs is not None \
                    else ""
                cells.append(f"<td>{_num(r.ours[group][stat])}{extra}</td>")
            cells.append(f"<td>{_num(r.mean_fn, 2)}</td>")
            cells.append(f"<td>{_pct(r.vs_sgp.get('linear_mean_pct'))}</td>")
            cells.append(f"<td>{_pct(r.vs_sgp.get('angular_mean_pct'))}</td>")
            best = r.vs_best_baseline
            cells.append(f"<td>{_pct(best.get('linear_rms_pct'))}"
                         f"{' (' + html.escape(best['baseline']) + ')' if best else ''}</td>")
            parts.append("<tr>" + "".join(cells) + "</tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts)
