#!/usr/bin/env bash
# The README demo: sets everything up from nothing (like scripts/test.sh), then
# runs the default optimiser (the adjoint-ranked discrete search) on a 10 x 10
# square packing: where to put exactly 8 tungsten-carbide intruders (81 sites,
# 45 symmetric design variables) so that the peak energy reaching the far wall
# is lowest. Prints where the result, pictures and VTK files are. About half a
# minute of optimisation plus set-up. Extra arguments go to `topopt-gran
# optimize`, e.g. `--optimizer ipopt` or `--set n_max=12`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export MPLBACKEND=Agg
OUT="${DEMO_OUT:-out/demo}"
topopt-gran optimize dispersion --set rows=10 --set cols=10 --set n_max=8 --set t_end=8e-4 \
    --out "$OUT" --overwrite "$@"
echo
echo "result:      $OUT/result.json   (objective, x, benchmarks, peak, peak_2x, analyses, wall time)"
echo "history:     $OUT/history.csv"
echo "picture:     $OUT/design.png    (energy curves: $OUT/energy.png, convergence: $OUT/convergence.png)"
echo "ParaView:    $OUT/design.vtu, the transient: $OUT/series/series.pvd"
