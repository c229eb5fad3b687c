"""One iteration of the training loop, part by part: collector step, episode accounting and replay write,
batch sample, gradient step.

The loop is ``trainers.train``'s own (its ``_Run`` holds the collector, buffer, sampler and update the trainer
builds from the config), timed with a host clock around each part (after a device sync on CUDA). Table A.1's
settings on LASA Angle, VMP, ReLU phase unless overridden:

    .venv/bin/python benchmarks/profile_loop.py
    .venv/bin/python benchmarks/profile_loop.py network.matmul_dtype=bfloat16
    .venv/bin/python benchmarks/profile_loop.py preset=quality --blocks 3

The first ``collector.init_random_frames`` (256 here) transitions fill the buffer; then 100 iterations warm up
and ``--blocks`` blocks of ``--iterations`` iterations are timed; the table shows each part's median over the
blocks.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from trainers.config import CONFIG_DIR, resolve_device, validate_config
from trainers.train import _Run

TASK = ["dataset=angle", "mp=vmp", "phase=relu"]
PARTS = ("collector step (policy + env)", "episode accounting + replay write", "sample", "gradient step")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="*", help="hydra overrides of the trained config")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks (default 5)")
    parser.add_argument("--iterations", type=int, default=200, help="iterations per block (default 200)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    fixed = ["collector.init_random_frames=256", "collector.total_frames=10_000_000", "eval.interval=0"]
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose(
            "train", overrides=[*TASK, *fixed, "logger=none", "logger.progress_bar=false", *args.overrides]
        )
    validate_config(cfg)
    device = resolve_device(cfg.device)
    run = _Run(cfg, Path(tempfile.mkdtemp(prefix="profile_loop_")), device)
    batches = iter(run.collector)

    def clock() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    def iteration(update: bool = True) -> tuple[float, ...]:
        t0 = clock()
        batch = next(batches)
        t1 = clock()
        run.collect(batch)
        if not update:
            return ()
        t2 = clock()
        sample = run.sample()
        t3 = clock()
        run.update(sample)
        return t1 - t0, t2 - t1, t3 - t2, clock() - t3

    while run.frames < cfg.collector.init_random_frames:
        iteration(update=False)
    for _ in range(100):
        iteration()
    blocks = []
    for _ in range(args.blocks):
        sums = [0.0] * len(PARTS)
        for _ in range(args.iterations):
            for index, seconds in enumerate(iteration()):
                sums[index] += seconds
        blocks.append([1e3 * total / args.iterations for total in sums])
    run.collector.shutdown()
    medians = [statistics.median(block[index] for block in blocks) for index in range(len(PARTS))]
    print(f"# one training iteration, overrides {' '.join(args.overrides) or '(none: Table A.1)'}")
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}, "
        f"load average {os.getloadavg()[0]:.2f}; median of {args.blocks} blocks of {args.iterations}\n"
    )
    print("| " + " | ".join(PARTS) + " | iteration |")
    print("|" + "---|" * (len(PARTS) + 1))
    print("| " + " | ".join(f"{value:.2f} ms" for value in medians) + f" | {sum(medians):.2f} ms |")


if __name__ == "__main__":
    main()
