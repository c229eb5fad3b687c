"""Conditioned-trajectory throughput: hvmp against movement-primitives and mp-pytorch (issue 2, section 5).

One unit of work is what an environment step does for every parallel environment: condition a primitive on
two via points (the first at the current phase, the second later) and decode the mean trajectory at 200
phases. All three libraries get the same problem: LASA Angle in canonical space, 2 DoF, K normalized RBFs per
DoF with the same centers and width, the same weight distribution, the same via points.

* hvmp ProMP and VMP: ``mp.condition(z_via, y_via).mean(z)`` over the whole batch at once, inside
  ``torch.no_grad()`` and ``hvmp.validation(False)``, the two contexts an environment step runs them in (one
  row per primitive repeats the work with validation on, to show what the value checks cost). Each twice:
  with one phase grid ``z [n_z]`` shared by the batch, and with ``z [B, n_z]``, a grid per trajectory, the
  layout the environment decodes its segments in.
* movement-primitives 0.9.1: its ``ProMP`` with hvmp's weight distribution, ``via_points`` (one
  ``condition_position`` per via point) and ``mean_trajectory``, in a Python loop over the batch; it has no
  VMP, so hvmp's VMP is compared against this ProMP loop too. It works in float64 numpy whatever ``--dtype``
  says. For large batches only the first ``--loop-subset`` trajectories are timed and the rate extrapolated.
* mp-pytorch 0.1.4: decoding alone (it has no via-point conditioning), ``update_inputs(times, params)`` and
  ``get_traj_pos()`` for the conditioned weights hvmp produced. Also twice: with times ``[B, n_z]``, the
  shape its docstrings ask for (timed on at most ``--decode-subset`` trajectories: it evaluates the basis per
  trajectory), and with one shared grid ``[n_z]``, which its einsum happens to broadcast. hvmp is compared
  with the mp-pytorch row of the same phase layout.

Before timing, the script checks that the libraries return the same trajectories. Each cell warms up, then
repeats the call for at least ``--min-time`` seconds and reports the median call. Peak memory is measured
per batch size in a fresh subprocess (see :func:`peak_memory`).

Run ``python benchmarks/bench_primitives.py --help`` for the flags; ``--quick`` finishes in seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import torch
from movement_primitives.promp import ProMP as LoopProMP
from movement_primitives.promp import via_points
from mp_pytorch.mp import MPFactory

import hvmp

BATCHES = (1, 256, 4096, 65536)
QUICK_BATCHES = (1, 64)
N_PHASES = 200
#: std of the via points around the prior mean (canonical units): VMP takes each branch about half the time
VIA_NOISE = 0.25
#: phase gap between the two via points: two positions much closer in phase than the RBF width (~0.03)
#: make the conditioning ill-posed, and float32 and float64 answers differ by more than the trajectories
MIN_VIA_GAP = 0.1
#: the issue's targets, checked at this batch size
TARGET_BATCH = 4096
TARGET_RATE = 2e6
TARGET_VS_LOOP = 300.0
TARGET_VS_DECODE = 10.0
#: bytes per trajectory may grow this much from TARGET_BATCH to the largest batch and still count as linear
LINEAR_MEMORY_SLACK = 1.25
#: largest deviation between the libraries' trajectories (canonical units, std 1) still called "the same";
#: float32 conditioning on two via points deviates about 6e-4 from movement-primitives's float64
AGREEMENT_TOL = {torch.float32: 5e-3, torch.float64: 1e-6}


@dataclasses.dataclass(frozen=True)
class Method:
    """One row kind of the table."""

    name: str
    library: str  # "hvmp", "movement-primitives" or "mp-pytorch"
    primitive: str = "promp"  # "promp" or "vmp"
    batched_phases: bool = False  # phases [B, n_z], a grid per trajectory, instead of one shared [n_z]

    @property
    def work(self) -> str:
        return "mean only" if self.library == "mp-pytorch" else "condition + mean"


HVMP = tuple(
    Method(f"hvmp {label}, z {layout}", "hvmp", primitive, layout != "[n_z]")
    for layout in ("[n_z]", "[B, n_z]")
    for primitive, label in (("promp", "ProMP"), ("vmp", "VMP"))
)
LOOP = Method("movement-primitives ProMP, loop", "movement-primitives")
DECODE = tuple(
    Method(f"mp-pytorch ProMP, times {layout}", "mp-pytorch", batched_phases=layout != "[n_z]")
    for layout in ("[n_z]", "[B, n_z]")
)
DECODE_SHARED, DECODE_BATCHED = DECODE
METHODS = {m.name: m for m in (*HVMP, LOOP, *DECODE)}


def decode_peer(method: Method) -> Method:
    """The mp-pytorch row an hvmp row is compared with: the same phase layout."""
    return next(d for d in DECODE if d.batched_phases == method.batched_phases)


# -- the shared problem --------------------------------------------------------------------------------------
def loop_width(n_basis: int) -> float:
    """The RBF variance movement-primitives hard-codes: ``h = -1 / (8 K^2 ln 0.7)`` (``overlap=0.7``)."""
    return -1.0 / (8.0 * n_basis**2 * math.log(0.7))


@dataclasses.dataclass
class Problem:
    """The primitives and the phase grid every library decodes at."""

    promp: hvmp.ProMP
    vmp: hvmp.VMP
    z: torch.Tensor  # [n_z]

    @classmethod
    def build(cls, n_basis: int, dtype: torch.dtype) -> Problem:
        # Fitted in float64 and then cast, so float32 runs and the float64 loop share one weight distribution.
        # Centers on [0, 1] (margin 0) and movement-primitives's width: the only basis it offers.
        demos = hvmp.data.load_dataset("angle").standardize().to(dtype=torch.float64)
        fit = {"n_basis": n_basis, "width": loop_width(n_basis), "margin": 0.0}
        promp = hvmp.ProMP.from_demos(demos, **fit).to(dtype=dtype)
        vmp = hvmp.VMP.from_demos(demos, **fit).to(dtype=dtype)
        return cls(promp, vmp, torch.linspace(0.0, 1.0, N_PHASES, dtype=dtype))

    def via(self, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Via points ``z_via [B, 2]`` and ``y_via [B, 2, n_dof]``, the same for a given batch size and seed.

        The first lies at the current phase, uniform in [0, 0.5], the second uniform between ``MIN_VIA_GAP``
        after it and the goal; positions scatter ``VIA_NOISE`` around the prior mean. Drawn in float64, so
        every dtype sees the same points.
        """
        g = torch.Generator().manual_seed(seed)
        f64 = torch.float64
        z_now = 0.5 * torch.rand(batch, generator=g, dtype=f64)
        z_next = z_now + MIN_VIA_GAP + (1.0 - MIN_VIA_GAP - z_now) * torch.rand(batch, generator=g, dtype=f64)
        z_via = torch.stack([z_now, z_next], dim=-1).to(self.z.dtype)
        noise = VIA_NOISE * torch.randn(batch, 2, self.promp.n_dof, generator=g, dtype=f64)
        with torch.no_grad():
            return z_via, self.promp.mean(z_via) + noise.to(self.z.dtype)

    def primitive(self, name: str):
        return self.promp if name == "promp" else self.vmp


# -- one call of work per library ----------------------------------------------------------------------------
def hvmp_work(primitive, z_via, y_via, z, validate: bool = False) -> Callable[[], torch.Tensor]:
    """Condition every batch element and decode its mean: returns ``[B, n_z, n_dof]``."""

    def run():
        with torch.no_grad(), hvmp.validation(validate):
            return primitive.condition(z_via, y_via).mean(z)

    return run


def loop_work(promp: hvmp.ProMP, z_via, y_via, z) -> Callable[[], list[np.ndarray]]:
    """movement-primitives, one trajectory at a time: returns ``B`` arrays ``[n_z, n_dof]``."""
    # both libraries flatten the weights dof-major, so mean and covariance carry over unchanged
    loop_promp = LoopProMP(promp.n_dof, promp.basis.n_basis).from_weight_distribution(
        promp.mean_w.double().flatten().numpy(), promp.cov_w.double().numpy()
    )
    zs, ys, t = z_via.double().numpy(), y_via.double().numpy(), z.double().numpy()

    def run():
        return [via_points(loop_promp, zs[i], ys[i]).mean_trajectory(t) for i in range(len(zs))]

    return run


def decode_work(promp: hvmp.ProMP, mean_w: torch.Tensor, times: torch.Tensor) -> Callable[[], torch.Tensor]:
    """mp-pytorch decoding weights ``mean_w [B, n_dof, K]`` at ``times [n_z]`` or ``[B, n_z]`` (tau = 1, so
    times are phases): returns ``[B, n_z, n_dof]``."""
    k = promp.basis.n_basis
    decoder = MPFactory.init_mp(
        mp_type="promp",
        # its bandwidth is 1 / variance in units of the center spacing: this reproduces hvmp's basis
        mp_args={
            "num_basis": k,
            "basis_bandwidth_factor": (1.0 / (k - 1)) ** 2 / promp.basis.width,
            "num_basis_outside": 0,
        },
        num_dof=promp.n_dof,
        tau=1.0,
        dtype=mean_w.dtype,
    )
    params = mean_w.reshape(mean_w.shape[0], -1)

    def run():
        decoder.update_inputs(times=times, params=params)
        return decoder.get_traj_pos()

    return run


def conditioned_weights(promp: hvmp.ProMP, z_via, y_via) -> torch.Tensor:
    with torch.no_grad(), hvmp.validation(False):
        return promp.condition(z_via, y_via).mean_w


def make_work(problem: Problem, method: Method, batch: int, subset: int | None = None, validate=False):
    """The call of ``method`` on the first ``min(batch, subset)`` of ``batch`` problems, and that number."""
    n = batch if subset is None else min(batch, subset)
    z_via, y_via = (x[:n] for x in problem.via(batch))
    z = problem.z.expand(n, -1) if method.batched_phases else problem.z
    if method.library == "hvmp":
        return hvmp_work(problem.primitive(method.primitive), z_via, y_via, z, validate), n
    if method.library == "movement-primitives":
        return loop_work(problem.promp, z_via, y_via, z), n
    return decode_work(problem.promp, conditioned_weights(problem.promp, z_via, y_via), z), n


# -- agreement between the libraries --------------------------------------------------------------------------
def agreement(problem: Problem, batch: int) -> dict[str, float]:
    """Largest absolute deviations (canonical units) that show every library does the same work."""
    z_via, y_via = problem.via(batch)
    out = {}
    with torch.no_grad(), hvmp.validation(False):
        for name, mp in (("ProMP", problem.promp), ("VMP", problem.vmp)):
            # a conditioned mean passes through its via points
            out[f"hvmp {name} mean - via points"] = float(
                (mp.condition(z_via, y_via).mean(z_via) - y_via).abs().max()
            )
    # every other row against the hvmp row with the same primitive and a shared phase grid
    reference = {
        m.primitive: (m.name, make_work(problem, m, batch)[0]()) for m in HVMP if not m.batched_phases
    }
    for method in METHODS.values():
        ref_name, ref = reference[method.primitive]
        if method.name != ref_name:
            result = make_work(problem, method, batch)[0]()
            result = torch.as_tensor(np.stack(result)) if isinstance(result, list) else result
            out[f"{ref_name} - {method.name}"] = float((ref.double() - result.double()).abs().max())
    return out


# -- timing -------------------------------------------------------------------------------------------------
def median_calls(fns: list[Callable[[], object]], min_time: float) -> tuple[list[float], int]:
    """Median seconds per call of each function, and the number of timed calls of each.

    Warm-up (at least one round, ``min_time / 5`` seconds per function) fills caches and starts the thread
    pool; then rounds of one call each repeat until ``min_time`` per function has passed, at least three
    times. Alternating the calls exposes every function to the same load from other processes, so their
    ratio holds on a busy machine; the median ignores the odd call another process interrupted.
    """
    deadline = time.perf_counter() + len(fns) * min_time / 5
    while True:
        for fn in fns:
            fn()
        if time.perf_counter() >= deadline:
            break
    times: list[list[float]] = [[] for _ in fns]
    deadline = time.perf_counter() + len(fns) * min_time
    while len(times[0]) < 3 or time.perf_counter() < deadline:
        for fn, record in zip(fns, times):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [statistics.median(t) for t in times], len(times[0])


@dataclasses.dataclass
class Cell:
    method: str
    batch: int
    seconds_per_call: float  # for the whole batch; extrapolated where timed < batch
    calls: int
    timed: int  # trajectories per timed call
    validation: bool = False

    @property
    def rate(self) -> float:
        return self.batch / self.seconds_per_call


def time_cells(problem: Problem, method: Method, batch: int, args, validations=(False,)) -> list[Cell]:
    """One cell per entry of ``validations`` (value checks off / on), timed together."""
    subset = {LOOP: args.loop_subset, DECODE_BATCHED: args.decode_subset}.get(method)
    work = [make_work(problem, method, batch, subset, validate) for validate in validations]
    seconds, calls = median_calls([fn for fn, _ in work], args.min_time)
    timed = work[0][1]
    return [
        Cell(method.name, batch, t * batch / timed, calls, timed, v) for t, v in zip(seconds, validations)
    ]


# -- memory --------------------------------------------------------------------------------------------------
def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(field)


def measure_peak_here(method: Method, batch: int, n_basis: int, dtype: torch.dtype) -> int:
    """Bytes one call of ``method`` adds to this process's peak resident memory (Linux only).

    A call at batch 1 first initializes the libraries; then writing 5 to ``/proc/self/clear_refs`` resets
    the peak (``VmHWM``) to the current resident set, one call runs, and the new peak minus the resident set
    before it is the call's working memory, output included.
    """
    problem = Problem.build(n_basis, dtype)
    make_work(problem, method, 1)[0]()
    fn, _ = make_work(problem, method, batch)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_bytes("VmRSS")
    fn()
    return _status_bytes("VmHWM") - before


def peak_memory(method: Method, batch: int, args) -> int | None:
    """:func:`measure_peak_here` in a fresh interpreter: memory freed by earlier cells but kept by the C
    allocator would otherwise be reused unseen. None where the platform cannot tell."""
    if not os.path.exists("/proc/self/clear_refs"):
        return None
    cmd = [sys.executable, os.path.abspath(__file__), "--memory-of", method.name, "--batches", str(batch)]
    cmd += ["--n-basis", str(args.n_basis), "--dtype", args.dtype, "--threads", str(args.threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


def memory_cells(args) -> list[tuple[Method, int]]:
    """Where peak memory is measured: not at B = 1, whose few KiB hide in pages the allocator already holds,
    nor where a peer was timed on a subset. Each cell imports torch anew in a subprocess (seconds), so
    ``--quick`` measures a single one."""
    if args.quick:
        return [(HVMP[0], args.batches[-1])]
    cells = [(m, b) for b in args.batches if b > 1 for m in (*HVMP, *DECODE)]
    return [(m, b) for m, b in cells if not (m is DECODE_BATCHED and b > args.decode_subset)]


# -- report --------------------------------------------------------------------------------------------------
def _si(x: float) -> str:
    for scale, prefix in ((1e9, " G"), (1e6, " M"), (1e3, " k")):
        if x >= scale:
            return f"{x / scale:.3g}{prefix}"
    return f"{x:.3g}"


def _duration(seconds: float) -> str:
    for scale, unit in ((1.0, "s"), (1e-3, "ms"), (1e-6, "µs")):
        if seconds >= scale:
            return f"{seconds / scale:.3g} {unit}"
    return f"{seconds * 1e9:.3g} ns"


def _ratio(x: float) -> str:
    return f"{x:,.0f}×" if x >= 100 else f"{x:.3g}×"


def _bytes(n: float) -> str:
    for scale, unit in ((2**30, "GiB"), (2**20, "MiB"), (2**10, "KiB")):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _hvmp_revision() -> str:
    """The last git commit that changed hvmp/, ``+`` if it has uncommitted changes since; "" outside git."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(hvmp.__file__)))

    def git(*cmd):
        return subprocess.run(
            ["git", "-C", root, *cmd], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        commit = git("log", "-1", "--format=%h", "--", "hvmp")
        return commit + ("+" if git("status", "--porcelain", "--", "hvmp") else "")
    except (OSError, subprocess.CalledProcessError):
        return ""


def header(args) -> dict:
    version = importlib.metadata.version
    return {
        "torch": torch.__version__,
        "hvmp": f"{hvmp.__version__} (git {_hvmp_revision() or 'n/a'})",
        "movement-primitives": version("movement-primitives"),
        "mp-pytorch": version("mp-pytorch"),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "cpu": f"{_cpu_model()} ({os.cpu_count()} logical cores)",
        "torch threads": torch.get_num_threads(),
        "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "unset (idle OpenMP threads spin)"),
        "load average (1 min) at start": round(os.getloadavg()[0], 2),
        "dtype": args.dtype,
        "K (basis functions per DoF)": args.n_basis,
        "phases decoded": N_PHASES,
        "via points": 2,
        "batch sizes": args.batches,
    }


def table(cells: list[Cell], memory: dict) -> str:
    rate = {(c.method, c.batch): c.rate for c in cells if not c.validation}
    seconds = {(c.method, c.batch): c.seconds_per_call for c in cells if not c.validation}
    rows = [
        "| B | implementation | work | time / call | trajectories / s | hvmp ÷ movement-primitives "
        "| hvmp ÷ mp-pytorch, same layout | peak memory | bytes / trajectory |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cells:
        method = METHODS[c.method]
        work = method.work + (f" ({c.timed} of {c.batch} timed)" if c.timed < c.batch else "")
        if c.validation:
            work += f", {c.seconds_per_call / seconds[c.method, c.batch]:.2f}× the time without"
        ratios = ["", ""]
        if method.library == "hvmp":
            ratios = [_ratio(c.rate / rate[p.name, c.batch]) for p in (LOOP, decode_peer(method))]
        mem = None if c.validation else memory.get((c.method, c.batch))
        mem_cells = ["", ""] if mem is None else [_bytes(mem), f"{mem / c.batch:,.0f}"]
        row = [
            str(c.batch),
            c.method + (", validation on" if c.validation else ""),
            work,
            ("≈ " if c.timed < c.batch else "") + _duration(c.seconds_per_call),
            _si(c.rate),
            *ratios,
            *mem_cells,
        ]
        rows.append("| " + " | ".join(row) + " |")
    notes = [
        "",
        "movement-primitives has no VMP: the VMP rows compare against its ProMP loop. "
        "≈: extrapolated from the timed trajectories.",
        "Peak memory: what one call adds to the resident set of a fresh process, output included.",
    ]
    return "\n".join(rows + notes)


def targets(cells: list[Cell], memory: dict, batches) -> list[dict]:
    """The issue's targets at ``TARGET_BATCH``; empty when that batch size was not measured."""
    if TARGET_BATCH not in batches:
        return []
    rate = {(c.method, c.batch): c.rate for c in cells if not c.validation}
    largest = max(batches)
    out = []
    for method in HVMP:
        r = rate[method.name, TARGET_BATCH]
        vs_loop = r / rate[LOOP.name, TARGET_BATCH]
        peer = decode_peer(method)
        vs_decode = r / rate[peer.name, TARGET_BATCH]
        out += [
            {
                "target": f"{method.name}: >= {_si(TARGET_RATE)} trajectories/s",
                "value": _si(r),
                "ok": r >= TARGET_RATE,
            },
            {
                "target": f"{method.name}: >= {TARGET_VS_LOOP:.0f}x {LOOP.name}",
                "value": f"{vs_loop:,.0f}x",
                "ok": vs_loop >= TARGET_VS_LOOP,
            },
            {
                "target": f"{method.name}: >= {TARGET_VS_DECODE:.0f}x {peer.name}",
                "value": f"{vs_decode:.3g}x",
                "ok": vs_decode >= TARGET_VS_DECODE,
            },
        ]
        small, big = memory.get((method.name, TARGET_BATCH)), memory.get((method.name, largest))
        if largest > TARGET_BATCH and small and big:
            growth = (big / largest) / (small / TARGET_BATCH)
            out.append(
                {
                    "target": f"{method.name}: memory linear in B (bytes/trajectory, B={largest} vs {TARGET_BATCH})",
                    "value": f"{growth:.2f}x",
                    "ok": growth <= LINEAR_MEMORY_SLACK,
                }
            )
    return out


# -- main ----------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    p.add_argument("--n-basis", type=int, default=20, help="basis functions K per DoF (default 20)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="hvmp and mp-pytorch")
    p.add_argument(
        "--batches", type=int, nargs="+", help=f"batch sizes (default {' '.join(map(str, BATCHES))})"
    )
    p.add_argument(
        "--min-time", type=float, default=0.5, help="seconds of timed calls per cell (default 0.5)"
    )
    p.add_argument(
        "--loop-subset",
        type=int,
        default=200,
        help="trajectories the movement-primitives loop times (default 200)",
    )
    p.add_argument(
        "--decode-subset",
        type=int,
        default=4096,
        help="trajectories mp-pytorch with times [B, n_z] times at most (default 4096)",
    )
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--quick", action="store_true", help="a tiny run in seconds: proves the script works")
    p.add_argument("--json", metavar="PATH", help="also write every number to PATH as JSON")
    p.add_argument("--memory-of", choices=list(METHODS), help=argparse.SUPPRESS)  # peak_memory's child
    args = p.parse_args(argv)
    if args.quick:
        args.batches = args.batches or list(QUICK_BATCHES)
        args.min_time = min(args.min_time, 0.05)
        args.loop_subset = min(args.loop_subset, 8)
        args.decode_subset = min(args.decode_subset, 32)
    args.batches = sorted(set(args.batches or BATCHES))
    if min(*args.batches, args.loop_subset, args.decode_subset, args.threads) < 1 or args.n_basis < 2:
        p.error("--batches, --loop-subset, --decode-subset and --threads must be >= 1, --n-basis >= 2")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    if args.memory_of:
        print(measure_peak_here(METHODS[args.memory_of], args.batches[0], args.n_basis, dtype))
        return 0

    problem = Problem.build(args.n_basis, dtype)
    info = header(args)
    print("## hvmp primitives benchmark\n")
    print("\n".join(f"- {k}: {v}" for k, v in info.items()))
    if info["load average (1 min) at start"] > (os.cpu_count() or 1) - args.threads + 0.5:
        # a parallel region waits for its slowest thread: with a busy neighbour, that is a scheduler timeslice
        print("- WARNING: other processes keep the cores busy; the timings below measure waiting for them")

    checks = agreement(problem, batch=min(64, max(args.batches)))
    print("\nSame work (largest absolute deviation, canonical units):")
    print("\n".join(f"- {k}: {v:.2e}" for k, v in checks.items()))
    if max(checks.values()) > AGREEMENT_TOL[dtype]:
        print(
            f"\nThe libraries disagree by more than {AGREEMENT_TOL[dtype]:g}: a comparison would not be fair."
        )
        return 1
    with torch.no_grad(), hvmp.validation(False):
        big = max(args.batches)
        inside = float(problem.vmp.condition(*problem.via(big)).inside.float().mean())
    print(f"- VMP batch elements whose via points were inside (f conditioned) at B={big}: {inside:.0%}")

    validated_batch = TARGET_BATCH if TARGET_BATCH in args.batches else max(args.batches)
    cells: list[Cell] = []
    for batch in args.batches:
        validated = []
        for method in (*HVMP, LOOP, *DECODE):
            if batch == validated_batch and method in HVMP[:2]:
                off, on = time_cells(problem, method, batch, args, validations=(False, True))
                cells.append(off)
                validated.append(on)
            else:
                cells += time_cells(problem, method, batch, args)
        cells += validated

    memory = {} if args.no_memory else {(m.name, b): peak_memory(m, b, args) for m, b in memory_cells(args)}

    print(f"\n{table(cells, memory)}\n")
    goals = targets(cells, memory, args.batches)
    if goals:
        print(f"Targets at B={TARGET_BATCH} ({args.threads} torch threads):")
        print("\n".join(f"- {'met   ' if g['ok'] else 'MISSED'} {g['target']}: {g['value']}" for g in goals))

    if args.json:
        record = {
            "config": info,
            "agreement": checks,
            "vmp_inside_fraction": inside,
            "cells": [dataclasses.asdict(c) | {"rate": c.rate} for c in cells],
            "peak_memory_bytes": [{"method": m, "batch": b, "bytes": v} for (m, b), v in memory.items()],
            "targets": goals,
        }
        with open(args.json, "w") as f:
            json.dump(record, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
