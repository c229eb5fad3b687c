"""Small builders for the parts of the SAC trainer, one per TorchRL component.

Laid out like TorchRL's ``sota-implementations/sac/utils.py`` so that the training loop, the evaluation CLI
and the benchmark assemble the same parts from the same config: the batched via-point environment, a
``ProbabilisticActor`` with a ``TanhNormal`` head, twin Q networks inside ``SACLoss`` (automatic entropy
coefficient), ``SoftUpdate`` targets, a ``TensorDictReplayBuffer`` and a ``Collector``.
"""

from __future__ import annotations

import contextlib
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
import torch._functorch.config
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers
from torchrl.record.loggers import CSVLogger, Logger, WandbLogger

import envs
from trainers.config import resolve_device

__all__ = [
    "LOSS_KEYS",
    "SAC_KEYS",
    "batch_split",
    "compile_enabled",
    "compile_env",
    "fuse_critics",
    "gradient_step",
    "logger_state",
    "make_actor",
    "make_collector",
    "make_critic",
    "make_env",
    "make_logger",
    "make_loss",
    "make_optimizer",
    "make_replay_buffer",
    "make_sac_agent",
    "make_update",
    "matmul_dtype",
    "native_bfloat16",
    "register_activation",
]

#: ``network.activation`` -> module class; extend with :func:`register_activation`
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
#: parameter-free layers that act on each number alone, which ``loss.fused_critics`` may apply to all critics at
#: once; :func:`register_activation` adds to it
ELEMENTWISE: set[type[nn.Module]] = {
    nn.ReLU,
    nn.Tanh,
    nn.ELU,
    nn.GELU,
    nn.SiLU,
    nn.LeakyReLU,
    nn.Sigmoid,
    nn.Softplus,
    nn.Mish,
    nn.Identity,
}


def register_activation(name: str, module_class: type[nn.Module], *, elementwise: bool = False) -> None:
    """Make ``network.activation=<name>`` build ``module_class()`` between hidden layers (validation included).

    ``elementwise=True`` says the module acts on each number alone, as ReLU does, so that ``loss.fused_critics``
    may apply it to all critics at once; the fused critics refuse other activations (set the option false)."""
    if not (isinstance(module_class, type) and issubclass(module_class, nn.Module)):
        raise TypeError(f"module_class must be a torch.nn.Module subclass, got {module_class!r}")
    ACTIVATIONS[name] = module_class
    if elementwise:
        ELEMENTWISE.add(module_class)


#: what SACLoss (and the optional semi-MDP discount) reads of a transition: all the replay buffers store. The
#: environment's step carries ~30 entries (reward terms, path statistics, flags) that the episode accounting
#: reads before storage; storing only these makes each transition 1.7x smaller (106 against 182 bytes on LASA)
SAC_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "dt"),
)

#: what one gradient step reports, in this order
LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy", "loss_bc")


def make_env(cfg: DictConfig, *, num_envs: int, seed: int | list[int]) -> EnvBase:
    """The batched via-point environment of the configured dataset x MP x phase cell, ``batch_size=[num_envs]``
    (a list of seeds: one generator per equal block of rows, see :class:`envs.ViaPointEnv`)."""
    return envs.make_env(
        dataset=cfg.dataset.name,
        mp=cfg.mp.name,
        phase=cfg.phase.name,
        num_envs=num_envs,
        device=cfg.env.device,
        seed=seed,
        n_basis=cfg.mp.n_basis,
        **OmegaConf.to_container(cfg.env.overrides, resolve=True),
    )


#: ``network.matmul_dtype`` -> the dtype the networks' matrix products run in (and ``auto``: see
#: :func:`matmul_dtype`)
MATMUL_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "bfloat16": torch.bfloat16,  # float16 is left out: its gradients would need loss scaling
}


def native_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 in hardware: CUDA GPUs of compute capability 8.0 and newer (and
    ROCm), CPUs with AVX512-BF16 or AMX. Elsewhere torch emulates it, slower than float32."""
    device = torch.device(device)
    if device.type == "cuda":  # the device asked about, not the current one
        if torch.version.hip:
            return True
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device) >= (8, 0)
    if device.type == "cpu":
        # torch.cpu's feature probes are private; a torch without them counts as no native bfloat16
        probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
        return any(getattr(torch.cpu, probe, lambda: False)() for probe in probes)
    return False


def matmul_dtype(cfg: DictConfig, device: torch.device) -> torch.dtype:
    """``network.matmul_dtype`` for networks on ``device``; ``auto`` is bfloat16 where the device multiplies
    it natively (:func:`native_bfloat16`), else float32."""
    name = OmegaConf.select(cfg, "network.matmul_dtype", default="float32")
    if name == "auto":
        return torch.bfloat16 if native_bfloat16(device) else torch.float32
    hidden = OmegaConf.select(cfg, "network.hidden_sizes", default=[256, 256])
    # warned where bfloat16 products would run (one hidden layer has none) on a device native_bfloat16 probes
    if (
        name == "bfloat16"
        and len(hidden) >= 2
        and torch.device(device).type in ("cpu", "cuda")
        and not native_bfloat16(device)
    ):
        warnings.warn(
            f"network.matmul_dtype=bfloat16 on {torch.device(device)}, which has no native bfloat16 products: "
            "torch emulates them, and the gradient step is many times slower than in float32 (186 against 14.7 "
            "ms at Table A.1's settings on an AVX2 CPU, benchmarks/README.md). network.matmul_dtype=auto picks "
            "bfloat16 only where it is native.",
            stacklevel=2,
        )
    return MATMUL_DTYPES[name]


#: how many :func:`gradient_step` blocks are open (a plain global: torch.compile guards on it like on any other)
_GRADIENT_STEPS_OPEN = 0


@contextlib.contextmanager
def gradient_step():
    """Inside: :class:`MatmulDtypeMLP` and the fused critics run their products in their ``matmul_dtype``.

    :func:`make_update`'s step and :class:`trainers.multirun.StackedSAC`'s run inside it; acting (collection,
    evaluation, the test protocol) runs outside, in float32, so the policy a run is evaluated and tested with
    is the float32 one whatever the training's products were.
    """
    global _GRADIENT_STEPS_OPEN
    _GRADIENT_STEPS_OPEN += 1
    try:
        yield
    finally:
        _GRADIENT_STEPS_OPEN -= 1


def input_and_output_layers(mlp: nn.Sequential) -> set[int]:
    """Indices of ``mlp``'s first and last Linear: the products a ``matmul_dtype`` network keeps in float32."""
    linears = [index for index, layer in enumerate(mlp) if isinstance(layer, nn.Linear)]
    return {linears[0], linears[-1]}


class MatmulDtypeMLP(MLP):
    """TorchRL's MLP whose matrix products run in ``matmul_dtype`` inside a :func:`gradient_step`, on batches of
    at least ``min_rows`` rows; parameters, their gradients and the output stay float32, and so does every
    forward outside a gradient step (acting, evaluating, testing).

    On CPUs with native bfloat16 (AVX512-BF16, AMX) a 256 x 256 product runs ~3.5x faster in bfloat16 than in
    float32 (benchmarks/README.md), so the replay batches of a gradient step gain. Below ``min_rows`` rows
    casting the weights costs more than the products save: measured on the 2-core CI machine for a 256 x 256
    MLP, forward and backward break even near 64 rows, the forward alone near 100. The loss arithmetic after
    the networks (tanh-Gaussian log-probabilities, TD targets) is float32 in either case, and so are the input
    and output layers' products: only the hidden 256 x 256 products, most of the arithmetic, run in bfloat16.
    In bfloat16 the first layer would round the observation and action to 8 significant bits and the last the
    Q-values (a Q near -10 to steps of 0.06) and the policy's location and scale. With every product in
    bfloat16 the compiled trainer's return at 3000 env steps trailed stable-baselines3's by 0.25 over 8 seeds
    (Welch p = 0.03); with these two in float32 it is within 0.11 of it (p = 0.35), at ~0.5 ms more per
    gradient step (benchmarks/README.md). Same parameter names as :class:`torchrl.modules.MLP`, so checkpoints
    move between the two.

    Each Linear casts its input and parameters itself (what ``torch.autocast`` does for a linear layer) rather
    than running under ``torch.autocast``: autocast does not reach into ``torch.vmap``, and the K stacked runs
    of :class:`trainers.multirun.StackedSAC` are one vmapped step. LayerNorm normalizes in float32, as
    autocast would.
    """

    def __init__(self, *args, matmul_dtype: torch.dtype, min_rows: int = 64, **kwargs):
        super().__init__(*args, **kwargs)
        self.matmul_dtype, self.min_rows = matmul_dtype, min_rows
        self._float32_layers = input_and_output_layers(self)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0]
        if not _GRADIENT_STEPS_OPEN or x.numel() < self.min_rows * x.shape[-1]:
            return super().forward(x)
        dtype, h = self.matmul_dtype, x
        for index, layer in enumerate(self):
            if index in self._float32_layers:  # float32: see the class docstring
                h = F.linear(h.to(x.dtype), layer.weight, layer.bias)
            elif isinstance(layer, nn.Linear):
                bias = None if layer.bias is None else layer.bias.to(dtype)
                h = F.linear(h.to(dtype), layer.weight.to(dtype), bias)
            elif isinstance(layer, nn.LayerNorm):
                h = layer(h.to(x.dtype))
            else:
                h = layer(h)
        out = h.to(x.dtype)
        return out.view(*out.shape[:-1], *self.out_features) if self._reshape_out else out


def _mlp(
    cfg: DictConfig, in_features: int, out_features: int, device: torch.device, *, critic: bool = False
) -> MLP:
    # LayerNorm in the critic keeps Q bounded under many gradient steps per transition (RLPD)
    layer_norm = critic and OmegaConf.select(cfg, "network.critic_layer_norm", default=False)
    dtype = matmul_dtype(cfg, device)
    extra = {} if dtype == torch.float32 else {"matmul_dtype": dtype}
    return (MatmulDtypeMLP if extra else MLP)(
        **extra,
        in_features=in_features,
        out_features=out_features,
        num_cells=list(cfg.network.hidden_sizes),
        activation_class=ACTIVATIONS[cfg.network.activation],
        norm_class=nn.LayerNorm if layer_norm else None,
        norm_kwargs={"normalized_shape": cfg.network.hidden_sizes[0]} if layer_norm else None,
        device=device,
    )


def make_actor(cfg: DictConfig, env: EnvBase, device: torch.device) -> ProbabilisticActor:
    """The squashed-Gaussian policy: observation ``[*B, obs_dim]`` -> action ``[*B, act_dim]`` in the spec's box.

    The MLP emits a location and a softplus-mapped scale per action dimension; ``TanhNormal`` squashes the
    sample into the action bounds. Under ``ExplorationType.DETERMINISTIC`` the actor returns the squashed mode,
    which is what the evaluation protocol runs.
    """
    action_spec = env.action_spec_unbatched.to(device)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = action_spec.shape[-1]
    net = nn.Sequential(
        _mlp(cfg, obs_dim, 2 * act_dim, device),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=cfg.network.scale_lb),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )


def make_critic(cfg: DictConfig, env: EnvBase, device: torch.device) -> ValueOperator:
    """One Q network: (observation, action) -> ``"state_action_value"`` ``[*B, 1]``; SACLoss clones it per Q."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec_unbatched.shape[-1]
    return ValueOperator(
        _mlp(cfg, obs_dim + act_dim, 1, device, critic=True), in_keys=["observation", "action"]
    )


def make_sac_agent(
    cfg: DictConfig, env: EnvBase, device: torch.device
) -> tuple[ProbabilisticActor, ValueOperator]:
    """Actor and Q network for ``env``'s observation and action specs."""
    return make_actor(cfg, env, device), make_critic(cfg, env, device)


def make_loss(
    cfg: DictConfig, actor: ProbabilisticActor, critic: ValueOperator
) -> tuple[SACLoss, SoftUpdate]:
    """``SACLoss`` (twin Q, automatic entropy coefficient) and its soft target-network updater.

    The loss reads the actor's parameters in place (the actor keeps acting with the trained weights) and
    owns ``num_qvalue_nets`` independent copies of ``critic``'s parameters plus their delayed targets.
    """
    target_entropy = cfg.loss.target_entropy
    loss = _SACLoss(
        actor_network=actor,
        qvalue_network=critic,
        num_qvalue_nets=cfg.loss.num_qvalue_nets,
        loss_function=cfg.loss.loss_function,
        alpha_init=cfg.loss.alpha_init,
        target_entropy=target_entropy if target_entropy == "auto" else float(target_entropy),
        delay_actor=False,
        delay_qvalue=True,
        deactivate_vmap=_deactivate_vmap(cfg),
    )
    loss.make_value_estimator(gamma=cfg.loss.gamma)
    if OmegaConf.select(cfg, "loss.discount", default="step") == "time":
        # the semi-MDP discount gamma^dt: TorchRL's TD(0) raises gamma to the power of this key per transition
        loss.value_estimator.set_keys(steps_to_next_obs=("next", "dt"))
    if OmegaConf.select(cfg, "loss.fused_critics", default=False):
        fuse_critics(loss)
    return loss, ForeachSoftUpdate(loss, tau=cfg.loss.tau)


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` (targets <- (1 - tau) targets + tau online) with each parameter group moved
    by one ``torch._foreach_lerp_`` over its tensors instead of tensordict's per-tensor ``lerp_``: the same
    arithmetic, ~0.1 ms less per gradient step for Table A.1's critics on one CPU thread."""

    def _step(self, p_source: TensorDictBase, p_target: TensorDictBase) -> None:
        if not isinstance(p_source, TensorDictBase):
            return super()._step(p_source, p_target)
        keys = list(p_source.keys(True, True))
        torch._foreach_lerp_(
            [p_target.get(key).data for key in keys], [p_source.get(key).data for key in keys], 1 - self.eps
        )


class FusedLayers:
    """An MLP's layers evaluated on parameters stacked ``[Q, ...]``: ``(h [1 or Q, N, F], params) -> [Q, N, out]``.

    Each Linear is one ``baddbmm`` over the ``Q`` axis, read straight from the stacked parameters (no vmap, no
    parameter swaps); LayerNorm and the elementwise activations act as the module's own. ``prefix`` is the
    MLP's key path inside ``params``; ``hint`` ends the error for a layer it cannot read from stacked parameters.
    """

    def __init__(self, mlp: nn.Sequential, prefix: tuple[str, ...], *, what: str, hint: str):
        self.layers: list[tuple[str, tuple[str, ...], object]] = []
        self._float32_layers = input_and_output_layers(mlp)
        for index, layer in enumerate(mlp):
            path = (*prefix, str(index))
            if isinstance(layer, nn.Linear) and layer.bias is not None:
                self.layers.append(("linear", path, None))
            elif isinstance(layer, nn.LayerNorm) and layer.elementwise_affine and layer.bias is not None:
                self.layers.append(("norm", path, layer))
            elif isinstance(layer, tuple(ELEMENTWISE)):
                self.layers.append(("elementwise", path, layer))  # the same on [Q, N, F] as on [N, F]
            else:
                raise TypeError(
                    f"cannot fuse {what} layer {index}: {layer!r} (fused: Linear, LayerNorm and the "
                    f"elementwise activations of trainers.factory.ELEMENTWISE); {hint}"
                )

    def __call__(
        self, h: torch.Tensor, params: TensorDictBase, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """The layers on ``h [1 or Q, N, F]``; with ``dtype``, each hidden Linear's product in it (see
        :class:`MatmulDtypeMLP`: the input and output layers' stay float32, and LayerNorm normalizes in float32)."""
        float_dtype = h.dtype
        for index, (kind, path, layer) in enumerate(self.layers):
            if kind == "linear":
                # [Q, out, in], [Q, out]
                weight, bias = params.get((*path, "weight")), params.get((*path, "bias"))
                if index in self._float32_layers:  # float32, as MatmulDtypeMLP's input and output layers
                    h = h.to(float_dtype)
                elif dtype is not None:
                    h, weight, bias = h.to(dtype), weight.to(dtype), bias.to(dtype)
                h = torch.baddbmm(bias.unsqueeze(-2), h.expand(weight.shape[0], *h.shape[-2:]), weight.mT)
            elif kind == "norm":
                scale, shift = params.get((*path, "weight")), params.get((*path, "bias"))
                h = torch.addcmul(
                    shift.unsqueeze(-2),
                    F.layer_norm(h.to(float_dtype), layer.normalized_shape, eps=layer.eps),
                    scale.unsqueeze(-2),
                )
            else:
                h = layer(h)
        return h


class _FusedCritics:
    """All of SACLoss's Q networks in one batched forward: ``(td [*B], params [Q, ...]) -> td [Q, *B]``.

    SACLoss evaluates its ``Q`` critics through ``_vmap_qnetworkN0``: under ``torch.vmap``, or (with
    ``deactivate_vmap``) in a loop that swaps each critic's parameters into the module. For the MLP critics
    built here both cost more than the arithmetic (benchmarks/profile_update.py): swapping parameters is
    hundreds of small tensor operations per call, three calls per gradient step. The critics' layers read
    straight from the stacked parameters instead (:class:`FusedLayers`). The arithmetic is the module's own;
    SACLoss, its parameters, targets and keys stay as they are.
    """

    def __init__(self, critic: ValueOperator):
        self.in_keys, self.out_key = list(critic.in_keys), critic.out_keys[0]
        # an MatmulDtypeMLP critic's products in its dtype, as its own forward would run them
        self.matmul_dtype = getattr(critic.module, "matmul_dtype", torch.float32)
        self.min_rows = getattr(critic.module, "min_rows", 0)
        self.layers = FusedLayers(
            critic.module, ("module",), what="critic", hint="set loss.fused_critics=false"
        )
        if not isinstance(getattr(critic.module, "out_features", 1), int):
            raise TypeError(
                "cannot fuse a critic whose MLP reshapes its output; set loss.fused_critics=false"
            )

    def __call__(self, td: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        x = torch.cat([td.get(key) for key in self.in_keys], -1)  # [*B, in]
        batch = x.shape[:-1]
        h = x.reshape(1, -1, x.shape[-1])  # [1, N, in]: the first layer broadcasts the inputs over Q
        cast = self.matmul_dtype != torch.float32 and _GRADIENT_STEPS_OPEN and h.shape[1] >= self.min_rows
        h = self.layers(h, params, self.matmul_dtype if cast else None)
        out = h.to(x.dtype).reshape(h.shape[0], *batch, h.shape[-1])  # [Q, *B, 1]
        return TensorDict({self.out_key: out}, batch_size=out.shape[:-1], device=out.device)


class _SACLoss(SACLoss):
    """TorchRL's SACLoss whose critics, once :func:`fuse_critics` fused them, stay fused: SACLoss rebuilds its
    critic function whenever its vmap settings change (``set_vmap_randomness`` calls ``_make_vmap``)."""

    def _make_vmap(self):
        super()._make_vmap()
        fused = self.__dict__.get("_fused_critics")  # holds no parameters: it reads those it is given
        if fused is not None:
            self._vmap_qnetworkN0 = fused


def fuse_critics(loss: SACLoss) -> None:
    """Make ``loss`` (from :func:`make_loss`) evaluate its critics with :class:`_FusedCritics`
    (``loss.fused_critics``): same values and gradients, a 1.1x faster gradient step at Table A.1's 256 x 256
    on one CPU thread (benchmarks/README.md, profile_update.py). ``TypeError`` for a critic with layers it
    cannot read from stacked parameters, or for a loss not built by :func:`make_loss`."""
    if not isinstance(loss, _SACLoss):
        raise TypeError(
            f"fuse_critics needs the SACLoss that trainers.factory.make_loss builds, got {type(loss)}"
        )
    loss.__dict__["_fused_critics"] = _FusedCritics(loss.qvalue_network)  # refuses an unknown critic first
    loss._make_vmap()


def _deactivate_vmap(cfg: DictConfig) -> bool:
    """SACLoss's ``deactivate_vmap``: as configured, except under ``torch.compile``, which needs the vmap.

    The loop that replaces vmap (torchrl's ``pseudo_vmap``) removes TensorDict from torch's pytree registry
    and puts it back on every call; dynamo guards on that dict's version, so a compiled step recompiles on
    every call and falls back to eager at the recompile limit (8): it would run eager and report "compiled".
    """
    return bool(OmegaConf.select(cfg, "loss.deactivate_vmap", default=False)) and not compile_enabled(cfg)


def make_optimizer(cfg: DictConfig, loss: SACLoss) -> torch.optim.Optimizer:
    """One Adam over actor, critics and log-alpha, all at ``optim.lr`` (as stable-baselines3 does)."""
    lr = cfg.optim.lr
    # fused: one kernel per parameter group instead of a handful of ops per tensor (the networks are small, so
    # per-op overhead dominates an update; same arithmetic up to float rounding)
    return group_optimizers(
        torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr, fused=True),
        torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=lr, fused=True),
        torch.optim.Adam([loss.log_alpha], lr=lr, fused=True),
    )


def compiler_available(device: torch.device) -> bool:
    """Whether ``torch.compile`` can generate code for ``device``: inductor needs a C++ compiler for the CPU
    and Triton for CUDA."""
    try:
        if device.type == "cuda":
            from torch.utils._triton import has_triton

            return has_triton()
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()  # raises when none of the compilers it searches for is installed
    except Exception:  # any failure to find one means: do not compile
        return False
    return True


def compile_enabled(cfg: DictConfig) -> bool:
    """Whether the gradient step is compiled: ``compile.enabled`` true/false, or ``auto``: when the run's
    budget takes at least ``compile.min_updates`` gradient steps (compilation then pays for itself) and the
    device has what ``torch.compile`` needs (:func:`compiler_available`)."""
    enabled = cfg.compile.enabled
    if enabled == "auto":
        updates = max(cfg.collector.total_frames - cfg.collector.init_random_frames, 0) * cfg.optim.utd_ratio
        return updates >= cfg.compile.min_updates and compiler_available(resolve_device(cfg.device))
    return bool(enabled)


#: environments of at most this many rows are compiled by ``compile.env``: there a step is per-operation
#: overhead that compiling fuses away; larger batches are memory-bound and inductor's code is slower than eager
#: torch's (``bench_env.py --threads 1 --compile``, session 11, VMP: 3.16x at N = 1, 2.98x at 64, 0.88x at 1024,
#: 0.77x at 16,384; ProMP 1.93x, 3.28x, 0.77x, 0.59x). 256 lies between the measured 64 and 1024 rows; the
#: break-even itself was not measured
COMPILE_ENV_MAX_ROWS = 256


def compile_env(cfg: DictConfig, env: envs.ViaPointEnv) -> envs.ViaPointEnv:
    """The training environment ``env``, its dynamics compiled in place (:meth:`envs.ViaPointEnv.compile`)
    where the gradient step is (:func:`compile_enabled`), ``compile.env`` is on and the batch has at most
    :data:`COMPILE_ENV_MAX_ROWS` rows. (Under ``auto`` the trainer's loop runs with dynamo's
    ``suppress_errors``: a failed compilation steps eager.)"""
    small = env.batch_size.numel() <= COMPILE_ENV_MAX_ROWS
    if small and compile_enabled(cfg) and OmegaConf.select(cfg, "compile.env", default=True):
        env.compile()
    return env


def make_update(
    cfg: DictConfig,
    loss: SACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    *,
    planner_rows: int = 0,
    bc_weight: float | None = None,
) -> Callable[[TensorDictBase], torch.Tensor]:
    """One SAC gradient step: batch of transitions -> :data:`LOSS_KEYS` values ``[6]`` (detached).

    Actor, critics and entropy coefficient step together on the sum of their losses (their parameters are
    disjoint), then the target Q networks move a fraction ``loss.tau`` towards the online ones. With
    ``planner_rows`` (the last rows of every batch are planner data, see :mod:`trainers.planner_data`) and
    ``planner_data.bc_weight > 0`` (or ``bc_weight``, which replaces it) the actor loss adds that weight times the
    mean squared distance between the policy's mode and the planner's action on those rows (``loss_bc``, logged;
    0 without). ``compile.enabled`` (see :func:`compile_enabled`) wraps the step in ``torch.compile``.
    """
    if bc_weight is None:
        bc_weight = float(OmegaConf.select(cfg, "planner_data.bc_weight", default=0.0))
    bc_weight = bc_weight if planner_rows else 0.0
    # the actor's first module maps observations to the pre-tanh location; tanh(loc) is the policy's mode
    locate = loss.actor_network.module[0]

    def behaviour_cloning(batch: TensorDictBase) -> torch.Tensor:
        rows = batch[-planner_rows:]
        loc = locate(rows.select("observation").clone())["loc"]
        return (torch.tanh(loc) - rows["action"]).square().sum(-1).mean()

    def objective(batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The loss to minimize, and the LOSS_KEYS values (detached)."""
        losses = loss(batch)
        total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
        bc = behaviour_cloning(batch) if bc_weight > 0 else torch.zeros((), device=total.device)
        stats = torch.stack([*(losses[key].detach() for key in LOSS_KEYS[:-1]), bc.detach()])
        return total + bc_weight * bc, stats

    def step(objective_fn, batch: TensorDictBase) -> torch.Tensor:
        total, stats = objective_fn(batch)
        total.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        target_updater.step()
        return stats

    if not compile_enabled(cfg):

        def update(batch: TensorDictBase) -> torch.Tensor:
            with gradient_step():
                return step(objective, batch)

        return update
    # SACLoss computes its target entropy on first use and stores it: done inside the compiled step, that write
    # makes dynamo trace the loss a second time
    _ = loss.target_entropy
    # Only the objective is compiled (AOTAutograd compiles its backward with it). backward() and the optimizer
    # break dynamo's graph anyway (fused Adam is not traced), into a dozen small compiled regions whose guard
    # checks cost ~0.1 ms each per step; eager, the fused Adam step is one kernel per group.
    compiled = torch.compile(objective, mode=cfg.compile.mode)
    # read when AOTAutograd partitions forward and backward, at the first calls and any recompilation
    recompute = bool(
        OmegaConf.select(cfg, "compile.recompute", default=True)
    )  # (configs saved before it: on)
    # auto turned compilation on by itself: where it fails (a compiler's headers missing, say), train eager
    fall_back = cfg.compile.enabled == "auto"

    def compiled_update(batch: TensorDictBase) -> torch.Tensor:
        # entered outside the compiled code: dynamo then only reads the flag
        with (
            gradient_step(),
            torch._functorch.config.patch(aggressive_recomputation=recompute),
            torch._dynamo.config.patch(suppress_errors=fall_back),
        ):
            return step(compiled, batch)

    return compiled_update


def make_replay_buffer(
    cfg: DictConfig, device: torch.device | str, run_dir: str | Path | None
) -> TensorDictReplayBuffer:
    """Uniform replay of ``replay_buffer.size`` transitions, sampled in batches of ``optim.batch_size``.

    ``storage: tensor`` keeps the buffer in memory on ``device`` (allocated on the first write);
    ``storage: memmap`` keeps it in files under ``<run_dir>/replay_buffer`` (so it needs ``run_dir``) and moves
    samples to ``device``.
    """
    size, device = cfg.replay_buffer.size, torch.device(device)
    if cfg.replay_buffer.storage == "memmap":
        if run_dir is None:
            raise ValueError(
                "replay_buffer.storage=memmap keeps the buffer under <run_dir>: give make_replay_buffer a run_dir"
            )
        run_dir = Path(run_dir)
        # scratch space: a resumed run refills the buffer from its checkpoint, not from these files
        scratch = run_dir / "replay_buffer"
        shutil.rmtree(scratch, ignore_errors=True)
        storage = LazyMemmapStorage(size, scratch_dir=scratch, device="cpu")
    else:
        storage = LazyTensorStorage(size, device=device)
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=batch_split(cfg)[0])
    if cfg.replay_buffer.storage == "memmap" and device.type != "cpu":
        buffer.append_transform(lambda batch: batch.to(device, non_blocking=True))
    return buffer


def batch_split(cfg: DictConfig) -> tuple[int, int]:
    """Rows of every gradient step's batch drawn from the online replay buffer and from planner data."""
    scenes = OmegaConf.select(cfg, "planner_data.scenes", default=0)
    planner = round(cfg.planner_data.ratio * cfg.optim.batch_size) if scenes else 0
    return cfg.optim.batch_size - planner, planner


def make_collector(
    cfg: DictConfig, env: EnvBase, actor: ProbabilisticActor, device: torch.device | str
) -> Collector:
    """Steps ``env`` with the exploring actor, ``collector.frames_per_batch`` transitions per iteration.

    The first ``collector.init_random_frames`` transitions use uniform random actions (learning starts).
    Batches come out ``[num_envs, frames_per_batch / num_envs]``, time last, and each batch is the same
    tensordict refilled: consume it (account for it, copy it into the replay buffer) before the next. The policy
    is compiled (TorchRL's ``compile_policy``) where the gradient step is and ``compile.policy`` is on.
    """
    compile_policy = compile_enabled(cfg) and bool(OmegaConf.select(cfg, "compile.policy", default=True))
    device = torch.device(device)
    return Collector(
        env,
        actor,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=cfg.collector.total_frames,
        init_random_frames=cfg.collector.init_random_frames,
        policy_device=device,
        env_device=cfg.env.device,
        storing_device=device,
        # the policy reads the observation only; nothing to append to the env
        auto_register_policy_transforms=False,
        # trajectory ids cost a copy and an update of the carrier per step, and nothing here reads them (the
        # episode accounting uses the done flags)
        track_traj_ids=False,
        # every batch is consumed before the next is collected: a fresh one per iteration would cost a clone of
        # the whole carrier per env step (with the policy compiled, benchmarks/profile_loop.py's collector step
        # at Table A.1's N = 1 went 2.80 -> 1.90 ms together with compile.env, session 11). CPU only:
        # on CUDA TorchRL then runs the whole iteration, the caller's code between batches included, on a side
        # stream and synchronizes the host after every batch
        return_same_td=device.type == "cpu" and torch.device(cfg.env.device).type == "cpu",
        # a 256 x 256 actor acting on one row is mostly module overhead eager
        compile_policy=compile_policy,
    )


def make_logger(cfg: DictConfig, run_dir: str | Path, state: dict | None = None) -> Logger | None:
    """The configured TorchRL logger writing under ``run_dir``, or None for ``logger=none``.

    ``state`` is what a checkpoint recorded about the logger (:func:`logger_state`). CSV files are simply
    appended to (the trainer first drops rows past the checkpoint, see ``checkpoint.truncate_csv``). A wandb
    run is continued, online, by rewinding it to the wandb step it had reached at the checkpoint (wandb's
    ``resume_from``), which drops the rows a killed process logged after it; offline runs cannot be rewound
    and keep them (docs/training.md). Each wandb logger is its own wandb run, also when several runs train
    in one process.
    """
    backend, run_dir = cfg.logger.backend, Path(run_dir)
    if backend == "none":
        return None
    if backend == "csv":
        return CSVLogger(exp_name="logs", log_dir=str(run_dir))
    run_id = None if state is None else state.get("id")
    resume = {}
    if run_id is not None and cfg.logger.mode == "online" and "wandb_step" in state:
        # resume and resume_from are exclusive in wandb.init; TorchRL's default is resume="allow". wandb's own
        # step counts log calls (TorchRL logs the env step as a metric), so the rewind uses the one saved.
        resume = {"resume": None, "resume_from": f"{run_id}?_step={state['wandb_step']}"}
        run_id = None
    return WandbLogger(
        exp_name=run_dir.name,
        save_dir=str(run_dir),
        id=run_id,
        project=cfg.logger.project,
        entity=cfg.logger.entity,
        group=cfg.logger.group,
        mode=cfg.logger.mode,
        config=OmegaConf.to_container(cfg, resolve=True),
        log_env_packages=False,
        reinit="create_new",  # K runs in one process: K wandb runs, not K loggers sharing the first run
        **resume,
    )


def logger_state(logger: Logger | None) -> dict | None:
    """What a checkpoint keeps about ``logger`` to resume it: the wandb run's id and step (None otherwise)."""
    if isinstance(logger, WandbLogger):
        return {"id": logger.experiment.id, "wandb_step": int(logger.experiment.step)}
    return None
