"""Reading scans from real files (Open3D and numpy formats) and refusing bad ones."""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import read_scan, write_scan


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(0, 8, 500), rng.uniform(0, 40, 500), rng.normal(0, 0.01, 500)])


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".pts", ".csv", ".npy"])
def test_round_trip(tmp_path, cloud, suffix):
    path = write_scan(tmp_path / f"scan{suffix}", cloud)
    back = read_scan(path)
    assert back.shape == cloud.shape and back.dtype == np.float64
    assert np.allclose(back, cloud, atol=1e-6)


def test_xyzn_and_csv_with_named_columns(tmp_path, cloud):
    xyzn = tmp_path / "scan.xyzn"
    np.savetxt(xyzn, np.column_stack([cloud, np.tile([0, 0, 1.0], (len(cloud), 1))]))
    assert np.allclose(read_scan(xyzn), cloud, atol=1e-6)
    csv = tmp_path / "named.csv"
    rows = "\n".join(f"{i},{z},{x},{y}" for i, (x, y, z) in enumerate(cloud))
    csv.write_text("idx,Z,X,Y\n" + rows + "\n")
    assert np.allclose(read_scan(csv), cloud)
    semi = tmp_path / "semi.csv"
    semi.write_text("\n".join(f"{x};{y};{z}" for x, y, z in cloud))
    assert np.allclose(read_scan(semi), cloud)


def test_missing_unreadable_and_unsupported_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_scan(tmp_path / "nope.ply")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"this is not a ply file\x00\x01")
    with pytest.raises(InputError, match="not a PLY file") as info:
        read_scan(garbage)
    assert info.value.field == str(garbage)
    other = tmp_path / "scan.stp"
    other.write_text("1 2 3")
    with pytest.raises(InputError, match="unsupported scan format"):
        read_scan(other)
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("x,y,z\n1,2,three\n")
    with pytest.raises(InputError, match="cannot parse"):
        read_scan(bad_csv)
    pickled = tmp_path / "obj.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="npy"):
        read_scan(pickled)


def test_empty_clouds_are_refused(tmp_path):
    empty_csv = tmp_path / "empty.csv"
    empty_csv.write_text("x,y,z\n")
    with pytest.raises(InputError, match="no points"):
        read_scan(empty_csv)
    empty_ply = tmp_path / "empty.ply"
    empty_ply.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                         "property float y\nproperty float z\nend_header\n")
    with pytest.raises(InputError, match="no points|empty"):
        read_scan(empty_ply)


def test_nan_coordinates_are_refused(tmp_path, cloud):
    cloud[17, 1] = np.nan
    path = tmp_path / "nan.npy"
    np.save(path, cloud)
    with pytest.raises(InputError, match="NaN/inf.*point 17"):
        read_scan(path)
    text = tmp_path / "inf.xyz"
    text.write_text("0 0 0\n1 1 inf\n5 5 0\n")
    with pytest.raises(InputError, match="NaN/inf"):
        read_scan(text)


def test_units_that_look_wrong_are_refused(tmp_path, cloud):
    metres = tmp_path / "metres.ply"
    write_scan(metres, cloud / 1000.0)
    with pytest.raises(InputError, match="looks like metres"):
        read_scan(metres)
    huge = tmp_path / "micrometres.npy"
    np.save(huge, cloud * 1000.0)
    with pytest.raises(InputError, match="> 10 m"):
        read_scan(huge)
    with pytest.raises(InputError, match="only 'mm'") as info:
        read_scan(tmp_path / "whatever.ply", units="m")
    assert info.value.field == "units"
