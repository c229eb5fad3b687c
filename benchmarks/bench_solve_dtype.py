"""What solving the conditioning in float64 costs the environment: macro steps with ``hvmp.promp.SOLVE_DTYPE``
float32 (the old solve) against float64 (the default), alternating repeat by repeat.

    .venv/bin/python benchmarks/bench_solve_dtype.py          # BendedLine, sigmoid phase, preset=quality's env
    .venv/bin/python benchmarks/bench_solve_dtype.py --quick

One thread; N = 1 and 16 environments (the single run and ``preset=quality``'s batch); 100 random actions per
repeat, median of 5 repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from hydra import compose, initialize_config_dir

import hvmp.promp
from trainers import factory

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a tiny run in seconds: proves the script works")
    args = parser.parse_args()
    repeats, steps = (2, 5) if args.quick else (5, 100)
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfgs = {
            mp: compose(
                "train", overrides=["preset=quality", f"mp={mp}", "phase=sigmoid", "dataset=bendedline"]
            )
            for mp in ("promp", "vmp")
        }
    print(
        f"# env macro step, BendedLine, sigmoid phase, preset=quality env; 1 thread, load {os.getloadavg()[0]:.2f}\n"
    )
    print("| MP | N | float32 solve | float64 solve | ratio |")
    print("|---|---|---|---|---|")
    for mp, cfg in cfgs.items():
        for n in (1, 16):
            env = factory.make_env(cfg, num_envs=n, seed=0)
            td = env.reset()
            times: dict[torch.dtype, list[float]] = {torch.float32: [], torch.float64: []}
            for rep in range(repeats):
                for solve in times:
                    hvmp.promp.SOLVE_DTYPE = solve
                    generator = torch.Generator().manual_seed(rep)
                    actions = [torch.rand(n, 4, generator=generator) * 2 - 1 for _ in range(steps)]
                    start = time.perf_counter()
                    for action in actions:
                        td["action"] = action
                        _, td = env.step_and_maybe_reset(td)
                    times[solve].append((time.perf_counter() - start) / steps)
            hvmp.promp.SOLVE_DTYPE = torch.float64
            narrow, wide = (statistics.median(times[d]) for d in (torch.float32, torch.float64))
            print(f"| {mp} | {n} | {1e3 * narrow:.2f} ms | {1e3 * wide:.2f} ms | {wide / narrow:.2f}x |")


if __name__ == "__main__":
    main()
