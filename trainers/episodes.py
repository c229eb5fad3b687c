"""Per-episode statistics of the batched via-point environment, for training curves and evaluation alike.

An episode is a handful of macro steps (one via point each). :class:`EpisodeTracker` accumulates each
environment's reward and reward terms step by step and emits one record per finished episode;
:func:`run_episodes` drives a deterministic policy through an environment and returns those records.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["EPISODE_FIELDS", "REWARD_TERMS", "EpisodeTracker", "episode_metrics", "run_episodes", "summarize"]

#: the unweighted reward terms of Eq. (3.1), as the environment reports them
REWARD_TERMS = ("r_sim", "r_speed", "r_goal", "r_col")
#: one value per finished episode: the return and each term summed over the episode, whether it reached the
#: goal without collision, whether it collided, its length in via points (macro steps), and the fraction of
#: its via points inside the nominal confidence ellipse (r_sim > 0 exactly then, eq. 3.2)
EPISODE_FIELDS = ("episode_return", *REWARD_TERMS, "success", "collision", "episode_length", "via_inside")


class EpisodeTracker:
    """Running per-environment sums over consecutive transitions; emits the episodes that end.

    Parameters
    ----------
    num_envs : int
        Batch size of the environment whose transitions are fed to :meth:`update`.
    """

    def __init__(self, num_envs: int):
        self.sums = torch.zeros(num_envs, 1 + len(REWARD_TERMS))  # [n_envs, return + terms]
        self.collided = torch.zeros(num_envs, dtype=torch.bool)
        self.inside = torch.zeros(num_envs)  # via points inside the nominal ellipse so far
        #: episodes each environment has finished so far
        self.finished = torch.zeros(num_envs, dtype=torch.long)

    def update(self, transition: TensorDictBase) -> dict[str, torch.Tensor]:
        """Add one transition per environment; return the episodes it ends.

        Parameters
        ----------
        transition : TensorDictBase
            Batch ``[n_envs]`` with the ``("next", ...)`` entries of one environment step.

        Returns
        -------
        dict of str to tensor
            :data:`EPISODE_FIELDS` plus ``"env"`` (which environment) and ``"ordinal"`` (that environment's
            how-manieth episode, from 0), each ``[n_done]``, float32 except the integer ``env``/``ordinal``.
        """
        nxt = transition["next"]
        terms = [nxt["reward"], *(nxt[key] for key in REWARD_TERMS)]
        self.sums += torch.cat(terms, dim=-1).to(self.sums)
        self.collided |= nxt["collision"].reshape(-1).cpu()
        self.inside += (nxt["r_sim"].reshape(-1) > 0).cpu()
        done = nxt["done"].reshape(-1).cpu()
        sums = self.sums[done]
        episodes = {name: sums[:, i] for i, name in enumerate(("episode_return", *REWARD_TERMS))}
        episodes["success"] = nxt["success"].reshape(-1).cpu()[done].float()
        episodes["collision"] = self.collided[done].float()
        episodes["episode_length"] = nxt["n_via"].reshape(-1).cpu()[done].float()
        episodes["via_inside"] = self.inside[done] / episodes["episode_length"]
        episodes["env"] = done.nonzero().reshape(-1)
        episodes["ordinal"] = self.finished[done]
        self.sums[done] = 0
        self.collided[done] = False
        self.inside[done] = 0
        self.finished += done
        return episodes


def _concat(records: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {key: torch.cat([record[key] for record in records]) for key in records[0]}


@torch.no_grad()
def run_episodes(
    env: EnvBase, policy, *, seed: int, max_steps: int, first_episode_only: bool
) -> dict[str, torch.Tensor]:
    """Run the deterministic ``policy`` in ``env`` from seeded start states and collect finished episodes.

    Parameters
    ----------
    env : EnvBase
        Batched environment, ``batch_size=[n_envs]``; finished environments restart automatically.
    policy : TensorDictModule
        Reads ``"observation"``, writes ``"action"``; run under ``ExplorationType.DETERMINISTIC``.
    seed : int
        Seeds ``env`` before its reset, so the same seed replays the same start states.
    max_steps : int
        Macro steps per environment at most.
    first_episode_only : bool
        True: keep each environment's first episode and stop once all have one (the periodic evaluation:
        ``n_envs`` episodes). False: keep every episode that ends within ``max_steps`` (the test protocol).

    Returns
    -------
    dict of str to tensor
        As :meth:`EpisodeTracker.update`, concatenated, ``[n_episodes]`` each.
    """
    num_envs = env.batch_size[0]
    tracker = EpisodeTracker(num_envs)
    policy_device = next(policy.parameters()).device
    env.set_seed(seed)
    records = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        state = env.reset()
        for _ in range(max_steps):
            action = policy(state.to(policy_device)).get("action")
            transition, state = env.step_and_maybe_reset(state.set("action", action.to(env.device)))
            episodes = tracker.update(transition)
            if first_episode_only:
                episodes = {key: value[episodes["ordinal"] == 0] for key, value in episodes.items()}
            records.append(episodes)
            if first_episode_only and bool((tracker.finished > 0).all()):
                break
    return _concat(records)


def summarize(episodes: dict[str, torch.Tensor]) -> dict[str, tuple[float, float]]:
    """Mean and standard deviation over episodes of every :data:`EPISODE_FIELDS` entry (NaN when none ended)."""
    summary = {}
    for name in EPISODE_FIELDS:
        values = episodes[name].double()
        if values.numel() == 0:
            summary[name] = (float("nan"), float("nan"))
        else:
            summary[name] = (values.mean().item(), values.std(correction=0).item())
    return summary


def episode_metrics(prefix: str, episodes: dict[str, torch.Tensor]) -> dict[str, float]:
    """The logged episode curves ``<prefix>/<name>``: means over ``episodes`` (empty when none ended).

    Names: ``episode_return``, the four reward terms, ``success_rate``, ``collision_rate``, ``episode_length``
    (via points), ``via_inside`` and ``episodes`` (how many episodes the means are over).
    """
    count = episodes["episode_return"].numel()
    if count == 0:
        return {}
    mean = {name: value for name, (value, _) in summarize(episodes).items()}
    renamed = {"success": "success_rate", "collision": "collision_rate"}
    metrics = {f"{prefix}/{renamed.get(name, name)}": value for name, value in mean.items()}
    metrics[f"{prefix}/episodes"] = float(count)
    return metrics
