#!/usr/bin/env bash
# Regenerates docs/training.md's collector.batch_runs learning check: the 12 runs of experiment=table4_3_angle
# (LASA Angle, ProMP/VMP x ReLU/linear phase, seeds 0-2; then seeds 3-5) in one process each, Table A.1's settings
# with bfloat16 products, 4,000 env steps, with and without batched collection (~35 minutes on one core).
#
#   bash docs/make_batch_runs.sh runs/batch_runs
#
# The table (eval/success_rate and eval/episode_return at 1,000-4,000 steps, mean +/- std over the 24 runs of
# each variant) is printed at the end and saved to <out>/summary.md.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/batch_runs}
PY=${PYTHON:-.venv/bin/python}
export OMP_WAIT_POLICY=PASSIVE

for batch in true false; do
  for seeds in 0,1,2 3,4,5; do
    "$PY" -m trainers.train -m experiment=table4_3_angle hydra/launcher=batched threads=1 "seed=$seeds" \
      "collector.batch_runs=$batch" network.matmul_dtype=bfloat16 collector.total_frames=4000 \
      eval.interval=1000 eval.test_at_end=false logger.interval=250 checkpoint.interval=1000 \
      logger.progress_bar=false "hydra.sweep.dir=$OUT/$batch/seeds$seeds" >"$OUT-$batch-$seeds.log" 2>&1
  done
done

"$PY" - "$OUT" <<'EOF' | tee "$OUT/summary.md"
import statistics, sys
from pathlib import Path

out, steps = Path(sys.argv[1]), (1000, 2000, 3000, 4000)
print("| env steps | " + " | ".join(f"{s:,}" for s in steps) + " |")
print("|---|" + "---|" * len(steps))
for metric in ("success_rate", "episode_return"):
    for batch in ("true", "false"):
        curves = [
            dict((int(a), float(b)) for a, b, *_ in (line.split(",") for line in path.read_text().split()))
            for path in sorted((out / batch).glob(f"**/logs/scalars/eval/{metric}.csv"))
        ]
        cells = []
        for step in steps:
            values = [curve[step] for curve in curves if step in curve]
            cells.append(f"{statistics.mean(values):.2f} ± {statistics.pstdev(values):.2f} ({len(values)} runs)")
        print(f"| eval/{metric}, `batch_runs={batch}` | " + " | ".join(cells) + " |")
EOF
