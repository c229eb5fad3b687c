"""Many runs in one process: run-steps per second of K runs trained together against K separate processes.

Measured, on one machine in one invocation, for K in ``--runs``:

(a) the gradient step alone: K runs' ``SACLoss`` steps as one vmapped step (``trainers.multirun.StackedSAC``)
    against K single-run steps (``trainers.factory.make_update``) one after the other; run-updates per second;
(c) with ``--compile``: one run's step eager against ``torch.compile`` (the first calls, compilation included,
    and the steady rate), and after how many gradient steps compilation pays for itself;
(b) end to end (``--frames`` env steps per run, evaluation and test off): ``trainers.train.train_many`` with
    K runs in one process against the same K runs as separate ``python -m trainers.train`` processes,
    ``--parallel`` at a time (two on a 2-core machine); run-env-steps per second, wall clock included start-up;
    with ``--split P`` also the K runs as one sweep through the batched launcher, ``K / P`` runs per process and
    ``P`` processes at a time (``hydra.launcher.runs_per_process``, ``hydra.launcher.processes``: the same
    cores as the separate processes), the sweep listing each cell's seeds together so that they collect
    together.

Runs are the cells of one table (``--preset``, LASA Angle, 4 MP x phase cells x seeds), one torch thread per
process. ``python benchmarks/bench_runs_per_process.py --runs 1 3 --frames 400`` is a quick check.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from trainers import factory
from trainers.allocator import keep_freed_memory
from trainers.config import CONFIG_DIR, validate_config
from trainers.multirun import StackedSAC
from trainers.train import train_many

ROOT = Path(__file__).resolve().parent.parent
CELLS = [("vmp", "relu"), ("promp", "relu"), ("vmp", "linear"), ("promp", "linear")]


def cell_overrides(k: int, args) -> list[str]:
    mp, phase = CELLS[k % len(CELLS)]
    return [
        *([f"preset={args.preset}"] if args.preset else []),
        "dataset=angle",
        f"mp={mp}",
        f"phase={phase}",
        f"seed={k // len(CELLS)}",
        f"collector.total_frames={args.frames}",
        "eval.interval=0",
        "eval.test_at_end=false",
        "logger.progress_bar=false",
        "plan_cache_dir=null",
        "checkpoint.replay_buffer=false",
        f"logger.interval={args.frames}",
        f"checkpoint.interval={args.frames}",
        *args.override,
    ]


def compose_cells(k_runs: int, args, preset: str | None = None):
    """The first ``k_runs`` cells' configs, checked as the command line checks them."""
    if preset is not None:
        args = argparse.Namespace(**{**vars(args), "preset": preset})
    if args.frames == 0:  # (b) skipped: any valid budget, (a) never trains
        args = argparse.Namespace(**{**vars(args), "frames": 16})
    with initialize_config_dir(str(CONFIG_DIR), version_base=None):
        cfgs = [compose("train", overrides=cell_overrides(k, args)) for k in range(k_runs)]
    for cfg in cfgs:
        validate_config(cfg)
    return cfgs


def bench_update(k_runs: int, args) -> tuple[float, float, float]:
    """Run-updates per second (K single-run steps in a row, one stacked step; ``args.steps`` steps each) and the
    minor page faults per timed stacked step (per single-run step at K = 1)."""
    cfgs = compose_cells(k_runs, args)
    losses, actors, updates, batches = [], [], [], []
    for k, cfg in enumerate(cfgs):
        env = factory.make_env(cfg, num_envs=16, seed=k)
        torch.manual_seed(k)
        actor, critic = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target = factory.make_loss(cfg, actor, critic)
        updates.append(factory.make_update(cfg, loss, factory.make_optimizer(cfg, loss), target))
        losses.append(loss)
        actors.append(actor)
        rollout = env.rollout(16, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        batches.append(rollout[torch.randint(rollout.numel(), (cfg.optim.batch_size,))])

    def timed(step) -> tuple[float, float]:
        for _ in range(5):
            step()
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        start = time.perf_counter()
        for _ in range(args.steps):
            step()
        seconds = time.perf_counter() - start
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        return args.steps * k_runs / seconds, faults / args.steps

    separate, faults = timed(lambda: [update(batch) for update, batch in zip(updates, batches)])
    if k_runs == 1:
        return separate, separate, faults
    stacked = StackedSAC(losses, actors, lr=cfgs[0].optim.lr, tau=cfgs[0].loss.tau)
    batch = torch.stack(batches)
    return separate, *timed(lambda: stacked.update(batch))


def bench_compile(args) -> tuple[float, float, float]:
    """One run's gradient step eager and under ``torch.compile``: (eager updates/s, compiled updates/s,
    seconds of the first compiled calls, compilation included)."""
    (cfg,) = compose_cells(1, args, preset=args.compile_preset)
    rates = []
    first = 0.0
    for enabled in (False, True):
        cfg.compile.enabled = enabled
        env = factory.make_env(cfg, num_envs=16, seed=0)
        torch.manual_seed(0)
        actor, critic = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target = factory.make_loss(cfg, actor, critic)
        update = factory.make_update(cfg, loss, factory.make_optimizer(cfg, loss), target)
        rollout = env.rollout(16, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        batches = [rollout[torch.randint(rollout.numel(), (cfg.optim.batch_size,))] for _ in range(2)]
        start = time.perf_counter()
        for batch in batches * 3:  # compiles on the first call, may recompile once more
            update(batch)
        if enabled:
            first = time.perf_counter() - start
        start = time.perf_counter()
        for i in range(args.steps * 4):
            update(batches[i % 2])
        rates.append(args.steps * 4 / (time.perf_counter() - start))
    return rates[0], rates[1], first


def bench_one_process(k_runs: int, args, root: Path, *extra: str) -> float:
    """Run-env-steps per second of K runs in one process (``train_many``), start-up included."""
    cfgs = compose_cells(k_runs, argparse.Namespace(**{**vars(args), "override": [*args.override, *extra]}))
    start = time.perf_counter()
    train_many([(cfg, root / f"together-{k_runs}{''.join(extra)}" / str(k)) for k, cfg in enumerate(cfgs)])
    return k_runs * args.frames / (time.perf_counter() - start)


def bench_end_to_end(k_runs: int, args, root: Path) -> tuple[float, float]:
    """Run-env-steps per second: (K separate processes, ``args.parallel`` at a time; K runs in one process)."""
    together = bench_one_process(k_runs, args, root, *args.together_override)

    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    commands = [
        [
            sys.executable,
            "-m",
            "trainers.train",
            *cell_overrides(k, args),
            *args.separate_override,
            f"hydra.run.dir={root}/alone-{k_runs}/{k}",
        ]
        for k in range(k_runs)
    ]
    start = time.perf_counter()
    running: list[subprocess.Popen] = []
    finished: list[subprocess.Popen] = []
    for command in commands:
        if len(running) == args.parallel:
            finished.append(running.pop(0))
            finished[-1].wait()
        running.append(
            subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        )
    for process in running:
        process.wait()
    separate = k_runs * args.frames / (time.perf_counter() - start)
    # a process that failed would report a rate for work it never did
    failed = [" ".join(p.args[3:7]) for p in finished + running if p.returncode != 0]
    if failed:
        raise SystemExit(f"separate runs failed: {failed}")
    return separate, together


def bench_split(k_runs: int, args, root: Path) -> float:
    """Run-env-steps per second of the K runs as one sweep, ``K / args.split`` per process, ``args.split``
    processes at a time (``python -m trainers.train -m ... hydra/launcher=batched``), start-up included."""
    seeds = ",".join(str(seed) for seed in range(k_runs // len(CELLS)))
    common = [o for o in cell_overrides(0, args) if not o.startswith(("mp=", "phase=", "seed="))]
    command = [
        sys.executable,
        "-m",
        "trainers.train",
        "-m",
        *common,
        # cell by cell, seeds innermost: a process's share is whole cells, whose runs collect together
        f"mp={','.join(sorted({mp for mp, _ in CELLS}, reverse=True))}",
        f"phase={','.join(sorted({phase for _, phase in CELLS}, reverse=True))}",
        f"seed={seeds}",
        "hydra/launcher=batched",
        f"hydra.launcher.runs_per_process={k_runs // args.split}",
        f"hydra.launcher.processes={args.split}",
        f"hydra.sweep.dir={root}/split-{k_runs}",
    ]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"the split sweep failed:\n{done.stderr[-3000:]}")
    return k_runs * args.frames / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 3, 12], help="K, runs per process")
    parser.add_argument("--preset", default="quality", help="configs/preset/ of every run")
    parser.add_argument("--steps", type=int, default=50, help="gradient steps per run timed in (a)")
    parser.add_argument(
        "--frames", type=int, default=2000, help="env steps per run in (b), a multiple of 16; 0 skips"
    )
    parser.add_argument("--parallel", type=int, default=2, help="separate processes at a time in (b)")
    parser.add_argument(
        "--split",
        type=int,
        default=0,
        help="(b) also as P batched processes of K / P runs, P at a time (K a multiple of 4 and of P); 0: not",
    )
    parser.add_argument("--override", nargs="*", default=[], help="hydra overrides for every run")
    parser.add_argument(
        "--together-override",
        nargs="*",
        default=[],
        help="(b): further overrides of the K runs in one process only",
    )
    parser.add_argument(
        "--separate-override",
        nargs="*",
        default=[],
        help="(b): further overrides of the separate processes only, e.g. compile.enabled=true: their step "
        "compiled, as runs of the thesis's 500k steps compile it (compile.enabled=auto)",
    )
    parser.add_argument("--compile", action="store_true", help="(c): torch.compile's gain and its break-even")
    parser.add_argument(
        "--batch-runs-ab",
        action="store_true",
        help="(b) as one process with collector.batch_runs false then true, back to back (no separate processes)",
    )
    parser.add_argument(
        "--compile-preset",
        default="",
        help="preset of (c) ('' : Table A.1's 256 x 256, what the 500k runs use)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    # (a) in this process as the trainer runs: with the allocator its config asks for (the processes of (b)
    # set it themselves); glibc's setting cannot be undone, so an A/B takes two invocations
    kept = compose_cells(1, args)[0].keep_freed_memory and keep_freed_memory()
    print(
        f"# runs per process, preset={args.preset or 'Table A.1'}, LASA Angle cells; (a) on 1 torch thread; (b) "
        "as configured (threads=auto: 1 per single run, the cores for a group); "
        f"keep_freed_memory={kept}"
        + (f"; (b)'s one process: {' '.join(args.together_override)}" * bool(args.together_override))
        + (f"; (b)'s separate processes: {' '.join(args.separate_override)}" * bool(args.separate_override))
    )
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}\n"
    )
    print(
        "| K | (a) run-updates/s, K steps in a row | (a) one stacked step | ratio | page faults per stacked step |"
    )
    print("|---|---|---|---|---|")
    for k_runs in args.runs:
        separate, stacked, faults = bench_update(k_runs, args)
        print(
            f"| {k_runs} | {separate:.0f} | {stacked:.0f} | {stacked / separate:.2f} | {faults:.0f} |",
            flush=True,
        )
    if args.compile:
        eager, compiled, first = bench_compile(args)
        gain = 1 / eager - 1 / compiled  # seconds saved per update
        print(
            f"\n| (c) one run's gradient step, preset={args.compile_preset or 'Table A.1'} | updates/s | first 6 calls (s) |"
        )
        print("|---|---|---|")
        print(f"| eager | {eager:.0f} | |")
        print(f"| torch.compile | {compiled:.0f} ({compiled / eager:.2f}x) | {first:.1f} |")
        if gain > 0:
            print(f"\ncompilation pays off after about {first / gain:,.0f} gradient steps", flush=True)
    if not args.frames:
        return
    if args.batch_runs_ab:
        print(
            "\n| K | (b) K runs in one process, run-env-steps/s: collector.batch_runs=false | true | ratio |"
        )
        print("|---|---|---|---|")
        with tempfile.TemporaryDirectory() as tmp:
            for k_runs in args.runs:
                rates = [
                    bench_one_process(k_runs, args, Path(tmp), f"collector.batch_runs={on}")
                    for on in ("false", "true")
                ]
                print(
                    f"| {k_runs} | {rates[0]:.0f} | {rates[1]:.0f} | {rates[1] / rates[0]:.2f} |", flush=True
                )
        return
    split = f" | {args.split} processes of K / {args.split} runs | ratio" if args.split else ""
    print(
        f"\n| K | (b) run-env-steps/s, K processes {args.parallel} at a time | K runs in one process | ratio{split} |"
    )
    print("|---|---|---|---|" + ("---|---|" if args.split else ""))
    with tempfile.TemporaryDirectory() as tmp:
        for k_runs in args.runs:
            separate, together = bench_end_to_end(k_runs, args, Path(tmp))
            row = f"| {k_runs} | {separate:.0f} | {together:.0f} | {together / separate:.2f}"
            if args.split and k_runs % len(CELLS) == 0 and k_runs % args.split == 0:
                shared = bench_split(k_runs, args, Path(tmp))
                row += f" | {shared:.0f} | {shared / separate:.2f}"
            elif args.split:
                row += " | | "
            print(row + " |", flush=True)


if __name__ == "__main__":
    main()
