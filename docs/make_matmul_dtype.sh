#!/usr/bin/env bash
# Regenerates docs/training.md's "bfloat16 products" learning check: Table A.1's settings (LASA Angle, VMP,
# ReLU phase, one environment, 256 x 256, one gradient step per step) for 10,000 steps, float32 against
# network.matmul_dtype=bfloat16, 3 seeds each, two runs side by side on a 2-core CPU (~15 minutes).
#
#   bash docs/make_matmul_dtype.sh runs/matmul_dtype
#   EXPERIMENT=table4_4_sine MP=promp PHASE=linear bash docs/make_matmul_dtype.sh runs/matmul_dtype_sine
#
# Each variant's sweep summary (test r, success, ... as mean +/- std over the seeds) lands in
# <out>/<dtype>/summary.md; the evaluation curves in <out>/<dtype>/seed<S>/logs/scalars/eval/.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/matmul_dtype}
EXPERIMENT=${EXPERIMENT:-table4_3_angle}
MP=${MP:-vmp}
PHASE=${PHASE:-relu}
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE

run() { # seed, dtype
  "$PY" -m trainers.train "experiment=$EXPERIMENT" "mp=$MP" "phase=$PHASE" "seed=$1" "network.matmul_dtype=$2" \
    collector.total_frames=10000 eval.interval=1000 logger.interval=500 checkpoint.interval=5000 \
    logger.progress_bar=false "hydra.run.dir=$OUT/$2/seed$1" >"$OUT/$2/seed$1.log" 2>&1
}
mkdir -p "$OUT/float32" "$OUT/bfloat16"
for seed in 0 1 2; do
  run "$seed" float32 &
  run "$seed" bfloat16 &
  wait
done
"$PY" -m trainers.evaluate "sweep=$OUT/float32"
"$PY" -m trainers.evaluate "sweep=$OUT/bfloat16"
