"""The lfd_deburr.datasets package: one table reader, one error location, zip stages, pydantic."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lfd_deburr.datasets import (
    MAX_RATIO,
    RATIO_FLOOR_BYTES,
    location,
    over_ratio,
    read_dataset,
    read_table,
)
from lfd_deburr.datasets.bundle import ZipLimits, check_members, extract_member, open_zip
from lfd_deburr.errors import InputError, input_error_from
from lfd_deburr.metrology import read_scan
from lfd_deburr.skills import Demonstration, read_demonstration, write_demonstration

SAMPLES = Path(__file__).resolve().parents[1] / "data" / "samples"


def _demo(n: int = 40) -> Demonstration:
    t = np.linspace(0.0, 2.0, n)
    return Demonstration(
        t=t, p=10.0 * t, dc=0.2 + 0.0 * t, fn=12.0 + t, ft=4.0 + 0.0 * t, name="d0"
    )


# -- one error location ----------------------------------------------------------------------
def test_location_format():
    assert location("forces.csv", 12, "t") == "forces.csv:row 12:t"
    assert location("forces.csv", 50) == "forces.csv:row 50"
    assert location("forces.csv", "header") == "forces.csv:header"
    assert location("forces.csv", None, "fn") == "forces.csv:fn"


@settings(max_examples=25, deadline=None)
@given(n_rows=st.integers(1, 40), bad_row=st.integers(0, 39), column=st.integers(0, 2))
def test_every_table_reader_names_the_file_line_and_column(
    tmp_path_factory, n_rows, bad_row, column
):
    """The same bad cell is named the same way by the dataset lane, the lazy (calibration)
    lane and the scan lane: file line (header = row 1) and column."""
    bad_row = bad_row % n_rows
    folder = tmp_path_factory.mktemp("t")
    rows = [[float(i), float(2 * i), float(3 * i)] for i in range(n_rows)]
    cells = [[f"{v:g}" for v in r] for r in rows]
    cells[bad_row][column] = "oops"
    path = folder / "x.csv"
    path.write_text("x,y,z\n" + "\n".join(",".join(r) for r in cells) + "\n")
    want = f"x.csv:row {bad_row + 2}:{'xyz'[column]}"
    for kwargs in ({}, {"lazy": True, "required": ("x", "y", "z")}):
        with pytest.raises(InputError) as info:
            read_table(path, increasing=None, min_rows=1, **kwargs)
        assert info.value.field == want and "not a number: 'oops'" in info.value.message
    with pytest.raises(InputError) as info:
        read_scan(path)
    assert info.value.field == f"{path}:row {bad_row + 2}:{'xyz'[column]}"


def test_row_numbers_count_comment_and_blank_lines(tmp_path):
    path = tmp_path / "poses.csv"
    path.write_text("# poses\nx,z,v,point\n\n0,0,5,a\n# again\n1,nan,6,b\n")
    table = read_table(path, increasing=None, min_rows=1, comment="#", blank="skip", lazy=True)
    assert table.lines.tolist() == [4, 6] and table.text("point") == ["a", "b"]
    with pytest.raises(InputError) as info:
        table.numbers(["x", "z"])
    assert info.value.field == "poses.csv:row 6:z" and "finite" in info.value.message
    with pytest.raises(InputError) as info:
        table.require(["x", "y"], "the tool position")
    assert info.value.field == "poses.csv:header" and "missing column(s) y" in info.value.message


def test_streamed_table_checks_finite_and_increasing(tmp_path):
    path = tmp_path / "forces.csv"
    path.write_text("t,y,fn,ft\n0,0,10,3\n0.1,1,inf,3\n0.2,2,10,3\n")
    with pytest.raises(InputError) as info:
        read_table(path)
    assert info.value.field == "forces.csv:row 3:fn" and "finite" in info.value.message
    path.write_text("t,y,fn,ft\n0,0,10,3\n0.1,1,10,3\n0.1,2,10,3\n")
    with pytest.raises(InputError) as info:
        read_table(path)
    assert info.value.field == "forces.csv:row 4:t" and "increase" in info.value.message
    table = read_table(path, increasing=None)
    assert table.header == ["t", "y", "fn", "ft"] and table.lines.tolist() == [2, 3, 4]
    np.testing.assert_array_equal(table["fn"], [10, 10, 10])


def test_scan_csv_without_header_and_with_semicolons(tmp_path):
    headerless = tmp_path / "a.csv"
    headerless.write_text("0,0,0\n8,40,0.5\n4,20,nan\n")
    pts = read_scan(headerless, allow_nonfinite=True)
    assert pts.shape == (3, 3) and np.isnan(pts[2, 2])
    with pytest.raises(InputError, match="NaN/inf"):
        read_scan(headerless)  # NaN is for the report pipeline to drop, not for training
    semi = tmp_path / "b.csv"
    semi.write_text("# exported\nZ;X;Y\n1;0;0\n2;8;40\n")
    np.testing.assert_array_equal(read_scan(semi), [[0, 0, 1], [8, 40, 2]])


# -- read_demonstration through read_dataset ------------------------------------------------
def test_read_demonstration_checks_units_and_manifest(tmp_path):
    folder = write_demonstration(_demo(), tmp_path / "d")
    back = read_demonstration(folder)
    np.testing.assert_allclose(back.p, _demo().p, atol=1e-6)
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(
        json.dumps({**manifest, "units": {**manifest["units"], "length": "m"}})
    )
    with pytest.raises(InputError) as info:
        read_demonstration(folder)
    assert info.value.field == "manifest.json:units.length" and "convert" in info.value.message
    del manifest["units"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as info:
        read_demonstration(folder)
    assert info.value.field == "manifest.json:units"


def test_read_demonstration_names_bad_rows_and_kinds(tmp_path):
    folder = write_demonstration(_demo(), tmp_path / "d")
    lines = (folder / "trajectory.csv").read_text().splitlines()
    cells = lines[11].split(",")
    cells[0] = "x"
    lines[11] = ",".join(cells)
    (folder / "trajectory.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as info:
        read_demonstration(folder)
    assert info.value.field == "trajectory.csv:row 12:t"
    # forces in kN are caught as for every dataset
    demo = _demo()
    kn = Demonstration(demo.t, demo.p, demo.dc, demo.fn / 1000.0, demo.ft / 1000.0, name="kn")
    with pytest.raises(InputError, match="is it in kN") as info:
        read_demonstration(write_demonstration(kn, tmp_path / "kn"))
    assert info.value.field == "trajectory.csv:fn"
    deflection = tmp_path / "ramp"
    shutil.copytree(SAMPLES / "ramp-450", deflection)
    with pytest.raises(InputError) as info:
        read_demonstration(deflection)
    assert info.value.field == "manifest.json:kind" and "deflection" in info.value.message


# -- zip safety in stages ------------------------------------------------------------------
def _zip(path: Path, members: dict[str, bytes], level=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", level) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def test_zip_stage_checks_refuse_before_writing(tmp_path):
    limits = ZipLimits()
    for members, field, words in (
        ({"../evil.csv": b"1"}, "b.zip:../evil.csv", "escapes"),
        ({"a.csv": b"1", "A.CSV": b"2"}, "b.zip:A.CSV", "duplicate"),
        ({"big.csv": b"0" * (2 * RATIO_FLOOR_BYTES)}, "b.zip:big.csv", "ratio"),
    ):
        z = _zip(tmp_path / "b.zip", members)
        with open_zip(z, "b.zip") as zf, pytest.raises(InputError) as info:
            check_members(zf.infolist(), "b.zip", limits)
        assert info.value.field == field and words in info.value.message
    with pytest.raises(InputError, match="not a readable zip"):
        open_zip(_garbage(tmp_path), "x.zip")
    assert not over_ratio(RATIO_FLOOR_BYTES, 1) and over_ratio(RATIO_FLOOR_BYTES + 1, 1)
    assert not over_ratio(10 * RATIO_FLOOR_BYTES, 10 * RATIO_FLOOR_BYTES // int(MAX_RATIO) + 1)


def _garbage(tmp_path: Path) -> Path:
    path = tmp_path / "garbage.zip"
    path.write_bytes(b"PK not really")
    return path


def test_extract_member_counts_real_bytes_and_cleans_up(tmp_path):
    z = _zip(tmp_path / "b.zip", {"d/": b"", "d/a.csv": b"1,2,3\n" * 1000})
    root = (tmp_path / "out").resolve()
    root.mkdir()
    with open_zip(z, "b.zip") as zf:
        infos = zf.infolist()
        folder, total = extract_member(zf, infos[0], root, "b.zip", ZipLimits(), 0)
        assert folder is None and total == 0 and (root / "d").is_dir()
        target, total = extract_member(zf, infos[1], root, "b.zip", ZipLimits(), 0)
        assert target == root / "d" / "a.csv" and total == 6000
        # a running total over the limit stops the member and removes what it wrote
        (root / "d" / "a.csv").unlink()
        with pytest.raises(InputError, match="in total"):
            extract_member(zf, infos[1], root, "b.zip", ZipLimits(max_total_bytes=6500), 1000)
        assert not (root / "d" / "a.csv").exists()


def test_read_dataset_of_a_zip_names_rows_inside(tmp_path):
    src = SAMPLES / "ramp-450"
    forces = (src / "forces.csv").read_text().splitlines()
    cells = forces[6].split(",")
    cells[2] = "abc"
    forces[6] = ",".join(cells)
    members = {p.name: p.read_bytes() for p in src.iterdir() if p.is_file()}
    members["forces.csv"] = ("\n".join(forces) + "\n").encode()
    z = _zip(tmp_path / "bundle.zip", members)
    with pytest.raises(InputError) as info:
        read_dataset(z)
    header = forces[0].split(",")
    assert info.value.field == f"forces.csv:row 7:{header[2].strip().lower()}"


# -- the one pydantic → InputError helper ------------------------------------------------------
class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    rate: float = Field(gt=0)


class _Outer(BaseModel):
    model_config = ConfigDict(extra="forbid")
    inner: _Inner
    n: int = 1


def _validation_error(data) -> ValidationError:
    with pytest.raises(ValidationError) as info:
        _Outer.model_validate(data)
    return info.value


def test_input_error_from_pydantic():
    exc = _validation_error({"inner": {"rate": -1}})
    err = input_error_from(exc, "config")
    assert isinstance(err, InputError) and err.field == "config.inner.rate"
    assert "greater than 0" in err.message
    assert input_error_from(exc, "cell.toml", separator=":").field == "cell.toml:inner.rate"
    assert input_error_from(exc, empty="artifact").field == "inner.rate"
    two = _validation_error({"inner": {"rate": -1}, "n": "x"})
    listed = input_error_from(two, "p.toml", separator=":", all_problems=True)
    assert listed.field == "p.toml:inner.rate" and "; n: " in listed.message
    tagged = input_error_from(exc, "m", separator=":", skip_tags={"inner"})
    assert tagged.field == "m:rate"
    custom = input_error_from(exc, "m", message=lambda e, loc: f"{e['type']} at {loc}")
    assert custom.message == "greater_than at ['inner', 'rate']"


def test_every_copy_uses_the_helper_and_names_the_field():
    from calibration.profile import profile_from_dict
    from lfd_deburr.skills.skill import config_from
    from lfd_deburr.training.fitting import _config

    with pytest.raises(InputError) as info:
        config_from({"n_basis": "many"})
    assert info.value.field == "config.n_basis"
    with pytest.raises(InputError) as info:
        _config({"tau_count": "x"})
    assert info.value.field == "config.tau_count"
    with pytest.raises(InputError) as info:
        profile_from_dict({"force_limit": 0}, "cell.toml")
    assert info.value.field == "cell.toml:force_limit"
