#!/usr/bin/env bash
# Rebuild LIBERO-Spatial's data steps on a machine without the store (the warp-failure fixes
# need its features): the plan's demos on one core (the plan's run line says --workers 2;
# workers are not hashed, so this is the plan's artifact), then its two feature sets, with r4's
# whole exports (canonicalizer, heads, evals) imported first so nothing else is rebuilt.
# Resumable: rerun the same command after a stop. From the repository root (or a worktree of it):
#   SAVLA_DATA=/work/exp/store OMP_NUM_THREADS=1 nohup bash experiments/rebuild_spatial.sh > rebuild.log 2>&1 &
# About 1.5 h for the demos and ~2.5 h for the features on one core of the 2-core CPU machine.
set -euo pipefail
SAVLA=${SAVLA:-"python -m savla_cli"}
R4=${R4:-docs/results/spatial-full-r4}
$SAVLA collect --suite libero_spatial --tasks 0-9 --demos-per-task 50 --seed 0 --workers 1 --name spatial-full-demos
$SAVLA plan experiments/spatial.toml --scale full --jobs 1 --only feats-canon,feats-raw --import-from "$R4"
