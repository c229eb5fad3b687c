#!/usr/bin/env bash
# Regenerates the runs behind docs/quality.md: the lever ablation on LASA Angle, VMP + ReLU (3 seeds per
# variant, 20k env steps), the BC variant continued to 60k steps, preset=quality on the other cells of
# Tables 4.3 and 4.2, and the multi-start planner on the Angle cells.
#
#   bash docs/make_quality.sh [out dir, default runs/quality]     # about 3 hours on a 2-core CPU
#
# Two runs side by side (one torch thread each). Every run is a plain `python -m trainers.train` into its own
# directory; the tables are `python -m trainers.evaluate sweep=<out>/<variant>` (test tables exist already,
# so nothing is re-run; the planner's r comes from the shared cache).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/quality}
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$OUT"

run() { # variant seed dataset mp phase overrides...
  local variant=$1 seed=$2 dataset=$3 mp=$4 phase=$5
  shift 5
  "$PY" -m trainers.train "seed=$seed" "dataset=$dataset" "mp=$mp" "phase=$phase" \
    "hydra.run.dir=$OUT/$variant/$dataset-$mp-$phase/seed=$seed" "plan_cache_dir=$OUT/plans" \
    logger.progress_bar=false "$@" >"$OUT/$variant-$dataset-$mp-$phase-$seed.log" 2>&1
}

jobs_list() {
  for seed in 0 1 2; do
    echo "fast $seed angle vmp relu preset=fast"
    echo "fast_auto $seed angle vmp relu preset=fast loss.target_entropy=auto"
    # the first quality preset: canonical action units (the sections of docs/quality.md that say so)
    q="preset=quality env.overrides.dp_units=canonical env.overrides.dp_scale=1.0 env.overrides.dp_floor=0.0"
    echo "quality $seed angle vmp relu $q"
    echo "quality_planner $seed angle vmp relu $q planner_data.scenes=1000"
    echo "quality_planner_bc $seed angle vmp relu $q planner_data.scenes=1000 planner_data.bc_weight=1.0"
    for cell in "promp linear" "promp relu" "vmp linear"; do
      echo "quality $seed angle $cell $q"
    done
    for cell in "promp linear" "vmp linear" "promp sigmoid" "vmp sigmoid"; do
      echo "quality $seed bendedline $cell $q"
    done
    for cell in "promp linear" "vmp linear" "promp exp" "vmp exp"; do
      echo "quality $seed sine $cell $q"
    done
    # the covariance-unit lever (today's preset=quality) on the two worst cells
    echo "covariance $seed bendedline vmp sigmoid preset=quality"
    echo "covariance $seed sine vmp linear preset=quality"
  done
}
export -f run
export OUT PY
jobs_list | xargs -P 2 -L 1 bash -c 'run "$@"' _

# the BC variant continued from 20k to 60k env steps (the budget lever, measured on it)
for seed in 0 1 2; do
  "$PY" -m trainers.train "resume=$OUT/quality_planner_bc/angle-vmp-relu/seed=$seed" collector.total_frames=60000 \
    logger.progress_bar=false >"$OUT/quality-60k-$seed.log" 2>&1 &
  if [ "$seed" = 1 ]; then wait; fi
done
wait

# the multi-start planner on the Angle and BendedLine cells (the stronger reference of docs/quality.md)
for cell in "angle promp linear" "angle promp relu" "angle vmp linear" "angle vmp relu" \
  "bendedline promp linear" "bendedline vmp linear" "bendedline promp sigmoid" "bendedline vmp sigmoid"; do
  set -- $cell
  "$PY" -m trainers.plan "dataset=$1" "mp=$2" "phase=$3" planner.horizon=20 "planner.dt_starts=[0.0,-0.8]" \
    "plan_cache_dir=$OUT/plans" "hydra.run.dir=$OUT/plan-multistart-$1-$2-$3" >"$OUT/plan-multistart-$1-$2-$3.md"
done

for variant in "$OUT"/*/; do
  case "$(basename "$variant")" in plans | plan-multistart-*) continue ;; esac
  "$PY" -m trainers.evaluate "sweep=$variant"
done
