"""Form error of laser scans against a desired surface (DESIGN §4.7), with Open3D.

Units mm and deg; frame (DESIGN §3): y scanning (feed) direction, z outward normal,
x = y × z across the cut.

Typical use::

    from lfd_deburr.metrology import read_scan, crop_to_corners, PlaneReference, form_error
    points = read_scan("scan.ply")                          # (N, 3) mm
    points, roi = crop_to_corners(points, corners)          # r1..r4, thesis 6.1.1
    fe = form_error(points, PlaneReference.at_height(0.0), scan_direction=roi.along,
                    bin_width=0.5)
    fe.linear.mean, fe.angular.rms, fe.profile.y, fe.profile.delta, fe.profile.theta
"""

from lfd_deburr.metrology.form_error import (
    ALMOST_FLAT_FLOOR,
    ErrorStats,
    Flatness,
    FormError,
    LineFits,
    Profile,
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
    "MeshReference",
    "PlaneReference",
    "Profile",
    "Reference",
    "RegionOfInterest",
    "build_reference",
    "check_points",
    "check_units",
    "crop_to_corners",
    "error_stats",
    "fit_lines",
    "fit_plane_lstsq",
    "form_error",
    "minimum_zone_flatness",
    "read_scan",
    "remove_statistical_outliers",
    "validate_reference_spec",
    "voxel_down_sample",
    "write_scan",
]
