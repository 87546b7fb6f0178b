"""Benchmark: full form-error metrics of a 1,000,000-point scan (DESIGN §8: ≤ 2 s, 2 cores).

Prints median and p99 wall time over repeats, points/s, and as a yardstick a plain numpy
least-squares plane fit (``np.linalg.lstsq`` on [x, y, 1]) of the same cloud.

    .venv/bin/python benchmarks/bench_metrology.py [--points 1000000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from lfd_deburr.metrology import MeshReference, PlaneReference, crop_to_corners, form_error


def make_scan(n_points: int, seed: int = 0) -> np.ndarray:
    """A 40 x 8 mm tilted, wavy, rough surface on scan lines across x (like the sample scans)."""
    per_line = 1000
    n_lines = max(2, n_points // per_line)
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0.0, 40.0, n_lines), per_line)
    x = np.tile(np.linspace(0.0, 8.0, per_line), n_lines)
    z = 0.07 + 0.02 * np.sin(y / 6.0) + math.tan(math.radians(0.2)) * x
    z += rng.normal(0.0, 0.008, x.size)
    return np.column_stack([x, y, z])


def timed(fn, repeats: int) -> np.ndarray:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    pts = make_scan(args.points)
    n = len(pts)
    corners = [[8, 0, 0], [0, 40, 0], [8, 40, 0], [0, 0, 0]]
    reference = PlaneReference.at_height(0.0)

    def full_metrics():
        cropped, roi = crop_to_corners(pts, corners)
        return form_error(cropped, reference, scan_direction=roi.along, bin_width=0.5)

    def numpy_plane_fit():
        A = np.column_stack([pts[:, 0], pts[:, 1], np.ones(n)])
        return np.linalg.lstsq(A, pts[:, 2], rcond=None)[0]

    fe = full_metrics()  # warm-up (imports, allocator)
    numpy_plane_fit()
    t_full = timed(full_metrics, args.repeats)
    t_lsq = timed(numpy_plane_fit, args.repeats)
    med, p99 = np.median(t_full), np.percentile(t_full, 99)
    med_lsq = np.median(t_lsq)
    print(f"scan: {n:,} points, {fe.angular.n} lines, {fe.profile.y.size} y bins")
    print(f"full metrics (ROI crop + e_i + linear/angular stats + δ(y), θ(y) + LSQ and minimum-zone flatness + Sa/Sq):")
    print(f"  median {med * 1e3:8.1f} ms   p99 {p99 * 1e3:8.1f} ms   {n / med / 1e6:6.2f} M points/s   (target ≤ 2000 ms)")
    print(f"numpy lstsq plane fit (yardstick):")
    print(f"  median {med_lsq * 1e3:8.1f} ms   ratio full/yardstick = {med / med_lsq:.1f}x")
    # The same metrics on an unstructured cloud (y bins as lines) and against a CAD mesh.
    rng = np.random.default_rng(1)
    loose = np.column_stack([rng.uniform(0, 8, n), rng.uniform(0, 40, n), pts[:, 2]])
    t_loose = timed(lambda: form_error(loose, reference, bin_width=0.5), max(3, args.repeats // 2))
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_box(10.0, 42.0, 1.0).translate((-1.0, -1.0, -1.0))
    mesh_ref = MeshReference(mesh)
    t_mesh = timed(lambda: form_error(pts, mesh_ref, bin_width=0.5), max(3, args.repeats // 2))
    print(f"unstructured cloud (bins as lines): median {np.median(t_loose) * 1e3:8.1f} ms")
    print(f"CAD mesh reference (RaycastingScene): median {np.median(t_mesh) * 1e3:8.1f} ms")
    print(f"result: linear mean {fe.linear.mean:.4f} mm, rms {fe.linear.rms:.4f} mm; angular mean {fe.angular.mean:.4f} deg; "
          f"flatness LSQ {fe.flatness.least_squares:.4f} / min-zone {fe.flatness.minimum_zone:.4f} mm")


if __name__ == "__main__":
    main()
