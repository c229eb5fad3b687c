"""A hydra launcher that trains the jobs of a sweep K at a time in one process (``hydra/launcher=batched``).

    python -m trainers.train -m experiment=table4_3_angle hydra/launcher=batched        # 12 runs, one process
    python -m trainers.train -m experiment=table4_3_angle hydra/launcher=batched hydra.launcher.runs_per_process=4
    python -m trainers.train -m experiment=table4_3_angle hydra/launcher=batched \
        hydra.launcher.runs_per_process=6 hydra.launcher.processes=2         # two groups of 6, on two cores

Every job is composed, checked and given its directory exactly as hydra's basic launcher does (all of them
before any training starts, so a bad override fails at once); then each group of ``runs_per_process`` jobs is
trained by :func:`trainers.train.train_many`, one vmapped gradient step for the group, ``processes`` groups at a
time (each in a process of its own; with ``threads=auto`` the processes share the cores out). The jobs of a group must
share networks, optimizer and loop settings (:func:`trainers.multirun.check_batchable`); they may differ in
dataset, MP, phase, seed and env overrides, which is what the thesis's tables sweep.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import multiprocessing
from collections.abc import Iterator, Sequence
from pathlib import Path

from hydra._internal.core_plugins.basic_launcher import BasicLauncher
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict

__all__ = [
    "BatchedLauncher",
    "SequentialLauncher",
    "deferred",
    "deferred_training",
    "prepare_jobs",
    "train_groups",
]

log = logging.getLogger(__name__)

#: while :func:`deferred_training` is active, the jobs that ``trainers.train.main`` checked instead of training
#: them. It lives here, not in trainers.train: under ``python -m trainers.train`` that module runs as
#: ``__main__``, a second copy whose globals the launcher would not see.
deferred: list[tuple[DictConfig, Path]] | None = None


@contextlib.contextmanager
def deferred_training() -> Iterator[list[tuple[DictConfig, Path]]]:
    """Within this context ``trainers.train.main`` appends ``(config, run dir)`` of its checked job to the
    yielded list instead of training it."""
    global deferred
    deferred = []
    try:
        yield deferred
    finally:
        deferred = None


class BatchedLauncher(Launcher):
    """Hydra's basic launcher, except that the task runs ``runs_per_process`` jobs at a time, together.

    Configured by configs/hydra/launcher/batched.yaml (``runs_per_process``: jobs trained together, the last
    group may be smaller; 1 trains them one at a time, as hydra's basic launcher does; ``processes``: groups
    trained at the same time, each in a spawned process of its own; 1 trains them one after the other in the
    launcher's process).
    """

    def __init__(self, runs_per_process: int = 12, processes: int = 1) -> None:
        for name, value in (("runs_per_process", runs_per_process), ("processes", processes)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"hydra.launcher.{name}: a positive integer, got {value!r}")
        self.runs_per_process = runs_per_process
        self.processes = processes
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from trainers.multirun import check_batchable

        assert self.config is not None and self.hydra_context is not None and self.task_function is not None
        log.info(f"Launching {len(job_overrides)} jobs, {self.runs_per_process} per process")
        returns, jobs = prepare_jobs(
            self.config, self.hydra_context, self.task_function, job_overrides, initial_job_idx
        )
        groups = [jobs[i : i + self.runs_per_process] for i in range(0, len(jobs), self.runs_per_process)]
        for group in groups:  # every group is checked before the first one trains
            if len(group) > 1:
                check_batchable([cfg for cfg, _ in group])
        train_groups(groups, self.processes)
        return returns


class SequentialLauncher(BasicLauncher):
    """Hydra's basic launcher (every job in turn, in this process; a job that fails is reported with the others
    when all have run), except that every job is first composed and checked, and its config written to its
    run directory, before the first one trains (configs/hydra/launcher/sequential.yaml, the default of sweeps).
    A bad override then fails at once, and ``resume=<sweep dir>`` finds every cell of a sweep stopped early,
    the ones that never started included."""

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        assert self.config is not None and self.hydra_context is not None and self.task_function is not None
        prepare_jobs(self.config, self.hydra_context, self.task_function, job_overrides, initial_job_idx)
        return super().launch(job_overrides, initial_job_idx)


def prepare_jobs(
    config: DictConfig,
    hydra_context: HydraContext,
    task_function: TaskFunction,
    job_overrides: Sequence[Sequence[str]],
    initial_job_idx: int,
) -> tuple[list[JobReturn], list[tuple[DictConfig, Path]]]:
    """Compose, check and give its directory every job of a sweep, as hydra's basic launcher does, without
    training any (``trainers.train.main`` under :func:`deferred_training`); write each job's config to its run
    directory. The first job that fails its checks raises, before anything trains.

    Returns hydra's job returns and the ``(config, run dir)`` of every job, in order."""
    from trainers.config import RUN_CONFIG

    setup_globals()
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    Path(str(config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
    returns: list[JobReturn] = []
    with deferred_training() as prepared:
        for idx, overrides in enumerate(job_overrides, start=initial_job_idx):
            log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
            sweep_config = hydra_context.config_loader.load_sweep_config(config, list(overrides))
            with open_dict(sweep_config):
                sweep_config.hydra.job.id = idx
                sweep_config.hydra.job.num = idx
            ret = run_job(
                hydra_context=hydra_context,
                task_function=task_function,
                config=sweep_config,
                job_dir_key="hydra.sweep.dir",
                job_subdir_key="hydra.sweep.subdir",
            )
            if ret.status == JobStatus.FAILED:
                _ = ret.return_value  # re-raises the job's error before any training starts
            returns.append(ret)
            configure_log(config.hydra.hydra_logging, config.hydra.verbose)
        jobs = list(prepared)
    for cfg, run_dir in jobs:
        # each job's config is on disk from the start, so a sweep stopped before its later jobs began is still
        # found and continued by resume=<sweep dir>
        run_dir.mkdir(parents=True, exist_ok=True)
        if not (run_dir / RUN_CONFIG).exists():
            OmegaConf.save(cfg, run_dir / RUN_CONFIG, resolve=True)
    return returns, jobs


def train_groups(groups: list[list[tuple[DictConfig, Path]]], processes: int = 1) -> None:
    """Train each group of jobs with :func:`trainers.train.train_many`, ``processes`` groups at a time.

    With ``processes > 1`` every group trains in a spawned process of its own (a fresh one per group: nothing
    of one group's torch or dynamo state carries over to the next); the first group that fails cancels the
    groups not yet started, and its error is raised once the groups already running have ended.
    """
    from trainers.train import train_many  # imports this module: import late

    starts = [sum(len(group) for group in groups[:i]) for i in range(len(groups))]
    if processes == 1 or len(groups) == 1:
        for start, group in zip(starts, groups):
            log.info(f"Training jobs {start}-{start + len(group) - 1} in one process")
            train_many(group)
        return
    workers = min(processes, len(groups))
    log.info(f"Training {len(groups)} groups, {workers} processes at a time")
    # spawned, not forked: a fork would copy this process's torch thread pools and hydra's state
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, max_tasks_per_child=1) as pool:
        run_at_most(pool, workers, list(zip(starts, groups)), _train_group)


def run_at_most(pool, workers: int, items: list, fn) -> None:
    """``fn(group, workers)`` for each ``(start, group)`` of ``items`` on ``pool``, at most ``workers`` at a time.

    Submitted one at a time as others end, not all at once: an executor queues one item beyond its workers,
    which cancelling no longer stops, so after a failure one more group would still have trained. The first
    failure stops the submissions; its error is raised once the groups already running have ended.
    """
    pending, running, error = list(items), {}, None

    def submit() -> None:
        start, group = pending.pop(0)
        running[pool.submit(fn, group, workers)] = (start, len(group))

    for _ in range(min(workers, len(pending))):
        submit()
    while running:
        done, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
        for future in done:
            start, size = running.pop(future)
            try:
                future.result()
            except BaseException as err:  # re-raised below, after the groups still running have ended
                error = error or err
                continue
            log.info(f"Trained jobs {start}-{start + size - 1}")
            if error is None and pending:
                submit()
    if error is not None:
        raise error


def _train_group(group: list[tuple[DictConfig, Path]], processes: int) -> None:
    """A worker's :func:`~trainers.train.train_many`, one of ``processes`` at a time. Its results stay in the runs'
    directories: tensors sent back would travel as file descriptors of a process that has already exited
    (``max_tasks_per_child=1``)."""
    from trainers.train import train_many

    train_many(group, processes=processes)
