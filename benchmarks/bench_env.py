"""Macro steps per second of the via-point environment (issue 3), beside its gymnasium view, in one run.

One macro step is what an agent's action costs: map the action to a via point, condition the lower layer on
the particle and the via point, decode the segment at ``n_samples`` phases and check it for collisions.

* Batched: ``envs.make_env(num_envs=N)`` for N in {1, 64, 1024, 16384}, driven the way a TorchRL collector
  drives it, ``env.step_and_maybe_reset(td)`` with uniform random actions (finished episodes restart through
  partial resets inside the timed loop).
* ``--compile``: the same batch with its dynamics compiled (``ViaPointEnv.compile()``, inductor, one
  compilation per batch size, its time reported), as the trainer's ``compile.env`` runs it.
* Gymnasium view: ``envs.ViaPointGymEnv`` stepped one environment at a time with ``action_space.sample()``
  and ``reset()`` at the end of each episode, the loop stable-baselines3 runs.

Both on LASA Angle with the ReLU phase, for ProMP and VMP, with ``torch.set_num_threads(--threads)`` (2 by
default). Every cell warms up, then repeats for at least ``--min-time`` seconds; the table reports the median
step. Memory: the bytes of environment state per episode (exact), and the peak resident memory per episode of
a fresh process that runs the batch (``--memory``; Linux only).

``--tables rates`` gives the success and collision rates of the zero action (the nominal motion) and of uniform
random actions, on every dataset x MP x phase, over ``--rate-envs`` first episodes each: the numbers
docs/environment.md quotes for the calibration of the defaults.

Run ``python benchmarks/bench_env.py --help`` for the flags; ``--quick`` finishes in seconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

import envs

BATCHES = (1, 64, 1024, 16384)
QUICK_BATCHES = (1, 64)
MPS = ("promp", "vmp")
DATASET, PHASE = "angle", "relu"
#: the issue's targets, checked at the largest batch
TARGET_RATE = 3e5
TARGET_VS_GYM = 1000.0


def median_call(fn: Callable[[], object], min_time: float, warmup: int = 2) -> tuple[float, float]:
    """Median wall-clock and CPU seconds per call of ``fn`` over at least ``min_time`` s (and 3 calls).

    CPU time sums all threads; on a machine shared with other jobs it shows the work a step costs when the
    wall clock mostly shows the wait for a core.
    """
    for _ in range(warmup):
        fn()
    wall, cpu, start = [], [], time.perf_counter()
    while len(wall) < 3 or time.perf_counter() - start < min_time:
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def batched_step(mp: str, n: int, compile: bool = False) -> tuple[Callable[[], object], envs.ViaPointEnv]:
    env = envs.make_env(DATASET, mp=mp, phase=PHASE, num_envs=n, seed=0)
    if compile:
        env.compile()  # compiled at the first step (timed by the caller)
    g = torch.Generator().manual_seed(0)
    td = env.reset()

    def step():
        nonlocal td
        td["action"] = torch.rand(n, 4, generator=g) * 2 - 1
        _, td = env.step_and_maybe_reset(td)

    return step, env


def gym_step(mp: str) -> Callable[[], object]:
    env = envs.ViaPointGymEnv(dataset=DATASET, mp=mp, phase=PHASE)
    env.reset(seed=0)
    env.action_space.seed(0)

    def step():
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()

    return step


def state_bytes(env: envs.ViaPointEnv) -> int:
    return sum(v.numel() * v.element_size() for v in env._s.values())


def _peak_rss() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("VmHWM not found in /proc/self/status")


def peak_memory(mp: str, n: int) -> int:
    """Peak RSS growth (bytes) of a fresh process from building a 1-env batch to running an n-env batch."""
    code = (
        "import sys, torch, envs\n"
        f"sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
        "from bench_env import _peak_rss\n"
        f"torch.set_num_threads(1)\n"
        f"e = envs.make_env({DATASET!r}, mp={mp!r}, phase={PHASE!r}, num_envs=1, seed=0); e.rollout(3)\n"
        "base = _peak_rss()\n"
        f"e = envs.make_env({DATASET!r}, mp={mp!r}, phase={PHASE!r}, num_envs={n}, seed=0)\n"
        "e.rollout(3, break_when_any_done=False)\n"
        "print(_peak_rss() - base)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


def throughput(args) -> None:
    batches = QUICK_BATCHES if args.quick else BATCHES
    print(
        f"## Macro steps per second: {DATASET}, {PHASE} phase, random actions, {torch.get_num_threads()} threads\n"
    )
    header = "| N | MP | macro steps/s | ms per step | CPU ms per step | x gymnasium view | state bytes/env |"
    if args.memory:
        header += " peak RSS bytes/env |"
    if args.compile:
        header += " compiled: macro steps/s | x eager | compiling s |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    results = {}
    for mp in MPS:
        seconds, cpu = median_call(gym_step(mp), args.min_time)
        gym_rate = results[mp, "gym"] = 1.0 / seconds
        row = f"| 1 (gymnasium view) | {mp} | {gym_rate:,.0f} | {1e3 * seconds:.2f} | {1e3 * cpu:.2f} | 1 | |"
        print(row + (" |" if args.memory else ""), flush=True)
        for n in batches:
            step, env = batched_step(mp, n)
            seconds, cpu = median_call(step, args.min_time)
            rate = results[mp, n] = n / seconds
            row = f"| {n:,} | {mp} | {rate:,.0f} | {1e3 * seconds:.2f} | {1e3 * cpu:.2f} | {rate / gym_rate:,.0f} | "
            row += f"{state_bytes(env) / n:,.0f} |"
            if args.memory:
                row += f" {peak_memory(mp, n) / n:,.0f} |" if n >= 64 else " |"
            if args.compile:
                step, env = batched_step(mp, n, compile=True)
                start = time.perf_counter()
                step()
                compiling = time.perf_counter() - start
                compiled = n / median_call(step, args.min_time)[0]
                row += f" {compiled:,.0f} | {compiled / rate:.2f} | {compiling:.1f} |"
            print(row, flush=True)
    if not args.quick:
        n = batches[-1]
        print(
            f"\nTargets at N = {n:,} (issue 3): >= {TARGET_RATE:,.0f} macro steps/s, >= {TARGET_VS_GYM:,.0f}x the view"
        )
        for mp in MPS:
            rate, ratio = results[mp, n], results[mp, n] / results[mp, "gym"]
            verdict = "met" if rate >= TARGET_RATE and ratio >= TARGET_VS_GYM else "MISSED"
            print(f"- {mp}: {rate:,.0f} macro steps/s, {ratio:,.0f}x: {verdict}")


def first_episode_rates(env: envs.ViaPointEnv, policy: Callable[[int], torch.Tensor], max_steps: int = 200):
    """Success and collision rates over each environment's first episode."""
    n = env.batch_size[0]
    td = env.reset()
    finished = torch.zeros(n, dtype=torch.bool)
    success, collision = finished.clone(), finished.clone()
    for _ in range(max_steps):
        td["action"] = policy(n)
        nxt = env.step(td)["next"]
        ends = nxt["done"][:, 0] & ~finished
        success |= ends & nxt["success"][:, 0]
        collision |= ends & nxt["collision"][:, 0]
        finished |= ends
        if bool(finished.all()):
            break
        td = env.step_mdp(td.set("next", nxt))
    return float(success.float().mean()), float(collision.float().mean())


def rates(args) -> None:
    n = args.rate_envs
    print(
        f"\n## First-episode outcomes over {n:,} episodes (seed 0): zero action vs uniform random actions\n"
    )
    print("| dataset | MP | phase | zero: success | zero: collision | random: success | random: collision |")
    print("|---|---|---|---|---|---|---|")
    g = torch.Generator().manual_seed(1)
    for dataset in ("lshape", "angle", "sine", "bendedline"):
        for mp in MPS:
            for phase in ("linear", "relu", "sigmoid", "exp"):
                env = envs.make_env(dataset, mp=mp, phase=phase, num_envs=n, seed=0)
                zero = first_episode_rates(env, lambda k: torch.zeros(k, 4))
                env.set_seed(0)
                rand = first_episode_rates(env, lambda k: torch.rand(k, 4, generator=g) * 2 - 1)
                print(
                    f"| {dataset} | {mp} | {phase} | {zero[0]:.2f} | {zero[1]:.2f} | {rand[0]:.2f} | {rand[1]:.2f} |"
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds each cell repeats for")
    parser.add_argument("--quick", action="store_true", help="N in {1, 64}, short cells: a smoke run")
    parser.add_argument("--memory", action="store_true", help="measure peak RSS per env in subprocesses")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also each batch with its dynamics compiled (ViaPointEnv.compile)",
    )
    parser.add_argument(
        "--tables",
        nargs="+",
        choices=("throughput", "rates"),
        default=["throughput"],
        help="throughput: the speed table (default); rates: the zero/random-action outcome table",
    )
    parser.add_argument("--rate-envs", type=int, default=4096, help="episodes per cell of the outcome table")
    args = parser.parse_args()
    if args.quick:
        args.min_time, args.rate_envs = min(args.min_time, 0.2), min(args.rate_envs, 256)
    torch.set_num_threads(args.threads)
    if args.compile:  # every cell's environment compiles the same method: let each keep its own graph
        torch._dynamo.config.recompile_limit = 64
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, torch.set_num_threads({args.threads}), load average {load:.1f} "
        "(timings on a busy machine are noisy)\n"
    )
    with torch.no_grad():
        if "throughput" in args.tables:
            throughput(args)
        if "rates" in args.tables:
            rates(args)


if __name__ == "__main__":
    main()
