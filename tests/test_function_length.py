"""No function of the product grows past 100 lines, and the list of those still over only
shrinks (issue 32).

A function over 100 lines is one a reader cannot hold at once; the ones that still are
(`LONG`, with their length when listed) may not grow, and one brought under the bar must
leave the list, so a split cannot be undone unnoticed. A Typer command counts its option
declarations too: they are read as part of it.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("lfd_deburr", "service", "calibration", "lfd_app")
MAX_LINES = 100

#: ``"path:qualified name"`` → its length when listed (lines, decorators excluded)
LONG = {
    "calibration/tool.py:fit_tool_offset": 106,
    "lfd_deburr/cell/bridge.py:Bridge.__init__": 108,
    "lfd_deburr/cell/bridge.py:Bridge._compile_serve": 170,
    "lfd_deburr/cell/bridge.py:Bridge._run": 134,
    "lfd_deburr/cell/sim.py:FakeCell.run": 162,
    "lfd_deburr/learning/series.py:run_series": 121,
    "lfd_deburr/metrology/form_error.py:form_error": 104,
    "lfd_deburr/reports/batch.py:write_report": 109,
    "lfd_deburr/reports/experiment.py:render_experiment_html": 124,
    "lfd_deburr/reports/html.py:render_html": 176,
    "lfd_deburr/sim/dynamic.py:DynamicCell.run": 123,
    "lfd_deburr/sim/runner.py:run_pass": 129,
    "lfd_deburr/training/alignment.py:align_dataset": 115,
}


def _visit(node, rel: str, prefix: str, out: dict[str, int]) -> None:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.ClassDef):
            _visit(child, rel, f"{prefix}{child.name}.", out)
        elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
            name = f"{prefix}{child.name}"
            out[f"{rel}:{name}"] = (child.end_lineno or child.lineno) - child.lineno + 1
            _visit(child, rel, f"{name}.<locals>.", out)
        else:
            _visit(child, rel, prefix, out)


def function_lengths() -> dict[str, int]:
    """``{"path:qualified name": lines}`` of every function of the product's packages."""
    out: dict[str, int] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            _visit(ast.parse(path.read_text(encoding="utf-8"), rel), rel, "", out)
    return out


def test_no_function_is_over_the_bar_unless_listed_and_none_grows():
    lengths = function_lengths()
    new = {k: n for k, n in lengths.items() if n > MAX_LINES and k not in LONG}
    assert not new, f"functions over {MAX_LINES} lines (split them): {new}"
    grown = {k: (LONG[k], lengths[k]) for k in LONG if lengths.get(k, 0) > LONG[k]}
    assert not grown, f"listed functions that grew (listed, now): {grown}"


def test_the_list_only_shrinks():
    lengths = function_lengths()
    gone = [k for k in LONG if k not in lengths]
    assert not gone, f"listed functions that no longer exist (remove them from LONG): {gone}"
    under = {k: lengths[k] for k in LONG if lengths[k] <= MAX_LINES}
    assert not under, f"listed functions now within {MAX_LINES} lines (remove from LONG): {under}"
    assert list(LONG) == sorted(LONG), "keep LONG sorted"
