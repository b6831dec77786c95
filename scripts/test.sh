#!/usr/bin/env bash
# The test command: sets everything up from nothing, then runs the default
# (fast) test suite. Extra arguments go to pytest, e.g. `-m slow`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh"
# LAMMPS for the cross-checks (tests/test_numerics.py, tests/test_three_d_lammps.py): Debian's
# package, where the machine can get it. Without it those tests skip, so a failed install only says so.
if ! command -v lmp >/dev/null 2>&1 && [ -z "${TOPOPT_GRAN_LMP:-}" ]; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    lammps() { DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends lammps >/dev/null 2>&1; }
    if ! lammps && ! { $SUDO apt-get update -qq >/dev/null 2>&1 && lammps; }; then
        echo "LAMMPS could not be installed: its cross-checks will be skipped" >&2
    fi
fi
cd "$ROOT"
export MPLBACKEND=Agg
exec python -m pytest -q "$@"
