"""Every metric against the truth or an independent numpy computation, on generated clouds.

Clouds: flat + noise, tilted ±0.2° across, 0.05° along, a step, a wave, spatter, 1 M points.
Tolerance: 0.001 mm and 0.001° (the issue's bar); most agree to rounding. The independent
computation fits each line with ``np.polyfit`` in a Python loop and each plane with
``np.linalg.lstsq``, sharing no code with the library.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linprog

from lfd_deburr.metrology import PlaneReference, form_error

MM = 1e-3
DEG = 1e-3


def grid(n_lines=121, per_line=61, length=40.0, width=8.0, surface=None, noise=0.0, seed=0):
    y = np.repeat(np.linspace(0.0, length, n_lines), per_line)
    x = np.tile(np.linspace(0.0, width, per_line), n_lines)
    z = surface(x, y) if surface is not None else np.zeros_like(x)
    if noise:
        z = z + np.random.default_rng(seed).normal(0.0, noise, x.size)
    return np.column_stack([x, y, z])


def tan_deg(a):
    return math.tan(math.radians(a))


def groups(key, u, v):
    """(u, v) of the points sharing each exact value of ``key`` (a scan line or column)."""
    order = np.argsort(key, kind="stable")
    cuts = np.flatnonzero(np.diff(key[order])) + 1
    return zip(np.split(u[order], cuts), np.split(v[order], cuts))


def numpy_metrics(pts):
    """Every metric of a grid cloud against z = 0, from first principles."""
    x, y, e = pts[:, 0], pts[:, 1], pts[:, 2]
    out = {
        "mean": e.mean(),
        "std": np.sqrt(((e - e.mean()) ** 2).mean()),
        "rms": np.sqrt((e**2).mean()),
        "max": e.max(),
        "min": e.min(),
    }
    for q, key in ((0.1, "p0_1"), (1.0, "p1"), (99.0, "p99"), (99.9, "p99_9")):
        out[key] = np.percentile(e, q)
    across = [np.degrees(np.arctan(np.polyfit(gx, ge, 1)[0])) for gx, ge in groups(y, x, e)]
    along = [np.degrees(np.arctan(np.polyfit(gy, ge, 1)[0])) for gy, ge in groups(x, y, e)]
    for name, a in (("across", np.array(across)), ("along", np.array(along))):
        out[f"{name}_mean"] = a.mean()
        out[f"{name}_std"] = a.std()
        out[f"{name}_rms"] = np.sqrt((a**2).mean())
    A = np.column_stack([x, y, np.ones_like(x)])
    r = e - A @ np.linalg.lstsq(A, e, rcond=None)[0]
    out["flat_ls"] = np.ptp(r)
    out["sa"] = np.abs(r).mean()
    out["sq"] = np.sqrt((r**2).mean())
    return out


def minimum_zone_lp(pts):
    """Minimum zone by one LP over all points (the library solves it on an active set)."""
    x, y, z = pts.T
    one = np.ones_like(x)
    A = np.vstack([np.column_stack([-x, -y, -one, -one]), np.column_stack([x, y, one, -one])])
    res = linprog(
        [0, 0, 0, 1],
        A_ub=A,
        b_ub=np.concatenate([-z, z]),
        bounds=[(None, None)] * 3 + [(0, None)],
        method="highs",
    )
    return 2 * res.x[3]


def check_all(pts, fe, mz=True):
    want = numpy_metrics(pts)
    d = fe.to_dict()
    lin, ac, al = d["linear"], d["angular"], d["angular_along"]
    for key in ("mean", "std", "rms", "max", "min", "p0_1", "p1", "p99", "p99_9"):
        assert lin[key] == pytest.approx(want[key], abs=MM), key
    for key in ("mean", "std", "rms"):
        assert ac[key] == pytest.approx(want[f"across_{key}"], abs=DEG), f"across {key}"
        assert al[key] == pytest.approx(want[f"along_{key}"], abs=DEG), f"along {key}"
    assert d["flatness"]["least_squares"] == pytest.approx(want["flat_ls"], abs=MM)
    assert d["sa"] == pytest.approx(want["sa"], abs=MM) and d["sq"] == pytest.approx(
        want["sq"], abs=MM
    )
    if mz:
        assert d["flatness"]["minimum_zone"] == pytest.approx(minimum_zone_lp(pts), abs=MM)
    # δ(y), θ(y) on 0.5 mm bins from y = 0.
    x, y, e = pts.T
    k = np.floor(y / 0.5)
    delta, theta = [], []
    for kk in np.unique(k):
        sel = k == kk
        delta.append(e[sel].mean())
        theta.append(np.degrees(np.arctan(np.polyfit(x[sel], e[sel], 1)[0])))
    assert np.allclose(fe.profile.delta, delta, atol=MM)
    assert np.allclose(fe.profile.theta, theta, atol=DEG)
    assert np.allclose(fe.profile.y, (np.unique(k) + 0.5) * 0.5)
    return want


def test_flat_plus_noise():
    pts = grid(noise=0.008, seed=1)
    fe = form_error(pts)
    check_all(pts, fe)
    assert abs(fe.linear.mean) < 0.001 and fe.linear.std == pytest.approx(0.008, abs=0.0005)


@pytest.mark.parametrize("angle", [0.2, -0.2])
def test_tilted_across(angle):
    pts = grid(surface=lambda x, y: 0.05 + tan_deg(angle) * (x - 4.0), noise=0.002, seed=2)
    fe = form_error(pts)
    check_all(pts, fe)
    assert fe.angular.mean == pytest.approx(angle, abs=DEG)
    assert fe.angular_along.mean == pytest.approx(0.0, abs=DEG)


def test_tilted_along_by_a_twentieth_of_a_degree():
    pts = grid(surface=lambda x, y: tan_deg(0.05) * (y - 20.0), noise=0.002, seed=3)
    fe = form_error(pts)
    check_all(pts, fe)
    assert fe.angular_along.mean == pytest.approx(0.05, abs=DEG)
    assert fe.angular_along.std < DEG and fe.angular.mean == pytest.approx(0.0, abs=DEG)
    assert fe.column_mode == "scan-columns" and fe.angular_along.n == 61
    # The sign rule of docs/design.md §3 along the feed: rising toward +y is positive.
    down = grid(surface=lambda x, y: -tan_deg(0.05) * y)
    assert form_error(down).angular_along.mean == pytest.approx(-0.05, abs=1e-9)


def test_step():
    pts = grid(surface=lambda x, y: np.where(y > 20.0, 0.1, 0.0))
    fe = form_error(pts)
    check_all(pts, fe)
    frac = (pts[:, 1] > 20.0).mean()
    assert fe.linear.mean == pytest.approx(0.1 * frac, abs=1e-12)
    assert fe.extremes["max"] == pytest.approx(0.1) and fe.extremes["min"] == 0.0
    assert fe.flatness.minimum_zone <= fe.flatness.least_squares + 1e-12


def test_wave():
    pts = grid(
        surface=lambda x, y: 0.02 * np.sin(2 * np.pi * y / 10.0) + tan_deg(0.1) * x,
        noise=0.001,
        seed=4,
    )
    fe = form_error(pts)
    want = check_all(pts, fe)
    assert fe.angular.mean == pytest.approx(0.1, abs=DEG)
    assert want["max"] == pytest.approx(0.02 + tan_deg(0.1) * 8, abs=0.005)


def test_spatter_is_measured_not_hidden_without_outlier_removal():
    pts = grid(noise=0.004, seed=5)
    rng = np.random.default_rng(6)
    hit = rng.choice(len(pts), len(pts) // 100, replace=False)
    pts[hit, 2] += rng.uniform(0.3, 1.0, hit.size)
    fe = form_error(pts)
    check_all(pts, fe)
    assert fe.extremes["p99_9"] > 0.3 and fe.extremes["p99"] < 0.3  # 1 % lifted


def test_reference_plane_other_than_z0():
    pts = grid(surface=lambda x, y: 0.3 + 0.01 * x + 0.002 * y, noise=0.003, seed=7)
    ref = PlaneReference(0.01, 0.002, 0.25)
    fe = form_error(pts, ref)
    shifted = pts.copy()
    shifted[:, 2] -= ref.height(pts[:, 0], pts[:, 1])
    check_all(shifted, fe, mz=False)
    assert fe.linear.mean == pytest.approx(0.05, abs=MM)


def test_a_million_points():
    pts = grid(
        n_lines=1000,
        per_line=1000,
        surface=lambda x, y: 0.07 + tan_deg(0.2) * x + tan_deg(0.05) * y,
        noise=0.008,
        seed=8,
    )
    fe = form_error(pts, minimum_zone=False)
    check_all(pts, fe, mz=False)
    assert fe.n_points == 1_000_000
    assert fe.angular.mean == pytest.approx(0.2, abs=DEG)
    assert fe.angular_along.mean == pytest.approx(0.05, abs=DEG)
