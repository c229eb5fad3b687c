#!/usr/bin/env bash
# Regenerates the tables and figures of docs/results.md: the thesis's Tables 4.1-4.4, 16 cells x 3 seeds.
#
#   bash docs/make_results.sh [out dir, default runs/results]       # about 2.5 hours on a 2-core CPU
#
# One hydra multirun per dataset, MP and phase (the experiment/ configs' seed grid), the two MPs side by side
# (one per core: the trainer uses one torch thread). budget() holds the env steps per run that docs/results.md
# reports for each cell: the smallest multiple of 16k at which its evaluation success had plateaued. The
# runs in docs/results.md were trained in chunks (`resume=<run> collector.total_frames=...`); training
# straight to the budget, as here, gives statistically equivalent, not bit-identical, runs.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/results}
mkdir -p "$OUT"
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE # idle OpenMP threads sleep: the two processes share two cores

declare -A EXPERIMENT=([lshape]=table4_1_lshape [bendedline]=table4_2_bendedline [angle]=table4_3_angle
                       [sine]=table4_4_sine)
declare -A PHASE=([lshape]=relu [bendedline]=sigmoid [angle]=relu [sine]=exp)

budget() { # dataset mp phase -> env steps per run
  case "$1/$2/$3" in
    angle/*) echo 16000 ;;
    bendedline/promp/sigmoid) echo 64000 ;;
    bendedline/vmp/sigmoid | sine/promp/linear) echo 48000 ;;
    *) echo 32000 ;;
  esac
}

train_cells() { # dataset mp [overrides...]: its linear and phase cells, 3 seeds each, one after the other
  local dataset=$1 mp=$2
  shift 2
  for phase in linear "${PHASE[$dataset]}"; do
    "$PY" -m trainers.train -m "experiment=${EXPERIMENT[$dataset]}" preset=fast \
      "hydra.sweeper.params.mp=$mp" "hydra.sweeper.params.phase=$phase" \
      "collector.total_frames=$(budget "$dataset" "$mp" "$phase")" \
      checkpoint.interval=4000 eval.interval=4000 logger.interval=1000 logger.progress_bar=false \
      "hydra.sweep.dir=$OUT/$dataset-$mp" "hydra.sweep.subdir=$phase-seed\${seed}" "$@" \
      >"$OUT/$dataset-$mp-$phase.log" 2>&1
  done
}

for dataset in bendedline sine lshape angle; do
  train_cells "$dataset" promp &
  train_cells "$dataset" vmp &
  wait
done

# Sine, ProMP, exp phase with TorchRL's default target entropy (docs/results.md: why 0.25 fails there)
"$PY" -m trainers.train -m experiment=table4_4_sine preset=fast hydra.sweeper.params.mp=promp \
  hydra.sweeper.params.phase=exp loss.target_entropy=auto collector.total_frames=32000 \
  checkpoint.interval=4000 eval.interval=4000 logger.interval=1000 logger.progress_bar=false \
  "hydra.sweep.dir=$OUT-variants/sine-promp-exp-auto-entropy" "hydra.sweep.subdir=seed\${seed}" \
  >"$OUT-variants.log" 2>&1

"$PY" -m trainers.evaluate "sweep=$OUT" retest=true   # summary.md: the tables, 1000 test steps per run
"$PY" -m trainers.evaluate "sweep=$OUT-variants" retest=true
for dataset in lshape bendedline angle sine; do         # per table: curves and one episode per cell
  "$PY" -m trainers.plot "dir=$OUT/$dataset-promp" "dir=$OUT/$dataset-vmp" "out=$OUT/$dataset" cells_only=true
  for name in learning_curves eval_curves cell_episodes; do
    cp "$OUT/$dataset/$name.png" "docs/figures/results_${dataset}_$name.png"
  done
done
