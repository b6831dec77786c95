#!/usr/bin/env bash
# Set up everything topopt_gran needs on a fresh Debian machine, idempotently:
# system libraries (Ipopt, SuiteSparse), a virtual environment in .venv and the
# package with its dependencies. Sourced by scripts/demo.sh and scripts/test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${TOPOPT_GRAN_VENV:-$ROOT/.venv}"

# Ipopt and SuiteSparse to build cyipopt and scikit-sparse; EGL/Mesa so that
# pyvista renders off-screen with no display.
APT_PKGS="coinor-libipopt-dev libsuitesparse-dev pkg-config libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
need_apt=0
for pkg in $APT_PKGS; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt=1
done
if [ "$need_apt" = 1 ]; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $APT_PKGS >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip wheel setuptools
fi
# Re-install only when the project definition changed since the last install.
stamp="$VENV/.topopt_gran_installed"
if [ ! -f "$stamp" ] || [ "$ROOT/pyproject.toml" -nt "$stamp" ]; then
    # numpy first: scikit-sparse 0.4 builds against it without build isolation.
    "$VENV/bin/pip" install -q "numpy>=1.24,<2.3" "cython>=0.29,<3.1" setuptools wheel
    "$VENV/bin/pip" install -q --no-build-isolation "scikit-sparse<0.5"
    "$VENV/bin/pip" install -q -e "$ROOT[test]"
    touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
