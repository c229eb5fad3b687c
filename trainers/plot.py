"""Pictures of training runs: ``python -m trainers.plot dir=<dir>`` (or ``hvmp-plot dir=<dir>``).

``<dir>`` is one run directory (it holds the run's ``config.yaml``) or any directory above runs, such as a
sweep's. Figures of all runs go into ``<dir>`` (several directories are drawn together into ``--out``),
pictures of one run into the run:

=================================  ================================================================  =========
file                               shows                                                             thesis
=================================  ================================================================  =========
``<dir>/learning_curves.png``      episode length, episodic return and success rate over env        A.1, A.2
                                   steps from the ``train/`` rows: a column per dataset, a colour
                                   per cell (MP x phase and whatever else differs), mean ± std over
                                   seeds; a dashed line per cell at the planner's r on the test
                                   scenes (from the runs' test tables)
``<dir>/eval_curves.png``          the same from the deterministic ``eval/`` rows, when logged       --
``<dir>/cell_episodes.png``        one deterministic episode per cell (its first seed's policy) on   4.4-4.19
                                   the same scene, a row per dataset: path, via points, obstacle
``<run>/episode.png``              one deterministic episode of the checkpointed policy, 2 x 2       4.4-4.19
``<run>/episode.gif``              the same episode animated                                         --
=================================  ================================================================  =========

The curves read the CSV files of TorchRL's ``CSVLogger`` (``logger=csv``, the default), one ``step,value``
file per metric under ``<run>/logs/scalars/<prefix>/<name>.csv`` (docs/training.md lists the metrics).
The episode pictures need the run's ``checkpoint.pt``; a run without one gets its curves only.

::

    python -m trainers.plot dir=runs/sweeps/<time>                  # curves of the sweep, an episode per run
    python -m trainers.plot dir=runs/angle/vmp-relu/seed=0/<time>   # one run
    python -m trainers.plot dir=<dir> cells_only=true               # curves and cell_episodes.png only
    python -m trainers.plot dir=<dir> episodes=false                # curves only (fast)
    python -m trainers.plot dir=<dir> curves=episode_return,r_sim   # other curves (docs/training.md)
    python -m trainers.plot dir=<sweep a> dir=<sweep b> out=<dir>   # several sweeps in one set of figures
    python -m trainers.plot --help                                  # every key
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.font_manager import FontProperties
from matplotlib.ticker import EngFormatter

import envs
import hvmp.plot as hp
from envs import reward_term_label
from envs.render import Episode, plot_episode, plot_episode_path, run_episode, save_gif
from trainers import checkpoint as ckpt
from trainers.cells import group_cells
from trainers.cli import arg, parse
from trainers.config import RUN_CONFIG, load_run_config
from trainers.evaluate import TEST_CSV, load_policy

__all__ = [
    "CURVES",
    "find_runs",
    "main",
    "metric_label",
    "planner_reference",
    "plot_cell_episodes",
    "plot_learning_curves",
    "plot_run_episode",
    "read_scalars",
    "seed_band",
]

#: the curves of Figures A.1/A.2, metric name -> axis label
CURVES = {
    "episode_length": "episode length (via points)",
    "episode_return": "episodic return",
    "success_rate": "success rate",
}
LEARNING_CURVES, EVAL_CURVES, CELL_EPISODES, EPISODE_PNG, EPISODE_GIF = (
    "learning_curves.png",
    "eval_curves.png",
    "cell_episodes.png",
    "episode.png",
    "episode.gif",
)
#: matplotlib's tab10 reordered so that two cells (ProMP, VMP) come out green and blue, as in the thesis
_PALETTE = [plt.get_cmap("tab10")(i) for i in (2, 0, 1, 4, 3, 5, 6, 7, 8, 9)]
_FIGURE_DPI = 110
#: figure titles by log prefix: whose episodes the rows average
_SOURCES = {
    "train": "training episodes (exploring policy)",
    "eval": "evaluation episodes (deterministic policy)",
}


def metric_label(name: str) -> str:
    """The axis label of a logged episode curve: :data:`CURVES`' own, a reward term's label (built-in or
    registered with :func:`envs.register_reward_term`), else the name itself."""
    if name in CURVES:
        return CURVES[name]
    if name in envs.REWARD_TERMS:
        return f"{reward_term_label(name)} (summed over the episode)"
    return name


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=_FIGURE_DPI)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------
# runs and their logs
# ---------------------------------------------------------------------------------------------------------
def find_runs(root: str | Path) -> list[Path]:
    """The run directories at or below ``root``: those holding a ``config.yaml`` the trainer wrote.

    Hydra's own record (``.hydra/config.yaml``) and anything else below a hidden directory is skipped.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a directory")
    runs = [
        path.parent
        for path in root.rglob(RUN_CONFIG)
        if not any(part.startswith(".") for part in path.parent.relative_to(root).parts)
    ]
    return sorted(runs)


def read_scalars(run_dir: str | Path, prefix: str = "train") -> dict[str, np.ndarray]:
    """A run's logged curves under ``prefix`` (``train``, ``eval`` or ``test``).

    Returns
    -------
    dict of str to ndarray
        Metric name (``"success_rate"``, ...) -> ``[n_rows, 2]`` float64 array of (env step, value), sorted
        by step; empty when the run logged nothing there (``logger=none`` or ``wandb``, or no rows yet).
    """
    folder = Path(run_dir) / "logs" / "scalars" / prefix
    curves = {}
    for path in sorted(folder.glob("*.csv")):
        # complete step,value lines only: a run killed mid-write (still running, not yet resumed) may end in a
        # torn one, which trainers.checkpoint.truncate_csv drops on resume
        text = path.read_text()
        lines = [
            line for line in text.splitlines(keepends=True) if line.endswith("\n") and line.count(",") == 1
        ]
        rows = np.loadtxt(lines, delimiter=",", ndmin=2) if lines else np.empty((0, 2))
        if rows.size:
            curves[path.stem] = rows[np.argsort(rows[:, 0], kind="stable")]
    return curves


def seed_band(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation over seeds at every logged step.

    Seeds of one cell log at the same steps; a seed that stopped early (or skipped a row because no episode
    ended in it) simply does not count at the steps it lacks.

    Parameters
    ----------
    curves : sequence of ndarray, each shape (n_rows, 2)
        (step, value) rows of one metric, one array per seed.

    Returns
    -------
    steps, mean, std, count : ndarray, shape (n_steps,)
        The union of the seeds' steps; mean and population std (``ddof=0``, as the test tables) over the
        ``count`` seeds logged at each step.
    """
    if not curves:
        raise ValueError("curves must hold at least one seed's (step, value) rows")
    steps = np.unique(np.concatenate([np.asarray(c)[:, 0] for c in curves]))
    table = np.full((len(curves), len(steps)), np.nan)  # [n_seeds, n_steps]
    for row, curve in zip(table, curves):
        curve = np.asarray(curve)
        row[np.searchsorted(steps, curve[:, 0])] = curve[:, 1]
    count = np.isfinite(table).sum(0)
    mean = np.nanmean(table, axis=0)
    std = np.sqrt(np.nanmean((table - mean) ** 2, axis=0))
    return steps, mean, std, count


def _axes_grid(axes, shape: tuple[int, int], layout: str) -> np.ndarray:
    """The caller's axes as a ``shape`` grid, or ValueError naming what is needed (numpy's reshape error
    named neither the argument nor the grid)."""
    grid = np.asarray(axes, dtype=object)
    if grid.size != shape[0] * shape[1]:
        raise ValueError(f"axes must hold {shape[0]} x {shape[1]} Axes ({layout}), got {grid.size}")
    return grid.reshape(shape)


def planner_reference(runs: Sequence[Path]) -> float | None:
    """The planner's r on the test scenes of a cell, from its runs' test tables (None when none has it)."""
    values = []
    for run in runs:
        table = Path(run) / TEST_CSV
        if table.is_file():
            with open(table, newline="") as file:
                values += [float(row["mean"]) for row in csv.DictReader(file) if row["metric"] == "planner r"]
    return float(np.mean(values)) if values else None


# ---------------------------------------------------------------------------------------------------------
# learning curves
# ---------------------------------------------------------------------------------------------------------
def plot_learning_curves(
    runs: str | Path | Sequence[str | Path],
    axes=None,
    *,
    prefix: str = "train",
    metrics: Mapping[str, str] | Sequence[str] | None = None,
) -> np.ndarray:
    """Learning curves of runs over env steps, mean ± std over seeds per cell (thesis Figures A.1, A.2).

    Parameters
    ----------
    runs : path or sequence of paths
        A run or sweep directory (searched with :func:`find_runs`), or run directories.
    axes : Axes, shape (n_metrics, n_datasets), optional
    prefix : {"train", "eval"}
        Which rows: ``train`` averages the exploring policy's episodes since the previous row, ``eval`` the
        deterministic evaluation episodes.
    metrics : dict or sequence of str, optional
        Metric name -> axis label, a row of panels each, or metric names labelled by :func:`metric_label` (a
        registered reward term by its label); default :data:`CURVES`.

    Returns
    -------
    axes : ndarray of Axes, shape (n_metrics, n_datasets)
        A column per dataset; in every panel one colour per cell (the same cell has the same colour in
        every column) with a line for the mean and a band of ± one std over seeds.
    """
    metrics = CURVES if metrics is None else metrics
    if isinstance(runs, (str, Path)):
        runs = find_runs(runs)
    runs = [Path(run) for run in runs]
    logs = {run: read_scalars(run, prefix) for run in runs}
    runs = [run for run in runs if logs[run]]
    if not runs:
        raise FileNotFoundError(
            f"no {prefix}/ curves found: the runs need CSV logs under <run>/logs/scalars/{prefix}/ (logger=csv)"
        )
    # loads the runs' configs, which imports their plugins (registered terms' labels)
    cells = group_cells(runs)
    if not isinstance(metrics, Mapping):
        metrics = {name: metric_label(name) for name in metrics}
    labels = list(dict.fromkeys(label for by_cell in cells.values() for label in by_cell))
    colors = {label: _PALETTE[i % len(_PALETTE)] for i, label in enumerate(labels)}
    if axes is None:
        _, axes = plt.subplots(
            len(metrics), len(cells), figsize=(max(6.0, 4.6 * len(cells) + 0.6), 2.5 * len(metrics) + 0.9),
            layout="constrained", squeeze=False, sharex="col",
        )  # fmt: skip
    axes = _axes_grid(axes, (len(metrics), len(cells)), "a row per metric, a column per dataset")
    for col, (dataset, by_cell) in enumerate(cells.items()):
        for row, (metric, axis_label) in enumerate(metrics.items()):
            ax = axes[row, col]
            for label, cell_runs in by_cell.items():
                curves = [logs[run][metric] for run in cell_runs if metric in logs[run]]
                if not curves:
                    continue
                steps, mean, std, _ = seed_band(curves)
                seeds = f"{len(curves)} seed{'s' * (len(curves) != 1)}"
                hp.line_band(steps, mean, std, ax, color=colors[label],
                             label=f"{label} ({seeds}): mean ± std")  # fmt: skip
                if len(steps) == 1:  # a line of one point draws nothing: mark it
                    ax.errorbar(steps, mean, yerr=std, color=colors[label], marker="o", capsize=3,
                                label=f"{label} ({seeds}): mean ± std")  # fmt: skip
                reference = planner_reference(cell_runs) if metric == "episode_return" else None
                if reference is not None:
                    ax.axhline(reference, color=colors[label], linestyle="--", linewidth=1.0,
                               label=f"{label}: planner r on the test scenes")  # fmt: skip
            ax.set_ylabel(axis_label)
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.grid(alpha=0.3)
            if metric.endswith("_rate"):
                ax.set_ylim(-0.03, 1.03)
        axes[0, col].set_title(dataset)
        axes[-1, col].set_xlabel("env steps")
    fig = axes[0, 0].figure
    if not fig.get_suptitle():  # a caller's own title stays
        fig.suptitle(_SOURCES.get(prefix, f"{prefix}/ rows"))
    # a single column of panels is too narrow for three legend entries side by side
    ncols = min(len(labels), 3 if axes.shape[1] > 1 else 2)
    if max(map(len, labels), default=0) > 40:  # cells told apart by several keys: one entry per line fits
        ncols = 1
    for old in [legend for legend in fig.legends if getattr(legend, "_hvmp_cells", False)]:
        old.remove()  # drawn again into the same axes: one legend, not one per call
    legend = hp.legend(
        fig, list(axes.flat), loc="outside lower center", ncols=ncols, wrap=_legend_width(fig, ncols)
    )
    if legend is not None:
        legend._hvmp_cells = True
    return axes


def _legend_width(fig, ncols: int) -> int:
    """Characters per line of a legend entry that fit ``ncols`` columns across ``fig`` at the legend's font:
    longer labels (cells told apart by many keys) wrap instead of running off the figure."""
    points = FontProperties(size="small").get_size_in_points()
    per_inch = 72.0 / (0.6 * points)  # an average glyph of the default sans font is ~0.55 em wide
    return max(20, int(fig.get_figwidth() * per_inch / ncols) - 8)  # less the swatch and the padding


# ---------------------------------------------------------------------------------------------------------
# episodes of a checkpointed policy
# ---------------------------------------------------------------------------------------------------------
def _policy_episode(run_dir: Path, seed: int | None, max_steps: int | None):
    """One deterministic episode of a run's checkpointed policy on the CPU: ``(env, Episode)``.

    Defaults: the run's ``eval.seed`` (its first evaluation scene) and ``eval.max_episode_steps``.
    """
    cfg = load_run_config(run_dir)
    cfg.env.device = "cpu"  # drawing needs no accelerator, whatever the run trained on
    cfg, env, actor = load_policy(run_dir, cfg=cfg, device="cpu")
    seed = cfg.eval.seed if seed is None else seed
    max_steps = cfg.eval.max_episode_steps if max_steps is None else max_steps
    return env, run_episode(env, actor, seed=seed, max_steps=max_steps)


def plot_run_episode(
    run_dir: str | Path,
    *,
    seed: int | None = None,
    max_steps: int | None = None,
    frames_per_step: int = 6,
) -> Episode:
    """Run one deterministic episode of a run's checkpointed policy; write ``episode.png`` and ``.gif``.

    Parameters
    ----------
    run_dir : path
        A run directory with ``config.yaml`` and ``checkpoint.pt``.
    seed : int, optional
        Seed of the episode's start and obstacle; default: the run's ``eval.seed``, so the picture shows
        the first of its evaluation episodes.
    max_steps : int, optional
        Macro steps at most; default: the run's ``eval.max_episode_steps``.
    frames_per_step : int
        GIF frames per macro step (see :func:`envs.render.save_gif`).

    Returns
    -------
    Episode
        What was drawn.
    """
    run_dir = Path(run_dir)
    env, episode = _policy_episode(run_dir, seed, max_steps)
    _save(plot_episode(env, episode)[0, 0].figure, run_dir / EPISODE_PNG)
    save_gif(env, episode, run_dir / EPISODE_GIF, frames_per_step=frames_per_step)
    env.close()
    return episode


def plot_cell_episodes(
    runs: str | Path | Sequence[str | Path],
    axes=None,
    *,
    seed: int | None = None,
    max_steps: int | None = None,
) -> np.ndarray:
    """One deterministic episode per cell, a row per dataset, every cell of a row on the same scene.

    Each cell shows the policy of its first checkpointed seed (runs sorted by path; cells without a checkpoint
    are left out), so a row compares how the MP x phase cells of a dataset pass the same obstacle.

    Parameters
    ----------
    runs : path or sequence of paths
        A run or sweep directory (searched with :func:`find_runs`), or run directories.
    axes : Axes, shape (n_datasets, n_cells), optional
        ``n_cells`` is the largest number of checkpointed cells of a dataset; spare panels are hidden.
    seed : int, optional
        Seed of the scene (start and obstacle); default: each run's ``eval.seed``.
    max_steps : int, optional
        Macro steps at most; default: each run's ``eval.max_episode_steps``.

    Returns
    -------
    axes : ndarray of Axes, shape (n_datasets, n_cells)
    """
    runs = find_runs(runs) if isinstance(runs, str | Path) else [Path(run) for run in runs]
    # each cell's first checkpointed seed: a first seed not checkpointed yet (still starting) leaves the next
    chosen = {
        dataset: {
            label: checkpointed[0]
            for label, cell in cells.items()
            if (checkpointed := [run for run in sorted(cell) if (run / ckpt.CHECKPOINT).exists()])
        }
        for dataset, cells in group_cells(runs).items()
    }
    chosen = {dataset: cells for dataset, cells in chosen.items() if cells}
    if not chosen:
        raise FileNotFoundError(f"no run with a {ckpt.CHECKPOINT} among {len(runs)} runs: nothing to draw")
    n_rows, n_cols = len(chosen), max(len(cells) for cells in chosen.values())
    if axes is None:
        _, axes = plt.subplots(n_rows, n_cols, figsize=(3.6 * n_cols, 3.9 * n_rows + 1.0), layout="constrained",
                               squeeze=False)  # fmt: skip
    axes = _axes_grid(axes, (n_rows, n_cols), "a row per dataset, a column per cell")
    for row, (dataset, cells) in zip(axes, chosen.items()):
        for ax, (label, run) in zip(row, cells.items()):
            env, episode = _policy_episode(run, seed, max_steps)
            title = (
                f"{dataset}: {label}\n{episode.outcome}, {episode.n_steps} via, "
                f"return {episode.episode_return:.2f}"
            )
            plot_episode_path(env, episode, ax, title=title)
            env.close()
        for ax in row[len(cells) :]:
            ax.set_visible(False)
    for ax in axes[:, 1:].flat:
        ax.set_ylabel("")
    for ax in axes[:-1].flat:
        ax.set_xlabel("")
    visible = [ax for ax in axes.flat if ax.get_visible()]
    # the legend spans the figure: as many columns as a row of panels has room for
    hp.legend(axes[0, 0].figure, visible, loc="outside lower center", ncols=min(4, max(2, n_cols)))
    return axes


# ---------------------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------------------
@dataclass
class PlotArgs:
    """Command-line keys of ``python -m trainers.plot`` (``key=value``)."""

    dir: str | None = arg(None, "a run directory or a directory of runs (a sweep); repeat dir= for several")
    out: str | None = arg(None, "where the figures go (default: the one dir; needed for several)")
    episodes: bool = arg(True, "false: draw the learning curves only")
    cells_only: bool = arg(False, "the curves and one episode per cell, no picture per run")
    seed: int | None = arg(None, "episode seed (default: the run's eval.seed)")
    max_steps: int | None = arg(None, "macro steps per episode at most")
    frames_per_step: int = arg(6, "GIF frames per macro step")
    curves: str | None = arg(
        None, "logged metrics drawn, a row each: episode_return,r_sim (default: A.1/A.2's)"
    )


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m trainers.plot`` and ``hvmp-plot``."""
    prog = "python -m trainers.plot"
    argv = sys.argv[1:] if argv is None else list(argv)
    # dir= may repeat, and run directories contain the dotlist's grammar (mp=vmp,seed=0): taken verbatim
    dirs = [Path(word[4:]) for word in argv if word.startswith("dir=")]
    args = parse(
        PlotArgs,
        [word for word in argv if not word.startswith("dir=")],
        prog=prog,
        summary="Learning curves of a run or sweep directory, an episode per cell, and one (PNG + GIF) per run.",
    )
    if not dirs:
        raise SystemExit(f"{prog}: dir=<run or sweep dir> is required (--help lists the keys)")
    if args.out is None and len(dirs) > 1:
        raise SystemExit(
            f"{prog}: out=<dir> is required with several directories: where should their figures go?"
        )
    out = dirs[0] if args.out is None else Path(args.out)
    runs = sorted({run for folder in dirs for run in find_runs(folder)})
    if not runs:
        where = ", ".join(str(folder) for folder in dirs)
        raise SystemExit(f"{where}: no training runs there (directories with a {RUN_CONFIG})")
    curves = (
        None if args.curves is None else [name.strip() for name in args.curves.split(",") if name.strip()]
    )
    if curves is not None:  # a misspelt name would draw an empty panel
        logged = {name for run in runs for prefix in ("train", "eval") for name in read_scalars(run, prefix)}
        missing = [name for name in curves if name not in logged]
        if missing:
            raise SystemExit(
                f"{prog}: curves={args.curves}: no run logged {', '.join(missing)} "
                f"(logged: {', '.join(sorted(logged)) or 'nothing'})"
            )
    out.mkdir(parents=True, exist_ok=True)
    plt.switch_backend("Agg")  # files only: no window is ever opened
    # a context, not torch.set_grad_enabled(False): main() also runs in-process (tests, notebooks)
    with torch.no_grad():
        for prefix, name in (("train", LEARNING_CURVES), ("eval", EVAL_CURVES)):
            if any(read_scalars(run, prefix) for run in runs):
                axes = plot_learning_curves(runs, prefix=prefix, metrics=curves)
                _save(axes[0, 0].figure, out / name)
                print(f"-> {out / name}")
            else:
                print(f"{out}: no {prefix}/ CSV logs (logger=csv), no {name}")
        if not args.episodes:
            return
        if any((run / ckpt.CHECKPOINT).exists() for run in runs):
            axes = plot_cell_episodes(runs, seed=args.seed, max_steps=args.max_steps)
            _save(axes[0, 0].figure, out / CELL_EPISODES)
            print(f"-> {out / CELL_EPISODES}")
        if args.cells_only:
            return
        for run in runs:
            if not (run / ckpt.CHECKPOINT).exists():
                print(f"{run}: no {ckpt.CHECKPOINT}, no episode pictures")
                continue
            episode = plot_run_episode(
                run, seed=args.seed, max_steps=args.max_steps, frames_per_step=args.frames_per_step
            )
            vias = f"{episode.n_steps} via point{'s' * (episode.n_steps != 1)}"
            print(f"-> {run / EPISODE_PNG}, {run / EPISODE_GIF} ({episode.outcome}, {vias})")


if __name__ == "__main__":
    main()
