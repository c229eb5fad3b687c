"""Environments of HVMP: the via-point semi-MDP (thesis sections 3.1, 3.2, 4.1).

:class:`ViaPointEnv` is a batched TorchRL environment; :func:`make_env` builds it from names;
:func:`register_reward_term` adds a reward term to it (:mod:`envs.rewards`);
:class:`ViaPointGymEnv` is the same task as a single-episode ``gymnasium.Env``, registered as
``"hvmp/ViaPoint-v0"`` on import; :func:`run_first_episodes` is the one loop that drives a deterministic policy
through a batch's first episodes (pictures and the trainers' evaluation both run it). Builds on :mod:`hvmp`;
never imports the trainers.
"""

from envs.episodes import FIRST_EPISODE, run_first_episodes
from envs.gym import ENV_ID, ViaPointGymEnv, register
from envs.rewards import (
    REWARD_TERMS,
    MacroStep,
    RewardTerm,
    register_reward_term,
    reward_term_label,
    unregister_reward_term,
)
from envs.viapoint import (
    LOWER_LAYERS,
    OBSERVATION_LAYOUT,
    PATH_KEYS,
    SCENE_KEYS,
    TERM_KEYS,
    ViaPointConfig,
    ViaPointEnv,
    lower_layer_label,
    make_env,
    register_lower_layer,
)

register()

__all__ = [
    "ENV_ID",
    "FIRST_EPISODE",
    "LOWER_LAYERS",
    "OBSERVATION_LAYOUT",
    "PATH_KEYS",
    "REWARD_TERMS",
    "SCENE_KEYS",
    "TERM_KEYS",
    "MacroStep",
    "RewardTerm",
    "ViaPointConfig",
    "ViaPointEnv",
    "ViaPointGymEnv",
    "lower_layer_label",
    "make_env",
    "register_lower_layer",
    "register_reward_term",
    "reward_term_label",
    "run_first_episodes",
    "unregister_reward_term",
]
