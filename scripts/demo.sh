#!/usr/bin/env bash
# The README demo: sets everything up from nothing (like scripts/test.sh), then
# runs a short optimisation of a hexagonal material problem (61 beads, steel/PTFE,
# 33 design variables) with Ipopt and prints where the result, picture and VTK
# file are. About a minute or two on 2 cores. Extra arguments go to
# `topopt-gran optimize`, e.g. `--max-iter 40` or `--optimizer mma`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export MPLBACKEND=Agg
OUT="${DEMO_OUT:-out/demo}"
topopt-gran optimize hex_min_end --optimizer ipopt --max-iter 15 --out "$OUT" --overwrite "$@"
echo
echo "result:      $OUT/result.json   (objective, x, benchmarks, peak, peak_2x, analyses, wall time)"
echo "history:     $OUT/history.csv"
echo "picture:     $OUT/design.png    (energy curves: $OUT/energy.png, convergence: $OUT/convergence.png)"
echo "ParaView:    $OUT/design.vtu, the transient: $OUT/series/series.pvd"
