#!/usr/bin/env bash
# Set up everything lfd-deburr needs on a fresh Debian machine, idempotently:
#   system libraries (Open3D needs libusb-1.0-0; the tests need chromium, CloudCompare and
#   mosquitto),
#   a virtual environment in .venv installed from requirements.lock, the project itself.
# Usage: scripts/setup.sh [--test]     (--test adds what only the test suite needs)
set -euo pipefail
cd "$(dirname "$0")/.."
want_test=0
[[ "${1:-}" == "--test" ]] && want_test=1

log() { printf '\033[1m[setup]\033[0m %s\n' "$*" >&2; }

# --- system packages -------------------------------------------------------
need_apt=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
if (( want_test )); then
  # Debian's chromium: the tests drive it directly and through Playwright (the Python
  # package from requirements.lock, given executable_path=/usr/bin/chromium; it never
  # downloads a browser of its own)
  command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
  # the reference tool the metrology is checked against (runs headless, offscreen Qt)
  command -v CloudCompare >/dev/null 2>&1 || need_apt+=(cloudcompare)
  # the MQTT broker the plant-event tests start on a free port (tests/test_service_mqtt.py)
  [[ -x /usr/sbin/mosquitto ]] || need_apt+=(mosquitto)
fi
if (( ${#need_apt[@]} )); then
  if [[ $(id -u) -ne 0 ]]; then
    log "missing system packages: ${need_apt[*]} (run as root, or install them with apt-get)"; exit 1
  fi
  log "installing system packages: ${need_apt[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null
  apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

# --- Python environment ----------------------------------------------------
# Prefer the distribution's Python: Debian builds it with PGO and LTO, which runs the
# per-cycle control code about 1.8x faster than a plain source build (benchmarks/README.md).
ok_python() { "$1" -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; }
PY=${PYTHON:-}
if [[ -z $PY ]]; then
  for candidate in /usr/bin/python3.11 /usr/bin/python3 python3; do
    if ok_python "$candidate"; then PY=$candidate; break; fi
  done
fi
[[ -n $PY ]] && ok_python "$PY" \
  || { log "Python >= 3.11 with venv is required (set PYTHON=/path/to/python3.11)"; exit 1; }
PY=$("$PY" -c "import sys; print(sys.executable)")
if [[ -x .venv/bin/python && $(readlink -f .venv/bin/python) != $(readlink -f "$PY") ]]; then
  log "rebuilding .venv on $PY"; rm -rf .venv
fi
[[ -x .venv/bin/python ]] || { log "creating .venv with $PY"; "$PY" -m venv .venv; }

# Reinstall only when the lock, the project metadata or the compiled module's source changed.
stamp=.venv/.lfd-deburr-installed
digest=$(cat requirements.lock pyproject.toml lfd_deburr/cell/_*.c lfd_deburr/cell/_*.h | sha256sum | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$digest" ]]; then
  log "installing dependencies from requirements.lock"
  # pip's own notices about this machine's optional local package mirrors, and
  # setuptools' boxed notices about editable installs and pyproject ext-modules, are noise
  # here; with pipefail a failing pip still fails the script.
  quiet() { "$@" 2>&1 | { grep -v -E -e 'is ignored: it is neither a file nor a directory' \
                                  -e 'BuildBackendWarning: (Editable installation|`\[tool.setuptools.ext-modules)' \
                                  -e 'read_configuration\(filepath|with strategy, WheelFile' \
                                  -e '^ *(!!|\*+)? *$' \
                                  -e 'Please be careful with folders|name as your package as they may' \
                            || true; }; }
  quiet .venv/bin/python -m pip install -q --upgrade pip
  quiet .venv/bin/python -m pip install -q -r requirements.lock
  quiet .venv/bin/python -m pip install -q --no-deps -e .
  echo "$digest" > "$stamp"
fi
