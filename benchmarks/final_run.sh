#!/usr/bin/env bash
# One run of every ATM_001 figure on the merged code (evaluation only; nothing is chosen here).
#   benchmarks/final_run.sh WORK        (WORK holds ATM_001/ and the bench_<look>/ datasets, or gets them)
# 1. registration x look matrix and depth SI (bench_appearance.py), 2. blank frames, 3. Table 3 on the
# 240 pairs, 4. the summary (the tracking acceptance runs are separate: `bronchopt simulate-sequence`, `track`).
set -euo pipefail
WORK=${1:?usage: final_run.sh WORK}
PY=.venv/bin/python
BO=.venv/bin/bronchopt
CASE=$WORK/ATM_001
[ -d "$CASE" ] || $BO prepare ../shared/data/airways/ATM_001_0000.nii.gz --out "$CASE" --spacing 0.5 0.8203125 0.8203125
stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
stamp matrix
$PY benchmarks/bench_appearance.py --case "$CASE" --work "$WORK" --looks default two_led fiberscope \
    --methods init offsetnet diffrend-best diffrend-oracle bronchopt --pairs 240 --workers 2
stamp blank
for m in bronchopt diffrend-best; do
  [ -f "$WORK/res_blank/$m/summary.json" ] || $BO evaluate "$WORK/bench_default" --method $m --pairs 240 --blank \
      --workers 2 --figures 0 --out "$WORK/res_blank/$m"
done
stamp table3
for m in bronchopt bronchopt-no-diffrend bronchopt-mlp-diffrend bronchopt-mlp bronchopt-untuned \
         bronchopt-untuned-no-diffrend bronchopt-untuned-mlp-diffrend bronchopt-untuned-mlp; do
  [ -f "$WORK/t3/$m/summary.json" ] || $BO evaluate "$WORK/bench_default" --method $m --pairs 240 --workers 2 \
      --figures 0 --out "$WORK/t3/$m"
done
stamp summary
$PY benchmarks/final_summary.py --work "$WORK" --blank "$WORK/res_blank/bronchopt" "$WORK/res_blank/diffrend-best"
stamp done
