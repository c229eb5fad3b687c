"""The thesis's test protocol and its tables: ``python -m trainers.evaluate run=<dir>`` or ``sweep=<dir>``.

The test (thesis 4.1) runs the trained policy deterministically for ``eval.test_steps`` (1000) macro steps
from a fixed seed and reports, as mean +/- std over the episodes that ended, the rows of Tables 4.1-4.4: the
return r, the reward terms r_sim, r_speed, r_goal and r_col (each summed over the episode), the success rate
and the number of via points per episode; then the fraction of via points inside the nominal 95 % ellipse
(``EXTRA_ROWS``), which tells a negative r_sim from bad luck: outside via points are what make it negative.
A sweep's summary adds what each run cost (``COST_ROWS``: env steps and wall-clock minutes).

::

    python -m trainers.evaluate run=runs/angle/vmp-relu/seed=0/<time>   # -> <run>/test.csv, <run>/test.md
    python -m trainers.evaluate sweep=runs/sweeps/<time>                # -> <sweep>/summary.csv, summary.md

``sweep=`` tests every run of a sweep that has no test table yet and lays the results out like the thesis's
tables: one table per dataset, a column per MP x phase cell, mean +/- std over seeds of the per-run means.
Other keys: ``steps=`` and ``seed=`` replace the run's ``eval.test_steps`` / ``eval.seed``; ``retest=true``
re-runs tests that already have a table.
"""

from __future__ import annotations

import csv
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from trainers import checkpoint as ckpt
from trainers.config import RUN_CONFIG, load_run_config, resolve_device, validate_config
from trainers.episodes import REWARD_TERMS, run_episodes, summarize
from trainers.factory import make_actor, make_env

__all__ = [
    "EXTRA_ROWS",
    "MP_LABELS",
    "PHASE_LABELS",
    "TEST_ROWS",
    "aggregate_sweep",
    "evaluate_run",
    "load_policy",
    "main",
    "run_test_protocol",
]

#: table row label -> episode field, in the order of Tables 4.1-4.4
TEST_ROWS = {
    "r": "episode_return",
    **{term: term for term in REWARD_TERMS},
    "success rate": "success",
    "number of via points": "episode_length",
}
#: rows after the thesis's in every test table: how the via points relate to the demonstrations
EXTRA_ROWS = {"via points inside": "via_inside"}
#: rows after the thesis's: what each run of a cell cost (a run that logged no wall clock shows n/a)
COST_ROWS = {
    "env steps": lambda mean, std: f"{mean:,.0f}" if std == 0 else f"{mean:,.0f} ± {std:,.0f}",
    "wall-clock (min)": lambda mean, std: "n/a" if math.isnan(mean) else _pm(mean, std),
}
TEST_CSV, TEST_MD, SUMMARY_CSV, SUMMARY_MD = "test.csv", "test.md", "summary.csv", "summary.md"
MP_LABELS = {"promp": "ProMP", "vmp": "VMP"}
PHASE_LABELS = {"linear": "linear", "relu": "ReLU", "sigmoid": "sig", "exp": "exp"}


def _pm(mean: float, std: float) -> str:
    return f"{mean:.2f} ± {std:.2f}"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def run_test_protocol(cfg: DictConfig, actor, run_dir: Path) -> dict[str, torch.Tensor]:
    """Run the test protocol for ``actor`` and write its table to ``run_dir`` (``test.csv``, ``test.md``).

    Returns
    -------
    dict of str to tensor
        The test episodes, as :func:`trainers.episodes.run_episodes` returns them.
    """
    env = make_env(cfg, num_envs=cfg.eval.test_envs, seed=cfg.eval.seed)
    episodes = run_episodes(
        env,
        actor,
        seed=cfg.eval.seed,
        max_steps=cfg.eval.test_steps // cfg.eval.test_envs,
        first_episode_only=False,
    )
    env.close()
    per_field = summarize(episodes)
    summary = {label: per_field[field] for label, field in {**TEST_ROWS, **EXTRA_ROWS}.items()}
    n = episodes["episode_return"].numel()
    with open(run_dir / TEST_CSV, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["metric", "mean", "std", "episodes"])
        writer.writerows([label, mean, std, n] for label, (mean, std) in summary.items())
    title = f"{cfg.dataset.name}, {MP_LABELS[cfg.mp.name]} {PHASE_LABELS[cfg.phase.name]}, seed {cfg.seed}"
    table = _markdown(["metric", title], [[label, _pm(*value)] for label, value in summary.items()])
    note = f"\n{n} episodes in {cfg.eval.test_steps} deterministic macro steps, seed {cfg.eval.seed}.\n"
    (run_dir / TEST_MD).write_text(table + note)
    return episodes


def load_policy(run_dir: str | Path, *, cfg: DictConfig | None = None, device=None):
    """A run's config, a one-episode environment of its cell and its last checkpointed actor.

    Parameters
    ----------
    run_dir : path
        A training run directory (it holds the run's config and checkpoint).
    cfg : DictConfig, optional
        The run's config with changes (e.g. another evaluation seed); default: as the run saved it.
    device : torch.device or str, optional
        Where the actor runs; default: the run's configured device.

    Returns
    -------
    cfg, env, actor
    """
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir) if cfg is None else cfg
    path = run_dir / ckpt.CHECKPOINT
    state = ckpt.load_checkpoint(path)
    env = make_env(cfg, num_envs=1, seed=cfg.eval.seed)
    actor = make_actor(cfg, env, resolve_device(cfg.device) if device is None else torch.device(device))
    try:
        actor.load_state_dict(state["actor"])
    except (RuntimeError, KeyError) as err:
        raise ckpt.CheckpointError(f"{path}: does not match {run_dir / RUN_CONFIG} ({err})") from err
    return cfg, env, actor


def evaluate_run(run_dir: str | Path, *, steps: int | None = None, seed: int | None = None) -> dict:
    """Run :func:`run_test_protocol` on a run's policy as last checkpointed (the final one for a finished run)."""
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    if steps is not None:
        cfg.eval.test_steps = steps
    if seed is not None:
        cfg.eval.seed = seed
    validate_config(cfg)
    cfg, env, actor = load_policy(run_dir, cfg=cfg)
    env.close()
    return run_test_protocol(cfg, actor, run_dir)


def _read_test(run_dir: Path) -> dict[str, float]:
    with open(run_dir / TEST_CSV, newline="") as file:
        return {row["metric"]: float(row["mean"]) for row in csv.DictReader(file)}


def _read_cost(run_dir: Path, cfg: DictConfig) -> dict[str, float]:
    """What a run cost: its budget and, from its CSV log, its wall-clock minutes (NaN when not logged)."""
    wall = run_dir / "logs" / "scalars" / "train" / "wall_clock_s.csv"
    minutes = float("nan")
    if wall.is_file() and (lines := wall.read_text().split()):
        minutes = float(lines[-1].split(",")[1]) / 60.0
    return {"env steps": float(cfg.collector.total_frames), "wall-clock (min)": minutes}


def aggregate_sweep(sweep_dir: str | Path, *, retest: bool = False, **test_kwargs) -> str:
    """Test every run under ``sweep_dir`` (unless tested already) and write the thesis-style summary tables.

    Returns
    -------
    str
        The markdown written to ``<sweep_dir>/summary.md``.
    """
    sweep_dir = Path(sweep_dir)
    run_dirs = sorted(
        path.parent for path in sweep_dir.rglob(RUN_CONFIG) if (path.parent / ckpt.CHECKPOINT).exists()
    )
    if not run_dirs:
        raise FileNotFoundError(f"{sweep_dir}: no run directories (with {RUN_CONFIG} and {ckpt.CHECKPOINT})")
    # dataset -> (mp, phase) -> per-seed means of every row
    cells: dict[str, dict[tuple[str, str], list[dict[str, float]]]] = defaultdict(lambda: defaultdict(list))
    for run_dir in run_dirs:
        if retest or not (run_dir / TEST_CSV).exists():
            evaluate_run(run_dir, **test_kwargs)
        cfg = load_run_config(run_dir)
        cells[cfg.dataset.name][(cfg.mp.name, cfg.phase.name)].append(
            {**_read_test(run_dir), **_read_cost(run_dir, cfg)}
        )

    markdown, csv_rows = [], []
    phase_order = list(PHASE_LABELS)
    for dataset, by_cell in sorted(cells.items()):
        # thesis order: linear first, then the phase function; ProMP before VMP within a phase
        keys = sorted(by_cell, key=lambda cell: (phase_order.index(cell[1]), cell[0]))
        header = ["metric"] + [f"{MP_LABELS[mp]} {PHASE_LABELS[phase]}" for mp, phase in keys]
        rows = []
        for label in [*TEST_ROWS, *EXTRA_ROWS, *COST_ROWS]:
            row = [label]
            for key in keys:
                # a row an older test.csv lacks is NaN: shown as n/a (python -m trainers.evaluate retest=true)
                values = [run.get(label, math.nan) for run in by_cell[key]]
                values = torch.tensor(values, dtype=torch.float64)
                mean, std = values.mean().item(), values.std(correction=0).item()
                if label in COST_ROWS:
                    row.append(COST_ROWS[label](mean, std))
                else:
                    row.append("n/a" if math.isnan(mean) else _pm(mean, std))
                csv_rows.append([dataset, key[0], key[1], label, mean, std, len(values)])
            rows.append(row)
        seeds = {
            MP_LABELS[mp] + " " + PHASE_LABELS[phase]: len(runs) for (mp, phase), runs in by_cell.items()
        }
        markdown.append(f"### {dataset}\n\n" + _markdown(header, rows) + f"\nseeds per cell: {seeds}\n")
    with open(sweep_dir / SUMMARY_CSV, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["dataset", "mp", "phase", "metric", "mean", "std", "seeds"])
        writer.writerows(csv_rows)
    text = "\n".join(markdown)
    (sweep_dir / SUMMARY_MD).write_text(text)
    return text


@dataclass
class EvaluateArgs:
    """Command-line keys of ``python -m trainers.evaluate`` (``key=value``)."""

    run: str | None = None  # one run directory
    sweep: str | None = None  # a directory of runs (a hydra multirun directory)
    steps: int | None = None  # macro steps of the test; default: the run's eval.test_steps (1000)
    seed: int | None = None  # seed of the test episodes; default: the run's eval.seed
    retest: bool = False  # sweep: re-run tests that already wrote test.csv


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m trainers.evaluate`` and ``hvmp-evaluate``."""
    usage = "usage: python -m trainers.evaluate run=<run dir> | sweep=<sweep dir> [steps=N] [seed=S] [retest=true]"
    try:
        given = OmegaConf.from_cli(sys.argv[1:] if argv is None else argv)
        args = OmegaConf.merge(OmegaConf.structured(EvaluateArgs), given)
    except (ConfigKeyError, ValidationError) as err:
        raise SystemExit(f"{err.msg}\n{usage}") from None
    if (args.run is None) == (args.sweep is None):
        raise SystemExit(usage)
    if args.steps is not None and args.steps < 1:
        raise SystemExit(f"steps ({args.steps}) must be a positive integer")
    # a context, not torch.set_grad_enabled(False): main() also runs in-process (tests, notebooks)
    with torch.no_grad():
        if args.run is not None:
            evaluate_run(args.run, steps=args.steps, seed=args.seed)
            print((Path(args.run) / TEST_MD).read_text())
            print(f"-> {Path(args.run) / TEST_CSV}, {Path(args.run) / TEST_MD}")
        else:
            print(aggregate_sweep(args.sweep, retest=args.retest, steps=args.steps, seed=args.seed))
            print(f"-> {Path(args.sweep) / SUMMARY_CSV}, {Path(args.sweep) / SUMMARY_MD}")


if __name__ == "__main__":
    main()
