"""Dataset format lfd-deburr/dataset@1: validation of every kind of broken dataset."""

from __future__ import annotations

import json
import shutil
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.datasets import (
    export_json_schemas,
    manifest_json_schema,
    read_dataset,
    read_manifest,
    read_table,
    safe_extract_zip,
)
from lfd_deburr.errors import InputError

SAMPLES = Path(__file__).resolve().parents[1] / "data" / "samples"


@pytest.fixture
def sample(tmp_path) -> Path:
    """A writable copy of the ramp-450 sample dataset."""
    dst = tmp_path / "ramp"
    shutil.copytree(SAMPLES / "ramp-450", dst)
    return dst


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _write_manifest(folder: Path, data: dict) -> None:
    (folder / "manifest.json").write_text(json.dumps(data))


def _error(path, **kw) -> InputError:
    with pytest.raises(InputError) as info:
        read_dataset(path, **kw)
    return info.value


def test_sample_reads_and_summarises(sample):
    ds = read_dataset(sample)
    assert ds.kind == "deflection" and ds.name == "ramp-450"
    s = ds.summary()
    assert s["n_force_samples"] == 2051
    assert s["n_scan_points"] == ds.scan_points.shape[0] > 10_000
    assert s["y_range_mm"] == [-1.0, 40.0]
    # the ramp's top: Fn = k_c (0.6 mm − δ(Fn)) ≈ 28.8 N on the default cell, plus noise
    assert 28 < s["fn_range_n"][1] < 30
    json.dumps(s)  # JSON-ready
    assert set(ds.files) == {"forces.csv", "scan.ply"}


def test_same_content_same_hash_folder_or_zip(sample, tmp_path):
    a = read_dataset(sample)
    copy = tmp_path / "copy"
    shutil.copytree(sample, copy)
    # key order and whitespace of the manifest do not matter, content does
    m = _manifest(copy)
    (copy / "manifest.json").write_text(json.dumps(dict(reversed(list(m.items()))), indent=4))
    assert read_dataset(copy).sha256 == a.sha256
    bundle = tmp_path / "b.zip"
    with zipfile.ZipFile(bundle, "w") as zf:
        for p in sample.iterdir():
            zf.write(p, f"ramp/{p.name}")  # one top-level folder is accepted
    with read_dataset(bundle) as z:
        assert z.sha256 == a.sha256
        root = z.root
        assert root.is_dir()
    assert not root.exists()  # close() removed the temporary extraction
    csv = copy / "forces.csv"
    csv.write_text(csv.read_text().replace("0.04,", "0.0400001,", 1))
    assert read_dataset(copy).sha256 != a.sha256


def test_missing_manifest(tmp_path):
    (tmp_path / "x").mkdir()
    e = _error(tmp_path / "x")
    assert e.field == "manifest.json" and "missing" in e.message


def test_missing_file(sample):
    (sample / "scan.ply").unlink()
    e = _error(sample)
    assert e.field == "scan.ply" and "missing" in e.message
    m = _manifest(sample)
    m["scan"] = "scan.ply"
    m["forces"] = "nope.csv"
    _write_manifest(sample, m)
    assert _error(sample).field == "nope.csv"


def test_wrong_columns(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    lines[0] = lines[0].replace("fn", "f_n")
    csv.write_text("\n".join(lines))
    e = _error(sample)
    assert e.field == "forces.csv:header" and "fn" in e.message
    lines[0] = "t,y,fn,fn,dz,dv,dx"
    csv.write_text("\n".join(lines))
    assert "twice" in _error(sample).message


def test_non_increasing_t(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    cells = lines[11].split(",")
    cells[0] = lines[10].split(",")[0]  # row 12 repeats row 11's time
    lines[11] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    e = _error(sample)
    assert e.field == "forces.csv:row 12:t" and "increase" in e.message


@pytest.mark.parametrize("bad", ["nan", "inf", "", "abc"])
def test_nan_and_garbage_rows(sample, bad):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    cells = lines[99].split(",")
    cells[2] = bad
    lines[99] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    e = _error(sample)
    assert e.field == "forces.csv:row 100:fn"


def test_short_row(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    lines[6] = "0.2,1.0"
    csv.write_text("\n".join(lines))
    assert _error(sample).field == "forces.csv:row 7"


def test_no_overlap_in_y(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        c = ln.split(",")
        c[1] = repr(float(c[1]) + 100.0)  # the log now runs at y 99..140 mm
        out.append(",".join(c))
    csv.write_text("\n".join(out))
    e = _error(sample)
    assert e.field == "forces.csv:y" and "overlap" in e.message


@pytest.mark.parametrize(
    "key,value", [("length", "m"), ("force", "kN"), ("time", "ms"), ("angle", "rad")]
)
def test_unknown_units(sample, key, value):
    m = _manifest(sample)
    m["units"][key] = value
    _write_manifest(sample, m)
    e = _error(sample)
    assert e.field == f"manifest.json:units.{key}" and "mm, deg, N, s" in e.message


def test_manifest_field_errors(sample):
    m = _manifest(sample)
    m["process"]["feed_mm_s"] = -1
    _write_manifest(sample, m)
    assert _error(sample).field == "manifest.json:process.feed_mm_s"
    m = _manifest(sample)
    m["process"]["feed_mm_s"] = 0.5
    m["kind"] = "deflexion"
    _write_manifest(sample, m)
    assert _error(sample).field.startswith("manifest.json")
    m["kind"] = "deflection"
    m["forces"] = "../forces.csv"
    _write_manifest(sample, m)
    e = _error(sample)
    assert e.field == "manifest.json:forces" and "inside" in e.message
    m["forces"] = "forces.csv"
    m["forcse"] = "typo"
    _write_manifest(sample, m)
    assert _error(sample).field == "manifest.json:forcse"
    (sample / "manifest.json").write_text("{not json")
    assert _error(sample).field == "manifest.json"


def _zip_with(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


@pytest.mark.parametrize(
    "name", ["../evil.txt", "a/../../evil.txt", "/abs.txt", "C:/win.txt", "a\\..\\b.txt"]
)
def test_zip_escaping_paths_refused(tmp_path, name):
    z = _zip_with(tmp_path / "bad.zip", {"manifest.json": b"{}", name: b"x"})
    dest = tmp_path / "out"
    with pytest.raises(InputError) as info:
        safe_extract_zip(z, dest)
    assert info.value.field == f"bad.zip:{name}" and "refused" in info.value.message
    assert not (tmp_path / "evil.txt").exists()
    e = _error(z)
    assert e.field == f"bad.zip:{name}"


def test_zip_symlink_and_duplicates_refused(tmp_path):
    z = tmp_path / "link.zip"
    with zipfile.ZipFile(z, "w") as zf:
        info = zipfile.ZipInfo("scan.ply")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(InputError, match="symbolic link"):
        safe_extract_zip(z, tmp_path / "o1")
    d = tmp_path / "dup.zip"
    with zipfile.ZipFile(d, "w") as zf, pytest.warns(UserWarning):
        zf.writestr("a.csv", "1")
        zf.writestr("a.csv", "2")
    with pytest.raises(InputError, match="duplicate"):
        safe_extract_zip(d, tmp_path / "o2")


def test_zip_oversize_members_refused(tmp_path):
    # 2 MB of zeros compresses to a few kB: a small bomb, caught by the declared size
    z = _zip_with(tmp_path / "bomb.zip", {"manifest.json": b"{}", "big.csv": b"0" * 2_000_000})
    assert z.stat().st_size < 50_000
    with pytest.raises(InputError) as info:
        safe_extract_zip(z, tmp_path / "o", max_member_bytes=1_000_000)
    assert info.value.field == "bomb.zip:big.csv" and "bytes" in info.value.message
    with pytest.raises(InputError, match="in total"):
        safe_extract_zip(z, tmp_path / "o2", max_total_bytes=1_500_000)
    with pytest.raises(InputError, match="entries"):
        safe_extract_zip(z, tmp_path / "o3", max_members=1)
    assert _error(z, max_member_bytes=1_000_000).field == "bomb.zip:big.csv"


def test_zip_lying_header_caught_on_actual_bytes(tmp_path):
    """A member whose header declares fewer bytes than it inflates to is cut off."""
    z = _zip_with(tmp_path / "liar.zip", {"big.csv": b"1" * 300_000})
    raw = bytearray(z.read_bytes())
    # patch the declared uncompressed size (local header offset 22, central dir entry + 24)
    raw[22:26] = (1000).to_bytes(4, "little")
    cd = raw.rfind(b"PK\x01\x02")
    raw[cd + 24 : cd + 28] = (1000).to_bytes(4, "little")
    z.write_bytes(bytes(raw))
    with pytest.raises(InputError) as info:
        safe_extract_zip(z, tmp_path / "o", max_member_bytes=100_000)
    assert info.value.field.startswith("liar.zip")
    assert not (tmp_path / "o" / "big.csv").exists()


def test_not_a_zip(tmp_path):
    p = tmp_path / "x.zip"
    p.write_bytes(b"not a zip")
    assert _error(p).field == "x.zip"


def test_demonstration_and_scan_kinds(tmp_path):
    demo = tmp_path / "demo"
    demo.mkdir()
    t = np.arange(50) * 0.01
    rows = np.column_stack([t, 0.5 * t, 0.1 + 0 * t, 10 + t, 3 + t])
    np.savetxt(demo / "traj.csv", rows, delimiter=",", header="t,p,dc,fn,ft", comments="")
    m = {
        "format": "lfd-deburr/dataset@1",
        "kind": "demonstration",
        "name": "demo 1",
        "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
        "trajectory": "traj.csv",
    }
    _write_manifest(demo, m)
    ds = read_dataset(demo)
    assert ds.summary()["n_samples"] == 50 and ds.trajectory["dc"][0] == pytest.approx(0.1)
    np.savetxt(demo / "traj.csv", rows[:, :4], delimiter=",", header="t,p,dc,fn", comments="")
    assert _error(demo).field == "traj.csv:header"

    scan = tmp_path / "scan"
    scan.mkdir()
    shutil.copy(SAMPLES / "straight-450" / "scan.ply", scan / "s.ply")
    _write_manifest(
        scan,
        {
            "format": "lfd-deburr/dataset@1",
            "kind": "scan",
            "name": "s",
            "units": m["units"],
            "scan": "s.ply",
            "reference": {"type": "plane", "z": 0.0},
        },
    )
    ds = read_dataset(scan)
    assert ds.kind == "scan" and ds.summary()["n_scan_points"] > 10_000
    assert ds.reference().to_dict()["c"] == 0.0


def test_parquet_needs_pyarrow(tmp_path):
    p = tmp_path / "f.parquet"
    p.write_bytes(b"PAR1")
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="pyarrow"):
            read_table(p)


def test_schemas_exported_and_current(tmp_path):
    written = export_json_schemas(tmp_path)
    committed = Path(__file__).resolve().parents[1] / "data" / "schema"
    for p in written:
        assert json.loads(p.read_text()) == json.loads((committed / p.name).read_text()), (
            f"data/schema/{p.name} is stale: run python -m lfd_deburr.datasets"
        )
    assert "oneOf" in manifest_json_schema()
    assert read_manifest(_sample_manifest()).kind == "deflection"


def _sample_manifest() -> dict:
    return json.loads((SAMPLES / "ramp-450" / "manifest.json").read_text())


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=30))
def test_table_round_trip_and_increasing_check(tmp_path_factory, values):
    """Any finite column round-trips; t must increase strictly, the first bad row is named."""
    folder = tmp_path_factory.mktemp("tbl")
    t = np.asarray(values)
    path = folder / "f.csv"
    data = np.column_stack([t, t, t, t])
    np.savetxt(path, data, delimiter=",", header="t,y,fn,ft", comments="", fmt="%.17g")
    steps = np.diff(t)
    if (steps > 0).all():
        cols = read_table(path)
        np.testing.assert_array_equal(cols["fn"], t)
    else:
        with pytest.raises(InputError) as info:
            read_table(path)
        first = int(np.argmax(steps <= 0)) + 1
        assert info.value.field == f"f.csv:row {first + 2}:t"


# -- untrusted files: limits ----------------------------------------------------------------------
def test_blank_line_inside_the_data_is_an_error_of_its_row(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    lines.insert(29, "")  # line 30 of the file
    csv.write_text("\n".join(lines) + "\n\n\n")
    e = _error(sample)
    assert e.field == "forces.csv:row 30" and "blank line" in e.message
    del lines[29]
    csv.write_text("\n".join(lines) + "\n\n\n")  # trailing blank lines are fine
    assert read_dataset(sample).summary()["n_force_samples"] == 2051


def test_csv_line_too_long_is_refused(sample):
    csv = sample / "forces.csv"
    lines = csv.read_text().splitlines()
    lines[4] = lines[4] + "," + "9" * 70_000
    csv.write_text("\n".join(lines) + "\n")
    e = _error(sample)
    assert e.field == "forces.csv:row 5" and "longer than 65536" in e.message


@pytest.mark.parametrize(
    "meta, field, phrase",
    [
        ('{"a": 1e309}', "manifest.json:meta.a", "overflows to infinity"),
        ('{"a": [0, -1e999]}', "manifest.json:meta.a.1", "overflows to infinity"),
        ('{"a": Infinity}', "manifest.json:meta.a", "Infinity"),
        ('{"a": NaN}', "manifest.json:meta.a", "NaN"),
        ('{"n": ' + "1" * 5000 + "}", "manifest.json:meta.n", "5000 digits"),
        ('{"n": -' + "1" * 31 + "}", "manifest.json:meta.n", "31 digits"),
        ("[" * 100_000 + "]" * 100_000, "manifest.json", "nested 100001 levels deep"),
        ('{"a": ' * 40 + "1" + "}" * 40, "manifest.json", "at most 32"),
    ],
)
def test_manifest_json_limits(sample, meta, field, phrase):
    text = (sample / "manifest.json").read_text().rstrip()
    (sample / "manifest.json").write_text(text[:-1] + f', "meta": {meta}}}')
    e = _error(sample)
    assert e.field == field and phrase in e.message, e


def test_manifest_json_limits_on_a_dict_and_in_range_values_kept(sample):
    m = _manifest(sample)
    m["meta"] = {"gain": float("inf")}
    with pytest.raises(InputError) as info:
        read_manifest(m)
    assert info.value.field == "manifest.json:meta.gain"
    m["meta"] = {"gain": 1.7e308, "n": 10**29, "deep": [[[[1]]]], "s": "[[[[{{{{"}
    assert read_manifest(m).meta["n"] == 10**29
    assert read_manifest(json.dumps(m)).meta == m["meta"]


def test_zip_bomb_refused_on_the_ratio_declared_or_actual(tmp_path):
    z = _zip_with(tmp_path / "bomb.zip", {"manifest.json": b"{}", "big.csv": b"0" * 8_000_000})
    with pytest.raises(InputError) as info:
        safe_extract_zip(z, tmp_path / "o1")
    assert info.value.field == "bomb.zip:big.csv" and "ratio over 200:1" in info.value.message
    assert not (tmp_path / "o1" / "big.csv").exists()
    # allowed when asked for, and small members are not held to the ratio
    safe_extract_zip(z, tmp_path / "o2", max_ratio=None)
    assert (tmp_path / "o2" / "big.csv").stat().st_size == 8_000_000
    small = _zip_with(tmp_path / "small.zip", {"zeros.csv": b"0" * 500_000})
    safe_extract_zip(small, tmp_path / "o3")
    # a header that lies about the size is caught on the bytes actually inflated
    raw = bytearray(z.read_bytes())
    cd = raw.rfind(b"PK\x01\x02")
    at = raw.find(b"big.csv") - 30  # the member's local header
    packed = int.from_bytes(raw[at + 18 : at + 22], "little")
    for pos in (at + 22, cd + 24):
        raw[pos : pos + 4] = (packed * 2).to_bytes(4, "little")  # "2:1"
    z.write_bytes(bytes(raw))
    with pytest.raises(InputError) as info:
        safe_extract_zip(z, tmp_path / "o4")
    assert info.value.field == "bomb.zip:big.csv"
    assert not (tmp_path / "o4" / "big.csv").exists()


def test_truncated_scan_in_a_dataset_names_the_file(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "manifest.json").write_text(
        json.dumps(
            {
                "format": "lfd-deburr/dataset@1",
                "kind": "scan",
                "name": "s",
                "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
                "scan": "scan.ply",
            }
        )
    )
    pts = np.column_stack([np.linspace(0, 8, 600), np.linspace(0, 40, 600), np.zeros(600)])
    (d / "scan.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
        b"property double x\nproperty double y\nproperty double z\n"
        b"end_header\n" + pts.tobytes()
    )
    seen = []
    with pytest.raises(InputError) as info:
        read_dataset(d, on_read=seen.append)
    assert info.value.field == "scan.ply"
    assert "declares 1000 vertices, holds 600" in info.value.message
    assert seen == ["manifest.json", "scan.ply"]


def _rewrite_forces(folder: Path, transform) -> None:
    """Rewrite forces.csv with ``transform(header, rows)`` -> (header, rows) (text)."""
    lines = (folder / "forces.csv").read_text().splitlines()
    header, rows = transform(lines[0], lines[1:])
    (folder / "forces.csv").write_text("\n".join([header, *rows]) + "\n")


def _scale_fn(factor: float):
    def transform(header, rows):
        names = header.split(",")
        i = names.index("fn")
        out = []
        for row in rows:
            cells = row.split(",")
            cells[i] = repr(float(cells[i]) * factor)
            out.append(",".join(cells))
        return header, out

    return transform


def test_forces_in_kilonewton_are_named_as_such(sample):
    _rewrite_forces(sample, _scale_fn(1e-3))
    err = _error(sample)
    assert err.field == "forces.csv:fn" and "is it in kN?" in err.message


def test_a_flipped_force_sign_is_named_as_such(sample):
    _rewrite_forces(sample, _scale_fn(-1.0))
    err = _error(sample)
    assert err.field == "forces.csv:fn" and "sign flipped" in err.message
    assert "%" in err.message


def test_semicolon_and_decimal_comma_csv_are_named_as_such(sample, tmp_path):
    def semicolons(header, rows):
        return header.replace(",", ";"), [r.replace(",", ";") for r in rows]

    _rewrite_forces(sample, semicolons)
    err = _error(sample)
    assert err.field == "forces.csv:header" and "';'-separated" in err.message

    other = tmp_path / "comma"
    shutil.copytree(SAMPLES / "ramp-450", other)

    def decimal_commas(header, rows):
        # a locale export that kept ',' as the separator and wrote 0,25 for 0.25
        return header, [r.replace(".", ",") for r in rows]

    _rewrite_forces(other, decimal_commas)
    err = _error(other)
    assert err.field.startswith("forces.csv:row 2") and "decimal commas" in err.message


def test_the_sample_forces_pass_the_plausibility_checks():
    from lfd_deburr.datasets import check_force_plausibility

    for name in ("ramp-450", "straight-450"):
        ds = read_dataset(SAMPLES / name)
        check_force_plausibility(ds.forces, "forces.csv")  # no error: N, positive
