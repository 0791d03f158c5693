#!/usr/bin/env bash
# Closed-loop screenings of the warp study's best non-oracle fix, the replicate border (eval
# --treatment fill-replicate), on r4's SAVLA head behind its learned canonicalizer, each against
# the untreated head on the same episodes, on screening init states only (docs/experiment_warp.md).
# Needs r4's heads in the store (experiments/probe_r4.sh imports them). From the repository root:
#   SAVLA_DATA=/work/exp/store OMP_NUM_THREADS=1 bash experiments/screen_wedge_r4.sh
set -euo pipefail
SAVLA=${SAVLA:-"python -m savla_cli"}
E="$SAVLA eval --head spatial-full-savla-s0 --suite libero_spatial"
# 1. the one-sided failures: tasks 0, 1, 2, 8 at +-15/+-25, init states 40-45 (96 episodes each; done in session 22)
A="$E --tasks 0,1,2,8 --rotations=-25,-15,15,25 --init-states 40-45"
$A --treatment fill-replicate --name scr-wedge-r4-savla-fill-replicate
$A --name scr-wedge-r4-savla-none
# 2. all 13 angles x 10 tasks, init states 40-44 (650 episodes each; started at the end of session 22)
B="$E --tasks 0-9 --rotations -30:30:5 --init-states 40-44"
$B --treatment fill-replicate --name scr13-r4-savla-fill-replicate
$B --name scr13-r4-savla-none
