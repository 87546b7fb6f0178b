"""One router per resource (docs/design.md §7): health, datasets, models, sessions, reports,
calibrations."""
