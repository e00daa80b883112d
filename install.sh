#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian/Ubuntu machine: Mesa for offscreen rendering without a
# GPU, a virtual environment in .venv, and the project (editable) with its test and policy (torch) extras. Safe to run again.
#   --with-browser   also Debian's chromium, for the viewer's headless-browser tests (CI uses it)
set -euo pipefail
cd "$(dirname "$0")"

DEBIAN_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6)
for arg in "$@"; do
  case "$arg" in
    --with-browser) DEBIAN_PACKAGES+=(chromium) ;;
    *) echo "install.sh: unknown option $arg (known: --with-browser)" >&2; exit 2 ;;
  esac
done
if command -v apt-get >/dev/null 2>&1; then
  missing=()
  for p in "${DEBIAN_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "install.sh: installing Debian packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
else
  echo "install.sh: no apt-get; make sure EGL (Mesa) or OSMesa is installed for offscreen rendering" >&2
fi

PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade "pip>=23,<27"
.venv/bin/python -m pip install -q -e ".[test,policy]"
echo "install.sh: done (.venv)"
