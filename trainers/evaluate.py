"""The thesis's test protocol and its tables: ``python -m trainers.evaluate run=<dir>`` or ``sweep=<dir>``.

The test (thesis 4.1) runs the trained policy deterministically on ``eval.test_episodes`` (300) fixed scenes
drawn from ``eval.test_seed``, one episode each, and reports, as mean +/- std over the episodes, the rows of
Tables 4.1-4.4: the return r, the reward terms r_sim, r_speed, r_goal and r_col (each summed over the episode;
then any registered with :func:`envs.register_reward_term`, labelled by their labels), the success rate and the
number of via points per episode. Then ``EXTRA_ROWS``: the fraction of via points
inside the nominal 95 % ellipse (outside via points are what make r_sim negative), the share of the executed
path inside the demonstrations' 95 % band and its mean Mahalanobis distance to the nominal marginal at the
same phase (how well the demonstrated style is kept), and the share of episodes cut off unfinished by
``eval.max_episode_steps`` (failures). Then ``GAP_ROWS``: the reference planner's r on the same scenes
(:mod:`trainers.plan`, cached), the policy's gap to it and the share of scenes where the policy is within 0.1
of it. A sweep's summary adds what each run cost (``COST_ROWS``: env steps and wall-clock minutes).

::

    python -m trainers.evaluate run=runs/angle/vmp-relu/seed=0/<time>   # -> <run>/test.csv, <run>/test.md
    python -m trainers.evaluate sweep=runs/sweeps/<time>                # -> <sweep>/summary.csv, summary.md

``sweep=`` tests every run of a sweep that has no test table yet and lays the results out like the thesis's
tables: one table per dataset, a column per MP x phase cell, mean +/- std over seeds of the per-run means.
Other keys: ``episodes=`` and ``seed=`` replace the run's ``eval.test_episodes`` / ``eval.test_seed``;
``retest=true`` re-runs tests that already have a table; ``planner=false`` leaves out the planner's rows.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from envs import lower_layer_label, reward_term_label
from hvmp.phase import phase_label
from trainers import checkpoint as ckpt
from trainers.cells import group_cells
from trainers.cli import arg, parse
from trainers.config import (
    CONFIG_DIR,
    CONFIG_NAME,
    RUN_CONFIG,
    identity_differences,
    load_run_config,
    resolve_device,
    validate_config,
)
from trainers.episodes import REWARD_TERMS, reward_terms, run_episodes, summarize, terms_of
from trainers.factory import make_actor, make_env
from trainers.plan import planner_test

__all__ = [
    "EXTRA_ROWS",
    "GAP_ROWS",
    "TEST_ROWS",
    "aggregate_sweep",
    "evaluate_run",
    "load_policy",
    "main",
    "run_test_protocol",
    "table_rows",
    "test_summary",
    "test_table",
]

#: the rows of Tables 4.1-4.4 around the reward terms: table row label -> episode field
_BEFORE_TERMS = {"r": "episode_return"}
_AFTER_TERMS = {"success rate": "success", "number of via points": "episode_length"}
#: rows after the thesis's in every test table: how via points and executed paths relate to the demonstrations,
#: and the episodes a step limit cut off
EXTRA_ROWS = {
    "via points inside": "via_inside",
    "path inside band": "path_inside",
    "path Mahalanobis": "path_mahalanobis",
    "unfinished": "unfinished",
}
#: rows comparing the policy with the reference planner on the same scenes (per-scene differences)
GAP_ROWS = ("planner r", "gap to planner", "within 0.1 of planner")
#: a policy is "within" the planner on a scene when its return is at least the planner's minus this
WITHIN = 0.1
#: rows after the thesis's: what each run of a cell cost (a run that logged no wall clock shows n/a)
COST_ROWS = {
    "env steps": lambda mean, std: f"{mean:,.0f}" if std == 0 else f"{mean:,.0f} ± {std:,.0f}",
    "wall-clock (min)": lambda mean, std: "n/a" if math.isnan(mean) else _pm(mean, std),
}
TEST_CSV, TEST_MD, SUMMARY_CSV, SUMMARY_MD = "test.csv", "test.md", "summary.csv", "summary.md"


def table_rows(terms: Iterable[str] | None = None) -> dict[str, str]:
    """Table row label -> episode field, in the order of Tables 4.1-4.4: ``r``, the reward terms, the success
    rate and the number of via points.

    Parameters
    ----------
    terms : iterable of str, optional
        Reward terms (default: every one registered now, :data:`envs.REWARD_TERMS`); a registered term's row
        comes after the built-in ones, labelled by its label (:func:`envs.register_reward_term`).

    Raises
    ------
    ValueError
        For a term whose label is already another row's.
    """
    rows = dict(_BEFORE_TERMS)
    others = {*_AFTER_TERMS, *EXTRA_ROWS, *GAP_ROWS, *COST_ROWS}
    for term in reward_terms(terms):
        label = reward_term_label(term)
        if label in rows or label in others:
            raise ValueError(f"reward term {term!r}: its label {label!r} is already a row of the test tables")
        rows[label] = term
    return {**rows, **_AFTER_TERMS}


#: :func:`table_rows` of the built-in terms: the rows of Tables 4.1-4.4 exactly
TEST_ROWS = table_rows(REWARD_TERMS)


def _pm(mean: float, std: float) -> str:
    return f"{mean:.2f} ± {std:.2f}"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def test_summary(
    episodes: dict[str, torch.Tensor], planner: dict[str, torch.Tensor] | None = None
) -> dict[str, tuple[float, float]]:
    """Every row of a test table as (mean, std) over episodes; with ``planner`` (the planner's episodes on the
    same scenes, in the same order) also :data:`GAP_ROWS`."""
    per_field = summarize(episodes)
    rows = {**table_rows(terms_of(episodes)), **EXTRA_ROWS}
    summary = {label: per_field[field] for label, field in rows.items()}
    if planner is not None:
        policy_r, planner_r = episodes["episode_return"].double(), planner["episode_return"].double()
        if policy_r.shape != planner_r.shape:
            raise ValueError(
                f"the planner's episodes ({planner_r.numel()}) are not the policy's scenes ({policy_r.numel()})"
            )
        gap = policy_r - planner_r
        within = (gap >= -WITHIN).double()
        for label, values in zip(GAP_ROWS, (planner_r, gap, within)):
            summary[label] = (values.mean().item(), values.std(correction=0).item())
    return summary


def test_table(
    episodes: dict[str, torch.Tensor], title: str, planner: dict[str, torch.Tensor] | None = None
) -> str:
    """The markdown test table of ``episodes`` (one column, ``title``), with the gap rows given ``planner``."""
    summary = test_summary(episodes, planner)
    return _markdown(["metric", title], [[label, _pm(*value)] for label, value in summary.items()])


def run_test_protocol(
    cfg: DictConfig, actor, run_dir: Path, *, planner: bool = True
) -> dict[str, torch.Tensor]:
    """Run the test protocol for ``actor`` and write its table to ``run_dir`` (``test.csv``, ``test.md``).

    ``planner`` adds :data:`GAP_ROWS`, from the planner's cached episodes on the same scenes (planned now if
    this cell's scenes have not been planned before).

    Returns
    -------
    dict of str to tensor
        The test episodes, as :func:`trainers.episodes.run_episodes` returns them.
    """
    env = make_env(cfg, num_envs=cfg.eval.test_episodes, seed=cfg.eval.test_seed)
    episodes = run_episodes(env, actor, seed=cfg.eval.test_seed, max_steps=cfg.eval.max_episode_steps)
    env.close()
    reference = planner_test(cfg) if planner else None
    summary = test_summary(episodes, reference)
    n = episodes["episode_return"].numel()
    with open(run_dir / TEST_CSV, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["metric", "mean", "std", "episodes"])
        writer.writerows([label, mean, std, n] for label, (mean, std) in summary.items())
    title = (
        f"{cfg.dataset.name}, {lower_layer_label(cfg.mp.name)} {phase_label(cfg.phase.name)}, seed {cfg.seed}"
    )
    table = _markdown(["metric", title], [[label, _pm(*value)] for label, value in summary.items()])
    note = (
        f"\n{n} deterministic episodes on the scenes of seed {cfg.eval.test_seed} (at most "
        f"{cfg.eval.max_episode_steps} macro steps each).\n"
    )
    (run_dir / TEST_MD).write_text(table + note)
    return episodes


def load_policy(run_dir: str | Path, *, cfg: DictConfig | None = None, device=None):
    """A run's config, a one-episode environment of its cell and its last checkpointed actor.

    Parameters
    ----------
    run_dir : path
        A training run directory (it holds the run's config and checkpoint).
    cfg : DictConfig, optional
        The run's config with changes (e.g. another evaluation seed); default: as the run saved it. What the
        run is (its seed, dataset, MP, phase, environment and networks) must stay as its checkpoint has it.
    device : torch.device or str, optional
        Where the actor runs; default: the run's configured device.

    Returns
    -------
    cfg, env, actor
    """
    run_dir, given = Path(run_dir), cfg is not None
    cfg = load_run_config(run_dir) if cfg is None else cfg
    path = run_dir / ckpt.CHECKPOINT
    state = ckpt.load_checkpoint(path)
    # another run's checkpoint with networks of the same shapes would load, and be tested under this label
    differ = [] if state.get("config") is None else identity_differences(cfg, state["config"])
    if differ:
        described = "the given cfg" if given else run_dir / RUN_CONFIG
        raise ckpt.CheckpointError(
            f"{path} was written by another run than {described} describes: they differ in "
            f"{', '.join(differ[:6])}{' ...' if len(differ) > 6 else ''}"
        )
    env = make_env(cfg, num_envs=1, seed=cfg.eval.seed)
    actor = make_actor(cfg, env, resolve_device(cfg.device) if device is None else torch.device(device))
    try:
        actor.load_state_dict(state["actor"])
    except (RuntimeError, KeyError) as err:
        raise ckpt.CheckpointError(f"{path}: does not match {run_dir / RUN_CONFIG} ({err})") from err
    return cfg, env, actor


def evaluate_run(
    run_dir: str | Path, *, episodes: int | None = None, seed: int | None = None, planner: bool = True
) -> dict:
    """Run :func:`run_test_protocol` on a run's policy as last checkpointed (the final one for a finished run)."""
    run_dir = Path(run_dir)
    # checked as the caller passed them, before they become the run's eval.test_* fields
    for name, value, low in (("episodes", episodes, 1), ("seed", seed, 0)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
            raise ValueError(f"{name} ({value!r}) must be an integer >= {low}")
    cfg = _with_test_defaults(load_run_config(run_dir))
    if episodes is not None:
        cfg.eval.test_episodes = episodes
    if seed is not None:
        cfg.eval.test_seed = seed
    validate_config(cfg)
    cfg, env, actor = load_policy(run_dir, cfg=cfg)
    env.close()
    return run_test_protocol(cfg, actor, run_dir, planner=planner)


def _with_test_defaults(cfg: DictConfig) -> DictConfig:
    """A run saved before ``eval.test_episodes``/``eval.test_seed`` existed gets today's defaults for them."""
    defaults = OmegaConf.load(Path(CONFIG_DIR) / f"{CONFIG_NAME}.yaml")
    for key in ("test_episodes", "test_seed"):
        if key not in cfg.eval:
            cfg.eval[key] = defaults.eval[key]
    for key in ("eval.test_steps", "eval.test_envs"):
        if OmegaConf.select(cfg, key, default=None) is not None:
            cfg.eval.pop(key.split(".")[1])
    for key in ("planner", "plan_cache_dir"):
        if key not in cfg:
            cfg[key] = defaults[key]
    return cfg


def _read_test(run_dir: Path) -> dict[str, float]:
    with open(run_dir / TEST_CSV, newline="") as file:
        return {row["metric"]: float(row["mean"]) for row in csv.DictReader(file)}


def _test_episodes(run_dir: Path) -> int:
    """How many scenes a run's ``test.csv`` covers (its ``episodes`` column)."""
    with open(run_dir / TEST_CSV, newline="") as file:
        return int(next(csv.DictReader(file))["episodes"])


def _read_cost(run_dir: Path, cfg: DictConfig) -> dict[str, float]:
    """What the tested policy cost: env steps and wall-clock minutes at its checkpoint, the one the test loads
    (a run stopped before its budget reports where it stopped). What an older or unreadable checkpoint lacks
    comes from the budget and the CSV log's last wall-clock (NaN when not logged)."""
    try:
        state = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
    except ckpt.CheckpointError:
        state = {}
    frames = state.get("frames", cfg.collector.total_frames)
    if "wall_clock_s" in state:
        return {"env steps": float(frames), "wall-clock (min)": float(state["wall_clock_s"]) / 60.0}
    wall = run_dir / "logs" / "scalars" / "train" / "wall_clock_s.csv"
    minutes = float("nan")
    if wall.is_file() and (lines := wall.read_text().split()):
        minutes = float(lines[-1].split(",")[1]) / 60.0
    return {"env steps": float(frames), "wall-clock (min)": minutes}


def aggregate_sweep(sweep_dir: str | Path, *, retest: bool = False, **test_kwargs) -> str:
    """Test every run under ``sweep_dir`` (unless tested already) and write the thesis-style summary tables.

    A test protocol other than the runs' own (``episodes``, ``seed`` or ``planner=False`` given) retests every
    run, since the tables the runs wrote when they finished were made with theirs. Runs whose tables cover
    different numbers of scenes are named below the summary.

    Returns
    -------
    str
        The markdown written to ``<sweep_dir>/summary.md``.
    """
    sweep_dir = Path(sweep_dir)
    unknown = sorted(set(test_kwargs) - {"episodes", "seed", "planner"})
    if unknown:  # checked before any run is tested: they used to be ignored when every run was tested already
        raise TypeError(
            f"aggregate_sweep() got unexpected keyword arguments {unknown}; it takes episodes, seed, planner"
        )
    # hydra's own record (<run>/.hydra/config.yaml, .hydra/resumed/) is no run
    configured = sorted(
        path.parent
        for path in sweep_dir.rglob(RUN_CONFIG)
        if not any(part.startswith(".") for part in path.parent.relative_to(sweep_dir).parts)
    )
    run_dirs = [run for run in configured if (run / ckpt.CHECKPOINT).exists()]
    if not run_dirs:
        raise FileNotFoundError(f"{sweep_dir}: no run directories (with {RUN_CONFIG} and {ckpt.CHECKPOINT})")
    unstarted = [str(run.relative_to(sweep_dir)) for run in configured if run not in run_dirs]
    if test_kwargs.get("episodes") is not None or test_kwargs.get("seed") is not None:
        retest = True
    if test_kwargs.get("planner", True) is False:
        retest = True
    scenes: dict[int, list[str]] = defaultdict(list)  # test episodes -> the runs tested on that many
    for run_dir in run_dirs:
        if retest or not (run_dir / TEST_CSV).exists():
            evaluate_run(run_dir, **test_kwargs)
        scenes[_test_episodes(run_dir)].append(str(run_dir.relative_to(sweep_dir)))
    # dataset -> cell label -> per-seed means of every row. Cells as the learning curves group them: runs that
    # differ in more than their seed (optim.lr=0.1 beside 3e-4) are columns of their own, not seeds of one
    cells: dict[str, dict[str, list[dict[str, float]]]] = {}
    cell_of: dict[str, tuple[str, str]] = {}  # label -> (mp, phase), for summary.csv
    for dataset, by_label in group_cells(run_dirs).items():
        cells[dataset] = {}
        for label, runs in by_label.items():
            configs = [load_run_config(run) for run in runs]
            cell_of[label] = (configs[0].mp.name, configs[0].phase.name)
            cells[dataset][label] = [
                {**_read_test(run), **_read_cost(run, cfg)} for run, cfg in zip(runs, configs)
            ]

    # the terms registered now, and after them those of test tables written where other terms were registered
    term_rows = list(table_rows())
    known = {*term_rows, *EXTRA_ROWS, *GAP_ROWS, *COST_ROWS}
    written = [
        label for by_cell in cells.values() for runs in by_cell.values() for run in runs for label in run
    ]
    other = [label for label in dict.fromkeys(written) if label not in known]
    after = term_rows.index(next(iter(_AFTER_TERMS)))
    gap_rows = GAP_ROWS if test_kwargs.get("planner", True) is not False else ()  # planner=false: left out
    labels = [*term_rows[:after], *other, *term_rows[after:], *EXTRA_ROWS, *gap_rows, *COST_ROWS]
    markdown, csv_rows = [], []
    for dataset, by_cell in sorted(cells.items()):
        keys = list(by_cell)  # thesis order (group_cells): linear first, ProMP before VMP within a phase
        header = ["metric", *keys]
        rows = []
        for label in labels:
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
                csv_rows.append([dataset, *cell_of[key], label, mean, std, len(values), key])
            rows.append(row)
        seeds = {key: len(runs) for key, runs in by_cell.items()}
        markdown.append(f"### {dataset}\n\n" + _markdown(header, rows) + f"\nseeds per cell: {seeds}\n")
    with open(sweep_dir / SUMMARY_CSV, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["dataset", "mp", "phase", "metric", "mean", "std", "seeds", "cell"])
        writer.writerows(csv_rows)
    if len(scenes) > 1:  # e.g. one run retested alone on other scenes: its column would mix protocols
        listed = "; ".join(f"{n} scenes: {', '.join(runs)}" for n, runs in sorted(scenes.items()))
        markdown.append(
            f"**The runs' tests cover different numbers of scenes** ({listed}); test them alike with "
            "`retest=true` (and the same `episodes=` / `seed=`).\n"
        )
    if unstarted:  # configured but never checkpointed: not in the tables, and said so
        markdown.append(
            f"**Left out, no {ckpt.CHECKPOINT} yet** ({len(unstarted)}): {', '.join(unstarted)}; resume the sweep "
            "to train them.\n"
        )
    text = "\n".join(markdown)
    (sweep_dir / SUMMARY_MD).write_text(text)
    return text


@dataclass
class EvaluateArgs:
    """Command-line keys of ``python -m trainers.evaluate`` (``key=value``)."""

    run: str | None = arg(None, "one run directory")
    sweep: str | None = arg(None, "a directory of runs (a hydra multirun directory)")
    episodes: int | None = arg(None, "scenes of the test; default: the run's eval.test_episodes (300)")
    seed: int | None = arg(None, "seed of the test scenes; default: the run's eval.test_seed")
    retest: bool = arg(False, "sweep: re-run tests that already wrote test.csv")
    planner: bool = arg(
        True, "add the planner's r and the policy's gap to it (planned once per cell, cached)"
    )


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m trainers.evaluate`` and ``hvmp-evaluate``."""
    prog = "python -m trainers.evaluate"
    args = parse(EvaluateArgs, argv, prog=prog, summary="The test table of a run, or the summary of a sweep.")
    if (args.run is None) == (args.sweep is None):
        raise SystemExit(
            f"{prog}: give exactly one of run=<run dir> and sweep=<sweep dir> (--help lists the keys)"
        )
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"episodes ({args.episodes}) must be a positive integer")
    if args.seed is not None and args.seed < 0:  # named as typed, before it becomes the run's eval.test_seed
        raise SystemExit(f"seed ({args.seed}) must be an integer >= 0")
    # a context, not torch.set_grad_enabled(False): main() also runs in-process (tests, notebooks)
    with torch.no_grad():
        if args.run is not None:
            evaluate_run(args.run, episodes=args.episodes, seed=args.seed, planner=args.planner)
            print((Path(args.run) / TEST_MD).read_text())
            print(f"-> {Path(args.run) / TEST_CSV}, {Path(args.run) / TEST_MD}")
        else:
            kwargs = {"episodes": args.episodes, "seed": args.seed, "planner": args.planner}
            print(aggregate_sweep(args.sweep, retest=args.retest, **kwargs))
            print(f"-> {Path(args.sweep) / SUMMARY_CSV}, {Path(args.sweep) / SUMMARY_MD}")


if __name__ == "__main__":
    main()
