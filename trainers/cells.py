"""Which runs are one cell of a sweep: the grouping that the learning curves (trainers.plot) and the summary
tables (trainers.evaluate) share, so that a figure and a table never disagree on what was averaged over seeds.

A cell is a dataset, an MP and a phase function, plus every other setting that differs between the runs and
says what a run learned (``optim.lr=0.1``, a reward weight); settings that say how or where it ran do not
(:data:`NOT_A_CELL`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from envs import lower_layer_label
from hvmp.phase import phase_label, phase_rank
from trainers.config import load_run_config

#: config keys that never tell cells apart: the seed is what a cell averages over, resume is a path, and a
#: budget shows as the length of a cell's curves (cells continued to different budgets stay one table); and
#: how a run was executed, not what it learned (compiled or not, threads, memory, progress output, whether
#: it collected together with other runs: runs trained alone and by the batched launcher, which saves
#: compile.enabled=false, are one cell), and the bookkeeping around it (where it logged, checkpointed and cached
#: plans, on which device, when it was evaluated and which planner it was compared with)
NOT_A_CELL = (
    "seed",
    "resume",
    "collector.total_frames",
    "threads",
    "keep_freed_memory",
    "collector.batch_runs",
    "plan_cache_dir",
    "device",
    "env.device",
    "imports",
    # when evaluations ran, not what they measured (their episodes, seed and horizon do tell curves apart)
    "eval.interval",
    "eval.test_at_end",
)
NOT_A_CELL_PREFIXES = ("compile.", "checkpoint.", "logger.", "planner.")


def flat_config(cfg: DictConfig) -> dict[str, str]:
    """A config's leaves as dotted keys -> printed values, for comparing runs (an empty group has none)."""
    flat = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = str(node)

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return flat


def group_cells(runs: Sequence[Path]) -> dict[str, dict[str, list[Path]]]:
    """Runs grouped by dataset, then by cell label, both in thesis order (linear phase first, ProMP first)."""
    configs = {run: load_run_config(run) for run in runs}
    flats = {run: flat_config(cfg) for run, cfg in configs.items()}
    keys = set().union(*flats.values())
    # what tells two cells apart beyond dataset, MP and phase: any other key whose value differs
    extra = sorted(
        key
        for key in keys
        if len({flat.get(key) for flat in flats.values()}) > 1
        and key not in NOT_A_CELL
        and not key.startswith(NOT_A_CELL_PREFIXES)
        and key.split(".")[0] not in ("dataset", "mp", "phase")
    )
    grouped: dict[str, dict[tuple, list[Path]]] = defaultdict(lambda: defaultdict(list))
    for run, cfg in configs.items():
        key = (
            phase_rank(cfg.phase.name),
            cfg.phase.name,
            cfg.mp.name,
            # a key only some runs set (an env override) keeps the environment's default in the others
            tuple(f"{k}={flats[run].get(k, 'default')}" for k in extra),
        )
        grouped[cfg.dataset.name][key].append(run)
    cells: dict[str, dict[str, list[Path]]] = {}
    for dataset in sorted(grouped):
        cells[dataset] = {}
        for key in sorted(grouped[dataset]):
            _, phase, mp, extras = key
            label = f"{lower_layer_label(mp)} {phase_label(phase)}"
            cells[dataset][", ".join([label, *extras])] = grouped[dataset][key]
    return cells
