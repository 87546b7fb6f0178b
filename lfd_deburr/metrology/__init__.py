"""Form error of laser scans against a desired surface (docs/design.md §4.7), with Open3D.

Units mm and deg; frame (docs/design.md §3): y scanning (feed) direction, z outward normal,
x = y × z across the cut.

Typical use::

    from lfd_deburr.metrology import read_scan, crop_to_corners, PlaneReference, form_error
    points = read_scan("scan.ply")                          # (N, 3) mm
    points, roi = crop_to_corners(points, corners)          # r1..r4, thesis 6.1.1
    fe = form_error(points, PlaneReference.at_height(0.0), scan_direction=roi.along,
                    bin_width=0.5)
    fe.linear.mean, fe.angular.rms, fe.profile.y, fe.profile.delta, fe.profile.theta
    fe.angular_along.mean, fe.extremes["p99_9"], fe.flatness.minimum_zone
    write_deviation_ply("deviation.ply", points, fe.e)       # scalar field for CloudCompare
    material_removed(before_points, points).stats.mean      # before/after comparison (mm)
"""

from lfd_deburr.metrology.compare import MaterialRemoved, material_removed
from lfd_deburr.metrology.deviations import deviation_ply_bytes, write_deviation_ply
from lfd_deburr.metrology.form_error import (
    ALMOST_FLAT_FLOOR,
    ErrorStats,
    Flatness,
    FormError,
    LineFits,
    Profile,
    check_geometry,
    error_extremes,
    error_stats,
    fit_lines,
    form_error,
    minimum_zone_flatness,
)
from lfd_deburr.metrology.io import check_points, check_units, read_scan, write_scan
from lfd_deburr.metrology.preprocess import (
    RegionOfInterest,
    crop_to_corners,
    remove_statistical_outliers,
    voxel_down_sample,
)
from lfd_deburr.metrology.reference import (
    MeshReference,
    PlaneReference,
    Reference,
    build_reference,
    fit_plane_lstsq,
    validate_reference_spec,
)

__all__ = [
    "ALMOST_FLAT_FLOOR",
    "ErrorStats",
    "Flatness",
    "FormError",
    "LineFits",
    "MaterialRemoved",
    "MeshReference",
    "PlaneReference",
    "Profile",
    "Reference",
    "RegionOfInterest",
    "build_reference",
    "check_geometry",
    "check_points",
    "check_units",
    "crop_to_corners",
    "deviation_ply_bytes",
    "error_extremes",
    "error_stats",
    "fit_lines",
    "fit_plane_lstsq",
    "form_error",
    "material_removed",
    "minimum_zone_flatness",
    "read_scan",
    "remove_statistical_outliers",
    "validate_reference_spec",
    "voxel_down_sample",
    "write_deviation_ply",
    "write_scan",
]
