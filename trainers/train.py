"""Train the via-point policy with SAC: ``python -m trainers.train [hydra overrides]`` (or ``hvmp-train``).

Examples
--------
::

    python -m trainers.train                                         # defaults: VMP, ReLU phase, LASA Angle
    python -m trainers.train mp=promp phase=sigmoid dataset=bendedline seed=1
    python -m trainers.train -m mp=promp,vmp phase=linear,relu dataset=angle seed=0,1,2   # an ablation
    python -m trainers.train resume=runs/angle/vmp-relu/seed=0/<time>                  # continue a run

The loop is TorchRL's SAC reference loop: collect a batch, add it to the replay buffer, take
``optim.utd_ratio`` gradient steps per collected transition, soft-update the targets; every
``logger.interval`` env steps log a row, every ``eval.interval`` evaluate deterministically, every
``checkpoint.interval`` save a checkpoint. docs/training.md lists every logged metric.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
import tqdm
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, ListConfig, OmegaConf
from torchrl.record.loggers import CSVLogger

from trainers import checkpoint as ckpt
from trainers import launcher
from trainers.config import (
    CONFIG_DIR,
    CONFIG_NAME,
    IDENTITY_FREE,
    RUN_CONFIG,
    RUN_IDENTITY,
    apply_process_settings,
    flat_items,
    identity_differences,
    load_run_config,
    refuse_added_keys,
    refuse_no_ops,
    resolve_device,
    validate_config,
)
from trainers.episodes import EpisodeTracker, episode_metrics, run_episodes
from trainers.evaluate import TEST_MD, run_test_protocol
from trainers.factory import (
    LOSS_KEYS,
    SAC_KEYS,
    batch_split,
    compile_enabled,
    compile_env,
    logger_state,
    make_collector,
    make_env,
    make_logger,
    make_loss,
    make_optimizer,
    make_replay_buffer,
    make_sac_agent,
    make_update,
    matmul_dtype,
)
from trainers.multirun import StackedPolicy, StackedSAC, check_batchable, collection_groups
from trainers.planner_data import make_batch_sampler, pretrain, run_transitions

__all__ = ["cli", "main", "quote_paths", "train", "train_many"]

#: Table A.1's number of training steps
THESIS_STEPS = 500_000
#: the evaluation video (``logger.video``): instants per macro step, frames per second (two macro steps a second)
VIDEO_FRAMES_PER_STEP, VIDEO_FPS = 4, 8


class _Window:
    """What happened since the last logged row: finished episodes, losses, steps, updates and wall time."""

    def __init__(self):
        self.losses: list[torch.Tensor] = []  # [len(LOSS_KEYS)] per gradient step
        self.frames = self.updates = 0
        self.start = time.perf_counter()

    def row(self, tracker: EpisodeTracker) -> dict[str, float]:
        """The row's metrics; drains the episodes ``tracker`` accumulated since the last row."""
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        metrics = tracker.drain_means("train")
        if self.losses:
            means = torch.stack(self.losses).mean(0).tolist()
            metrics.update({f"train/{key}": value for key, value in zip(LOSS_KEYS, means)})
        metrics["train/env_steps_per_s"] = self.frames / elapsed
        metrics["train/updates_per_s"] = self.updates / elapsed
        return metrics


def _cloned(state):
    """``state`` (nested dicts of tensors) with every tensor cloned into storage of its own."""
    if isinstance(state, dict):
        return type(state)((key, _cloned(value)) for key, value in state.items())
    return state.clone() if isinstance(state, torch.Tensor) else state


def _crossed(before: int, after: int, interval: int) -> bool:
    """Whether a multiple of ``interval`` lies in ``(before, after]``."""
    return interval > 0 and after // interval > before // interval


@dataclasses.dataclass(frozen=True)
class _Schedule:
    """The step counts the loop reads for every run at every step, read from the config once: an OmegaConf
    attribute read costs tens of microseconds, several per run and step (12 runs: ~2 ms per iteration)."""

    total_frames: int
    init_random_frames: int
    utd_ratio: float
    row: int
    save: int
    eval: int

    @classmethod
    def of(cls, cfg: DictConfig) -> _Schedule:
        return cls(
            total_frames=cfg.collector.total_frames,
            init_random_frames=cfg.collector.init_random_frames,
            utd_ratio=cfg.optim.utd_ratio,
            row=cfg.logger.interval,
            save=cfg.checkpoint.interval,
            eval=cfg.eval.interval,
        )


#: the trainer's messages in hydra's job log (``<run dir>/train.log``) as well as on the console: they are
#: printed (so that the Python API shows them too), and torchrl's logger has a console handler of its own and
#: does not propagate, so without this the log file of every run stayed empty
log = logging.getLogger("hvmp.train")
log.propagate = False


def say(message: str) -> None:
    """Print ``message`` and write it to the run's log file (when hydra made one: :func:`_log_to_job_file`)."""
    print(message)
    log.info(message)


def _log_to_job_file() -> None:
    """Give the trainer's and torchrl's loggers the file handlers hydra put on the root logger for this job, and
    none of an earlier job's: a sweep's jobs share the process, and a closed handler would reopen its file."""
    files = [handler for handler in logging.getLogger().handlers if isinstance(handler, logging.FileHandler)]
    for logger in (log, logging.getLogger("torchrl")):
        for handler in [h for h in logger.handlers if isinstance(h, logging.FileHandler) and h not in files]:
            logger.removeHandler(handler)
        for handler in files:
            if handler not in logger.handlers:
                logger.addHandler(handler)
        logger.setLevel(min(logger.level or logging.INFO, logging.INFO))


def _checked_state(cfg: DictConfig, run_dir: Path) -> dict | None:
    """The checkpoint in ``run_dir`` (None without one), refused unless ``cfg`` may continue it."""
    path = run_dir / ckpt.CHECKPOINT
    if not path.exists():
        return None
    state = ckpt.load_checkpoint(path)
    _check_continuation(cfg, state, path)  # the command line checks the same in _resume_config
    return state


def _check_continuation(cfg: DictConfig, state: dict, path: Path) -> None:
    """CheckpointError (another run) or ValueError (a budget below it) unless ``cfg`` may continue the
    checkpoint ``state`` (at ``path``): the same run
    (:data:`~trainers.config.RUN_IDENTITY`) and a budget it has not passed. The Python API's ``train(cfg,
    run_dir)`` used to continue any checkpoint under any config, and rewrite config.yaml to match."""
    saved = state.get("config")
    differ = [] if saved is None else identity_differences(cfg, saved)
    if differ:
        shown = ", ".join(
            f"{key} ({OmegaConf.select(OmegaConf.create(saved), key)!r} there)" for key in differ[:6]
        )
        raise ckpt.CheckpointError(
            f"{path}: does not match this run's config, it holds another run: it differs in {shown}"
            f"{' ...' if len(differ) > 6 else ''}. A run continues as what it is; start a new one in another "
            "directory. Nothing was changed."
        )
    _check_budget(cfg.collector.total_frames, state["frames"], path)


def _check_budget(total_frames: int, frames: int, where: Path) -> None:
    """ValueError unless a budget of ``total_frames`` reaches the checkpoint at env step ``frames``
    (``where``: the run directory or its checkpoint): the command line checks before config.yaml is
    rewritten (:func:`_resume_config`), the Python API when it loads the checkpoint."""
    if frames > total_frames:
        raise ValueError(
            f"collector.total_frames ({total_frames}) must be >= {frames}: {where} is checkpointed at env step "
            f"{frames}, and a resumed run continues from there. Nothing was changed."
        )


class _Run:
    """One run's parts and bookkeeping: env, agent, loss, buffer, collector, logger, counters, checkpoint.

    :func:`train_many` steps several of these in lockstep; everything here is per run, so a run trained beside
    others writes the same directory, logs and checkpoints as one trained alone.
    """

    def __init__(self, cfg: DictConfig, run_dir: Path, device: torch.device, state: dict | None):
        """``state``: the run's checkpoint as :func:`_checked_state` read and checked it (None: none)."""
        self.cfg, self.run_dir = cfg, run_dir
        self.every = _Schedule.of(cfg)
        run_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint_path = run_dir / ckpt.CHECKPOINT
        self.state = state

        torch.manual_seed(cfg.seed)  # each run's networks start as they would in a process of their own
        self.train_env = compile_env(cfg, make_env(cfg, num_envs=cfg.env.num_envs, seed=cfg.seed))
        self.eval_env = (
            make_env(cfg, num_envs=cfg.eval.episodes, seed=cfg.eval.seed) if cfg.eval.interval else None
        )
        self.actor, critic = make_sac_agent(cfg, self.train_env, device)
        self.loss, self.target_updater = make_loss(cfg, self.actor, critic)
        self.optimizer = make_optimizer(cfg, self.loss)
        self.replay_buffer = make_replay_buffer(cfg, device, run_dir)
        self.collector = make_collector(cfg, self.train_env, self.actor, device)
        self.frames = self.updates = 0
        self.saved_frames = 0  # the step of the checkpoint on disk (0: none yet)
        self.wall_clock_before = 0.0  # seconds of training before this process, summed over earlier resumes
        self.tested = False
        self.test_episodes = None
        if state is not None:
            try:
                self.loss.load_state_dict(state["loss"])
                self.optimizer.load_state_dict(state["optimizer"])
                self.collector.load_state_dict(state["collector"])
            except (RuntimeError, KeyError, ValueError) as err:
                raise ckpt.CheckpointError(
                    f"{self.checkpoint_path}: does not match this run's config ({err})"
                ) from err
            if "replay_buffer" in state:
                ckpt.load_buffer(self.replay_buffer, state["replay_buffer"], keys=SAC_KEYS)
            self.frames, self.updates = state["frames"], state["updates"]
            self.saved_frames = self.frames
            self.wall_clock_before = state.get("wall_clock_s", 0.0)
            # a run continued to a larger budget is tested again at its new end: test.csv must describe
            # the policy the run ends with
            self.tested = state["tested"] and self.frames >= cfg.collector.total_frames
            # Episodes in flight do not survive a restart: the collector starts fresh ones, drawn from the
            # environment's generator as it was at the checkpoint (older checkpoints: seeded by the step).
            if "env_rng" in state:
                self.train_env.set_rng_state(state["env_rng"])
            else:
                self.train_env.set_seed(cfg.seed + self.frames)
            self.collector.reset()
            if cfg.logger.backend == "csv":
                ckpt.truncate_csv(run_dir / "logs", self.frames)
                # checkpointed at its end but untested (the test failed or was killed): the test runs again,
                # so rows it may have logged at this step go
                test_rows = run_dir / "logs" / "scalars" / "test"
                if not state["tested"] and self.frames >= cfg.collector.total_frames and test_rows.is_dir():
                    ckpt.truncate_csv(test_rows, self.frames - 1)
        elif cfg.logger.backend == "csv":
            # no checkpoint: a process killed before its first one left rows this run logs again from step 0
            ckpt.truncate_csv(run_dir / "logs", 0)
        # written once the checkpoint is known to fit: resume and evaluate read the config from here
        OmegaConf.save(cfg, run_dir / RUN_CONFIG, resolve=True)
        self.logger = make_logger(cfg, run_dir, None if state is None else state.get("logger"))
        # logger.video: one scene, the same at every evaluation, played by a single environment
        video = OmegaConf.select(cfg, "logger.video", default=False)
        self.video_env = (
            make_env(cfg, num_envs=1, seed=cfg.eval.seed)
            if video and self.logger is not None and self.eval_env is not None
            else None
        )
        say(
            f"hvmp-train: {cfg.dataset.name} / {cfg.mp.name} / {cfg.phase.name} phase, seed {cfg.seed}: "
            f"{'resuming at' if state else 'starting'} step {self.frames} of {cfg.collector.total_frames} "
            f"-> {run_dir}"
            + (
                ""
                # one hidden layer has no hidden product: its network runs in float32 whatever matmul_dtype says
                if (dtype := matmul_dtype(cfg, device)) == torch.float32 or len(cfg.network.hidden_sizes) < 2
                else f" (networks' hidden products in {dtype})"
            )
            + (
                f" (compiling {_compiled_parts(cfg, self.train_env)}: compile.enabled={cfg.compile.enabled})"
                if compile_enabled(cfg)
                else ""
            )
        )
        # the planner's transitions, planned (or read from the cache) once for the batches and the pretraining
        pretrain_steps = OmegaConf.select(cfg, "planner_data.pretrain_steps", default=0)
        needs_data = batch_split(cfg)[1] > 0 or (state is None and pretrain_steps > 0)
        data = run_transitions(cfg) if needs_data else None
        self.sample, planner_rows = make_batch_sampler(cfg, self.replay_buffer, device, data=data)
        self.update = make_update(
            cfg, self.loss, self.optimizer, self.target_updater, planner_rows=planner_rows
        )
        self.pretrained = False
        if state is None:  # a resumed run was pretrained before its first checkpoint
            pretrained = pretrain(cfg, self.loss, self.optimizer, self.target_updater, device, data=data)
            self.pretrained = pretrained is not None
            if pretrained is not None:
                values = ", ".join(f"{key} {value:.3g}" for key, value in zip(LOSS_KEYS, pretrained.tolist()))
                say(f"hvmp-train: {cfg.planner_data.pretrain_steps} steps on planner data: {values}")
        # replaced when the run's optimizer is shared, or when it collects through a shared collector
        self.optimizer_state = self.optimizer.state_dict
        self.collector_state = lambda: _cloned(self.collector.state_dict())
        self.env_rng_state = self.train_env.rng_state
        # on the device: no per-step host sync; the terms are the environment's (registered ones included)
        self.tracker = EpisodeTracker(cfg.env.num_envs, device=device, terms=self.train_env.term_keys)
        self.window = _Window()
        self.last_success: float | None = None  # the latest logged train/success_rate, for the progress bar
        self.started = time.perf_counter()

    def wall_clock(self) -> float:
        return self.wall_clock_before + time.perf_counter() - self.started

    def log(self, metrics: dict[str, float]) -> None:
        if self.logger is not None and metrics:
            self.logger.log_metrics(metrics, step=self.frames)

    def save(self) -> None:
        cfg = self.cfg
        payload = {
            "frames": self.frames,
            "updates": self.updates,
            "wall_clock_s": self.wall_clock(),
            "tested": self.tested,
            "config": OmegaConf.to_container(cfg, resolve=True),
            # clones: with several runs in one process these are views of the stacked [K, ...] parameters, and
            # torch.save writes a view's whole storage (every run's weights)
            "actor": _cloned(self.actor.state_dict()),
            "loss": _cloned(self.loss.state_dict()),
            "optimizer": self.optimizer_state(),
            "collector": self.collector_state(),
            "rng": ckpt.get_rng_state(),
            "env_rng": self.env_rng_state(),
        }
        if cfg.checkpoint.replay_buffer:
            payload["replay_buffer"] = ckpt.state_of_buffer(self.replay_buffer)
        if logger_state(self.logger) is not None:
            payload["logger"] = logger_state(self.logger)
        ckpt.save_checkpoint(payload, self.checkpoint_path)
        self.saved_frames = self.frames

    def collect(self, batch) -> tuple[int, int]:
        """Account for a collected batch and store it; returns the step counts before and after it."""
        before, self.frames = self.frames, self.frames + batch.numel()
        tracked = batch.select(*self.tracker.keys)  # select, then index or reshape: a few entries, not all
        for t in range(batch.shape[-1]):
            self.tracker.accumulate(tracked[..., t])
        self.replay_buffer.extend(batch.select(*SAC_KEYS).reshape(-1))
        return before, self.frames

    def updates_due(self) -> int:
        every = self.every
        return math.floor(max(self.frames - every.init_random_frames, 0) * every.utd_ratio) - self.updates

    def after_updates(self, before: int, due: int) -> None:
        """Count ``due`` gradient steps, then log, evaluate, test and save as the intervals ask."""
        cfg, frames, total = self.cfg, self.frames, self.every.total_frames
        self.updates += due
        self.window.frames += frames - before
        self.window.updates += due
        row_due = self.row_due(before)
        if row_due:
            row = self.window.row(self.tracker)
            row["train/wall_clock_s"] = self.wall_clock()
            self.log(row)
            self.last_success = row.get("train/success_rate", self.last_success)
        if self.eval_env is not None and (_crossed(before, frames, self.every.eval) or frames == total):
            self.log(_evaluate(cfg, self.eval_env, self.actor))
            if self.video_env is not None:
                _log_video(cfg, self.logger, self.video_env, self.actor, step=frames)
        if self.save_due(before):  # at the end too: the final test runs after the loop, from a checkpoint
            self.save()
        if row_due:  # the next row's rates start after this row's evaluation and checkpoint
            self.window = _Window()

    def test_at_end(self) -> None:
        """The final test (``eval.test_at_end``), logged and checkpointed; the training is checkpointed before it,
        so a test that fails (or is killed) loses no training, and the run, resumed, is tested then."""
        if self.saved_frames != self.frames:
            self.save()
        self.test_episodes = run_test_protocol(self.cfg, self.actor, self.run_dir)
        self.log(episode_metrics("test", self.test_episodes))
        self.tested = True
        self.save()

    def row_due(self, before: int) -> bool:
        """Whether the step from ``before`` to now logs a train/* row."""
        return _crossed(before, self.frames, self.every.row) or self.frames == self.every.total_frames

    def save_due(self, before: int) -> bool:
        """Whether the step from ``before`` to now writes a checkpoint."""
        return _crossed(before, self.frames, self.every.save) or self.frames == self.every.total_frames

    def non_finite(self, before: int) -> str | None:
        """What went NaN or infinite by this step, where this step logs or saves, else None.

        Nothing checks the numbers of a gradient step as it runs (TorchRL switches torch.distributions'
        argument checks off process-wide), so a diverged run would otherwise train on, log NaN rows and save
        NaN weights over its last good checkpoint. The window's losses are read when a row is due and the
        parameters when a checkpoint is: one host read each, only at those steps."""
        frames = self.frames
        if self.row_due(before) and self.window.losses:
            finite = torch.stack(self.window.losses).isfinite().all(0).tolist()
            bad = [key for key, ok in zip(LOSS_KEYS, finite) if not ok]
            if bad:
                return f"{self.run_dir}: {', '.join(bad)} not finite in the gradient steps up to env step {frames}"
        if self.save_due(before):
            names, params = zip(*self.loss.named_parameters())
            finite = torch.stack([p.isfinite().all() for p in params]).tolist()  # one host read
            bad = [name for name, ok in zip(names, finite) if not ok]
            if bad:
                return (
                    f"{self.run_dir}: parameters not finite at env step {frames} ({', '.join(bad[:3])}, ...)"
                )
        return None

    def parameters_finite(self) -> bool:
        """Whether every parameter of this run's loss (actor, critics, entropy coefficient) is finite."""
        return bool(torch.stack([p.isfinite().all() for _, p in self.loss.named_parameters()]).all())

    def release(self) -> None:
        """Shut the collector and the video environment down and close the log files (also after an error)."""
        self.collector.shutdown()
        if self.video_env is not None:
            self.video_env.close()
        if self.logger is not None:
            self.logger.close()
            # TorchRL's CSV logger closes its files only when garbage-collected, and this run is in a reference
            # cycle: without this a notebook kept ~20 descriptors open per train() call
            if isinstance(self.logger, CSVLogger):
                for file in self.logger.experiment.files.values():
                    file.close()

    def close(self) -> None:
        self.release()
        total = self.cfg.collector.total_frames
        if self.state is not None and self.state["frames"] == total:
            say(f"hvmp-train: {self.run_dir} had already finished at step {total}")


class _SharedCollector:
    """One collector for the runs of one cell trained in one process (``collector.batch_runs``).

    The ``k`` runs (contiguous in :class:`trainers.multirun.StackedSAC`'s stack) step one environment of
    ``k * env.num_envs`` rows, rows ``[i * n, (i + 1) * n)`` run ``i``'s, with one policy call for all
    (:class:`trainers.multirun.StackedPolicy`, batched products over the stacked actors): one environment step
    and one policy call per iteration instead of ``k``. Each run still accounts for, stores and logs its own
    rows, and its rows draw their scenes from a generator of their own (the environment's per-block seeds),
    seeded, saved and restored as a run trained alone would: a run meets the same sequence of training scenes
    whichever runs it is grouped with. Its checkpoint holds what a collector of its own would (its frames, its
    actor's weights, its generator's state), so it resumes alone or in a group alike; the group's step
    counters resume from its first run's checkpoint.
    """

    def __init__(self, runs: list[_Run], stacked: StackedSAC, start: int, device: torch.device):
        first, k = runs[0], len(runs)
        cfg, self.runs, self.rows = first.cfg, runs, first.cfg.env.num_envs
        # each run's rows draw from a generator of its own, seeded as the run's own environment would be
        self.env = make_env(cfg, num_envs=k * self.rows, seed=[run.cfg.seed for run in runs])
        scaled = OmegaConf.merge(
            cfg,
            {
                "env": {"num_envs": k * self.rows},
                "collector": {
                    key: k * cfg.collector[key]
                    for key in ("total_frames", "frames_per_batch", "init_random_frames")
                },
            },
        )
        # the group's actor parameters: views of the stack, so the policy acts with the latest weights
        params = stacked.params["actor_network_params"].detach()[start : start + k]
        policy = StackedPolicy(first.actor, params)
        self.collector = make_collector(scaled, self.env, policy, device)
        if first.state is not None:
            self.collector.load_state_dict(self._scaled(first.state["collector"], k), strict=False)
            for block, run in enumerate(runs):  # as each run's own environment continues (see _Run)
                if "env_rng" in run.state:
                    state = run.state["env_rng"]
                else:  # older checkpoints: seeded by the step
                    state = (
                        torch.Generator(self.env.device).manual_seed(run.cfg.seed + run.frames).get_state()
                    )
                self.env.set_rng_state(state, block)
            self.collector.reset()
        for block, run in enumerate(runs):
            run.collector_state = functools.partial(self._run_state, block)
            run.env_rng_state = functools.partial(self.env.rng_state, block)

    @staticmethod
    def _scaled(state: dict, factor: float) -> dict:
        """A collector state's step counters times ``factor`` (the rows of one run -> the group's, or back)."""

        def scale(value):
            return round(value * factor) if isinstance(value, int) else value

        return {
            "env_state_dict": state.get("env_state_dict", {}),
            "frames": scale(state["frames"]),
            "iter": state["iter"],
            "collector_progress": {
                key: scale(v) for key, v in (state.get("collector_progress") or {}).items()
            },
        }

    def _run_state(self, index: int) -> dict:
        # the run's own collector (never stepped) supplies the single-run format and the actor's weights
        own = _cloned(self.runs[index].collector.state_dict())
        return {**own, **self._scaled(_cloned(self.collector.state_dict()), 1 / len(self.runs))}

    def __iter__(self):
        n = self.rows
        # what the runs store and account for (_Run.collect), selected before slicing: ~19 of ~30 entries
        keys = {*SAC_KEYS, *self.runs[0].tracker.keys}
        for batch in self.collector:
            batch = batch.select(*keys)
            yield [batch[i * n : (i + 1) * n] for i in range(len(self.runs))]

    def shutdown(self) -> None:
        self.collector.shutdown()


def _compiled_parts(cfg: DictConfig, env) -> str:
    """What a compiled run compiles, for its start line (``env``: its training environment)."""
    parts = ["the gradient step"]
    parts += ["the environment's dynamics"] if env._dynamics is not type(env)._transition else []
    parts += ["the policy"] if OmegaConf.select(cfg, "compile.policy", default=True) else []
    return ", ".join(parts[:-1]) + " and " + parts[-1] if len(parts) > 1 else parts[0]


def train(cfg: DictConfig, run_dir: str | Path) -> dict[str, torch.Tensor] | None:
    """Train (or continue training) the run in ``run_dir`` to ``collector.total_frames`` env steps.

    A checkpoint already in ``run_dir`` is continued from; its replayed rows are first dropped from the CSV
    logs, so every step is logged exactly once however often the run was killed.

    Returns
    -------
    dict or None
        The final test's episodes (see :func:`trainers.episodes.run_episodes`) when this call ran the test
        (``eval.test_at_end``), else None.
    """
    return train_many([(cfg, run_dir)])[0]


def train_many(
    jobs: list[tuple[DictConfig, str | Path]], *, processes: int = 1
) -> list[dict[str, torch.Tensor] | None]:
    """Train K runs in one process, in lockstep: K collectors, K replay buffers, one gradient step for all.

    With K = 1 this is the plain single-run trainer (its update may be compiled). With K > 1 the runs' networks
    are stacked and updated by one vmapped step (:class:`trainers.multirun.StackedSAC`); the runs may differ in
    cell, seed and scenes (:data:`trainers.multirun.SHARED_KEYS_FREE`), nothing else. Each run writes its own
    directory exactly as :func:`train` does, so it can later be resumed alone. ``processes``: how many such
    processes train at the same time (the batched launcher's); ``threads=auto`` shares the cores out between them.

    Returns
    -------
    list
        Per run, what :func:`train` returns.

    The process's torch thread count (the ``threads`` setting) applies while the runs train; the caller's is
    restored afterwards, so a notebook's evaluation and plots after ``train()`` run as before it.
    """
    threads, built = torch.get_num_threads(), []
    try:
        return _train_many([(cfg, Path(run_dir)) for cfg, run_dir in jobs], processes=processes, built=built)
    except BaseException:
        # an error or an interrupt mid-run: the runs' log files and collectors are released (their checkpoints
        # and rows are on disk already), and the progress bar ends its line
        for part in built:
            with contextlib.suppress(Exception):
                if isinstance(part, _Run):
                    part.release()
                elif isinstance(part, _SharedCollector):
                    part.shutdown()
                else:  # the progress bar
                    part.close()
        raise
    finally:
        torch.set_num_threads(threads)


def _train_many(
    jobs: list[tuple[DictConfig, Path]], *, processes: int, built: list
) -> list[dict[str, torch.Tensor] | None]:
    # a run launched by hydra logs to its train.log; a group trained after all its jobs were prepared (the batched
    # launcher) has no one job's file, and the Python API none: there the messages are printed only
    _log_to_job_file()
    cfgs = [cfg for cfg, _ in jobs]
    for cfg in cfgs:  # the Python API checks what the command line checks, before anything is built
        validate_config(cfg)
    if len(jobs) > 1:
        check_batchable(cfgs)
        # compile.enabled=auto is off with several runs (the stacked step is not compiled): saying so in each
        # run's config keeps its loss on the configured critics' loop and its pretraining eager too
        cfgs = [OmegaConf.merge(run_cfg, {"compile": {"enabled": False}}) for run_cfg in cfgs]
        jobs = [(run_cfg, run_dir) for run_cfg, (_, run_dir) in zip(cfgs, jobs)]
    # the runs of one cell next to each other: each group's stacked actor parameters are then one slice
    if len(jobs) > 1 and OmegaConf.select(cfgs[0], "collector.batch_runs", default=False):
        groups = collection_groups(cfgs)
    else:
        groups = [[index] for index in range(len(jobs))]
    order = [index for group in groups for index in group]
    jobs, cfgs = [jobs[index] for index in order], [cfgs[index] for index in order]
    cfg = cfgs[0]
    np.random.seed(cfg.seed)  # noqa: NPY002  (the legacy global RNG, for libraries that draw from it)
    random.seed(cfg.seed)
    apply_process_settings(cfg, runs=len(jobs), processes=processes)
    device = resolve_device(cfg.device)
    # every run's checkpoint checked before any run is built: a group refused for one of them changes none
    states = [_checked_state(run_cfg, run_dir) for run_cfg, run_dir in jobs]
    runs = [_Run(run_cfg, run_dir, device, state) for (run_cfg, run_dir), state in zip(jobs, states)]
    built.extend(runs)  # released by train_many if anything below raises
    if len({run.frames for run in runs}) > 1:
        raise ckpt.CheckpointError(
            "runs trained in one process continue from the same step; their checkpoints are at steps "
            + ", ".join(f"{run.frames} ({run.run_dir})" for run in runs)
            + ": resume them one at a time"
        )
    stacked = None
    if len(runs) > 1:
        stacked = StackedSAC(
            [run.loss for run in runs], [run.actor for run in runs], lr=cfg.optim.lr, tau=cfg.loss.tau
        )
        if runs[0].state is not None:
            stacked.load_optimizer_states([run.state["optimizer"] for run in runs])
        elif runs[0].pretrained:  # the pretraining's Adam moments carry on, as in a run trained alone
            stacked.load_optimizer_states([run.optimizer.state_dict() for run in runs])
        for k, run in enumerate(runs):
            run.optimizer_state = functools.partial(stacked.optimizer_state, k)
    # what each iteration collects from: a shared collector per group of several runs, else the run's own
    sources, start = [], 0
    for group in groups:
        members = runs[start : start + len(group)]
        if len(members) > 1:
            sources.append(_SharedCollector(members, stacked, start, device))
            built.append(sources[-1])
        else:
            sources.append([batch] for batch in members[0].collector)
        start += len(group)
    # after everything is built (a collector draws from torch's generator as it starts), so that a resumed
    # process continues the stream where the killed one saved it
    if len(runs) > 1:
        torch.manual_seed(cfg.seed)  # the runs' shared stream: exploration noise and replay sampling
    if runs[0].state is not None:
        ckpt.set_rng_state(runs[0].state["rng"])
    if cfg.collector.total_frames < THESIS_STEPS:
        say(
            f"hvmp-train: a short budget, minutes on a laptop CPU (the progress bar shows the ETA); the thesis "
            f"trains {THESIS_STEPS:_} steps: collector.total_frames={THESIS_STEPS:_} or experiment=table4_*"
        )
    for run in runs:  # building and loading the other runs is not this run's training time
        run.started = time.perf_counter()
        run.window = _Window()

    total = cfg.collector.total_frames
    progress = tqdm.tqdm(
        total=total * len(runs),
        initial=runs[0].frames * len(runs),
        unit="step",
        disable=not cfg.logger.progress_bar,
        dynamic_ncols=True,
    )
    built.append(progress)
    # compile.enabled=auto: a part that fails to compile (the step, the dynamics, or the policy, which the
    # collector compiles at its first calls inside this loop) trains eager with a warning instead of raising
    fall_back = stacked is None and cfg.compile.enabled == "auto" and compile_enabled(cfg)
    with torch._dynamo.config.patch(suppress_errors=fall_back), _naming_diverged(runs, stacked):
        for parts in zip(*sources):
            batches = [batch for part in parts for batch in part]
            spans = [run.collect(batch) for run, batch in zip(runs, batches)]
            due = runs[0].updates_due()
            if stacked is None:
                run = runs[0]
                for _ in range(due):
                    run.window.losses.append(run.update(run.sample()))
            else:
                for _ in range(due):
                    per_run = stacked.update(torch.stack([run.sample() for run in runs]))
                    for run, losses in zip(runs, per_run.unbind(0)):
                        run.window.losses.append(losses)
            # every run checked before any logs or saves: runs of one process stay at one checkpointed step
            problems = [
                problem for run, (before, _) in zip(runs, spans) if (problem := run.non_finite(before))
            ]
            if problems:
                raise FloatingPointError(
                    "\n".join(problems) + "\nnothing was saved at this step; the last checkpoint is at step "
                    f"{runs[0].saved_frames}: continue from it (resume=<run dir>) with a change that steadies the "
                    "step (e.g. a lower optim.lr), or start anew"
                )
            for run, (before, _) in zip(runs, spans):
                run.after_updates(before, due)
            successes = [run.last_success for run in runs if run.last_success is not None]
            if successes:
                progress.set_postfix(success=f"{sum(successes) / len(successes):.2f}", refresh=False)
            progress.update(sum(after - before for before, after in spans))
    progress.close()
    # every run is checkpointed at its end before the first test runs: a test that fails loses no run's training,
    # and the runs left untested (also ones resumed at their end after such a failure) are tested when resumed
    for run in runs:
        if run.frames >= total and run.cfg.eval.test_at_end and not run.tested:
            run.test_at_end()
    for source in sources:
        if isinstance(source, _SharedCollector):
            source.shutdown()
    for run in runs:
        run.close()
    results: list[dict[str, torch.Tensor] | None] = [None] * len(runs)
    for index, run in zip(order, runs):
        results[index] = run.test_episodes
    return results


@contextlib.contextmanager
def _naming_diverged(runs: list[_Run], stacked: StackedSAC | None):
    """Name the runs whose parameters went NaN or infinite when an error ends the loop between the steps that
    check them (a log row or a checkpoint): the environment refuses the diverged policy's actions first, and
    its message cannot tell which of a group's runs acted. Stacked runs train the stack's parameters."""
    try:
        yield
    except ValueError as err:
        if stacked is None:
            finite = [run.parameters_finite() for run in runs]
        else:
            leaves = stacked.params.values(include_nested=True, leaves_only=True)
            finite = (
                torch.stack([leaf.reshape(len(leaf), -1).isfinite().all(1) for leaf in leaves])
                .all(0)
                .tolist()
            )
        diverged = [str(run.run_dir) for run, ok in zip(runs, finite) if not ok]
        if not diverged:
            raise
        raise FloatingPointError(
            f"{', '.join(diverged)}: parameters not finite (the environment refused the policy's actions: "
            f"{err}); nothing was saved after step {runs[0].saved_frames}, the last checkpoint: continue from it "
            "(resume=<run dir>) with a change that steadies the step (e.g. a lower optim.lr), or start anew"
        ) from err


def _evaluate(cfg: DictConfig, eval_env, actor) -> dict[str, float]:
    """``eval.episodes`` deterministic episodes from the same seeded start states, as ``eval/*`` metrics."""
    episodes = run_episodes(eval_env, actor, seed=cfg.eval.seed, max_steps=cfg.eval.max_episode_steps)
    return episode_metrics("eval", episodes)


def _log_video(cfg: DictConfig, logger, env, actor, *, step: int) -> None:
    """One deterministic episode on ``env`` (one environment, the scene of ``eval.seed``) as the video
    ``eval/episode``, ``[1, T, 3, H, W]`` uint8 with ``T = 1 + VIDEO_FRAMES_PER_STEP * n_steps``."""
    from envs.render import episode_frames, run_episode  # matplotlib only for runs that log videos

    episode = run_episode(env, actor, seed=cfg.eval.seed, max_steps=cfg.eval.max_episode_steps)
    frames = torch.from_numpy(episode_frames(env, episode, frames_per_step=VIDEO_FRAMES_PER_STEP))
    # CSVLogger saves the tensor (logs/videos/eval/episode_<step>.pt) and ignores fps; wandb encodes an mp4
    logger.log_video("eval/episode", frames[None], step=step, fps=VIDEO_FPS)


#: switches added after runs were saved without them (their code defaults apply there): a resumed old run may
#: still set them
_ADDED_LEAVES = (
    "collector.batch_runs",
    "compile.recompute",
    "compile.env",
    "compile.policy",
    "keep_freed_memory",
)


def _resume_config(cfg: DictConfig, run_dir: Path, overrides: list[str] | None = None) -> DictConfig:
    """The config saved in ``run_dir``, with the plain-value overrides of this command applied.

    A resumed run keeps its cell and networks (:data:`~trainers.config.RUN_IDENTITY`: dataset, MP, phase, environment, seed,
    networks); other leaf values such as ``collector.total_frames``, ``eval.interval`` or
    ``loss.target_entropy`` may change, config groups may not.
    ``overrides`` default to hydra's task overrides of this command.
    """
    saved = load_run_config(run_dir)
    absent = object()
    for item in HydraConfig.get().overrides.task if overrides is None else overrides:
        key = item.split("=", 1)[0]
        if key == "resume":
            continue
        current = OmegaConf.select(saved, key, default=absent)
        if (current is absent and key not in _ADDED_LEAVES) or isinstance(current, (DictConfig, ListConfig)):
            raise ValueError(
                f"{key}: a resumed run keeps its saved config (its dataset, MP, phase, networks, ...); only "
                f"plain values such as collector.total_frames can be overridden, got {item!r}"
            )
        merged = OmegaConf.merge(saved, OmegaConf.from_dotlist([item]))
        identity = key.split(".", 1)[0] in RUN_IDENTITY and key not in IDENTITY_FREE
        if identity and current is not absent and OmegaConf.select(merged, key) != current:
            raise ValueError(
                f"{key}: a resumed run keeps what it is ({key} = {current!r} in {run_dir}); continuing it "
                f"with {item!r} would file one run under another cell, or load its checkpoint into other "
                "networks. Start a new run instead (another directory); budgets, evaluation, logging, "
                "checkpoints and the optimizer and loss settings may change"
            )
        saved = merged
    path = run_dir / ckpt.CHECKPOINT
    if path.exists():  # refused before the saved config.yaml is rewritten with a budget the run never had
        _check_budget(saved.collector.total_frames, ckpt.checkpoint_frames(path), run_dir)
    saved.resume = str(run_dir)
    return saved


#: characters of hydra's override grammar that run directories contain (``seed=0``, ``mp=vmp,phase=relu``)
_GRAMMAR = set("=,[]{}()'\" ")
#: overrides whose value is a path typed by a user
_PATH_KEYS = ("resume", "hydra.run.dir", "hydra.sweep.dir")


def quote_paths(args: list[str]) -> list[str]:
    """``resume=<run dir>`` as typed: hydra would parse the ``=`` and ``,`` of run directory names as grammar.

    Each path value of :data:`_PATH_KEYS` that holds such characters and is not quoted already is quoted for
    hydra (``resume='runs/sweeps/x/mp=vmp,seed=0'``); everything else passes through unchanged.
    """
    quoted = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key in _PATH_KEYS and value[:1] not in ("'", '"') and _GRAMMAR & set(value):
            arg = f"{key}='" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
        quoted.append(arg)
    return quoted


def unfinished_runs(sweep_dir: Path, budget: int | None = None) -> list[Path]:
    """The run directories under ``sweep_dir`` whose checkpoint has not reached ``budget`` (default: each run's
    configured budget), that have no checkpoint yet (killed before the first one, or never started: sweeps
    write every cell's config before the first trains), or that reached it untested (their test at the end
    failed or was killed)."""
    runs = []
    for config in sorted(sweep_dir.rglob(RUN_CONFIG)):
        run = config.parent
        if ".hydra" in run.relative_to(sweep_dir).parts:
            continue
        path = run / ckpt.CHECKPOINT
        cfg = load_run_config(run)
        target = cfg.collector.total_frames if budget is None else budget
        if not path.exists():
            runs.append(run)
            continue
        frames, tested = ckpt.checkpoint_progress(path)
        if frames < target or (frames == target and not tested and cfg.eval.test_at_end):
            runs.append(run)
    return runs


#: ``resume=<sweep dir>`` with one of these continues the unfinished runs together, K per process
_BATCHED = ("hydra/launcher=batched", "hydra.launcher.runs_per_process=", "hydra.launcher.processes=")


def _resume_sweep(sweep_dir: Path, overrides: list[str]) -> None:
    """``resume=<sweep dir>``: continue every unfinished run below it, one after the other, each with
    ``resume=<run dir>`` and this command's other overrides; with ``hydra/launcher=batched`` (and optionally
    ``hydra.launcher.runs_per_process=K``, default 12, and ``hydra.launcher.processes=P``, default 1) K at a
    time in one process, one vmapped step, P such groups at a time."""

    def integer(arg: str) -> int:
        key, _, value = arg.partition("=")
        try:
            return int(value.replace("_", ""))
        except ValueError:
            raise SystemExit(f"hvmp-train: {key}: an integer, got {value!r}") from None

    if not any(".hydra" not in config.relative_to(sweep_dir).parts for config in sweep_dir.rglob(RUN_CONFIG)):
        raise SystemExit(
            f"hvmp-train: resume={sweep_dir}: neither a run directory (no {RUN_CONFIG}) nor a sweep holding any; "
            "pass the directory a run or a sweep (-m) wrote"
        )
    budgets = [integer(arg) for arg in overrides if arg.startswith("collector.total_frames=")]
    runs = unfinished_runs(sweep_dir, budgets[-1] if budgets else None)
    print(f"hvmp-train: {sweep_dir} is a sweep: continuing its {len(runs)} unfinished run(s)")
    batched = [arg for arg in overrides if arg.startswith(_BATCHED)]
    if batched:
        per_process = [integer(arg) for arg in batched if arg.startswith(_BATCHED[1])]
        processes = [integer(arg) for arg in batched if arg.startswith(_BATCHED[2])]
        k, p = per_process[-1] if per_process else 12, processes[-1] if processes else 1
        for name, value in (("runs_per_process", k), ("processes", p)):
            if value < 1:
                raise SystemExit(f"hydra.launcher.{name}: a positive integer, got {value}")
        plain = [arg for arg in overrides if not arg.startswith(_BATCHED)]
        by_step: dict[int, list] = {}  # runs continue together only from the same step
        for run in runs:
            cfg = _resume_config(None, run, plain)
            validate_config(cfg)
            path = run / ckpt.CHECKPOINT
            by_step.setdefault(ckpt.checkpoint_frames(path) if path.exists() else 0, []).append((cfg, run))
        groups = [jobs[i : i + k] for jobs in by_step.values() for i in range(0, len(jobs), k)]
        for group in groups:
            if len(group) > 1:
                check_batchable([cfg for cfg, _ in group])
        launcher.train_groups(groups, p)
        return
    for run in runs:
        command = [sys.executable, "-m", "trainers.train", *quote_paths([f"resume={run}", *overrides])]
        if subprocess.run(command).returncode:
            raise SystemExit(f"hvmp-train: {run} failed; the sweep's other runs were not continued")


def cli() -> None:
    """``python -m trainers.train`` and ``hvmp-train``: hydra's command line, run directories as typed;
    ``resume=<sweep dir>`` continues every unfinished run of a sweep."""
    args = sys.argv[1:]
    values = [arg.partition("=")[2] for arg in args if arg.startswith("resume=")]
    resume = [value.strip("'\"") for value in values]
    # hydra reads an unquoted null in any case as None (a fresh run); anything else is a path
    if resume and values[-1].lower() != "null" and not Path(resume[-1]).exists():
        # before hydra makes the run directory (hydra.run.dir is ${resume}): a typo must leave nothing behind
        raise SystemExit(f"hvmp-train: resume={resume[-1]}: no such directory; nothing was started")
    if resume and not (Path(resume[-1]) / RUN_CONFIG).is_file() and Path(resume[-1]).is_dir():
        _resume_sweep(Path(resume[-1]), [arg for arg in args if not arg.startswith("resume=")])
        return
    sys.argv[1:] = quote_paths(args)
    main()


def refuse_existing_run(cfg: DictConfig, run_dir: Path) -> None:
    """Refuse to start a fresh run in a directory that holds a checkpoint: continuing it silently under another
    config would mix two runs in one directory and overwrite its checkpoint.

    Raises
    ------
    SystemExit
        Naming the directory, how to continue it, and the keys whose values differ from its saved config.
    """
    if cfg.resume is not None or not (run_dir / ckpt.CHECKPOINT).exists():
        return
    message = f"{run_dir} already holds a training run (its {ckpt.CHECKPOINT})"
    try:
        saved = flat_items(OmegaConf.to_container(load_run_config(run_dir), resolve=True))
        wanted = flat_items(OmegaConf.to_container(cfg, resolve=True))
        changed = sorted(
            key
            for key in saved.keys() | wanted.keys()
            if key != "resume" and saved.get(key) != wanted.get(key)
        )
    except (FileNotFoundError, ValueError):
        changed = None
    if changed:
        shown = ", ".join(f"{key} ({saved.get(key)!r} -> {wanted.get(key)!r})" for key in changed[:8])
        message += f" with a different config: {shown}" + (" ..." if len(changed) > 8 else "")
    raise SystemExit(
        f"{message}. Nothing was changed. Continue it with `resume={run_dir}` (plain values such as "
        "collector.total_frames may be overridden), or start the new run in another directory."
    )


def _discard_launch_record(run_dir: Path) -> None:
    """What hydra wrote for a fresh launch that its checks refused (``.hydra/``, ``train.log``, and the run
    directory itself once empty): before, every typo left a directory under runs/. Nothing else is touched."""
    shutil.rmtree(run_dir / ".hydra", ignore_errors=True)
    (run_dir / "train.log").unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # not empty: it holds something else
        run_dir.rmdir()


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    """The hydra entry point (:func:`cli` is the command line's)."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    refuse_existing_run(cfg, run_dir)
    fresh = cfg.resume is None
    try:
        if not fresh:
            cfg = _resume_config(cfg, run_dir)
        validate_config(cfg)
        if fresh:
            refuse_no_ops(cfg)
            refuse_added_keys(HydraConfig.get().overrides.task)
    except (ValueError, TypeError):
        if fresh:
            _discard_launch_record(run_dir)
        raise
    if launcher.deferred is not None:  # hydra/launcher=batched trains the checked jobs together
        launcher.deferred.append((cfg, run_dir))
        return
    if train(cfg, run_dir) is not None:
        say((run_dir / TEST_MD).read_text())


if __name__ == "__main__":
    cli()
