"""E57 and LAS/LAZ scans: read, scaled to mm where the format says so, errors named.

The writers of the optional packages make the files; each test is skipped where its package
is not installed (``pip install 'lfd-deburr[e57]'`` / ``'lfd-deburr[las]'``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import formats
from lfd_deburr.reports import AnalysisConfig, build_report


def cloud(seed=0):
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0.0, 40.0, 41), 21)
    x = np.tile(np.linspace(0.0, 8.0, 21), 41)
    return np.column_stack([x, y, 0.05 + 0.001 * x + rng.normal(0, 0.004, x.size)])


def write_las(path, pts):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([1e-6, 1e-6, 1e-6])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(str(path))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_and_laz_round_trip(tmp_path, suffix):
    if suffix == ".laz":
        pytest.importorskip("lazrs")
    pts = cloud()
    write_las(tmp_path / f"s{suffix}", pts)
    got = formats.read_points(tmp_path / f"s{suffix}")
    assert np.allclose(got, pts, atol=1e-6)
    rep = build_report([("A", tmp_path / f"s{suffix}")], tmp_path / "r", AnalysisConfig())
    assert rep.document["scans"][0]["metrics"]["linear"]["mean"] == pytest.approx(
        (pts[:, 2]).mean(), abs=1e-6
    )


def test_truncated_and_foreign_las_files_are_errors(tmp_path):
    write_las(tmp_path / "s.las", cloud())
    data = (tmp_path / "s.las").read_bytes()
    (tmp_path / "cut.las").write_bytes(data[: len(data) - 2000])
    with pytest.raises(InputError, match="declares 861 points, holds") as err:
        formats.read_points(tmp_path / "cut.las")
    assert err.value.field.endswith("cut.las")
    (tmp_path / "junk.las").write_bytes(b"not a las file" * 20)
    with pytest.raises(InputError, match="LAS"):
        formats.read_points(tmp_path / "junk.las")


def test_e57_in_metres_is_read_in_mm(tmp_path):
    pye57 = pytest.importorskip("pye57")
    pts = cloud()
    e57 = pye57.E57(str(tmp_path / "s.e57"), mode="w")
    e57.write_scan_raw(
        {
            "cartesianX": pts[:, 0] / 1000,
            "cartesianY": pts[:, 1] / 1000,
            "cartesianZ": pts[:, 2] / 1000,
        }
    )
    e57.close()
    got = formats.read_points(tmp_path / "s.e57")
    assert np.allclose(got, pts, atol=1e-9)
    rep = build_report([("A", tmp_path / "s.e57")], tmp_path / "r", AnalysisConfig())
    doc = json.loads((tmp_path / "r" / "report.json").read_text())
    assert doc["scans"][0]["source"] == "s.e57" and rep.scans[0].n_points_used == len(pts)
    (tmp_path / "junk.e57").write_bytes(b"\x00" * 4096)
    with pytest.raises(InputError, match="E57"):
        formats.read_points(tmp_path / "junk.e57")


def test_missing_optional_package_says_what_to_install(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_laspy(name, *args, **kwargs):
        if name == "laspy":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_laspy)
    (tmp_path / "s.las").write_bytes(b"LASF")
    with pytest.raises(InputError, match=r"lfd-deburr\[las\]"):
        formats.read_points(tmp_path / "s.las")
