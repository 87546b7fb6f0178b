"""Learning across passes converges with the defaults (docs/design.md §10), fast: the
learning cell shrunk to a 10 mm part at 2 mm/s (its ±15 % stiffness wave and fixture span
shrunk with it, so the part still holds one period), tool wear 3 % per pass, calibration
runs that stop below the production force, and no setting changed from its default.

After 3 learning passes (pass 4) the RMS is within 1.15× the noise floor and at most 0.7×
pass 1's, no pass more than 10 % worse than the one before; it fails if the feedforward
stopped being learnt or applied, or if the session held the correction above the model's
range again (the previous default: pass 4 ≈ 1.2× the floor here). The full-size figures
are ``benchmarks/bench_passes.py``'s.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.learning.series import SHORT_CALIBRATION, calibrate, run_series
from lfd_deburr.sim import learning_cell
from lfd_deburr.sim.profiles import make_profile

LENGTH = 10.0
TRAIN = {"estimator": "rbf", "tau_count": 6}


@pytest.fixture(scope="module")
def cell():
    return learning_cell(feed=2.0, stiffness_period=LENGTH, fixture_span=LENGTH)


@pytest.fixture(scope="module")
def calibration(cell, tmp_path_factory):
    return calibrate(cell, SHORT_CALIBRATION, tmp_path_factory.mktemp("cal"), LENGTH)


@pytest.mark.parametrize("seed", [100, 300])
def test_iterate_with_the_defaults_reaches_the_floor_on_a_wearing_cell(
    cell, calibration, tmp_path, seed
):
    part = make_profile("straight", depth=0.45, length=LENGTH)
    rows = run_series("iterate", cell, calibration, 5, part, tmp_path, TRAIN, seed=seed)
    rms = np.array([r["linear_rms"] for r in rows])
    floor = np.array([r["floor_rms"] for r in rows])
    # the part runs above the calibration's forces: the case the defaults must handle
    assert min(r["beyond_share"] for r in rows) > 0.5, rows
    assert rms[3] <= 1.15 * floor[3], rms / floor
    assert rms[3] <= 0.7 * rms[0], rms
    assert (rms[1:] <= 1.1 * rms[:-1]).all(), rms
