#!/usr/bin/env bash
# One-time set-up (safe to re-run; fast when nothing changed):
#  - the system library Open3D needs at import (libusb-1.0-0), via apt when missing and root;
#  - a virtual environment at .venv with the package, its command and the test tools.
# The CPU build of torch is pinned in constraints.txt (an unpinned torch pulls a CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by Open3D)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: Open3D needs the system library libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3.12 python3.10 python3; do
    if command -v "$cand" >/dev/null; then PY=$cand; break; fi
  done
fi
stamp=.venv/.installed
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt constraints.txt ]; then
  exit 0
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt -e '.[dev]'
touch "$stamp"
echo "setup: .venv ready ($(.venv/bin/python --version))"
