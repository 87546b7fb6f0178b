"""Benchmark: full form-error metrics of a 1,000,000-point scan (docs/design.md §8: ≤ 2 s, 2 cores).

Prints median and p99 wall time over repeats, points/s, and as a yardstick a plain numpy
least-squares plane fit (``np.linalg.lstsq`` on [x, y, 1]) of the same cloud. Then the
whole command: ``lfd-deburr report`` on the same cloud written as a binary PLY, timed from
process start to report written (target ≤ 2.5 s; analysis ≤ 1 s), beside a numpy read of
that file plus an SVD plane fit measured in the same run.

    .venv/bin/python benchmarks/bench_metrology.py [--points 1000000] [--repeats 7]
        [--cli-repeats 3] [--skip-cli]
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def write_binary_ply(path: Path, pts: np.ndarray) -> None:
    """x, y, z as binary little-endian doubles (what a laser scanner's software exports)."""
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    )
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())


def numpy_read_and_svd_fit(path: Path) -> np.ndarray:
    """The yardstick: read the PLY with numpy and fit a plane by SVD; returns the normal."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    pts = np.frombuffer(data, dtype="<f8", offset=end).reshape(-1, 3)
    centred = pts - pts.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][2]


def cli_run(ply: Path, out: Path, extra: list[str]) -> float:
    """Seconds from process start to report written for ``lfd-deburr report``."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lfd_app",
            "report",
            str(ply),
            "--out",
            str(out),
            "--overwrite",
            *extra,
        ],
        capture_output=True,
        text=True,
    )
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0 or not (out / "report.html").is_file():
        raise SystemExit(f"lfd-deburr report failed:\n{proc.stderr}")
    return elapsed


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
    parser.add_argument("--cli-repeats", type=int, default=3)
    parser.add_argument("--skip-cli", action="store_true")
    args = parser.parse_args()
    print(
        f"load average at start: {' '.join(f'{v:.2f}' for v in os.getloadavg())} "
        f"({os.cpu_count()} CPUs)"
    )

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
    print(
        "full metrics (ROI crop + e_i + linear/angular stats + δ(y), θ(y) + LSQ and minimum-zone flatness + Sa/Sq):"
    )
    print(
        f"  median {med * 1e3:8.1f} ms   p99 {p99 * 1e3:8.1f} ms   {n / med / 1e6:6.2f} M points/s   (target ≤ 2000 ms)"
    )
    print("numpy lstsq plane fit (yardstick):")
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
    print(
        f"result: linear mean {fe.linear.mean:.4f} mm, rms {fe.linear.rms:.4f} mm; angular mean {fe.angular.mean:.4f} deg; "
        f"flatness LSQ {fe.flatness.least_squares:.4f} / min-zone {fe.flatness.minimum_zone:.4f} mm"
    )
    if args.skip_cli:
        return
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "scan.ply"
        write_binary_ply(ply, pts)
        numpy_read_and_svd_fit(ply)  # warm the page cache for both contenders alike
        t_np = timed(lambda: numpy_read_and_svd_fit(ply), args.repeats)
        runs = {
            "defaults (deviation PLY, minimum zone)": [],
            "--no-deviations --no-minimum-zone": ["--no-deviations", "--no-minimum-zone"],
        }
        print(
            f"whole CLI run, lfd-deburr report on a {ply.stat().st_size / 1e6:.0f} MB binary PLY "
            f"(process start -> report written; target ≤ 2500 ms):"
        )
        for name, extra in runs.items():
            t = np.array([cli_run(ply, Path(tmp) / "out", extra) for _ in range(args.cli_repeats)])
            print(f"  {name:40s} median {np.median(t) * 1e3:8.1f} ms   min {t.min() * 1e3:8.1f} ms")
        print(
            f"numpy read + SVD plane fit of the same file (same run): median "
            f"{np.median(t_np) * 1e3:8.1f} ms"
        )
        # Where the CLI's time goes, in this process (imports already paid).
        from lfd_deburr.reports import AnalysisConfig, build_report
        from lfd_deburr.reports.analysis import analyse_points, read_points

        cfg = AnalysisConfig().validated()
        t_read = timed(lambda: read_points(ply), 1)[0]
        cloud = read_points(ply)
        t_an = timed(lambda: analyse_points(cloud, "scan", cfg), 1)[0]
        t_all = timed(
            lambda: build_report([("scan", ply)], Path(tmp) / "inproc", cfg, overwrite=True), 1
        )[0]
        print(
            f"  in-process breakdown: read {t_read * 1e3:.0f} ms (lfd_deburr.metrology.read_scan), "
            f"analysis {t_an * 1e3:.0f} ms (target ≤ 1000 ms), plots + files "
            f"{(t_all - t_read - t_an) * 1e3:.0f} ms, whole build_report {t_all * 1e3:.0f} ms"
        )
    print(f"load average at end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
