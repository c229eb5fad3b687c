"""Why a compiled gradient step was slower than an eager one on this CPU, and what ``compile.recompute`` changes.

Until session 10 the compiled SAC step measured slower than the eager one on the 2-core CI machine
(benchmarks/README.md, ``bench_runs_per_process.py --compile``): inductor's kernels that write boolean masks.
This script shows it, in two parts:

(a) one elementwise comparison, ``x <= 0`` over 131,072 float32 values, eager against compiled, writing a
    boolean result and (for contrast) a float32 one: on the CI machine's CPU inductor's vectorized boolean
    store is an order of magnitude slower than eager torch, its float store is not;
(b) the SAC step at Table A.1's 256 x 256 (``network.matmul_dtype`` of ``--matmul-dtype``): eager, compiled as
    AOTAutograd partitions it by default, and compiled with ``compile.recompute`` (the trainer's default),
    each compiled one profiled with inductor's kernel profiling (its generated kernels by time per step). By
    default AOTAutograd saves ReLU's backward masks as booleans, so the kernels that write them
    (``..._threshold_backward...``) lead the table; recomputed in the backward, they vanish.

    .venv/bin/python benchmarks/profile_compile.py            # (a) and (b), 1 thread
    .venv/bin/python benchmarks/profile_compile.py --quick    # (a) only, seconds
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
import torch._inductor.config as inductor_config
from hydra import compose, initialize_config_dir
from torch.profiler import ProfilerActivity, profile

from trainers import factory
from trainers.config import CONFIG_DIR


def _per_call_us(fn, *args, calls: int = 100, repeats: int = 5) -> float:
    for _ in range(10):
        fn(*args)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn(*args)
        times.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(times)


def comparison_table() -> None:
    x = torch.randn(131_072)
    kernels = {
        "x <= 0 -> bool": lambda v: v <= 0,
        "(x <= 0) as float32": lambda v: (v <= 0).to(v.dtype),
        "relu(x) (float32 out)": torch.relu,
    }
    print("(a) one elementwise kernel over 131,072 float32 values, us per call (median of 5 x 100)\n")
    print("| kernel | eager | compiled | compiled / eager |")
    print("|---|---|---|---|")
    for name, fn in kernels.items():
        eager, compiled = _per_call_us(fn, x), _per_call_us(torch.compile(fn), x)
        print(f"| {name} | {eager:.1f} | {compiled:.1f} | {compiled / eager:.2f}x |", flush=True)


def compiled_step_kernels(matmul_dtype: str, top: int) -> None:
    inductor_config.cpp.enable_kernel_profile = True  # each generated kernel a profiler event
    with initialize_config_dir(str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["dataset=angle", f"network.matmul_dtype={matmul_dtype}"])
    env = factory.make_env(cfg, num_envs=16, seed=0)
    rollout = env.rollout(16, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
    batch = rollout[torch.randint(rollout.numel(), (cfg.optim.batch_size,))]
    variants = {
        "eager": (False, False),
        "compiled": (True, False),
        "compiled, compile.recompute": (True, True),
    }
    updates, step_ms = {}, {}
    for name, (enabled, recompute) in variants.items():
        cfg.compile.enabled, cfg.compile.recompute = enabled, recompute
        # dynamo caches compiled code per function, and its guards do not look at the partitioner's
        # settings: without a reset the second compiled variant would reuse the first one's graphs
        torch._dynamo.reset()
        torch.manual_seed(0)
        actor, critic = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target = factory.make_loss(cfg, actor, critic)
        updates[name] = factory.make_update(cfg, loss, factory.make_optimizer(cfg, loss), target)
        for _ in range(6):  # compiles (and may recompile once) on the first calls
            updates[name](batch)
    for _ in range(3):  # the variants alternate, so that a shared machine's load falls on all alike
        for name, update in updates.items():
            step_ms.setdefault(name, []).append(_per_call_us(update, batch, calls=20, repeats=1) / 1e3)
    print(
        f"\n(b) one SAC step at Table A.1's 256 x 256, network.matmul_dtype={matmul_dtype}, ms (median of 3 x 20)\n"
    )
    print("| step | ms | eager / this | inductor's kernels, ms per step (profiled) |")
    print("|---|---|---|---|")
    eager = statistics.median(step_ms["eager"])
    tables = {}
    for name, update in updates.items():
        kernels = ""
        if name != "eager":
            steps = 10
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(steps):
                    update(batch)
            events = [e for e in prof.key_averages() if e.key.startswith("graph_") and "cpp_fused" in e.key]
            events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
            kernels = f"{sum(e.self_cpu_time_total for e in events) / steps / 1e3:.2f}"
            tables[name] = [
                (
                    e.key.split("_cpp_fused_", 1)[-1][:60],
                    e.self_cpu_time_total / steps / 1e3,
                    e.count // steps,
                )
                for e in events[:top]
            ]
        ms = statistics.median(step_ms[name])
        print(f"| {name} | {ms:.2f} | {eager / ms:.2f}x | {kernels} |")
    for name, rows in tables.items():
        print(f"\n{name}: the largest generated kernels\n")
        print("| kernel | ms per step | calls per step |")
        print("|---|---|---|")
        for kernel, ms, calls in rows:
            print(f"| {kernel} | {ms:.3f} | {calls} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--matmul-dtype", default="bfloat16", choices=["float32", "bfloat16"])
    parser.add_argument("--top", type=int, default=8, help="kernels listed in (b)")
    parser.add_argument("--quick", action="store_true", help="(a) only")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"# torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}\n"
    )
    comparison_table()
    if not args.quick:
        compiled_step_kernels(args.matmul_dtype, args.top)


if __name__ == "__main__":
    main()
