#!/usr/bin/env bash
# The warp-failure study's probes on r4's Spatial heads (issue 40; docs/experiment_warp.md):
# imports r4's whole exports (canonicalizer, SAVLA, the baseline, the wrapper), collects 20 held-out
# demos (seed 1, 2 per task), rerenders every 8th frame at the 13 sweep angles, then probes.
# Every step is a cache hit when done before. Run from the repository root, store in $SAVLA_DATA:
#   SAVLA_DATA=/work/exp/store OMP_NUM_THREADS=1 bash experiments/probe_r4.sh
set -euo pipefail
SAVLA=${SAVLA:-"python -m savla_cli"}
R4=docs/results/spatial-full-r4
$SAVLA import $R4/spatial-full-canon $R4/spatial-full-savla-s0 $R4/spatial-full-groot-s0 $R4/spatial-full-groot-canon-s0
$SAVLA collect --suite libero_spatial --tasks 0-9 --demos-per-task 2 --seed 1 --workers 1 --name probe-demos-s1
$SAVLA rerender --demos probe-demos-s1 --rotations -30:30:5 --frame-stride 8 --name probe-rr-s1
P="$SAVLA probe --rerendered probe-rr-s1"
# the validation rows: the four heads and front ends the committed r4 sweeps ran
$P --head spatial-full-savla-s0 --canon-mode learned --name probe-r4-savla-learned
$P --head spatial-full-groot-s0 --canon-mode none --name probe-r4-groot-raw
$P --head spatial-full-groot-canon-s0 --canon-mode learned --canon spatial-full-canon --name probe-r4-wrap
$P --head spatial-full-savla-s0 --canon-mode oracle-angle --name probe-r4-savla-angle
# attribution: the wedge, the parallax and theta_hat, for SAVLA and for the wrapper
for T in mask-wedge fill-true wedge-only fill-telea fill-replicate; do
  $P --head spatial-full-savla-s0 --canon-mode oracle-angle --treatment $T --name probe-r4-savla-angle-$T
done
$P --head spatial-full-savla-s0 --canon-mode oracle-view --name probe-r4-savla-view
for T in fill-true wedge-only mask-wedge; do
  $P --head spatial-full-groot-canon-s0 --canon-mode oracle-angle --treatment $T --name probe-r4-wrap-angle-$T
done
$P --head spatial-full-groot-canon-s0 --canon-mode oracle-angle --name probe-r4-wrap-angle
