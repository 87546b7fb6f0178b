"""One router per resource (DESIGN §7): health, datasets, models, sessions, reports,
calibrations."""
