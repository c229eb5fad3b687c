#!/usr/bin/env bash
# Regenerates docs/results.md's "The cells that miss": the four ProMP cells that miss at 20k continued to
# larger budgets, and the levers measured on the Sine ProMP cells (3 seeds each, 300 test scenes).
#
#   bash docs/make_results.sh runs/results      # first: the 20k runs these continue
#   bash docs/make_misses.sh runs/results       # then: several hours on a 2-core CPU
#
# A run is continued in a copy of its directory (`resume=<dir>` continues every unfinished run below it, all
# of them in one process with hydra/launcher=batched), so the 20k tables stay as they are.
set -euo pipefail
cd "$(dirname "$0")/.."
IN=${1:-runs/results}
OUT=${2:-$IN/misses}
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE

continue_to() { # budget, experiment, cells...: copies of those cells' runs continued to the budget
  local budget=$1 experiment=$2
  shift 2
  mkdir -p "$OUT/budget$budget/$experiment"
  for cell in "$@"; do
    for seed in 0 1 2; do
      cp -r "$IN/$experiment/$cell-seed$seed" "$OUT/budget$budget/$experiment/"
    done
  done
  "$PY" -m trainers.train "resume=$OUT/budget$budget" hydra/launcher=batched \
    "collector.total_frames=$budget" logger.progress_bar=false >"$OUT/budget$budget.log" 2>&1
  "$PY" -m trainers.evaluate "sweep=$OUT/budget$budget/$experiment"
}

lever() { # name, phases, overrides...: the Sine ProMP cells at 20k with one change
  local name=$1 phases=$2
  shift 2
  "$PY" -m trainers.train -m experiment=table4_4_sine preset=quality hydra/launcher=batched threads=1 \
    hydra.sweeper.params.mp=promp "hydra.sweeper.params.phase=$phases" "$@" \
    checkpoint.interval=5000 eval.interval=5000 logger.interval=1000 logger.progress_bar=false \
    "plan_cache_dir=$OUT/plans" "hydra.sweep.dir=$OUT/$name" \
    'hydra.sweep.subdir=${mp.name}-${phase.name}-seed${seed}' >"$OUT/$name.log" 2>&1
  "$PY" -m trainers.evaluate "sweep=$OUT/$name"
}

# the budgets: 40k for the four misses (docs/results.md's first table), 60k and 100k for two of them
continue_to 40000 table4_2_bendedline promp-linear promp-sigmoid &
continue_to 40000 table4_4_sine promp-linear promp-exp &
wait
IN=$OUT/budget40000 continue_to 60000 table4_2_bendedline promp-linear &
IN=$OUT/budget40000 continue_to 100000 table4_4_sine promp-linear &
wait

# the levers on the Sine ProMP cells (20k; "both" at 30k, six seeds)
lever none linear,exp collector.total_frames=20000 &
lever planner_data linear,exp collector.total_frames=20000 planner_data.scenes=1000 &
wait
lever entropy linear,exp collector.total_frames=20000 loss.target_entropy=-8 &
lever floor linear,exp collector.total_frames=20000 env.overrides.dp_floor=0.1 &
wait
lever both exp collector.total_frames=30000 loss.target_entropy=-8 env.overrides.dp_floor=0.1 \
  "hydra.sweeper.params.seed='0,1,2,3,4,5'"   # six seeds: the first three alone overstated it

# session 6, from scratch: six seeds to 60k on Sine ProMP-exp ("Six seeds, longer budgets, ..."); the
# both-levers sweep was stopped at 25k (kill it when its evaluation curves have been flat for 10k steps,
# then `python -m trainers.evaluate sweep=$OUT/both60` tests its last checkpoint)
lever entropy60 exp collector.total_frames=60000 loss.target_entropy=-8 "hydra.sweeper.params.seed='0,1,2,3,4,5'" &
lever both60 exp collector.total_frames=60000 loss.target_entropy=-8 env.overrides.dp_floor=0.1 \
  "hydra.sweeper.params.seed='0,1,2,3,4,5'" &
wait

# the entropy target on whole tables (20k, 3 seeds; all cells of each experiment in one process)
table_entropy() { # experiment, name
  "$PY" -m trainers.train -m "experiment=$1" preset=quality hydra/launcher=batched loss.target_entropy=-8 \
    collector.total_frames=20000 checkpoint.interval=5000 eval.interval=5000 logger.interval=1000 \
    logger.progress_bar=false "plan_cache_dir=$OUT/plans" "hydra.sweep.dir=$OUT/$2" \
    'hydra.sweep.subdir=${mp.name}-${phase.name}-seed${seed}' >"$OUT/$2.log" 2>&1
  "$PY" -m trainers.evaluate "sweep=$OUT/$2"
}
table_entropy table4_3_angle angle_entropy
table_entropy table4_4_sine sine_entropy &
table_entropy table4_2_bendedline bendedline_entropy &
wait

# session 7 on Sine ProMP-exp ("The one-step optimum is an edge"): planner data with the lower entropy target
# (both sweeps were stopped at 15k, their evaluation curves flat since 10k), a still lower target from scratch
# and continued from entropy60's 60k checkpoints, and pretraining on planner data
lever pd50 exp collector.total_frames=30000 loss.target_entropy=-8 planner_data.scenes=1000 planner_data.ratio=0.5 &
lever pd25 exp collector.total_frames=30000 loss.target_entropy=-8 planner_data.scenes=1000 planner_data.ratio=0.25 &
wait
lever e16 exp collector.total_frames=30000 loss.target_entropy=-16 "hydra.sweeper.params.seed='0,1,2,3,4,5'" &
cp -r "$OUT/entropy60" "$OUT/e16cont"
"$PY" -m trainers.train "resume=$OUT/e16cont" hydra/launcher=batched collector.total_frames=80000 \
  loss.target_entropy=-16 >"$OUT/e16cont.log" 2>&1 && "$PY" -m trainers.evaluate "sweep=$OUT/e16cont" retest=true &
wait
lever pre exp collector.total_frames=30000 loss.target_entropy=-8 planner_data.scenes=1000 planner_data.ratio=0.5 \
  planner_data.pretrain_steps=3000 planner_data.pretrain_bc_weight=10
# the return around the first action of e16's seed 5 (the slice table)
"$PY" docs/action_slice.py "$OUT/e16/promp-exp-seed5" --add --rows -0.1 0 0.05 --values -0.3 -0.2 -0.1 -0.05 0 0.05 0.1

# session 7: the entropy target on Table 4.1 (20k), and Angle's ProMP cells with it continued to 40k
table_entropy table4_1_lshape lshape_entropy &
mkdir -p "$OUT/angle_e8_40k"
cp -r "$OUT"/angle_entropy/promp-*-seed* "$OUT/angle_e8_40k/"
"$PY" -m trainers.train "resume=$OUT/angle_e8_40k" hydra/launcher=batched collector.total_frames=40000 \
  >"$OUT/angle_e8_40k.log" 2>&1 && "$PY" -m trainers.evaluate "sweep=$OUT/angle_e8_40k" &
wait

# session 8 on Sine ProMP-exp: the cloning term kept online (planner_data.bc_weight needs one process per run,
# so three processes side by side)
for seed in 0 1 2; do
  "$PY" -m trainers.train experiment=table4_4_sine mp=promp phase=exp "seed=$seed" preset=quality \
    loss.target_entropy=-8 planner_data.scenes=1000 planner_data.ratio=0.5 planner_data.bc_weight=1 \
    collector.total_frames=15008 checkpoint.interval=5000 eval.interval=5000 logger.interval=1000 \
    logger.progress_bar=false "hydra.run.dir=$OUT/bc_online/promp-exp-seed$seed" >"$OUT/bc_online_$seed.log" 2>&1 &
done
wait
"$PY" -m trainers.evaluate "sweep=$OUT/bc_online"
