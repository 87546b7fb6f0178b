"""Reading scans from real files (Open3D and numpy formats) and refusing bad ones."""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import read_scan, write_scan


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    return np.column_stack(
        [rng.uniform(0, 8, 500), rng.uniform(0, 40, 500), rng.normal(0, 0.01, 500)]
    )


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
    with pytest.raises(InputError, match="not a number: 'three'") as info:
        read_scan(bad_csv)
    assert info.value.field == f"{bad_csv}:row 2:z"  # the one table-error location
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
    empty_ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    )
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


# -- untrusted files: checked before any reader, read with bounded memory ----------------------
def _ply(fmt: str, n: int, extra_header: str = "", props: str = "double") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\n{extra_header}element vertex {n}\nproperty {props} x\n"
        f"property {props} y\nproperty {props} z\nend_header\n"
    ).encode()


@pytest.mark.parametrize(
    "fmt, dtype", [("binary_little_endian", "<f8"), ("binary_big_endian", ">f4"), ("ascii", None)]
)
def test_ply_read_by_numpy_matches_open3d(tmp_path, cloud, fmt, dtype):
    import open3d as o3d

    path = tmp_path / "scan.ply"
    if dtype is None:
        body = ("\n".join(f"{x!r} {y!r} {z!r}" for x, y, z in cloud.tolist()) + "\n").encode()
        path.write_bytes(_ply(fmt, len(cloud)) + body)
    else:
        props = "double" if dtype.endswith("8") else "float"
        path.write_bytes(_ply(fmt, len(cloud), props=props) + cloud.astype(dtype).tobytes())
    ours = read_scan(path)
    theirs = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    assert np.array_equal(ours, theirs)
    assert np.allclose(ours, cloud, atol=1e-5)


def test_ply_with_extra_properties_and_faces(tmp_path, cloud):
    """x, y, z taken by name among other properties; a face list after the vertices."""
    n = len(cloud)
    head = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty uchar red\n"
        "property float z\nproperty float y\nproperty float x\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode()
    rec = np.zeros(n, dtype=[("r", "u1"), ("z", "<f4"), ("y", "<f4"), ("x", "<f4")])
    rec["x"], rec["y"], rec["z"] = cloud[:, 0], cloud[:, 1], cloud[:, 2]
    face = bytes([3]) + np.array([0, 1, 2], "<i4").tobytes()
    path = tmp_path / "mesh.ply"
    path.write_bytes(head + rec.tobytes() + face)
    assert np.allclose(read_scan(path), cloud, atol=1e-5)
    path.write_bytes(head + rec.tobytes())  # the face is missing
    with pytest.raises(InputError, match="declares 1 face elements, holds at most 0"):
        read_scan(path)


def test_ply_header_line_over_the_limit_refused_before_open3d(tmp_path, cloud):
    path = tmp_path / "long.ply"
    path.write_bytes(
        _ply("binary_little_endian", len(cloud), "comment " + "A" * 1092 + "\n") + cloud.tobytes()
    )
    with pytest.raises(InputError, match="header line 3 is longer than 1000") as info:
        read_scan(path)
    assert info.value.field == str(path)
    word = tmp_path / "word.ply"
    word.write_bytes(
        _ply("ascii", 1).replace(b"property double x", b"property double " + b"x" * 300)
        + b"1 2 3\n"
    )
    with pytest.raises(InputError, match="word longer than"):
        read_scan(word)
    endless = tmp_path / "endless.ply"
    endless.write_bytes(b"ply\nformat ascii 1.0\n" + b"comment x\n" * 8000)
    with pytest.raises(InputError, match="no end_header in the first 65536 bytes"):
        read_scan(endless)


def test_truncated_binary_ply_is_an_error_never_padded(tmp_path):
    pts = np.column_stack([np.linspace(0, 8, 60_000), np.linspace(0, 40, 60_000), np.zeros(60_000)])
    path = tmp_path / "cut.ply"
    path.write_bytes(_ply("binary_little_endian", 100_000) + pts.tobytes())
    with pytest.raises(InputError, match="declares 100000 vertices, holds 60000") as info:
        read_scan(path)
    assert info.value.field == str(path)


def test_ascii_ply_short_or_corrupt(tmp_path, cloud):
    rows = [f"{x} {y} {z}" for x, y, z in cloud]
    short = tmp_path / "short.ply"
    short.write_bytes(_ply("ascii", 1000) + ("\n".join(rows[:300]) + "\n").encode())
    with pytest.raises(InputError, match="declares 1000 vertices, holds only 300"):
        read_scan(short)
    bad = list(rows)
    bad[41] = "1.0 2.0 x"
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(_ply("ascii", len(rows)) + ("\n".join(bad) + "\n").encode())
    with pytest.raises(InputError, match=r"corrupt data at line 49: not a number: 'x'"):
        read_scan(corrupt)  # 7 header lines + row 42
    bad[41] = "1.0 2.0"
    corrupt.write_bytes(_ply("ascii", len(rows)) + ("\n".join(bad) + "\n").encode())
    with pytest.raises(InputError, match="corrupt data at line 49: has 2 values, expected 3"):
        read_scan(corrupt)


def test_pcd_checked_and_read_by_numpy(tmp_path, cloud):
    head = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {d}\n"
    )
    n = len(cloud)
    binary = tmp_path / "b.pcd"
    binary.write_bytes(head.format(n=n, d="binary").encode() + cloud.tobytes())
    assert np.array_equal(read_scan(binary), cloud)
    ascii_ = tmp_path / "a.pcd"
    ascii_.write_text(
        head.format(n=n, d="ascii") + "\n".join(f"{x!r} {y!r} {z!r}" for x, y, z in cloud.tolist())
    )
    assert np.array_equal(read_scan(ascii_), cloud)
    binary.write_bytes(head.format(n=n, d="binary").encode() + cloud.tobytes()[: n * 12])
    with pytest.raises(InputError, match=f"declares {n} points, holds {n // 2}"):
        read_scan(binary)
    binary.write_bytes(
        ("# " + "A" * 3000 + "\n" + head.format(n=n, d="binary")).encode() + cloud.tobytes()
    )  # Open3D silently misreads this one
    with pytest.raises(InputError, match="header line 1 is longer than 1000"):
        read_scan(binary)


def test_text_scans_name_the_bad_line(tmp_path, cloud):
    xyz = tmp_path / "s.xyz"
    lines = [f"{x} {y} {z}" for x, y, z in cloud]
    lines[9] = "1 2 three"
    xyz.write_text("\n".join(lines))
    with pytest.raises(InputError, match="corrupt data at line 10: not a number: 'three'"):
        read_scan(xyz)
    long = tmp_path / "long.xyz"
    long.write_text("1" * 70_000 + " 2 3\n")
    with pytest.raises(InputError, match="line 1: is longer than 65536"):
        read_scan(long)
    pts = tmp_path / "s.pts"
    pts.write_text(f"{len(cloud) + 5}\n" + "\n".join(f"{x} {y} {z}" for x, y, z in cloud))
    with pytest.raises(
        InputError, match=f"declares {len(cloud) + 5} points, holds only {len(cloud)}"
    ):
        read_scan(pts)
    pts.write_text(f"{len(cloud)}\n" + "\n".join(f"{x} {y} {z} 7 1 2 3" for x, y, z in cloud))
    assert np.allclose(read_scan(pts), cloud)
    csv = tmp_path / "s.csv"
    csv.write_text("x,y,z\n" + "\n".join(f"{x},{y},{z}" for x, y, z in cloud[:5]) + "\n1,2,zz\n")
    with pytest.raises(InputError, match="not a number: 'zz'") as info:
        read_scan(csv)
    assert info.value.field == f"{csv}:row 7:z"


def test_point_count_over_the_limit_refused_from_the_header(tmp_path):
    """A header declaring more points than the limit is refused before anything is read."""
    from lfd_deburr.metrology import io

    path = tmp_path / "huge.ply"
    path.write_bytes(_ply("binary_little_endian", io.MAX_POINTS + 1))
    with pytest.raises(InputError, match=f"declares {io.MAX_POINTS + 1} vertices, at most"):
        read_scan(path)


def test_ascii_ply_with_faces_before_the_vertices(tmp_path, cloud):
    """In ASCII every item is one line, so elements before the vertices are skipped."""
    head = (
        f"ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
        f"element vertex {len(cloud)}\nproperty double x\nproperty double y\n"
        "property double z\nend_header\n"
    )
    body = "3 0 1 2\n4 0 1 2 3\n" + "\n".join(f"{x!r} {y!r} {z!r}" for x, y, z in cloud.tolist())
    path = tmp_path / "faces-first.ply"
    path.write_text(head + body + "\n")
    assert np.array_equal(read_scan(path), cloud)
    path.write_text(head + body.replace(repr(cloud.tolist()[3][1]), "y?", 1) + "\n")
    with pytest.raises(InputError, match="corrupt data at line 15"):  # 9 + 2 faces + row 4
        read_scan(path)
