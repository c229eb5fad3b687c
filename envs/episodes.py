"""The one loop that drives a deterministic policy through the first episode of every environment of a batch.

Pictures (:func:`envs.render.run_episode`, one environment and a snapshot after every step) and the trainers'
evaluation, test and planner (``trainers.episodes.run_episodes``, a batch of scenes and per-episode records)
both run it, so they seed, reset, act and stop alike:

>>> import torch
>>> from envs import FIRST_EPISODE, make_env, run_first_episodes
>>> env = make_env("angle", mp="vmp", phase="relu", num_envs=3, seed=0)
>>> rollout = run_first_episodes(env, lambda td: td.set("action", torch.zeros(3, 4)), seed=0, max_steps=5)
>>> rollout.batch_size, rollout[FIRST_EPISODE].shape
(torch.Size([3, 1]), torch.Size([3, 1]))
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["FIRST_EPISODE", "run_first_episodes"]

#: key of the ``[N, T]`` mask of :func:`run_first_episodes`: which (environment, step) transitions belong to
#: that environment's first episode
FIRST_EPISODE = "first_episode"


def _policy_device(policy, env: EnvBase) -> torch.device:
    """Where ``policy`` computes: its first parameter's device (a TorchRL actor), else the environment's."""
    parameters = getattr(policy, "parameters", None)
    first = next(parameters(), None) if callable(parameters) else None
    return env.device if first is None else first.device


@torch.no_grad()
def run_first_episodes(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    max_steps: int,
    seed: int | None = None,
    on_reset: Callable[[TensorDictBase], TensorDictBase | None] | None = None,
    on_step: Callable[[TensorDictBase], None] | None = None,
) -> TensorDictBase:
    """Reset ``env`` and step ``policy`` until every environment's first episode has ended or ``max_steps`` passed.

    The policy runs under ``ExplorationType.DETERMINISTIC`` (a TorchRL actor acts with its mode) and
    ``torch.no_grad``. Environments whose first episode ends early are reset by TorchRL (``maybe_reset``) and
    keep stepping with the batch; :data:`FIRST_EPISODE` tells their later transitions apart. The loop syncs
    with the device twice per step: TorchRL's ``maybe_reset`` asks whether any episode ended, the loop whether
    all first episodes have.

    Parameters
    ----------
    env : EnvBase
        Batched environment, ``batch_size=[N]``.
    policy : callable
        TensorDict ``[N]`` in, TensorDict with ``"action"`` ``[N, *action]`` out: a TorchRL actor (the
        TensorDict is moved to its parameters' device, its action back to ``env.device``) or any callable,
        e.g. the planner's policy, which then sees the TensorDict on ``env.device``.
    max_steps : int
        Macro steps at most.
    seed : int, optional
        Reseeds ``env`` before the reset, so the same seed replays the same scenes.
    on_reset : callable, optional
        Called with the reset TensorDict ``[N]`` before the first action; what it returns (if not None)
        replaces it, e.g. an observation patched after placing an obstacle by hand.
    on_step : callable, optional
        Called with every transition ``[N]`` right after its step, before a finished environment is reset
        (the environment still shows the step's end, e.g. for ``env.snapshot``).

    Returns
    -------
    TensorDictBase
        The transitions, batch ``[N, T]`` with ``T <= max_steps`` the steps taken, on ``env.device``: the root
        entries the policy saw (observation, ``"action"``, ...) and the step's outcome under ``"next"``, plus
        :data:`FIRST_EPISODE` ``[N, T]`` (bool), true up to and including the step that ended each
        environment's first episode.

    Raises
    ------
    ValueError
        If ``max_steps`` is not a positive integer, or the policy's action does not have the environment's
        action shape.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    policy_device = _policy_device(policy, env)
    action_shape = env.full_action_spec[env.action_key].shape
    if seed is not None:
        env.set_seed(seed)
    transitions = []
    finished = torch.zeros(env.batch_size, dtype=torch.bool, device=env.device)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        state = env.reset()
        if on_reset is not None:
            patched = on_reset(state)
            state = state if patched is None else patched
        for _ in range(max_steps):
            action = policy(state.to(policy_device)).get("action")
            if action.shape != action_shape:
                raise ValueError(
                    f"policy must return actions of shape {list(action_shape)}, got {list(action.shape)}"
                )
            transition = env.step(state.set("action", action.to(env.device)))
            if on_step is not None:
                on_step(transition)
            transitions.append(transition)
            finished |= transition["next", "done"].reshape(env.batch_size)
            if len(transitions) == max_steps or bool(finished.all()):
                break
            # step_mdp shares its tensors with the kept transition's ("next", ...) entries, and a partial reset
            # merges the fresh episodes into them with where(out=...): tensordict 0.15.7 swaps in new tensors,
            # but nothing promises it, and a dozen small copies are cheap next to a step.
            state = env.maybe_reset(env.step_mdp(transition).clone())
    rollout = torch.stack(transitions, dim=-1)  # [N, T]
    done = rollout["next", "done"].reshape(rollout.batch_size)
    # a step belongs to the first episode while no earlier step of its environment ended an episode
    return rollout.set(FIRST_EPISODE, (done.cumsum(-1) - done.long()) == 0)
