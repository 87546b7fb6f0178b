"""What learning across passes achieves on the simulated learning cell (docs/design.md §10):
pose-dependent stiffness (±15 % along y), a fixture on two supports, tool wear 3 % per
pass; a straight 450 µm part, 40 mm, DMP-AL, one noise seed per pass.

- iterate with the defaults, from calibration runs that stop short of the production
  force (the part runs above the model's range; the session continues there at a bounded
  slope): after 3 passes (pass 4) the RMS is within 1.15× the noise floor (the ideal
  compensator that knows K_z(y), same cell, seed and wear) and at most 0.7× pass 1's, and
  no pass of 5 is more than 10 % worse than the one before;
- refine on this cell is refused (its passes cannot teach a force law: the pose
  dependence makes force and deflection anticorrelated): ``tests/test_learning_refine.py``.

``benchmarks/bench_passes.py`` prints the same series as a table.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.learning.series import SHORT_CALIBRATION, calibrate, run_series
from lfd_deburr.sim import learning_cell
from lfd_deburr.sim.profiles import make_profile

LENGTH = 40.0
#: a quicker fit than the default (fewer τ): the bars hold with it too
TRAIN = {"estimator": "rbf", "tau_count": 6}


@pytest.fixture(scope="module")
def cell():
    return learning_cell()


@pytest.fixture(scope="module")
def part():
    return make_profile("straight", depth=0.45, length=LENGTH)


def test_iterate_reaches_the_noise_floor(cell, part, tmp_path):
    calibration = calibrate(cell, SHORT_CALIBRATION, tmp_path / "cal", LENGTH)
    rows = run_series("iterate", cell, calibration, 5, part, tmp_path / "it", TRAIN)
    rms = np.array([r["linear_rms"] for r in rows])
    after3 = rows[3]
    assert min(r["beyond_share"] for r in rows) > 0.5, rows
    assert after3["linear_rms"] <= 1.15 * after3["floor_rms"], rows
    assert after3["linear_rms"] <= 0.7 * rms[0], rows
    assert (rms[1:] <= 1.1 * rms[:-1]).all(), rms
