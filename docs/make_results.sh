#!/usr/bin/env bash
# Regenerates the tables and figures of docs/results.md: the thesis's Tables 4.1-4.4 with preset=quality,
# 16 cells x 3 seeds at 20k env steps per run.
#
#   bash docs/make_results.sh [out dir, default runs/results]       # about 80 minutes on a 2-core CPU
#
# One hydra multirun per table (the experiment/ config's MP x phase x seed grid, 12 runs), all 12 trained in
# one process by the batched launcher (one vmapped gradient step for the 12 runs, docs/training.md), two
# tables side by side (one torch thread each, one per core).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/results}
mkdir -p "$OUT"
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE # idle OpenMP threads sleep: the two processes share two cores

table() { # experiment: its 12 runs in one process
  "$PY" -m trainers.train -m "experiment=$1" preset=quality hydra/launcher=batched threads=1 \
    collector.total_frames=20000 checkpoint.interval=5000 eval.interval=5000 logger.interval=1000 \
    logger.progress_bar=false "plan_cache_dir=$OUT/plans" "hydra.sweep.dir=$OUT/$1" \
    'hydra.sweep.subdir=${mp.name}-${phase.name}-seed${seed}' >"$OUT/$1.log" 2>&1
}

table table4_4_sine & table table4_2_bendedline & wait
table table4_1_lshape & table table4_3_angle & wait

declare -A DATASET=([table4_1_lshape]=lshape [table4_2_bendedline]=bendedline [table4_3_angle]=angle
                    [table4_4_sine]=sine)
for experiment in table4_1_lshape table4_2_bendedline table4_3_angle table4_4_sine; do
  dataset=${DATASET[$experiment]}
  "$PY" -m trainers.evaluate "sweep=$OUT/$experiment"   # summary.md: the table (tests ran at the end of training)
  "$PY" -m trainers.plot "dir=$OUT/$experiment" "out=$OUT/$dataset" cells_only=true
  for name in learning_curves eval_curves cell_episodes; do
    cp "$OUT/$dataset/$name.png" "docs/figures/results_${dataset}_$name.png"
  done
done
