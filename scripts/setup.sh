#!/usr/bin/env bash
# Idempotent set-up on a fresh machine: system libraries, a Python >= 3.12, .venv, the package.
set -euo pipefail
cd "$(dirname "$0")/.."

ok_python() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }

find_python() {
  local c
  if [ -n "${PYTHON:-}" ] && ok_python "$PYTHON"; then echo "$PYTHON"; return; fi
  for c in python3.13 python3.12 python3; do
    if command -v "$c" >/dev/null 2>&1 && ok_python "$c"; then command -v "$c"; return; fi
  done
  # pyenv installs versions that are not on PATH until selected; look in its tree directly.
  local root="${PYENV_ROOT:-$HOME/.pyenv}"
  for c in $(ls -d "$root"/versions/3.1[2-9]* "$root"/versions/3.[2-9][0-9]* 2>/dev/null | sort -rV); do
    if ok_python "$c/bin/python3"; then echo "$c/bin/python3"; return; fi
  done
  for c in /usr/local/bin/python3.1[2-9] /usr/bin/python3.1[2-9]; do
    if [ -x "$c" ] && ok_python "$c"; then echo "$c"; return; fi
  done
  return 1
}

need_lib() { ! ldconfig -p 2>/dev/null | grep -q "$1"; }

apt_install() {
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing $* with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
  else
    echo "setup: missing system packages; run: sudo apt-get install -y $*" >&2
    return 1
  fi
}

# Open3D's import needs libusb-1.0; MuJoCo's headless renderer needs EGL (pictures only).
if need_lib libusb-1.0.so.0; then apt_install libusb-1.0-0; fi
if need_lib libEGL.so.1; then apt_install libegl1 libgl1 libgl1-mesa-dri || \
  echo "setup: warning: no EGL, scene pictures will be skipped" >&2; fi

if [ ! -x .venv/bin/python ] || ! ok_python .venv/bin/python; then
  PY=$(find_python) || { echo "setup: no Python >= 3.12 found (install one, or set PYTHON=...)" >&2; exit 1; }
  echo "setup: creating .venv with $PY ($("$PY" --version))"
  rm -rf .venv
  "$PY" -m venv .venv
fi

stamp=.venv/.installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing the package and its dev extras into .venv (first time: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[dev]"
  touch "$stamp"
fi
