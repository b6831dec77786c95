#!/usr/bin/env bash
# The test command: sets everything up from nothing, then runs the default
# (fast) test suite. Extra arguments go to pytest, e.g. `-m slow`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export MPLBACKEND=Agg
exec python -m pytest -q "$@"
