"""K SAC runs in one process: their parameters stacked along a run dimension, one vmapped gradient step for all.

A gradient step of these small networks costs a few times its arithmetic in Python and TensorDict overhead
(benchmarks/README.md), and that overhead is paid once per call, not once per run: under ``torch.vmap`` the K
runs' ``SACLoss`` forward and backward is one call over ``[K, ...]`` parameters. The runs stay independent (the
sum of their losses has each run's own gradient; Adam is elementwise), so K runs in one process are K separate
runs up to the random streams they draw from.

Each run keeps its own ``SACLoss`` and actor, whose parameters become views of the stacked ones: the run's
collector acts with its own current weights, and its checkpoint (``loss.state_dict()``, plus
:meth:`StackedSAC.optimizer_state`) has exactly the single-run format, so ``resume=``, ``trainers.evaluate``
and ``trainers.plot`` treat the run as any other.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence

import torch
import torch.distributions.normal
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import SACLoss, group_optimizers

from trainers.config import flat_items
from trainers.factory import FusedLayers, batch_split, gradient_step

__all__ = ["SHARED_KEYS_FREE", "StackedPolicy", "StackedSAC", "check_batchable", "collection_groups"]

#: config keys that may differ between runs trained in one process (the cell, its seed and its scenes); every
#: other key shapes the networks, the update or the loop and must be equal
SHARED_KEYS_FREE = (
    "seed",
    "dataset.",
    "mp.",
    "phase.",
    "env.overrides.",
    "resume",
    "eval.seed",
    "eval.test_seed",
    # process-level settings: the group's process takes the first run's (trainers.config.apply_process_settings)
    "threads",
    "keep_freed_memory",
)


def _matches(key: str, patterns: Sequence[str]) -> bool:
    """Whether ``key`` is one of ``patterns`` or lies under one that ends with a dot."""
    return any(key == p or (p.endswith(".") and key.startswith(p)) for p in patterns)


def check_batchable(cfgs: Sequence[DictConfig]) -> None:
    """Refuse runs that cannot share one vmapped gradient step, naming the differing keys.

    Raises
    ------
    ValueError
        When two runs differ in a key outside :data:`SHARED_KEYS_FREE`, or ask for what the stacked step does
        not do (``compile.enabled=true``, behaviour cloning ``planner_data.bc_weight > 0``);
        ``compile.enabled=auto`` is simply off. Planner data itself is fine: each run samples its own mixed batch.
    """
    flat = [flat_items(OmegaConf.to_container(cfg, resolve=True)) for cfg in cfgs]
    differing = sorted(
        key
        for key in set().union(*flat)
        if not _matches(key, SHARED_KEYS_FREE) and len({repr(f.get(key)) for f in flat}) > 1
    )
    if differing:
        raise ValueError(
            "runs trained in one process share networks, optimizer and loop settings; these differ: "
            + ", ".join(differing[:8])
            + (" ..." if len(differing) > 8 else "")
            + " (train them in separate processes, hydra.launcher.runs_per_process=1)"
        )
    if batch_split(cfgs[0])[1] > 0 and cfgs[0].planner_data.bc_weight > 0:
        raise ValueError(
            "planner_data.bc_weight: the stacked gradient step has no behaviour-cloning term; "
            "set it 0 or train with hydra.launcher.runs_per_process=1"
        )
    if cfgs[0].compile.enabled is True:
        raise ValueError("compile.enabled: the stacked gradient step is not compiled; set it false or auto")


#: the config keys that make a run's training environment (:func:`trainers.factory.make_env`); runs equal in
#: all of them (they may differ in seed) can step as one batched environment
ENV_KEYS = ("dataset.name", "mp.name", "mp.n_basis", "phase.name", "env.")


def collection_groups(cfgs: Sequence[DictConfig]) -> list[list[int]]:
    """The runs (indices into ``cfgs``) whose training environments are alike (:data:`ENV_KEYS`), in order of
    first appearance; each group can collect through one batched environment and one stacked policy."""
    groups: dict[str, list[int]] = {}
    for index, cfg in enumerate(cfgs):
        flat = flat_items(OmegaConf.to_container(cfg, resolve=True))
        key = repr(sorted((k, repr(v)) for k, v in flat.items() if _matches(k, ENV_KEYS)))
        groups.setdefault(key, []).append(index)
    return list(groups.values())


def _standard_normal(shape, dtype, device) -> torch.Tensor:
    return torch.randn(shape, dtype=dtype, device=device)


@contextlib.contextmanager
def _batched_gaussian_noise() -> Iterator[None]:
    """``torch.distributions.Normal.rsample`` draws into ``torch.empty(shape).normal_()``, which vmap cannot
    randomize per run (an in-place draw into an unbatched tensor); ``torch.randn`` can. Same distribution."""
    original = torch.distributions.normal._standard_normal
    torch.distributions.normal._standard_normal = lambda *args, **kwargs: _standard_normal(*args, **kwargs)
    try:
        yield
    finally:
        torch.distributions.normal._standard_normal = original


class StackedPolicy(TensorDictModuleBase):
    """The exploring actors of ``k`` runs as one policy for one batched environment of ``k * n`` rows.

    Rows ``[i * n, (i + 1) * n)`` belong to run ``i``. The actors' MLPs run as one batched forward over
    ``params`` (``[k, ...]`` views of :class:`StackedSAC`'s stacked actor parameters, so the policy acts with
    the current weights; :class:`trainers.factory.FusedLayers`), then the actor's own location/scale map and
    tanh-Gaussian sampling act on all rows at once. One call instead of ``k``: at Table A.1's sizes an actor
    call is mostly per-call overhead (``torch.vmap`` over the actor costs more still: ~5 ms for 3 runs).
    """

    def __init__(self, actor: ProbabilisticActor, params: TensorDictBase):
        super().__init__()
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        network, self._sample = actor.module[0], actor.module[1]  # observation -> loc, scale; -> action
        mlp, self._loc_scale = network.module[0], network.module[1]
        prefix = ("module", "0", "module", "0")  # the MLP's parameters inside the actor's
        self._layers = FusedLayers(mlp, prefix, what="actor", hint="set collector.batch_runs=false")
        self._observation_key = network.in_keys[0]
        self._loc_key, self._scale_key = network.out_keys
        self.__dict__["_params"] = params  # not registered: each run's checkpoint holds its own weights

    @property
    def num_runs(self) -> int:
        return self._params.batch_size[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self._observation_key)  # [k * n, obs]
        h = self._layers(observation.reshape(self.num_runs, -1, observation.shape[-1]), self._params)
        loc, scale = self._loc_scale(h.reshape(observation.shape[0], -1))
        tensordict.set(self._loc_key, loc)
        tensordict.set(self._scale_key, scale)
        return self._sample(tensordict)


class StackedSAC:
    """The parameters of K ``SACLoss`` modules stacked ``[K, ...]``, updated by one vmapped gradient step.

    Parameters
    ----------
    losses : sequence of SACLoss, length K
        Built alike (same network shapes); their current values (fresh or loaded from checkpoints) are the
        stacked parameters' initial values.
    actors : sequence of ProbabilisticActor, length K
        The actors the runs' collectors act with; they are re-pointed at the stacked parameters.
    lr, tau : float
        Adam's learning rate and the soft target update's rate.
    """

    def __init__(
        self, losses: Sequence[SACLoss], actors: Sequence[ProbabilisticActor], *, lr: float, tau: float
    ):
        if len(losses) != len(actors) or len(losses) < 2:
            raise ValueError(f"losses and actors: K >= 2 of each, got {len(losses)} and {len(actors)}")
        self.losses, self.tau = list(losses), tau
        # the module the vmapped loss runs in: a copy, because swapping batched parameters in and out of a
        # run's own loss would also swap them in and out of its actor (they share the module) and leave that
        # actor's parameters unregistered (an empty state_dict in its checkpoint)
        base = copy.deepcopy(losses[0])
        self.params = TensorDict.from_modules(*losses, as_module=True)  # [K, ...] leaf parameters
        for k, (loss, actor) in enumerate(zip(losses, actors)):
            # views: the optimizer's in-place steps on the stack are what run k's loss and actor read
            self.params[k].to_module(loss)
            self.params[k]["actor_network_params"].to_module(actor)
        self._groups = [
            self._ordered("actor_network_params", losses[0].actor_network_params),
            self._ordered("qvalue_network_params", losses[0].qvalue_network_params),
            [self.params["log_alpha"]],
        ]
        self.optimizer = group_optimizers(*(torch.optim.Adam(g, lr=lr, fused=True) for g in self._groups))
        self._online = self.params["qvalue_network_params"]
        self._target = self.params["target_qvalue_network_params"]

        def total_loss(params: TensorDictBase, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
            with params.to_module(base):
                out = base(batch)
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            stats = [
                out[key].detach() for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")
            ]
            return total, torch.stack([*stats, torch.zeros_like(total)])

        self._vmapped = torch.vmap(total_loss, (0, 0), randomness="different")

    def _ordered(self, name: str, single: TensorDictBase) -> list[torch.Tensor]:
        # the single-run optimizer's parameter order (trainers.factory.make_optimizer), so its state converts
        stacked = self.params[name].flatten_keys()
        return [stacked[key] for key in single.flatten_keys().keys()]

    @property
    def num_runs(self) -> int:
        return self.params.batch_size[0]

    def update(self, batch: TensorDictBase) -> torch.Tensor:
        """One gradient step of every run on its own batch ``[K, batch_size]``; returns the
        :data:`trainers.factory.LOSS_KEYS` values per run, ``[K, 6]`` (detached)."""
        with _batched_gaussian_noise(), gradient_step():
            total, stats = self._vmapped(self.params, batch)
        total.sum().backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        with torch.no_grad():
            self._target.lerp_(self._online, self.tau)
        return stats

    # -- checkpoints in the single-run format ------------------------------------------------------
    def optimizer_state(self, k: int) -> dict:
        """Run ``k``'s share of the optimizer, as ``trainers.factory.make_optimizer``'s ``state_dict()``."""
        full = self.optimizer.state_dict()
        state = {
            index: {name: value if name == "step" else value[k].clone() for name, value in entry.items()}
            for index, entry in full["state"].items()
        }
        return {"state": state, "param_groups": full["param_groups"]}

    def load_optimizer_states(self, states: Sequence[dict]) -> None:
        """Stack K single-run optimizer states (from their checkpoints) into the shared optimizer."""
        full = self.optimizer.state_dict()
        first = states[0]["state"]
        full["state"] = {
            index: {
                name: value if name == "step" else torch.stack([s["state"][index][name] for s in states])
                for name, value in entry.items()
            }
            for index, entry in first.items()
        }
        self.optimizer.load_state_dict(full)
