"""Per-episode statistics of the batched via-point environment, for training curves and evaluation alike.

An episode is a handful of macro steps (one via point each). :class:`EpisodeTracker` accumulates each
environment's reward, reward terms and path similarity step by step and emits one record per finished
episode; :func:`run_episodes` drives a deterministic policy (a trained actor or the planner) through an
environment's first episodes and returns one record per environment, unfinished episodes included.

The reward terms are those of the environment's registry (:data:`envs.REWARD_TERMS`): the four of Eq. (3.1)
and any added with :func:`envs.register_reward_term`, which so become episode fields, logged curves
(``<prefix>/<name>``) and test-table rows like the built-in ones.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

import envs
from envs.episodes import run_first_episodes

__all__ = [
    "EPISODE_FIELDS",
    "REWARD_TERMS",
    "EpisodeTracker",
    "episode_fields",
    "episode_metrics",
    "reward_terms",
    "run_episodes",
    "summarize",
    "terms_of",
]

#: the built-in unweighted reward terms of Eq. (3.1) in the order of the thesis's tables (Tables 4.1-4.4);
#: :func:`reward_terms` adds the registered ones
REWARD_TERMS = ("r_sim", "r_speed", "r_goal", "r_col")
#: the fields of an episode before its reward terms: the return
_BEFORE_TERMS = ("episode_return",)
#: ... and after them: whether it reached the goal without collision, whether it collided, its length in via
#: points (macro steps), the fraction of its via points inside the nominal confidence ellipse (r_sim > 0
#: exactly then, eq. 3.2), the share of its executed path inside the demonstrations' 95 % band and the path's
#: mean Mahalanobis distance to the nominal marginal at the same phase (both over every executed path point),
#: and whether it was cut off unfinished by a step limit (then neither success nor collision: a failure)
_AFTER_TERMS = (
    "success",
    "collision",
    "episode_length",
    "via_inside",
    "path_inside",
    "path_mahalanobis",
    "unfinished",
)

#: logged names of the episode fields that are rates
_RENAMED = {"success": "success_rate", "collision": "collision_rate", "unfinished": "unfinished_rate"}
#: names a reward term must not take: the other episode fields, their logged names and the records' indices
_NOT_TERMS = frozenset({*_BEFORE_TERMS, *_AFTER_TERMS, *_RENAMED.values(), "episodes", "env", "ordinal"})


def reward_terms(terms: Iterable[str] | None = None) -> tuple[str, ...]:
    """Reward terms in table order: :data:`REWARD_TERMS`, then the others of ``terms`` in their order.

    Parameters
    ----------
    terms : iterable of str, optional
        Term names, e.g. an environment's ``term_keys``; default: every term of :data:`envs.REWARD_TERMS` now.

    Raises
    ------
    ValueError
        For a term named like another episode field (``"success"``, ``"episode_length"``, ...).
    """
    terms = tuple(envs.REWARD_TERMS) if terms is None else tuple(terms)
    clashing = sorted(set(terms) & _NOT_TERMS)
    if clashing:
        raise ValueError(f"reward term(s) {clashing} clash with episode fields of the same name; rename them")
    return (*REWARD_TERMS, *(term for term in terms if term not in REWARD_TERMS))


def episode_fields(terms: Iterable[str] | None = None) -> tuple[str, ...]:
    """One value per episode: ``episode_return``, every reward term of :func:`reward_terms` ``(terms)`` summed
    over the episode, then ``success``, ``collision``, ``episode_length``, ``via_inside``, ``path_inside``,
    ``path_mahalanobis`` and ``unfinished`` (see the comments of this module's constants)."""
    return (*_BEFORE_TERMS, *reward_terms(terms), *_AFTER_TERMS)


#: :func:`episode_fields` of the built-in terms only (what every environment has)
EPISODE_FIELDS = episode_fields(REWARD_TERMS)


class EpisodeTracker:
    """Running per-environment sums over consecutive transitions; emits the episodes that end.

    The state lives on ``device`` (the transitions' device): :meth:`accumulate` and :meth:`drain_means` never
    move data to the host, so a training loop on a GPU syncs once per logged row, not once per step.

    Parameters
    ----------
    num_envs : int
        Batch size of the environment whose transitions are fed to :meth:`update`.
    device : torch.device or str, optional
        Where the running sums live (default: the CPU).
    terms : iterable of str, optional
        The reward terms the transitions carry, e.g. the environment's ``term_keys``; default: every term
        registered now (:data:`envs.REWARD_TERMS`).
    """

    def __init__(
        self, num_envs: int, device: torch.device | str | None = None, terms: Iterable[str] | None = None
    ):
        self.device = torch.device("cpu") if device is None else torch.device(device)
        #: the reward terms summed, in table order (:func:`reward_terms`)
        self.terms = reward_terms(terms)
        #: what each record holds, in order (:func:`episode_fields`)
        self.fields = episode_fields(self.terms)
        #: the transition entries :meth:`accumulate` and :meth:`update` read: select them before indexing a
        #: collector's batch, whose dozens of other entries would each be indexed too
        read = (
            "collision",
            "r_sim",
            "path_points",
            "path_inside",
            "path_mahalanobis",
            "n_via",
            "done",
            "success",
        )
        self.keys = tuple(("next", key) for key in ("reward", *self.terms, *read))
        zeros = functools.partial(torch.zeros, device=self.device)
        self.sums = zeros(num_envs, 1 + len(self.terms))  # [n_envs, return + terms]
        self.collided = zeros(num_envs, dtype=torch.bool)
        self.inside = zeros(num_envs)  # via points inside the nominal ellipse so far
        # executed path points so far: how many, how many inside the band, their summed Mahalanobis distance
        self.path = zeros(num_envs, 3)
        self.length = zeros(num_envs)  # macro steps of the current episodes
        #: episodes each environment has finished so far
        self.finished = zeros(num_envs, dtype=torch.long)
        #: sums of :attr:`fields` over the episodes :meth:`accumulate` saw end, and how many ended
        self.totals = zeros(len(self.fields))
        self.count = zeros((), dtype=torch.long)

    def _step(self, transition: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Add one transition per environment; return ``(done [n_envs], success [n_envs])`` on the device."""
        nxt = transition["next"].to(self.device)
        terms = [nxt["reward"], *(nxt[key] for key in self.terms)]
        self.sums += torch.cat(terms, dim=-1).to(self.sums)
        self.collided |= nxt["collision"].reshape(-1)
        self.inside += nxt["r_sim"].reshape(-1) > 0
        points = nxt["path_points"]
        path = torch.cat([points, nxt["path_inside"] * points, nxt["path_mahalanobis"] * points], -1)
        self.path += path.to(self.path)
        self.length = nxt["n_via"].reshape(-1).float()
        return nxt["done"].reshape(-1), nxt["success"].reshape(-1).float()

    def _values(self, success: torch.Tensor, *, unfinished: bool) -> torch.Tensor:
        """Every environment's episode as it stands now, ``[n_envs, len(fields)]``."""
        length, path = self.length, self.path
        columns = [
            *self.sums.unbind(-1),
            success,
            self.collided.float(),
            length,
            self.inside / length,
            path[:, 1] / path[:, 0],
            path[:, 2] / path[:, 0],
            torch.full_like(length, float(unfinished)),
        ]
        return torch.stack(columns, -1)

    def _reset(self, done: torch.Tensor) -> None:
        # where, not a product: a non-finite term must not outlive its episode (NaN * 0 is NaN)
        keep = ~done
        self.sums = torch.where(keep[:, None], self.sums, 0.0)
        self.collided &= keep
        self.inside = torch.where(keep, self.inside, 0.0)
        self.path = torch.where(keep[:, None], self.path, 0.0)
        self.finished += done

    def update(self, transition: TensorDictBase) -> dict[str, torch.Tensor]:
        """Add one transition per environment; return the episodes it ends.

        Parameters
        ----------
        transition : TensorDictBase
            Batch ``[n_envs]`` with the ``("next", ...)`` entries of one environment step.

        Returns
        -------
        dict of str to tensor
            :attr:`fields` plus ``"env"`` (which environment) and ``"ordinal"`` (that environment's
            how-manieth episode, from 0), each ``[n_done]``, float32 except the integer ``env``/``ordinal``.
        """
        done, success = self._step(transition)
        episodes = self._records(done, self._values(success, unfinished=False))
        self._reset(done)
        return episodes

    def accumulate(self, transition: TensorDictBase) -> None:
        """:meth:`update` without records: the episodes that end are only summed into :attr:`totals`
        (no host sync; :meth:`drain_means` reads them)."""
        done, success = self._step(transition)
        values = self._values(success, unfinished=False)
        self.totals += torch.where(done[:, None], values, 0.0).sum(0)
        self.count += done.sum()
        self._reset(done)

    def drain_means(self, prefix: str) -> dict[str, float]:
        """:func:`episode_metrics` of the episodes accumulated since the last call (one host sync); resets."""
        count = int(self.count)
        means = (self.totals / max(count, 1)).tolist()
        self.totals.zero_()
        self.count.zero_()
        if count == 0:
            return {}
        # every accumulated episode ended by itself (accumulate counts done rows only): no unfinished rate
        metrics = {
            f"{prefix}/{_RENAMED.get(name, name)}": value
            for name, value in zip(self.fields, means)
            if name != "unfinished"
        }
        metrics[f"{prefix}/episodes"] = float(count)
        return metrics

    def _records(self, rows: torch.Tensor, values: torch.Tensor) -> dict[str, torch.Tensor]:
        picked = values[rows].cpu()
        episodes = {name: picked[:, i] for i, name in enumerate(self.fields)}
        episodes["env"] = rows.nonzero().reshape(-1).cpu()
        episodes["ordinal"] = self.finished[rows].cpu()
        return episodes

    def unfinished(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """Records of the episodes still running in ``rows [n_envs]`` (bool), as failures cut off now."""
        rows = rows.to(self.device)
        return self._records(rows, self._values(torch.zeros_like(self.length), unfinished=True))


def _concat(records: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {key: torch.cat([record[key] for record in records]) for key in records[0]}


def run_episodes(env: EnvBase, policy, *, seed: int, max_steps: int) -> dict[str, torch.Tensor]:
    """Run the deterministic ``policy`` through the first episode of every environment of ``env``.

    The scenes (start, obstacle) depend only on ``seed`` and the batch size, never on the policy: a trained
    actor and the planner (:mod:`trainers.plan`) meet the same scenes, one per environment. The loop is
    :func:`envs.episodes.run_first_episodes`; its transitions are then fed to an :class:`EpisodeTracker`.

    Parameters
    ----------
    env : EnvBase
        Batched environment, ``batch_size=[n_envs]``.
    policy : callable
        TensorDict in, TensorDict with ``"action"`` out (a TensorDictModule, or the planner's policy); run under
        ``ExplorationType.DETERMINISTIC``.
    seed : int
        Seeds ``env`` before its reset, so the same seed replays the same scenes.
    max_steps : int
        Macro steps per episode at most; an episode still running then is recorded as unfinished (a failure).

    Returns
    -------
    dict of str to tensor
        As :meth:`EpisodeTracker.update`, one record per environment ordered by ``"env"``, ``[n_envs]`` each.
    """
    rollout = run_first_episodes(env, policy, seed=seed, max_steps=max_steps)  # [n_envs, T]
    tracker = EpisodeTracker(env.batch_size[0], device=env.device, terms=getattr(env, "term_keys", None))
    records = []
    for t in range(rollout.shape[1]):
        episodes = tracker.update(rollout[:, t])
        records.append({key: value[episodes["ordinal"] == 0] for key, value in episodes.items()})
    running = tracker.finished == 0
    if bool(running.any()):
        records.append(tracker.unfinished(running))
    episodes = _concat(records)
    order = episodes["env"].argsort()
    return {key: value[order] for key, value in episodes.items()}


def terms_of(episodes: dict[str, torch.Tensor]) -> tuple[str, ...]:
    """The reward terms of records (as :func:`run_episodes` returns them), in table order: the built-in ones,
    and every term registered now that they carry."""
    return reward_terms(name for name in episodes if name in envs.REWARD_TERMS)


def summarize(episodes: dict[str, torch.Tensor]) -> dict[str, tuple[float, float]]:
    """Mean and standard deviation over episodes of every :func:`episode_fields` entry (NaN when none ended).

    The reward terms are the built-in ones and every registered term the records carry (records of an
    environment built before a registration lack it, and are summarized without it).
    """
    summary = {}
    for name in episode_fields(terms_of(episodes)):
        values = episodes[name].double()
        if values.numel() == 0:
            summary[name] = (float("nan"), float("nan"))
        else:
            summary[name] = (values.mean().item(), values.std(correction=0).item())
    return summary


def episode_metrics(prefix: str, episodes: dict[str, torch.Tensor]) -> dict[str, float]:
    """The logged episode curves ``<prefix>/<name>``: means over ``episodes`` (empty when none ended).

    Names: ``episode_return``, the reward terms (the four of Eq. 3.1, then registered ones under their names),
    ``success_rate``, ``collision_rate``, ``episode_length`` (via points), ``via_inside``, ``path_inside``,
    ``path_mahalanobis``, ``unfinished_rate`` and ``episodes`` (how many episodes the means are over).
    """
    count = episodes["episode_return"].numel()
    if count == 0:
        return {}
    mean = {name: value for name, (value, _) in summarize(episodes).items()}
    metrics = {f"{prefix}/{_RENAMED.get(name, name)}": value for name, value in mean.items()}
    metrics[f"{prefix}/episodes"] = float(count)
    return metrics
