"""Shared test settings."""

import os

from hypothesis import HealthCheck, settings

# Property tests: enough examples to find edge cases, no per-example deadline (a 2-core CI
# machine under load would make timing flaky), reproducible in CI.
settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("ci", parent=settings.get_profile("default"), derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")
