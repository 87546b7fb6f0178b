"""Reference surfaces: given/fitted planes and CAD meshes through Open3D's RaycastingScene."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import MeshReference, PlaneReference, form_error


def planar_mesh(z=0.0, x=(-1.0, 9.0), y=(-1.0, 41.0), n=4):
    """A flat rectangle z = const triangulated on an n x n grid, normals +z."""
    xs, ys = np.linspace(*x, n), np.linspace(*y, n)
    gx, gy = np.meshgrid(xs, ys)
    verts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i, (j + 1) * n + i + 1
            tris += [[a, b, d], [a, d, c]]  # counter-clockwise seen from +z
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(np.array(tris))
    )
    mesh.compute_triangle_normals()
    return mesh


def scan(seed=0, n=20_000, tilt_deg=0.2, offset=0.05, noise=0.008):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 8, n), rng.uniform(0, 40, n)
    z = offset + math.tan(math.radians(tilt_deg)) * x + rng.normal(0, noise, n)
    return np.column_stack([x, y, z])


@pytest.mark.parametrize("suffix", [".stl", ".ply"])
def test_mesh_and_plane_references_agree_on_a_planar_mesh(tmp_path, suffix):
    path = tmp_path / f"cad{suffix}"
    assert o3d.io.write_triangle_mesh(str(path), planar_mesh(z=0.02))
    pts = scan()
    by_mesh = form_error(pts, MeshReference(path), bin_width=2.0)
    by_plane = form_error(pts, PlaneReference.at_height(0.02), bin_width=2.0)
    assert np.allclose(by_mesh.e, by_plane.e, atol=2e-6)  # float32 ray casting
    assert by_mesh.linear.mean == pytest.approx(by_plane.linear.mean, abs=1e-6)
    assert by_mesh.linear.rms == pytest.approx(by_plane.linear.rms, abs=1e-6)
    assert by_mesh.angular.mean == pytest.approx(by_plane.angular.mean, abs=1e-4)
    assert np.allclose(by_mesh.profile.delta, by_plane.profile.delta, atol=1e-6)


def test_mesh_sign_is_positive_outside_a_closed_solid_like_open3d():
    box = o3d.geometry.TriangleMesh.create_box(10.0, 40.0, 5.0)  # top face at z = 5
    ref = MeshReference(box)
    pts = np.array([[5.0, 20.0, 5.3], [5.0, 20.0, 4.9], [5.0, 20.0, 5.0]])
    e = ref.residuals(pts)
    assert e == pytest.approx([0.3, -0.1, 0.0], abs=1e-5)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    o3d_signed = scene.compute_signed_distance(o3d.core.Tensor(pts[:2].astype(np.float32))).numpy()
    assert np.allclose(e[:2], o3d_signed, atol=1e-5)
    assert MeshReference(box, flip_normals=True).residuals(pts[:1]) == pytest.approx(
        [-0.3], abs=1e-5
    )


def test_icp_registers_a_shifted_scan_onto_the_mesh():
    rng = np.random.default_rng(2)
    x, y = rng.uniform(1, 9, 5000), rng.uniform(1, 39, 5000)
    # A sloped CAD face, so ICP sees the shift in z; the scan sits 0.3 mm above it.
    z = 0.1 * x
    mesh = planar_mesh(x=(0, 10), y=(0, 40), n=6)
    v = np.asarray(mesh.vertices)
    v[:, 2] = 0.1 * v[:, 0]
    mesh.vertices = o3d.utility.Vector3dVector(v)
    mesh.compute_triangle_normals()
    pts = np.column_stack([x, y, z + 0.3])
    plain = MeshReference(mesh)
    assert np.mean(plain.residuals(pts)) == pytest.approx(0.3 / math.sqrt(1.01), abs=1e-4)
    icp = MeshReference(mesh, icp=True, icp_max_distance=1.0)
    aligned = icp.register(pts)
    assert np.abs(icp.residuals(aligned)).max() < 1e-3
    assert icp.to_dict()["icp"] is True


def test_fitted_planes_recover_the_reference_region():
    rng = np.random.default_rng(4)
    x, y = rng.uniform(0, 10, 20_000), rng.uniform(0, 40, 20_000)
    z = 0.002 * x - 0.001 * y + 0.5 + rng.normal(0, 0.002, x.size)
    machined = x > 2.0
    z[machined] -= 0.3  # the cut; the strip x <= 2 is the unmachined reference region
    z[rng.integers(0, x.size, 50)] += 1.0  # burrs that RANSAC must ignore
    pts = np.column_stack([x, y, z])
    lsq = PlaneReference.fit(pts, "lsq", region=(0.0, 2.0, 0.0, 40.0))
    assert lsq.source == "lsq"
    ransac = PlaneReference.fit(pts, "ransac", region=~machined, ransac_threshold=0.01)
    for plane, tol in ((ransac, 2e-3), (lsq, 0.02)):
        assert plane.b == pytest.approx(-0.001, abs=tol / 10)
        assert plane.c == pytest.approx(0.5, abs=tol)
    fe = form_error(pts[machined], ransac)
    assert fe.linear.mean == pytest.approx(-0.3, abs=0.01)


def test_plane_from_normal_and_bad_planes():
    p = PlaneReference.from_normal((-0.1, 0.0, 1.0), (0.0, 0.0, 1.0))
    assert p.a == pytest.approx(0.1) and p.c == pytest.approx(1.0)
    assert p.residuals(np.array([[2.0, 5.0, 1.2]])) == pytest.approx([0.0])
    with pytest.raises(InputError, match="vertical"):
        PlaneReference.from_normal((1, 0, 0), (0, 0, 0))
    with pytest.raises(InputError, match="method"):
        PlaneReference.fit(scan(), "magic")
    with pytest.raises(InputError, match="region"):
        PlaneReference.fit(scan(), region=(100.0, 200.0, 0.0, 1.0))
    with pytest.raises(InputError, match="z_ref"):
        PlaneReference.at_height(float("nan"))


def test_bad_meshes_are_refused(tmp_path):
    with pytest.raises(InputError, match="no such mesh"):
        MeshReference(tmp_path / "nope.stl")
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"solid nothing\nendsolid nothing\n")
    with pytest.raises(InputError, match="no triangles"):
        MeshReference(junk)
    with pytest.raises(InputError, match="mesh"):
        MeshReference(tmp_path / "cad.step")


def test_reference_specs_as_in_dataset_manifests(tmp_path):
    from lfd_deburr.metrology import build_reference, validate_reference_spec

    plane = build_reference({"type": "plane", "z": 0.25})
    assert isinstance(plane, PlaneReference) and (plane.a, plane.b, plane.c) == (0.0, 0.0, 0.25)
    norm = validate_reference_spec({"type": "plane", "a": 0.01})
    assert validate_reference_spec(norm) == norm == {"type": "plane", "a": 0.01, "b": 0.0, "c": 0.0}
    assert o3d.io.write_triangle_mesh(str(tmp_path / "cad.stl"), planar_mesh())
    mesh = build_reference({"type": "mesh", "path": "cad.stl"}, base_dir=tmp_path)
    assert isinstance(mesh, MeshReference) and mesh.residuals(
        np.array([[1.0, 1.0, 0.5]])
    ) == pytest.approx([0.5], abs=1e-6)
    fitted = build_reference(
        {"type": "fit", "method": "lsq"}, scan(tilt_deg=0.0, offset=0.1, noise=0.0)
    )
    assert fitted.c == pytest.approx(0.1)
    for bad, field in [
        ({"type": "plane", "z": 0, "c": 1}, "reference"),
        ({"type": "plane", "zz": 0}, "reference"),
        ({"type": "mesh", "path": "missing.stl"}, "reference.path"),
        ({"type": "fit", "region": [1, 0, 0, 1]}, "reference.region"),
        ({"type": "fit"}, "reference"),
        ("plane", "reference"),
    ]:
        with pytest.raises(InputError) as info:
            build_reference(bad, base_dir=tmp_path)
        assert info.value.field == field
