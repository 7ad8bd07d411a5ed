#!/usr/bin/env bash
# Create .venv (if needed) and install mapkit with its dependencies into it.
# Used by `make demo`, `make test` and `make bench`; safe to run again.
set -euo pipefail
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

# open3d's wheel links against the system library libusb-1.0.
if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "install: libusb-1.0-0 is missing; installing it with apt-get (needed by open3d)"
        apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null && command -v apt-get >/dev/null; then
        echo "install: libusb-1.0-0 is missing; installing it with sudo apt-get (needed by open3d)"
        sudo -n apt-get update -qq >/dev/null && sudo -n DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "install: warning: the system library libusb-1.0-0 is missing and cannot be installed" \
             "from here; open3d will not import until you run: sudo apt-get install libusb-1.0-0" >&2
    fi
fi

# Debian's chromium renders the evaluation report in a test (tests/test_report_browser.py,
# which skips without it); optional: the install goes on when it cannot be had.
if [ ! -x /usr/bin/chromium ]; then
    chromium_missing="install: warning: chromium is not installed; the browser test of the report will be skipped"
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "install: chromium is missing; installing it with apt-get (for the report's browser test)"
        { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
            || echo "$chromium_missing (apt-get install chromium failed)" >&2
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null && command -v apt-get >/dev/null; then
        echo "install: chromium is missing; installing it with sudo apt-get (for the report's browser test)"
        { sudo -n apt-get update -qq >/dev/null && sudo -n DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
            || echo "$chromium_missing (sudo apt-get install chromium failed)" >&2
    else
        echo "$chromium_missing (run: sudo apt-get install chromium)" >&2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "install: creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
# torch is pinned: 2.13.0 is the CPU wheel this project is tested with (a plain `torch`
# from the index would pull a multi-GB CUDA build).
pip_install() {
    local log
    log=$(mktemp)
    if ! "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$@" >"$log" 2>&1; then
        grep -v 'is ignored: it is neither a file nor a directory' "$log" >&2 || true
        rm -f "$log"
        echo "install: pip install $* failed" >&2
        exit 1
    fi
    rm -f "$log"
}
echo "install: installing torch==2.13.0 and mapkit with its dependencies into $VENV"
pip_install "torch==2.13.0"
pip_install -e ".[dev]"
# compile the numba kernels now (into __pycache__), so the first real command pays nothing
echo "install: compiling the numba kernels (once per install)"
"$VENV/bin/python" -m mapkit.warmup
"$VENV/bin/python" -c "import open3d" 2>/dev/null || echo "install: warning: open3d does not import (is libusb-1.0-0 installed?)" >&2
