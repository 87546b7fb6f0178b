#!/usr/bin/env bash
# Quick-start command 2: set up what is missing (test extras included), then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --test
exec .venv/bin/python -m pytest "$@"
