#!/usr/bin/env bash
# One-time set-up: the system library Open3D's wheel needs, a .venv, and the Python dependencies.
# Idempotent; `make demo` and `make test` call it through the .venv/.installed stamp.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

have_libusb() { ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }
if [ "$(uname -s)" = "Linux" ] && ! have_libusb; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0 (needed by Open3D)"
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)
  elif [ "$(id -u)" = "0" ] && command -v dnf >/dev/null; then
    dnf install -y libusb1
  else
    echo "setup: Open3D needs libusb-1.0; install it first, e.g.: sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,cad,serve,campaign]"  # cad: the STEP/IGES tests; serve: the service tests; campaign: Dask
.venv/bin/python -c "import open3d, cv2, igraph, OCP, fastapi, asyncua, distributed; import batloc"
# the operator page's browser test: Debian's chromium (Playwright's own browser download does not
# work offline); where it cannot be installed setup says so and the browser test fails naming it
if [ "$(uname -s)" = "Linux" ] && [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing chromium (the operator page's browser test)"
    (apt-get install -y -q chromium >/dev/null 2>&1) || (apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null) \
      || echo "setup: chromium could not be installed; tests/test_service.py's browser test will fail" >&2
  else
    echo "setup: the browser test needs chromium at /usr/bin/chromium (sudo apt-get install -y chromium)" >&2
  fi
fi
touch .venv/.installed
echo "setup: ready (.venv)"
