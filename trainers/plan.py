"""A per-scene planner on the environment's own dynamics: the reference a trained policy is measured against.

The via-point task is deterministic and fully observed (the obstacle moves at a constant velocity that the
policy sees), so for every scene there is a best sequence of via points, and an optimal policy does at least as
well as any plan. :func:`plan` finds one by the cross-entropy method with kept elites, batched over scenes x
candidates through :meth:`envs.ViaPointEnv.simulate`; :class:`PlannerPolicy` runs it as a policy, open loop
(one plan per episode) or receding horizon (re-planned at every macro step, warm-started from the last plan).

::

    python -m trainers.plan dataset=angle mp=vmp phase=relu          # the test scenes of that cell, a table
    python -m trainers.plan planner.receding=false planner.iterations=20

The CLI takes the training config's groups and overrides (``configs/train.yaml``, section ``planner``), plans
on exactly the scenes of the test protocol (``eval.test_episodes`` scenes from ``eval.test_seed``) and prints
the test table of :mod:`trainers.evaluate` plus the cost in ms per scene. :func:`planner_test` caches its
result per cell, scene seed and planner settings, so sweep tables add the planner's r without re-planning.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

import envs
from trainers.config import CONFIG_DIR, CONFIG_NAME, apply_process_settings, validate_config
from trainers.episodes import episode_fields, run_episodes
from trainers.factory import make_env

__all__ = [
    "PlannerConfig",
    "PlannerPolicy",
    "main",
    "plan",
    "plan_episodes",
    "plan_from_starts",
    "planner_test",
]

#: the planner's version of the cache key: bump when a change alters what a cached plan would be
CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Settings of the cross-entropy-method planner (``planner.*`` in the training config).

    Each iteration samples ``candidates`` action sequences per scene from a diagonal Gaussian (the current
    mean itself and the ``kept_elites`` best sequences so far among them), plays them all in one batch, and
    refits the Gaussian to the ``elites`` best, smoothed by ``momentum``. Invalid values raise ``ValueError``
    naming the field.
    """

    #: action sequences evaluated per scene and iteration
    candidates: int = 128
    #: CEM iterations of a fresh plan
    iterations: int = 25
    #: CEM iterations of a warm-started re-plan (receding horizon, after the first macro step)
    replan_iterations: int = 8
    #: macro steps per sequence; episodes of this task take 1-4
    horizon: int = 6
    #: sequences the Gaussian is refitted to
    elites: int = 12
    #: best sequences carried into the next iteration's population unchanged
    kept_elites: int = 4
    #: initial standard deviation of every action dimension (actions live in [-1, 1])
    init_std: float = 0.6
    #: floor of the standard deviation, so the search never collapses to a point
    min_std: float = 0.02
    #: weight of the old mean and std in each refit
    momentum: float = 0.3
    #: re-plan at every macro step (True) or play one plan per episode (False)
    receding: bool = True
    #: seed of the sampling noise (shared by all scenes, so a scene's plan does not depend on the batch)
    seed: int = 0
    #: initial means of the duration action a[2] of a fresh plan, one CEM run each, the best kept: 0 starts from
    #: mid-length segments (few via points), -0.8 from short ones (many via points, which the reward can pay)
    dt_starts: tuple[float, ...] = (0.0,)

    def __post_init__(self):
        for name in ("candidates", "iterations", "replan_iterations", "horizon", "elites"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"planner.{name} ({value!r}) must be an integer >= 1")
        for name in ("kept_elites", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"planner.{name} ({value!r}) must be an integer >= 0")
        if self.elites > self.candidates:
            raise ValueError(
                f"planner.elites ({self.elites}) must be <= planner.candidates ({self.candidates})"
            )
        if self.kept_elites + 1 > self.candidates or self.kept_elites > self.elites:
            raise ValueError(
                f"planner.kept_elites ({self.kept_elites}) must be <= planner.elites ({self.elites}) and "
                f"< planner.candidates ({self.candidates})"
            )
        for name in ("init_std", "min_std"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"planner.{name} ({value!r}) must be a positive number")
        if isinstance(self.momentum, bool) or not (
            isinstance(self.momentum, (int, float)) and 0 <= self.momentum < 1
        ):
            raise ValueError(f"planner.momentum ({self.momentum!r}) must lie in [0, 1)")
        if not isinstance(self.receding, bool):
            raise ValueError(f"planner.receding ({self.receding!r}) must be true or false")
        try:
            bools = any(isinstance(v, bool) for v in self.dt_starts)
            starts = () if bools else tuple(float(v) for v in self.dt_starts)
        except (TypeError, ValueError):
            starts = ()
        if not starts or not all(-1.0 <= v <= 1.0 for v in starts):
            raise ValueError(
                f"planner.dt_starts ({self.dt_starts!r}) must be a non-empty list of numbers in [-1, 1]"
            )
        object.__setattr__(self, "dt_starts", starts)

    @classmethod
    def from_config(cls, cfg: DictConfig) -> PlannerConfig:
        """The ``planner`` section of a training config; an unknown key raises ``ValueError`` naming it."""
        section = OmegaConf.to_container(cfg.planner, resolve=True) if "planner" in cfg else {}
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(section) - known)
        if unknown:
            raise ValueError(f"unknown planner field(s) {unknown}; valid fields: {sorted(known)}")
        return cls(**section)


@torch.no_grad()
def plan(
    env,
    state: TensorDictBase,
    config: PlannerConfig = PlannerConfig(),
    *,
    init: torch.Tensor | None = None,
    iterations: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best action sequence found for each scene of ``state``.

    Parameters
    ----------
    env : envs.ViaPointEnv
        Any environment of the cell (its batch size does not matter): it supplies the dynamics.
    state : TensorDict, batch [S]
        Scenes as :meth:`envs.ViaPointEnv.get_state` returns them.
    config : PlannerConfig
    init : tensor, shape (S, H, 4), optional
        Mean of the first iteration (a warm start, e.g. the last plan shifted by one step); default zeros, the
        nominal motion.
    iterations : int, optional
        Overrides ``config.iterations``.

    Returns
    -------
    actions : tensor, shape (S, H, 4)
        The best sequence seen, in [-1, 1]; played from ``state`` it earns ``returns``.
    returns : tensor, shape (S,)
        Its undiscounted return (what the test tables call r).
    """
    s, c, h = state.batch_size[0], config.candidates, config.horizon
    dtype, device = env.mp.dtype, env.device
    if init is not None and tuple(init.shape) != (s, h, 4):
        raise ValueError(f"init must have shape [{s}, {h}, 4], got {list(init.shape)}")
    iterations = config.iterations if iterations is None else iterations
    mean = torch.zeros(s, h, 4, dtype=dtype, device=device) if init is None else init.to(device, dtype)
    std = torch.full_like(mean, config.init_std)
    repeated = state.unsqueeze(1).expand(s, c).reshape(s * c)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    best = mean.clamp(-1.0, 1.0)
    best_return = torch.full((s,), -math.inf, dtype=dtype, device=device)
    kept = None
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations ({iterations!r}) must be an integer >= 1")
    for _ in range(iterations):
        noise = torch.randn(c, h, 4, generator=generator, dtype=dtype, device=device)
        candidates = (mean[:, None] + std[:, None] * noise).clamp(-1.0, 1.0)  # [S, C, H, 4]
        candidates[:, 0] = mean.clamp(-1.0, 1.0)
        if kept is not None:
            candidates[:, 1 : 1 + kept.shape[1]] = kept
        returns = env.simulate(repeated, candidates.reshape(s * c, h, 4))["return"].reshape(s, c)
        order = returns.argsort(dim=-1, descending=True, stable=True)
        elite = candidates.gather(1, order[:, : config.elites, None, None].expand(s, config.elites, h, 4))
        kept = elite[:, : config.kept_elites]
        top = returns.gather(1, order[:, :1])[:, 0]
        better = top > best_return
        best = torch.where(better[:, None, None], elite[:, 0], best)
        best_return = torch.where(better, top, best_return)
        m = config.momentum
        mean = m * mean + (1 - m) * elite.mean(1)
        std = (m * std + (1 - m) * elite.std(1, correction=0)).clamp_min(config.min_std)
    return best, best_return


def plan_from_starts(env, state: TensorDictBase, config: PlannerConfig) -> torch.Tensor:
    """A fresh plan per scene: one CEM run from each of ``config.dt_starts``, the best sequence kept.

    Returns
    -------
    actions : tensor, shape (S, H, 4)
    """
    s, h = state.batch_size[0], config.horizon
    best, best_return = None, None
    for dt_start in config.dt_starts:
        init = torch.zeros(s, h, 4, dtype=env.mp.dtype, device=env.device)
        init[..., 2] = dt_start
        actions, returns = plan(env, state, config, init=init)
        if best is None:
            best, best_return = actions, returns
        else:
            better = returns > best_return
            best = torch.where(better[:, None, None], actions, best)
            best_return = torch.where(better, returns, best_return)
    return best


class PlannerPolicy:
    """The planner as a policy: TensorDict with ``"n_via"`` in, TensorDict with ``"action"`` out.

    It reads the scenes from ``env`` itself (:meth:`envs.ViaPointEnv.get_state`), so it drives exactly that
    environment. Open loop it plans every episode once, when it starts (``n_via == 0``), and again only if an
    episode outlives its plan's horizon; receding horizon it re-plans every running episode at every macro
    step, warm-started from its last plan shifted by one step. With ``first_episode_only`` an environment
    whose first episode has ended is not planned for again (its actions are then zeros).
    """

    def __init__(self, env, config: PlannerConfig = PlannerConfig(), *, first_episode_only: bool = False):
        self.env, self.config, self.first_episode_only = env, config, first_episode_only
        n = env.batch_size[0]
        self.plans = torch.zeros(n, config.horizon, 4, dtype=env.mp.dtype, device=env.device)
        self.cursor = torch.zeros(n, dtype=torch.long, device=env.device)  # next action of each plan
        self.retired = torch.zeros(n, dtype=torch.bool, device=env.device)  # first episode over
        self.called = False

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        n_via = tensordict.get("n_via").reshape(-1).to(self.env.device)
        fresh = n_via == 0
        if self.first_episode_only and self.called:
            self.retired |= fresh  # a fresh episode after the first call: that environment was reset
            self.plans[self.retired] = 0.0
        self.called = True
        if self.config.receding:
            due = torch.ones_like(fresh)
        else:
            due = fresh | (self.cursor >= self.config.horizon)
        rows = (due & ~self.retired).nonzero().reshape(-1)
        if rows.numel():
            # warm start: the rest of the current plan, then the nominal motion; fresh episodes start cold.
            # Warm and cold rows are planned apart so that a scene's plan never depends on its batch.
            shifted = torch.cat([self.plans[:, 1:], torch.zeros_like(self.plans[:, :1])], 1)
            warm = ~fresh[rows] & self.config.receding  # an exhausted open-loop plan has nothing to shift
            state = self.env.get_state()
            cold, hot = rows[~warm], rows[warm]
            if cold.numel():
                self.plans[cold] = plan_from_starts(self.env, state[cold], self.config)
            if hot.numel():
                self.plans[hot], _ = plan(
                    self.env,
                    state[hot],
                    self.config,
                    init=shifted[hot],
                    iterations=self.config.replan_iterations,
                )
            self.cursor[rows] = 0
        index = torch.arange(len(n_via), device=n_via.device)
        action = self.plans[index, self.cursor.clamp_max(self.config.horizon - 1)]
        self.cursor += 1
        return tensordict.set("action", action.to(torch.float32).to(tensordict.device))


def plan_episodes(env, config: PlannerConfig, *, seed: int, max_steps: int) -> dict[str, torch.Tensor]:
    """The planner through the first episode of every environment of ``env``: records as
    :func:`trainers.episodes.run_episodes` returns them (one per scene), plus ``"ms_per_scene"`` (wall-clock of
    the whole run divided by the number of scenes)."""
    policy = PlannerPolicy(env, config, first_episode_only=True)
    start = time.perf_counter()
    episodes = run_episodes(env, policy, seed=seed, max_steps=max_steps)
    episodes["ms_per_scene"] = torch.tensor(1e3 * (time.perf_counter() - start) / env.batch_size[0])
    return episodes


def cache_path(cfg: DictConfig, kind: str, scenes: list, cache_dir=None) -> Path | None:
    """Where planner results of ``kind`` are cached: one file per cell, ``scenes`` description and planner
    setting under ``cache_dir`` (default ``cfg.plan_cache_dir``); None when caching is off."""
    cache_dir = OmegaConf.select(cfg, "plan_cache_dir", default=None) if cache_dir is None else cache_dir
    if cache_dir is None:
        return None
    key = {
        "version": CACHE_VERSION,
        "dataset": cfg.dataset.name,
        "mp": cfg.mp.name,
        "n_basis": cfg.mp.n_basis,
        "phase": cfg.phase.name,
        "env": OmegaConf.to_container(cfg.env.overrides, resolve=True),
        "scenes": scenes,
        "planner": dataclasses.asdict(PlannerConfig.from_config(_planner_section(cfg))),
    }
    # registered reward terms change what is planned (a term by its name, weight and function's name); only
    # they enter the key, so caches of the built-in reward keep their file names
    registered = [
        [name, term.weight, getattr(term.fn, "__module__", ""), getattr(term.fn, "__qualname__", "")]
        for name, term in envs.REWARD_TERMS.items()
        if not term.builtin
    ]
    if registered:
        key["reward_terms"] = registered
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return Path(cache_dir) / (f"{digest}.pt" if kind == "test" else f"{kind}-{digest}.pt")


def save_atomically(payload, path: Path) -> None:
    """``torch.save`` through a temporary file and a rename: parallel readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{time.time_ns()}.tmp")
    torch.save(payload, partial)
    partial.replace(path)


def planner_test(cfg: DictConfig, *, cache_dir: str | Path | None = None) -> dict[str, torch.Tensor]:
    """The planner on the test protocol's scenes of ``cfg``'s cell, from the cache when planned before.

    Parameters
    ----------
    cfg : DictConfig
        A training config (a run's saved one will do): the cell, ``eval.test_*`` and ``planner``.
    cache_dir : path, optional
        Where plans are cached (``<key>.pt``, one per cell, scene seed and planner setting); default
        ``plan_cache_dir`` of ``cfg`` (null there: no cache).

    Returns
    -------
    dict of str to tensor
        As :func:`plan_episodes`.
    """
    config = PlannerConfig.from_config(_planner_section(cfg))
    scenes = [cfg.eval.test_seed, cfg.eval.test_episodes, cfg.eval.max_episode_steps]
    path = cache_path(cfg, "test", scenes, cache_dir)
    if path is not None and path.is_file():
        cached = torch.load(path, weights_only=True)
        if set(episode_fields()) <= set(cached):
            return cached
    env = make_env(cfg, num_envs=cfg.eval.test_episodes, seed=cfg.eval.test_seed)
    episodes = plan_episodes(env, config, seed=cfg.eval.test_seed, max_steps=cfg.eval.max_episode_steps)
    env.close()
    if path is not None:
        save_atomically(episodes, path)
    return episodes


def _planner_section(cfg: DictConfig) -> DictConfig:
    """``cfg`` itself when it has a ``planner`` section; else (a run saved before the planner existed) ``cfg``
    with the defaults of ``configs/train.yaml``."""
    if "planner" in cfg:
        return cfg
    defaults = OmegaConf.load(Path(CONFIG_DIR) / f"{CONFIG_NAME}.yaml")
    return OmegaConf.merge(cfg, {"planner": defaults.planner})


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    """``python -m trainers.plan [overrides]``: plan the test scenes of a cell and print its test table."""
    from trainers.evaluate import test_table  # evaluate imports this module for the gap rows

    validate_config(cfg)
    apply_process_settings(cfg)
    episodes = planner_test(cfg)
    config = PlannerConfig.from_config(cfg)
    mode = "receding horizon" if config.receding else "open loop"
    title = f"{cfg.dataset.name}, {cfg.mp.name} {cfg.phase.name}, planner ({mode})"
    print(test_table(episodes, title))
    print(
        f"{len(episodes['episode_return'])} scenes from seed {cfg.eval.test_seed}; "
        f"{float(episodes['ms_per_scene']):.1f} ms per scene (when planned, {torch.get_num_threads()} threads; "
        f"cache: {cfg.plan_cache_dir})"
    )


def cli() -> None:
    """``python -m trainers.plan`` and ``hvmp-plan``: hydra's command line, writing nothing but the plan cache.
    train.yaml's run directory is a training run's: a plan made one per call (``.hydra`` and ``plan.log``
    under runs/), so the planner's hydra keeps its record and log off disk (a ``hydra.run.dir=`` given on the
    command line still wins)."""
    import sys
    import tempfile

    sys.argv[1:] = [
        "hydra.output_subdir=null",
        "hydra/job_logging=stdout",
        f"hydra.run.dir={tempfile.gettempdir()}",
        *sys.argv[1:],
    ]
    main()


if __name__ == "__main__":
    cli()
