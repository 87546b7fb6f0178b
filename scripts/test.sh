#!/usr/bin/env bash
# Quick-start command 2: set up what is missing (test extras included), check lint, format,
# import contracts and types, then run the whole suite. Any failing step fails the script.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --test
step() { printf '\033[1m[test]\033[0m %s\n' "$*" >&2; }
# this checkout first on the path, so the checks read these files
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
step "ruff check"
.venv/bin/ruff check .
step "ruff format --check"
.venv/bin/ruff format --check .
step "lint-imports (import contracts, pyproject.toml [tool.importlinter])"
.venv/bin/lint-imports --no-logo
step "mypy (every package; strict: lfd_deburr.dmp, force_models, control; pyproject.toml allow-list)"
.venv/bin/mypy
step "pytest (4 workers, one module per worker at a time)"
# Most of the suite's time is waiting: servers starting, workers killed and their leases,
# real-time passes at the controller's rate. On this 2-core machine the whole suite took
# 15 min in one process, 10 min on 2 workers and 8 min on 4 (measured, session 9); a
# module's tests stay together on one worker, so its module-scoped server starts once.
exec .venv/bin/python -m pytest -n 4 --dist loadfile "$@"
