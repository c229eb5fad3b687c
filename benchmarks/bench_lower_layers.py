"""The three lower layers against each other and against plain batched torch: time per conditioned batch.

Issue 12 asks VMP and ProDMP to stay within 1.5x of ProMP's time per conditioned trajectory, and each to be at
least as fast as a plain batched torch implementation of the same conditioning (benchmarks/plain_torch.py:
explicit observation matrix, ``torch.linalg.solve``, ``searchsorted``; checked against hvmp's means before
anything is timed). One unit of work is bench_primitives.py's (condition on two via points, decode the mean
at 200 phases, under ``torch.no_grad()`` and ``hvmp.validation(False)``), for a phase grid shared by the batch
and one grid per trajectory (the layout the environment decodes segments in). All six implementations
alternate repeat by repeat, so that a shared machine's load falls on all alike; the tables report medians.

    .venv/bin/python benchmarks/bench_lower_layers.py                # B = 256 and 4096, 1 thread
    .venv/bin/python benchmarks/bench_lower_layers.py --quick
    .venv/bin/python benchmarks/bench_lower_layers.py --batches 1 16 256 4096 --compile

hvmp solves every conditioning in float64 (``hvmp.promp.SOLVE_DTYPE``: in float32, two via points close in
phase miss the second one), the plain versions in float32. ``hvmp float32 solve`` is hvmp with
``SOLVE_DTYPE = torch.float32``, like for like in dtype with the plain versions, timed in the same alternation.

``--compile`` adds hvmp's and the plain versions' calls compiled with ``torch.compile(dynamic=False)`` (inductor;
one compilation per batch size, layout and layer, its time printed), timed in the same alternation: hvmp's
primitives trace into one graph (tests/test_compile.py), so a user who compiles the code around them gets
the conditioning fused as well.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time

import torch

import hvmp
from hvmp.data import load_dataset

try:  # run as a script from the project root or from benchmarks/
    from benchmarks import plain_torch
except ImportError:
    import plain_torch


def conditioned_mean(impl, model, name, z_via, y_via, z):
    """One unit of work: hvmp's ``condition(...).mean(z)`` or the plain torch version of it."""
    if impl == "hvmp float32 solve":
        default, hvmp.promp.SOLVE_DTYPE = hvmp.promp.SOLVE_DTYPE, torch.float32
        try:
            return model.condition(z_via, y_via).mean(z)
        finally:
            hvmp.promp.SOLVE_DTYPE = default
    if impl.startswith("hvmp"):
        return model.condition(z_via, y_via).mean(z)
    return plain_torch.MEANS[name](model, z_via, y_via, z)


def _check_compiled(compiled: torch.Tensor, eager: torch.Tensor, impl: str, name: str) -> None:
    """The compiled mean is the eager one: 99.9 % of the values within 1e-3. Not all: via points near z = 0
    make ProDMP's system ill-conditioned (its basis vanishes there), and there float32 rounding in another
    order moves the means apart (up to ~6e-3 in a few of 4096 trajectories; both are that far from float64)."""
    close = ((compiled - eager).abs() <= 1e-3 + 1e-3 * eager.abs()).float().mean().item()
    if close < 0.999:
        raise SystemExit(f"{impl} {name}: only {100 * close:.2f} % of the compiled mean within 1e-3 of eager")


class Compiled:
    """``torch.compile``'d units of work, one per (implementation, layer, layout, batch size), compiled at
    their first call; ``seconds`` records how long each first call took."""

    def __init__(self):
        # one code object (conditioned_mean) serves every cell: let each keep its own compiled graph
        torch._dynamo.config.recompile_limit = 10_000
        torch._dynamo.config.accumulated_recompile_limit = 10_000
        self.functions: dict[tuple, object] = {}
        self.seconds: dict[tuple, float] = {}

    def __call__(self, key: tuple, *args):
        if key not in self.functions:
            self.functions[key] = torch.compile(conditioned_mean, dynamic=False)
            start = time.perf_counter()
            out = self.functions[key](*args)
            self.seconds[key] = time.perf_counter() - start
            return out
        return self.functions[key](*args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 4096], help="batch sizes B")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--repeats", type=int, default=7, help="alternating repeats (default 7)")
    parser.add_argument("--n-basis", type=int, default=20, help="basis functions per DoF (default 20)")
    parser.add_argument("--quick", action="store_true", help="a tiny run in seconds: proves the script works")
    parser.add_argument("--compile", action="store_true", help="also time both implementations compiled")
    args = parser.parse_args()
    if args.quick:
        args.batches, args.repeats = [64], 2
    torch.set_num_threads(args.threads)
    demos = load_dataset("angle").standardize()
    models = {
        cls.__name__: cls.from_demos(demos, n_basis=args.n_basis).to(dtype=torch.float32)
        for cls in (hvmp.ProMP, hvmp.VMP, hvmp.ProDMP)
    }
    print(
        f"# condition on 2 via points + decode 200 phases, float32, LASA Angle, K = {args.n_basis}; torch "
        f"{torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}, load "
        f"average {os.getloadavg()[0]:.2f}; median of {args.repeats} alternating repeats\n"
    )
    grid = torch.linspace(0.0, 1.0, 200)
    plain_torch.check_against_hvmp(models, grid)
    plain_torch.check_against_hvmp(models, grid.expand(64, -1))
    impls = ("hvmp", "hvmp float32 solve", "plain") + (
        ("hvmp compiled", "plain compiled") if args.compile else ()
    )
    compiled = Compiled()
    lines = {impl: [] for impl in impls}
    for batch in args.batches:
        generator = torch.Generator().manual_seed(0)
        z0 = 0.5 * torch.rand(batch, generator=generator)
        z_via = torch.stack([z0, z0 + 0.1 + 0.4 * torch.rand(batch, generator=generator)], -1)
        layouts = {"shared [n_z]": grid, "per trajectory [B, n_z]": grid.expand(batch, -1)}
        calls = max(3, 4000 // batch)
        times: dict[tuple[str, str], list[float]] = {}
        with torch.no_grad(), hvmp.validation(False):
            targets = {name: model.mean(z_via) + 0.1 for name, model in models.items()}
            for repeat in range(args.repeats):
                for layout, z in layouts.items():
                    for name, model in models.items():
                        for impl in impls:
                            args_ = (impl, model, name, z_via, targets[name], z)
                            call = conditioned_mean
                            if impl.endswith("compiled"):
                                call = functools.partial(compiled, (impl, name, layout, batch))
                                if repeat == 0:  # the compiled mean is the eager one
                                    _check_compiled(call(*args_), conditioned_mean(*args_), impl, name)
                            call(*args_)  # warm
                            start = time.perf_counter()
                            for _ in range(calls):
                                call(*args_)
                            times.setdefault((impl, layout, name), []).append(
                                (time.perf_counter() - start) / calls
                            )
        for layout in layouts:
            for impl in impls:
                # hvmp's rows against its ProMP; the plain rows against hvmp's row of the same mode; the float32
                # solve's against the plain row (> 1: hvmp faster)
                ours = "hvmp compiled" if impl.endswith("compiled") else "hvmp"
                base = statistics.median(times[(ours, layout, "ProMP")])
                cells = []
                for name in models:
                    t = statistics.median(times[(impl, layout, name)])
                    if impl == "hvmp float32 solve":
                        ratio = statistics.median(times[("plain", layout, name)]) / t
                    else:
                        ratio = (
                            t / base if impl == ours else t / statistics.median(times[(ours, layout, name)])
                        )
                    cells.append(f"{1e3 * t:.2f} ms ({ratio:.2f}x)")
                lines[impl].append(f"| {batch} | {layout} | " + " | ".join(cells) + " |")
    titles = {
        "hvmp": "hvmp, time per call (in brackets: / hvmp ProMP's on the same layout)",
        "hvmp float32 solve": "hvmp with SOLVE_DTYPE = float32, time per call (in brackets: plain torch's time / this; "
        "> 1: hvmp is faster)",
        "plain": "plain batched torch, time per call (in brackets: / hvmp's for the same layer; > 1: hvmp is faster)",
        "hvmp compiled": "hvmp compiled, time per call (in brackets: / compiled hvmp ProMP's on the same layout)",
        "plain compiled": "plain batched torch compiled (in brackets: / compiled hvmp's; > 1: hvmp is faster)",
    }
    for impl in impls:
        print(("\n" if impl != "hvmp" else "") + titles[impl] + "\n")
        print("| B | phase grid | " + " | ".join(models) + " |")
        print("|---|---|" + "---|" * len(models))
        print("\n".join(lines[impl]))
    if compiled.seconds:
        for impl in impls[2:]:
            seconds = [s for key, s in compiled.seconds.items() if key[0] == impl]
            print(
                f"\n{impl}: first call (compiling) {statistics.median(seconds):.1f} s median, "
                f"{min(seconds):.1f}-{max(seconds):.1f} s over {len(seconds)} cells"
            )


if __name__ == "__main__":
    main()
