"""The composed training configuration: checks before any work starts, devices, and a run's saved config.

Hydra composes ``configs/train.yaml``; :func:`validate_config` then rejects anything that would otherwise fail
minutes into a run (an unknown dataset, a negative budget, a batch larger than the buffer, ...) with a
``ValueError`` that names the offending field, e.g. ``optim.batch_size (512) must be <= replay_buffer.size``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import os
from pathlib import Path

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

import envs
import hvmp
from trainers.allocator import keep_freed_memory

__all__ = [
    "CONFIG_DIR",
    "CONFIG_NAME",
    "RUN_CONFIG",
    "flat_items",
    "import_plugins",
    "load_run_config",
    "resolve_device",
    "validate_config",
]

#: the hydra config directory, found from this file so the console scripts work from any directory
CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "configs")
CONFIG_NAME = "train"
#: every run directory holds its fully resolved training config under this name (resume and evaluate read it)
RUN_CONFIG = "config.yaml"

STORAGES = ("tensor", "memmap")
LOGGERS = ("csv", "wandb", "none")
LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
#: wandb encodes logged videos with moviepy (logger.video with logger=wandb)
_HAS_MOVIEPY = importlib.util.find_spec("moviepy") is not None

# `${hvmp_resumed:${resume},A,B}`: A when resuming, else B. configs/train.yaml uses it to send a resumed run
# back into its own directory without overwriting hydra's record of the original launch.
OmegaConf.register_new_resolver(
    "hvmp_resumed", lambda resume, resumed, fresh: fresh if resume is None else resumed, replace=True
)


def _launch_record(resume, output_dir, resumed: str, fresh: str):
    """Where hydra keeps its record of a launch inside the run directory (``hydra.output_subdir``): ``resumed``
    for ``resume=``, ``fresh`` for a new run, and nowhere (null) for a fresh launch into a directory that holds a
    checkpoint: the trainer refuses that launch, and the directory's own record must survive it."""
    if resume is not None:
        return resumed
    taken = output_dir is not None and (Path(output_dir) / "checkpoint.pt").exists()
    return None if taken else fresh


OmegaConf.register_new_resolver("hvmp_launch_record", _launch_record, replace=True)

#: a sweep's run directory is named by its overrides (hydra's ``override_dirname``); file systems allow 255 bytes
#: per name, and an ablation with many overrides exceeds that (``OSError: File name too long``)
RUN_DIRNAME_MAX_BYTES = 200


def run_dirname(overrides: str) -> str:
    """``overrides`` as a directory name: itself up to :data:`RUN_DIRNAME_MAX_BYTES` bytes, beyond that its
    readable beginning and a hash of the whole, so that runs differing only at the end keep distinct names.
    Nothing reads a run's settings from its name (each run directory holds its config), so a shortened name
    loses nothing."""
    encoded = str(overrides).encode()
    if len(encoded) <= RUN_DIRNAME_MAX_BYTES:
        return str(overrides)
    digest = hashlib.sha1(encoded).hexdigest()[:12]
    return encoded[: RUN_DIRNAME_MAX_BYTES - len(digest) - 1].decode(errors="ignore") + "-" + digest


OmegaConf.register_new_resolver("hvmp_run_dirname", run_dirname, replace=True)


def _fail(field: str, value, requirement: str) -> None:
    raise ValueError(f"{field} ({value!r}) must be {requirement}")


def _check_reward_terms() -> None:
    """Registered reward terms become episode fields, logged curves and table rows: refuse one whose name or
    label is taken there (before training, not when its first row is logged)."""
    from trainers.evaluate import table_rows  # evaluate imports this module
    from trainers.factory import LOSS_KEYS

    try:
        table_rows()  # checks the names against the episode fields too
    except ValueError as err:
        raise ValueError(f"envs.REWARD_TERMS: {err}") from None
    # the train/ curves that are not episode fields
    train_only = {*LOSS_KEYS, "env_steps_per_s", "updates_per_s", "wall_clock_s"}
    clashing = sorted(set(envs.REWARD_TERMS) & train_only)
    if clashing:
        raise ValueError(
            f"envs.REWARD_TERMS: reward term(s) {clashing} clash with train/ curves; rename them"
        )


def _check_int(cfg: DictConfig, field: str, minimum: int) -> int:
    value = OmegaConf.select(cfg, field)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        _fail(field, value, f"an integer >= {minimum}")
    return value


def _check_number(
    cfg: DictConfig,
    field: str,
    low: float,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """A finite real number (not a bool, not a string) in the interval from ``low`` to ``high``, each end
    closed unless ``*_open``; ValueError naming ``field`` otherwise, before any comparison could raise a bare
    TypeError or an infinity pass a one-sided bound."""
    value = OmegaConf.select(cfg, field)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(field, value, "a finite number")
    if value < low or (low_open and value == low) or value > high or (high_open and value == high):
        interval = (
            f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open or high == math.inf else ']'}"
        )
        _fail(field, value, f"in {interval}")
    return value


def _check_choice(cfg: DictConfig, field: str, choices: tuple[str, ...]) -> None:
    value = OmegaConf.select(cfg, field)
    if value not in choices:
        _fail(field, value, f"one of {', '.join(choices)}")


def _check_multiple(cfg: DictConfig, field: str, of: str) -> None:
    value, base = OmegaConf.select(cfg, field), OmegaConf.select(cfg, of)
    if value % base:
        _fail(field, value, f"a multiple of {of} ({base})")


def flat_items(node, prefix: str = "") -> dict[str, object]:
    """A plain (``OmegaConf.to_container``) config as ``{"dotted.key": leaf value}``."""
    if isinstance(node, dict):
        out = {}
        for key, value in node.items():
            out.update(flat_items(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: node}


def import_plugins(cfg: DictConfig) -> None:
    """Import the modules ``cfg.imports`` names, so that what they register (``hvmp.data.register_dataset``,
    ``hvmp.phase.register_phase``, ``envs.register_lower_layer``, ``envs.register_reward_term``,
    ``trainers.factory.register_activation``) exists in this process, a CLI's included."""
    names = OmegaConf.select(cfg, "imports", default=None) or []
    if isinstance(names, str) or not all(isinstance(name, str) and name for name in names):
        _fail("imports", names, "a list of module names")
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as err:
            raise ValueError(f"imports: cannot import {name!r} ({err}); is it on PYTHONPATH?") from None


def validate_config(cfg: DictConfig) -> None:
    """Check a composed training config; raise ``ValueError`` naming the first bad field.

    Every value is resolved here, so a missing mandatory value (``dataset=lasa`` without ``dataset.name``)
    also fails now, with OmegaConf's message naming the key. ``imports`` are imported first.
    """
    import_plugins(cfg)
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    _check_choice(cfg, "mp.name", tuple(envs.LOWER_LAYERS))
    _check_int(cfg, "mp.n_basis", 2)
    for field, check in (("phase.name", hvmp.make_phase), ("dataset.name", hvmp.data.load_dataset)):
        try:
            check(OmegaConf.select(cfg, field))
        except ValueError as err:
            raise ValueError(f"{field}: {err}") from None
    _check_int(cfg, "seed", 0)
    resolve_device(cfg.device)
    if cfg.threads is not None and cfg.threads != "auto":
        if isinstance(cfg.threads, bool) or not isinstance(cfg.threads, int) or cfg.threads < 1:
            _fail("threads", cfg.threads, "an integer >= 1, auto or null")

    _check_int(cfg, "env.num_envs", 1)
    resolve_device(cfg.env.device, "env.device")
    try:
        envs.ViaPointConfig.from_overrides(**OmegaConf.to_container(cfg.env.overrides, resolve=True))
    except (ValueError, TypeError) as err:
        raise ValueError(f"env.overrides: {err}") from None
    _check_reward_terms()
    if (
        not isinstance(cfg.network.hidden_sizes, ListConfig)
        or not cfg.network.hidden_sizes
        or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in cfg.network.hidden_sizes)
    ):
        sizes = cfg.network.hidden_sizes
        _fail(
            "network.hidden_sizes",
            list(sizes) if isinstance(sizes, ListConfig) else sizes,
            "a non-empty list of positive integers, e.g. [256,256]",
        )
    # the registries (register_activation), not copies of their names
    from trainers.factory import ACTIVATIONS, MATMUL_DTYPES

    _check_choice(cfg, "network.activation", tuple(ACTIVATIONS))
    if (
        OmegaConf.select(cfg, "network.critic_layer_norm", default=False)
        and len(set(cfg.network.hidden_sizes)) > 1
    ):
        _fail(
            "network.hidden_sizes", list(cfg.network.hidden_sizes), "of equal widths with critic_layer_norm"
        )
    _check_number(cfg, "network.scale_lb", 0, low_open=True)
    if "matmul_dtype" in cfg.network:
        _check_choice(cfg, "network.matmul_dtype", (*MATMUL_DTYPES, "auto"))

    _check_number(cfg, "optim.lr", 0, low_open=True)
    _check_int(cfg, "optim.batch_size", 1)
    _check_number(cfg, "optim.utd_ratio", 0, low_open=True)

    _check_number(cfg, "loss.gamma", 0, 1)
    _check_number(cfg, "loss.tau", 0, 1, low_open=True)
    _check_number(cfg, "loss.alpha_init", 0, low_open=True)
    entropy = cfg.loss.target_entropy
    if entropy != "auto" and (
        isinstance(entropy, bool) or not isinstance(entropy, (int, float)) or not math.isfinite(entropy)
    ):
        _fail("loss.target_entropy", entropy, 'a finite number or "auto"')
    _check_choice(cfg, "loss.loss_function", LOSS_FUNCTIONS)
    if "discount" in cfg.loss:
        _check_choice(cfg, "loss.discount", ("step", "time"))
    _check_int(cfg, "loss.num_qvalue_nets", 1)
    for key in (
        "keep_freed_memory",
        "network.critic_layer_norm",
        "loss.deactivate_vmap",
        "loss.fused_critics",
        "collector.batch_runs",
        "compile.recompute",
        "compile.env",
        "compile.policy",
        "checkpoint.replay_buffer",
        "eval.test_at_end",
        "logger.progress_bar",
    ):
        if not isinstance(OmegaConf.select(cfg, key, default=False), bool):
            _fail(key, OmegaConf.select(cfg, key), "true or false")

    _check_int(cfg, "collector.total_frames", 1)
    _check_int(cfg, "collector.frames_per_batch", 1)
    _check_int(cfg, "collector.init_random_frames", 0)
    _check_multiple(cfg, "collector.frames_per_batch", "env.num_envs")
    _check_multiple(cfg, "collector.total_frames", "collector.frames_per_batch")

    _check_int(cfg, "replay_buffer.size", 1)
    _check_choice(cfg, "replay_buffer.storage", STORAGES)
    if cfg.optim.batch_size > cfg.replay_buffer.size:
        _fail("optim.batch_size", cfg.optim.batch_size, f"<= replay_buffer.size ({cfg.replay_buffer.size})")

    _check_choice(cfg, "logger.backend", LOGGERS)
    _check_int(cfg, "logger.interval", 1)
    video = OmegaConf.select(cfg, "logger.video", default=False)
    if not isinstance(video, bool):
        _fail("logger.video", video, "true or false")
    if video and cfg.logger.backend == "wandb" and not _HAS_MOVIEPY:
        _fail("logger.video", video, "false with logger=wandb unless moviepy is installed")
    # Rows, checkpoints and evaluations share step boundaries: a checkpoint then always follows the row of
    # its step, which is what makes resumed logs exactly-once.
    if cfg.collector.frames_per_batch > cfg.logger.interval:
        _fail(
            "collector.frames_per_batch",
            cfg.collector.frames_per_batch,
            f"<= logger.interval ({cfg.logger.interval})",
        )
    _check_int(cfg, "checkpoint.interval", 1)
    _check_multiple(cfg, "checkpoint.interval", "logger.interval")
    _check_int(cfg, "eval.interval", 0)
    if cfg.eval.interval:
        _check_multiple(cfg, "eval.interval", "logger.interval")
    _check_int(cfg, "eval.episodes", 1)
    _check_int(cfg, "eval.seed", 0)
    _check_int(cfg, "eval.max_episode_steps", 1)
    if "planner_data" in cfg:
        known = {"scenes", "ratio", "bc_weight", "pretrain_steps", "pretrain_bc_weight", "seed_offset"}
        unknown = sorted(set(cfg.planner_data) - known)
        if unknown:
            raise ValueError(f"unknown planner_data field(s) {unknown}; known: {sorted(known)}")
        _check_int(cfg, "planner_data.scenes", 0)
        _check_int(cfg, "planner_data.seed_offset", 0)
        _check_number(cfg, "planner_data.ratio", 0, 1)
        _check_number(cfg, "planner_data.bc_weight", 0)
        if "pretrain_steps" in cfg.planner_data:
            _check_int(cfg, "planner_data.pretrain_steps", 0)
            if cfg.planner_data.pretrain_steps > 0 and cfg.planner_data.scenes == 0:
                _fail(
                    "planner_data.pretrain_steps",
                    cfg.planner_data.pretrain_steps,
                    "0 unless planner_data.scenes > 0 (there is nothing to pretrain on)",
                )
            _check_number(cfg, "planner_data.pretrain_bc_weight", 0)
    _check_int(cfg, "eval.test_episodes", 1)
    _check_int(cfg, "eval.test_seed", 0)
    if "planner" in cfg:
        from trainers.plan import PlannerConfig

        PlannerConfig.from_config(cfg)
    if cfg.compile.enabled not in (True, False, "auto"):
        _fail("compile.enabled", cfg.compile.enabled, 'true, false or "auto"')
    if cfg.compile.enabled == "auto":
        _check_int(cfg, "compile.min_updates", 0)
    if cfg.compile.mode is not None and cfg.compile.enabled is False:
        _fail("compile.mode", cfg.compile.mode, "null unless compile.enabled is true or auto")
    if cfg.compile.mode is not None:  # checked here: an unknown mode failed at the first compiled step
        import torch._inductor

        modes = tuple(torch._inductor.list_mode_options())
        if cfg.compile.mode not in modes:
            _fail("compile.mode", cfg.compile.mode, f"null or one of {', '.join(modes)}")
    cache = OmegaConf.select(cfg, "plan_cache_dir", default=None)
    if cache is not None and not isinstance(cache, str):
        _fail("plan_cache_dir", cache, "a directory path or null")


#: train.yaml's sections, whose keys it declares; ``env.overrides``, ``planner`` and ``planner_data`` are left
#: out: their own checks name unknown fields
_CLOSED_SECTIONS = (
    "dataset", "mp", "phase", "env", "network", "optim", "loss", "collector", "replay_buffer", "logger",
    "checkpoint", "eval", "compile",
)  # fmt: skip


def refuse_added_keys(overrides) -> None:
    """Refuse ``+section.key=value`` overrides (hydra's "add a key") in :data:`_CLOSED_SECTIONS`: train.yaml
    declares every key the trainer reads there, so an added one is read by nothing, and a sweep over it makes
    runs that differ in name only. Keys outside them (a config group on ``hydra.searchpath``, ``++``: add or
    override) pass."""
    for item in overrides:
        if not item.startswith("+") or item.startswith("++"):
            continue
        key = item[1:].split("=", 1)[0]
        section = key.split(".", 1)[0]
        if "." not in key or section not in _CLOSED_SECTIONS or key.startswith("env.overrides."):
            continue
        raise ValueError(
            f"{key}: not a key of configs/train.yaml, which declares every key the trainer reads; "
            f"`{item}` would add one that nothing reads. Check its spelling (docs/training.md lists the keys)"
        )


def refuse_no_ops(cfg: DictConfig) -> None:
    """Refuse settings a fresh run would silently ignore, naming the field: in an ablation they make runs
    that differ in name only. Not part of :func:`validate_config`, which also checks the saved configs of
    runs trained before these checks (retests, resumes, plans), whose settings must stay loadable."""
    data = OmegaConf.select(cfg, "planner_data", default=None)
    if data is None:
        return
    if data.bc_weight > 0 and data.scenes == 0:
        _fail(
            "planner_data.bc_weight",
            data.bc_weight,
            "0 unless planner_data.scenes > 0 (no planner rows to clone)",
        )
    if data.scenes > 0 and data.ratio > 0 and round(data.ratio * cfg.optim.batch_size) == 0:
        _fail(
            "planner_data.ratio",
            data.ratio,
            f"0 or large enough for one planner row of optim.batch_size ({cfg.optim.batch_size})",
        )


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


#: the most threads ``threads=auto`` gives one process of stacked runs
MAX_AUTO_THREADS = 8


def process_threads(cfg: DictConfig, *, runs: int = 1, processes: int = 1) -> int | None:
    """torch's intra-op threads for a process that trains ``runs`` runs of ``cfg`` while ``processes`` such
    processes share the machine: ``threads`` as configured, or for ``auto`` 1 for a single run (its 256 x 256
    step gains ~5 % from a second thread: 14.9 against 15.6 ms, benchmarks/README.md, session 7) and the cores
    shared out between the processes for stacked runs (at most :data:`MAX_AUTO_THREADS`), whose ``[K, ...]``
    products and elementwise work split well (12 runs at Table A.1's sizes: 1.4x on two threads). ``None``:
    torch's default. Float sums depend on the thread count, so bitwise-reproducible runs need a fixed
    ``threads``."""
    if cfg.threads != "auto":
        return cfg.threads
    # measured on 2 cores only; the cap keeps a large machine from spreading 12 small products over dozens
    return 1 if runs == 1 else max(1, min(usable_cores() // processes, MAX_AUTO_THREADS))


def apply_process_settings(cfg: DictConfig, *, runs: int = 1, processes: int = 1) -> None:
    """What a process that trains (``runs`` runs of ``cfg``, ``processes`` such processes at once) or plans with
    ``cfg`` sets for itself: torch's threads (:func:`process_threads`) and ``keep_freed_memory``
    (:func:`trainers.allocator.keep_freed_memory`; configs saved before it: on, as it changes speed and memory,
    not results)."""
    threads = process_threads(cfg, runs=runs, processes=processes)
    if threads is not None:
        torch.set_num_threads(threads)
    if OmegaConf.select(cfg, "keep_freed_memory", default=True):
        keep_freed_memory()


def resolve_device(name: str, field: str = "device") -> torch.device:
    """``"auto"`` -> cuda when available, else cpu; anything else as torch spells it, a CPU or CUDA device
    (``ValueError`` naming ``field`` otherwise: ``meta`` would parse, and fail only at the first step)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"{field} ({name!r}) must be cpu, cuda, cuda:N or auto")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{field} ({name!r}) asks for cuda, but torch sees no CUDA device")
    return device


def load_run_config(run_dir: str | Path) -> DictConfig:
    """The resolved training config a run saved in its directory (``<run_dir>/config.yaml``)."""
    path = Path(run_dir) / RUN_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a training run directory")
    cfg = OmegaConf.load(path)
    import_plugins(cfg)  # the run's registered datasets, terms, ...: its tables and plots need them
    return cfg


#: what a run is: its cell (dataset, MP, phase, environment with its reward weights, seed) and its networks,
#: which its checkpoint holds. A resumed run keeps these (restating a value is fine); how it goes on learning
#: (optimizer, loss, e.g. a lower entropy target for a continuation, docs/results.md), budgets, evaluation,
#: logging, checkpoints, devices, threads and compilation may change
RUN_IDENTITY = ("seed", "dataset", "mp", "phase", "env", "network")
IDENTITY_FREE = ("env.device",)


def identity_differences(cfg: DictConfig | dict, saved: DictConfig | dict) -> list[str]:
    """The leaves of :data:`RUN_IDENTITY` (dotted, e.g. ``dataset.name``) whose values differ between two
    configs (``saved``: a checkpoint's resolved config, or another run's)."""

    def leaves(node, prefix):
        if isinstance(node, dict):
            for key, value in node.items():
                yield from leaves(value, f"{prefix}.{key}" if prefix else str(key))
        else:
            yield prefix, node

    def identity(config):
        if isinstance(config, DictConfig):
            config = OmegaConf.to_container(config, resolve=True)
        return {
            key: value
            for section in RUN_IDENTITY
            for key, value in leaves(config.get(section), section)
            if key not in IDENTITY_FREE
        }

    mine, theirs = identity(cfg), identity(saved)
    return sorted(key for key in mine.keys() | theirs.keys() if mine.get(key) != theirs.get(key))
