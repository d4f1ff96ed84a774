#!/usr/bin/env bash
# Create the project's virtual environment (idempotent). Usage: setup_env.sh PYTHON VENV
set -euo pipefail
PY="${1:-python3}"
VENV="${2:-.venv}"
# open3d >= 0.20 needs libusb at import time on Linux; install it when we can (root + apt).
if [ "$(uname -s)" = Linux ] && ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "installing Debian package libusb-1.0-0 (needed by open3d)"
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null
  else
    echo "warning: libusb-1.0 missing and cannot apt-get it; open3d may fail to import" >&2
  fi
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[dev]"
