#!/usr/bin/env bash
# Finish a later full-scale build (r4: the fourth) once its plan has run: main's report over its
# rows (the issue's, and the true angle through the learned row's warp: its plan step
# sw-savla-angle-s0) and its own screenings (exported beside them), then every build pooled from its exports,
# each head a replicate, pairs within a replicate (docs/experiment_spatial.md, "The fourth build").
# On a machine without the build's store the whole exports are imported first: the report needs
# the evals, the heads and the canonicalizer, not the demos or features.
#   bash experiments/finish_build.sh r4   # SAVLA_DATA: the store (default ./data)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
BUILD=${1:?name the build, e.g. r4 (its exports: docs/results/spatial-full-BUILD)}
R=docs/results/spatial-full-$BUILD
B=docs/results/spatial-full
P=spatial-full

$PY -m savla_cli import "$R"
$PY -m savla_cli report $P-sw-savla-s0 $P-sw-groot-s0 $P-ex-savla-s0 $P-ex-groot-s0 $P-sw-groot-wrap-s0 $P-sw-savla-angle-s0 \
  --screening $P-scr-savla-s0-mid --screening $P-scr-savla-s0-end \
  --screening $P-scr-groot-s0-mid --screening $P-scr-groot-s0-end \
  --screening $P-scr-groot-canon-s0-mid --screening $P-scr-groot-canon-s0-end \
  --name $P-$BUILD-report
$PY -m savla_cli export $P-$BUILD-report --to "$R"
$PY experiments/pool_builds.py \
  --row "SAVLA@b1-s0=$B/$P-sw-savla-s0" --row "SAVLA@b1-s1=$B/$P-sw-savla-s1" \
  --row "SAVLA@$BUILD-s0=$R/$P-sw-savla-s0+$R/$P-ex-savla-s0" \
  --row "GR00T N1.5@b1-s0=$B/$P-sw-groot-s0" --row "GR00T N1.5@b1-s1=$B/$P-sw-groot-s1" \
  --row "GR00T N1.5@$BUILD-s0=$R/$P-sw-groot-s0+$R/$P-ex-groot-s0" \
  --row "GR00T N1.5 + canonicalization (full)@$BUILD-s0=$R/$P-sw-groot-wrap-s0" \
  --row "SAVLA + ground-truth angle@$BUILD-s0=$R/$P-sw-savla-angle-s0" \
  --row "SAVLA + true canonical view@b1-s0=$B/$P-sw-savla-view-s0" \
  --row "SAVLA w/o canonicalization@b1-s0=$B/$P-sw-savla-none-s0" \
  --out docs/results/pooled-b1-$BUILD.json --plot docs/spatial_full_sweep_pooled.png
