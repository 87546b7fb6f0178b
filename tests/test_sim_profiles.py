"""Profile shapes (thesis Fig. 6.5) and the source-000 burr models."""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.sim import (
    PROFILES,
    large_upsets,
    make_profile,
    ramped,
    random_burrs,
    scallops,
    sinusoidal,
    straight,
    trapezoidal,
)


def test_straight_is_constant_and_air_outside():
    p = straight(0.45)
    np.testing.assert_allclose(p.height([0.0, 13.0, 40.0]), 0.45)
    assert p.height(-0.1) == -np.inf and p.height(40.1) == -np.inf
    assert p.surface(4.5, 10.0) == -np.inf  # off the width
    assert p.surface(4.0, 10.0) == 0.45


def test_ramp_trapezoid_sinusoid_shapes():
    r = ramped(0.45, start_depth=0.05)
    np.testing.assert_allclose(r.height([0.0, 20.0, 40.0]), [0.05, 0.25, 0.45])
    t = trapezoidal(0.45, rise_fraction=0.25)
    np.testing.assert_allclose(
        t.height([0.0, 5.0, 10.0, 20.0, 30.0, 40.0]), [0.0, 0.225, 0.45, 0.45, 0.45, 0.0]
    )
    s = sinusoidal(0.40, period=20.0)
    h = s.height(np.linspace(0, 40, 4001))
    assert h.max() == pytest.approx(0.40) and h.min() == pytest.approx(0.20, abs=1e-6)


def test_random_burrs_have_the_source_statistics():
    p = random_burrs(depth=0.5, length=200.0, mean_burr_height=0.05, burr_frequency=2.0, seed=3)
    ys = p.ys
    burr = p.heights - 0.5
    assert burr.min() >= -1e-12 and burr.max() <= 0.1 + 1e-12
    # one hump per 0.5 mm: the cell maxima average h_a (uniform in [0, 2 h_a])
    peaks = [burr[(ys >= a) & (ys < a + 0.5)].max() for a in np.arange(0, 199.5, 0.5)]
    assert np.mean(peaks) == pytest.approx(0.05, abs=0.006)
    assert not np.array_equal(p.heights, random_burrs(length=200.0, seed=4).heights)


def test_large_upsets_have_three_pulses():
    p = large_upsets(mean_burr_height=0.0)
    np.testing.assert_allclose(
        p.height([5.0, 15.0, 35.0, 45.0, 65.0, 85.0]), [0.4, 1.0, 0.4, 1.0, 0.4, 1.0]
    )
    high = p.heights > 0.7
    assert np.count_nonzero(np.diff(high.astype(int)) == 1) == 3


def test_scallop_height_matches_the_source():
    p = scallops(depth=0.3, ball_diameter=30.0, pass_span=5.0)
    assert p.heights.max() - p.heights.min() == pytest.approx(0.21, abs=0.005)


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_every_profile_builds_by_name(name):
    p = make_profile(name)
    assert p.name == name
    assert (p.heights >= 0).all()
    assert p.depth == pytest.approx(p.heights.max())
