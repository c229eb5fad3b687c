"""Planner episodes as prior data for SAC, the way RLPD uses offline data (Ball et al., ICML 2023).

The planner (:mod:`trainers.plan`) solves ``planner_data.scenes`` training scenes before training starts; its
transitions sit in a replay buffer of their own, and every gradient step draws the share
``planner_data.ratio`` of its batch from it and the rest from the online buffer ("symmetric sampling": the
critic always sees how high the task's returns go, however little the policy has found by itself).
``planner_data.bc_weight`` adds a behaviour-cloning term on the planner rows to the actor loss, which pulls the
policy's mode towards the planner's actions while the critic catches up. ``planner_data.pretrain_steps``
gradient steps on the planner's transitions alone, before the first env step (:func:`pretrain`), start the
actor at the planner's behaviour and the critic at its values ("offline-to-online"): the online phase then
begins in the planner's basin instead of having to find it by exploration. The scenes are drawn from their own
seed (``seed + planner_data.seed_offset``), never the evaluation or test scenes, and their transitions are
cached with the planner's results (``plan_cache_dir``), so a resumed run or a second seed of the same scenes
does not plan again.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from trainers.factory import SAC_KEYS, batch_split, make_env, make_update
from trainers.plan import PlannerConfig, PlannerPolicy, cache_path, save_atomically

__all__ = ["SAC_KEYS", "make_batch_sampler", "planner_transitions", "pretrain", "run_transitions"]


@torch.no_grad()
def planner_transitions(cfg: DictConfig, *, seed: int) -> TensorDict:
    """The planner's transitions on ``cfg.planner_data.scenes`` scenes drawn from ``seed``, batch ``[T]``.

    One episode per scene, played to its end (at most ``eval.max_episode_steps`` macro steps), keys
    :data:`SAC_KEYS` plus ``("next", "success")``; cached under ``plan_cache_dir``.
    """
    path = cache_path(cfg, "transitions", [seed, cfg.planner_data.scenes, cfg.eval.max_episode_steps])
    if path is not None and path.is_file():
        saved = torch.load(path, weights_only=True)
        return TensorDict(saved["data"], batch_size=[saved["length"]])
    scenes = cfg.planner_data.scenes
    env = make_env(cfg, num_envs=scenes, seed=seed)
    policy = PlannerPolicy(env, PlannerConfig.from_config(cfg), first_episode_only=True)
    env.set_seed(seed)
    state = env.reset()
    running = torch.ones(scenes, dtype=torch.bool, device=env.device)
    steps = []
    for _ in range(cfg.eval.max_episode_steps):
        transition, state = env.step_and_maybe_reset(policy(state))
        steps.append(transition[running].select(*SAC_KEYS, ("next", "success")).cpu())
        running &= ~transition["next", "done"].reshape(-1)
        if not bool(running.any()):
            break
    env.close()
    data = torch.cat(steps)
    if path is not None:
        save_atomically({"length": data.numel(), "data": data.to_dict()}, path)
    return data


def run_transitions(cfg: DictConfig) -> TensorDict:
    """The planner's transitions on a run's own scenes (seed ``seed + planner_data.seed_offset``)."""
    return planner_transitions(cfg, seed=cfg.seed + cfg.planner_data.seed_offset)


def make_batch_sampler(
    cfg: DictConfig,
    replay_buffer: TensorDictReplayBuffer,
    device: torch.device,
    *,
    data: TensorDict | None = None,
):
    """``sample() -> TensorDict [optim.batch_size]``: the online buffer alone, or mixed with planner data.

    With ``planner_data.scenes > 0`` the last rows of every batch (:func:`trainers.factory.batch_split`) come
    from the planner's transitions (they are the rows :func:`trainers.factory.make_update` clones behaviour on).

    Returns
    -------
    sample : callable
    planner_rows : int
        How many rows of each batch are planner data.
    """
    online_rows, planner_rows = batch_split(cfg)
    if planner_rows == 0:
        return (lambda: replay_buffer.sample().to(device)), 0
    if data is None:
        data = run_transitions(cfg)
    planner_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.numel(), device=device), batch_size=planner_rows
    )
    planner_buffer.extend(data.select(*SAC_KEYS).to(device))

    def sample() -> TensorDictBase:
        planner = planner_buffer.sample().select(*SAC_KEYS)
        if online_rows == 0:
            return planner
        return torch.cat([replay_buffer.sample().select(*SAC_KEYS).to(device), planner])

    return sample, planner_rows


def pretrain(
    cfg: DictConfig, loss, optimizer, target_updater, device: torch.device, *, data: TensorDict | None = None
) -> torch.Tensor | None:
    """``planner_data.pretrain_steps`` gradient steps on batches of planner transitions alone.

    Each step is the run's SAC step (critic, actor, entropy coefficient, target update) on ``optim.batch_size``
    planner rows, with behaviour cloning on all of them at ``planner_data.pretrain_bc_weight``: the critic
    learns the planner's returns while the actor's mode is pulled onto the planner's actions. The optimizer's
    state carries on into online training. Returns the last step's :data:`trainers.factory.LOSS_KEYS` values,
    or None when ``pretrain_steps`` is 0. ``data``: the planner's transitions if already at hand.
    """
    steps = OmegaConf.select(cfg, "planner_data.pretrain_steps", default=0)
    if not steps:
        return None
    if data is None:
        data = run_transitions(cfg)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.numel(), device=device), batch_size=cfg.optim.batch_size
    )
    buffer.extend(data.select(*SAC_KEYS).to(device))
    update = make_update(
        cfg,
        loss,
        optimizer,
        target_updater,
        planner_rows=cfg.optim.batch_size,
        bc_weight=float(cfg.planner_data.pretrain_bc_weight),
    )
    values = None
    for _ in range(steps):
        values = update(buffer.sample().select(*SAC_KEYS))
    return values
