"""Learning across passes (docs/design.md §10): pass logs, pass-derived deflection datasets,
the iterative-learning feedforward u(y)."""

from lfd_deburr.learning.ilc import (
    BEYOND_WARN_SHARE,
    DEFAULT_GAIN,
    DEFAULT_SMOOTH_MM,
    FEEDFORWARD_FORMAT,
    ITERATE_BEYOND_RANGE,
    Feedforward,
    IteratePolicy,
    beyond_range_report,
    update_feedforward,
)
from lfd_deburr.learning.passes import (
    error_profile,
    forces_in_force,
    pass_weights,
    write_pass_dataset,
)
from lfd_deburr.learning.passlog import (
    PASS_LOG_COLUMNS,
    SessionLog,
    format_pass_log_row,
    pass_log_csv,
    pass_log_manifest,
)

__all__ = [
    "BEYOND_WARN_SHARE",
    "ITERATE_BEYOND_RANGE",
    "beyond_range_report",
    "DEFAULT_GAIN",
    "DEFAULT_SMOOTH_MM",
    "FEEDFORWARD_FORMAT",
    "Feedforward",
    "IteratePolicy",
    "update_feedforward",
    "PASS_LOG_COLUMNS",
    "SessionLog",
    "format_pass_log_row",
    "pass_log_csv",
    "pass_log_manifest",
    "error_profile",
    "forces_in_force",
    "pass_weights",
    "write_pass_dataset",
]
