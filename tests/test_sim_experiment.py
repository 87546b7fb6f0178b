"""The closed-loop experiment runner shared by the demo and the closed-loop benchmark."""

import numpy as np
import pytest

from lfd_deburr.control import make_policy
from lfd_deburr.reports.thesis import THESIS_TABLES, thesis_figures
from lfd_deburr.sim import SimConfig
from lfd_deburr.sim.experiment import (
    PROCESSES,
    WORKPIECES,
    run_experiment,
    summarise_runs,
    workpiece,
)


def test_workpieces_are_the_thesis_profiles():
    assert set(THESIS_TABLES) == set(WORKPIECES)
    assert workpiece("straight-300").height(np.array([20.0]))[0] == pytest.approx(0.30)
    assert workpiece("sinusoidal-400", length=10.0).length == 10.0
    assert thesis_figures("straight-450", "SGP")["linear"]["mean"] == 0.0701
    assert thesis_figures("sinusoidal-400", "SGP") is None  # Table 7.6 has no SGP column
    assert thesis_figures("ramped-450", "PID")["linear"]["rms"] == 0.042  # Table 7.7


def test_run_experiment_measures_every_pass():
    cfg = SimConfig()
    seen = []
    records = run_experiment(
        lambda p: make_policy(p, cfg.dt),
        ["straight-450"],
        ["none", "pid"],
        cfg,
        seeds=[1, 2],
        length=6.0,
        on_pass=seen.append,
    )
    assert [(r.process, r.seed) for r in records] == [
        ("none", 1),
        ("pid", 1),
        ("none", 2),
        ("pid", 2),
    ]
    assert seen == records and records[0].label == PROCESSES["none"] == "SGP"
    sgp = [r for r in records if r.process == "none"]
    assert all(0.05 < r.metrics["linear_mean"] < 0.09 for r in sgp)
    stats = summarise_runs(records)
    values = [r.metrics["linear_rms"] for r in sgp]
    mean, spread = stats[("straight-450", "none")]["linear_rms"]
    assert mean == pytest.approx(np.mean(values))
    assert spread == pytest.approx(np.std(values, ddof=1))
    assert (
        stats[("straight-450", "pid")]["mean_fn"][0] > stats[("straight-450", "none")]["mean_fn"][0]
    )


def test_quoted_baselines_are_stated_once_with_their_source_not_per_workpiece():
    from lfd_deburr.reports.experiment import (
        experiment_rows,
        quoted_baselines_note,
        render_experiment_html,
    )

    def stats(rms):
        return {"mean": rms / 2, "std": rms / 2, "rms": rms}

    metrics = {
        label: {"linear": stats(lin), "angular": stats(0.1), "mean_fn": 20.0}
        for label, lin in (("SGP", 0.03), ("DMP-L", 0.005), ("PID", 0.2), ("ADRC", 0.25))
    }
    rows = experiment_rows({"ramped-450": metrics, "straight-450": metrics})
    by = {(r.workpiece, r.label): r for r in rows}
    assert by[("ramped-450", "SGP")].thesis["linear"]["mean"] == 0.0256  # Table 7.3
    assert by[("ramped-450", "PID")].thesis is None  # Donder's cell, not this workpiece
    assert by[("straight-450", "ADRC")].thesis is None
    page = render_experiment_html(rows)
    note = quoted_baselines_note()
    assert "Donder" in note and "7.5 N" in note and "0.042" in note and "0.065" in note
    assert page.count("[0.042") == 0 and page.count("0.042 mm") == 1  # once, in the note
    assert "<b>vs SGP</b>" in page and "<b>vs best baseline</b>" in page
