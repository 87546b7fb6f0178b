#!/usr/bin/env bash
# Quick-start command 1: set up what is missing, then run the main job (`lfd-deburr demo`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/lfd-deburr demo "$@"
