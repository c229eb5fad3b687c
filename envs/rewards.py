"""The registry of reward terms: the four of eq. 3.1, and any registered with :func:`register_reward_term`.

Every term is an unweighted per-step value written next to ``"reward"`` (``("next", name)``, a reward key of
``reward_spec``); the reward is the weighted sum of all of them. Everything else derives from this registry:
the environment's specs and state, :meth:`~envs.ViaPointEnv.simulate`, the gymnasium ``info``, the trainers'
episode statistics, logged curves (``train/<name>``, ``eval/<name>``, ``test/<name>``) and test tables (a row
labelled with the term's label).

The built-in terms are computed inline by the environment (their weights are ``ViaPointConfig.k_sim`` etc.);
a registered term is a function of a :class:`MacroStep`:

>>> import torch
>>> from envs import make_env, register_reward_term, unregister_reward_term
>>> register_reward_term("r_height", lambda step: -step.position[:, 1].square(), weight=0.5, high=0.0)
>>> env = make_env("lshape", mp="promp", phase="linear", num_envs=2, seed=0)  # built after: has the term
>>> env.term_keys
('r_sim', 'r_col', 'r_goal', 'r_speed', 'r_height')
>>> unregister_reward_term("r_height")

An environment takes a snapshot of the registry when it is built: terms registered later do not change it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # the environment imports this module, not the other way round
    from envs.viapoint import ViaPointEnv

__all__ = [
    "RESERVED_KEYS",
    "REWARD_TERMS",
    "TERM_KEYS",
    "MacroStep",
    "RewardTerm",
    "register_reward_term",
    "reward_term_label",
    "unregister_reward_term",
]

#: the built-in unweighted terms of eq. 3.1, in the order the environment writes them
TERM_KEYS = ("r_sim", "r_col", "r_goal", "r_speed")

#: keys the environment writes itself (state, observation, done and reward entries) or TorchRL puts beside
#: them; a registered term must not take one, or it would overwrite it
RESERVED_KEYS = frozenset(
    {
        # outputs and TorchRL's own keys
        "observation",
        "action",
        "reward",
        "done",
        "terminated",
        "truncated",
        "next",
        "_reset",
        "episode_reward",  # RewardSum's default output
        "return",  # simulate()'s summed return, which the planner ranks by
        "steps",  # and its step count
        "success",
        "collision",
        "n_via",
        "dt",
        "path_inside",
        "path_mahalanobis",
        "path_points",
        # the state (ViaPointEnv._allocate_state)
        "position",
        "t",
        "t0",
        "z",
        "alpha",
        "obstacle_start",
        "obstacle_velocity",
        "via_z",
        "via_y",
        "segment",
        "segment_t",
    }
)


@dataclasses.dataclass(frozen=True)
class MacroStep:
    """What a registered reward term sees of one macro step, batched over ``M`` episodes.

    A read-only view: the tensors are the environment's own (no copies), so a term must not modify them in
    place. All are in the lower layer's dtype on the environment's device; ``M`` is the environment's batch in
    a TorchRL step and the number of rows still running in :meth:`~envs.ViaPointEnv.simulate`. A term may be
    called with or without autograd; the environment never asks for its gradient.

    Attributes
    ----------
    env : ViaPointEnv
        The environment (its ``config``, ``mp``, ``phase``, ``demos``, ``threshold``, ``start_mean``, ...).
    s : mapping of str to tensor
        The state before the step: :data:`envs.viapoint.SCENE_KEYS` (``position [M, 2]``, ``t``, ``t0``,
        ``z``, ``alpha``, ``n_via`` ``[M]``, ``obstacle_start``, ``obstacle_velocity`` ``[M, 2]``).
    action : tensor, shape (M, 4)
        The action, clipped to [-1, 1].
    dt, alpha, t0 : tensor, shape (M,)
        The step's duration, its phase speed and its phase offset (eqs. 3.13-3.18).
    dp : tensor, shape (M, 2)
        The via point's offset from the nominal mean at its phase (r_sim scores it).
    nominal : tensor, shape (M, 5)
        The nominal marginal at the via point's phase: mean x, mean y, covariance xx, xy, yy.
    via_z : tensor, shape (M, 2)
        Phases of the segment's start and target via points.
    via_y : tensor, shape (M, 2, 2)
        Their positions (start: the particle before the step; target: nominal mean + ``dp``).
    segment : tensor, shape (M, K, 2)
        The conditioned mean at the ``K = config.n_samples`` sample points of the step.
    times, phases : tensor, shape (M, K)
        Time and phase of each sample point.
    visited : tensor of bool, shape (M, K)
        The sample points the particle went through (up to and including the first hit).
    position : tensor, shape (M, 2)
        The particle after the step (at the first hit after a collision).
    t, z : tensor, shape (M,)
        Time and phase after the step.
    success, collision : tensor of bool, shape (M,)
        How the step ended: goal phase reached without a hit, or a hit (obstacle or arena).
    terms : mapping of str to tensor
        The built-in unweighted terms of this step, :data:`TERM_KEYS`, each ``[M]``.
    """

    env: ViaPointEnv
    s: Mapping[str, torch.Tensor]
    action: torch.Tensor
    dt: torch.Tensor
    alpha: torch.Tensor
    t0: torch.Tensor
    dp: torch.Tensor
    nominal: torch.Tensor
    via_z: torch.Tensor
    via_y: torch.Tensor
    segment: torch.Tensor
    times: torch.Tensor
    phases: torch.Tensor
    visited: torch.Tensor
    position: torch.Tensor
    t: torch.Tensor
    z: torch.Tensor
    success: torch.Tensor
    collision: torch.Tensor
    terms: Mapping[str, torch.Tensor]


@dataclasses.dataclass(frozen=True)
class RewardTerm:
    """One entry of :data:`REWARD_TERMS`.

    Attributes
    ----------
    name : str
        The key it is written under (``("next", name)``) and logged as.
    label : str
        What tables and figures call it.
    low, high : float
        Its bounds in ``reward_spec`` (infinite: unbounded on that side). r_speed's lower bound depends on the
        phase and ``alpha_range``; the environment sets it.
    fn : callable or None
        ``fn(step: MacroStep) -> tensor [M]``; None for a built-in term, which the environment computes inline.
    weight : float or None
        The default weight of a registered term (``ViaPointConfig.reward_weights`` overrides it per
        environment); None for a built-in term, weighted by the config field ``weight_field``.
    weight_field : str or None
        The :class:`~envs.ViaPointConfig` field holding a built-in term's weight (``"k_sim"``, ...).
    """

    name: str
    label: str
    low: float
    high: float
    fn: Callable[[MacroStep], torch.Tensor] | None = None
    weight: float | None = None
    weight_field: str | None = None

    @property
    def builtin(self) -> bool:
        """Whether the environment computes this term itself (the four of eq. 3.1)."""
        return self.fn is None


#: every reward term by name, in the order the environment writes them: the built-ins, then registered ones
REWARD_TERMS: dict[str, RewardTerm] = {
    "r_sim": RewardTerm("r_sim", "r_sim", -1.0, 1.0, weight_field="k_sim"),
    "r_col": RewardTerm("r_col", "r_col", -1.0, 0.0, weight_field="k_col"),
    "r_goal": RewardTerm("r_goal", "r_goal", -1.0, 1.0, weight_field="k_goal"),
    "r_speed": RewardTerm("r_speed", "r_speed", -math.inf, 0.0, weight_field="k_speed"),
}


def is_real(value) -> bool:
    """A real number (Python's or NumPy's), not a bool: True would pass as 1.0 where a length or weight belongs."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _real(value, name: str, *, finite: bool) -> float:
    if not is_real(value) or math.isnan(value):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if finite and not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def register_reward_term(
    name: str,
    fn: Callable[[MacroStep], torch.Tensor],
    *,
    weight: float = 1.0,
    low: float = -math.inf,
    high: float = math.inf,
    label: str | None = None,
) -> None:
    """Add a reward term to every environment built from now on (and so to training, tables and plots).

    Parameters
    ----------
    name : str
        A Python identifier (it becomes a TensorDict key, a hydra key and a CSV file name), neither a built-in
        term nor one of :data:`RESERVED_KEYS`. Registering a registered name again replaces that term.
    fn : callable
        ``fn(step)`` with ``step`` a :class:`MacroStep`, returns the unweighted term ``[M]`` (floating point,
        on the environment's device; cast to its dtype).
    weight : float
        Its default weight in the reward; ``ViaPointConfig.reward_weights`` (``env.overrides.reward_weights``)
        overrides it per environment.
    low, high : float
        Its bounds in ``reward_spec`` (``check_env_specs`` checks them); default unbounded.
    label : str, optional
        What tables and figures call it; default ``name``.

    Raises
    ------
    ValueError
        Naming the argument that is wrong.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"name must be a Python identifier, got {name!r}")
    if name in REWARD_TERMS and REWARD_TERMS[name].builtin:
        raise ValueError(f"name {name!r} is a built-in reward term; choose another name")
    if name in RESERVED_KEYS:
        raise ValueError(f"name {name!r} is a key the environment writes itself; choose another name")
    if not callable(fn):
        raise ValueError(f"fn must be callable (MacroStep -> tensor [M]), got {type(fn).__name__}")
    weight = _real(weight, "weight", finite=True)
    low, high = _real(low, "low", finite=False), _real(high, "high", finite=False)
    if low > high:
        raise ValueError(f"low must not exceed high, got low={low}, high={high}")
    if label is None:
        label = name
    if not isinstance(label, str) or not label:
        raise ValueError(f"label must be a non-empty string, got {label!r}")
    taken = {other.label: other.name for other in REWARD_TERMS.values() if other.name != name}
    taken.update({other: other for other in REWARD_TERMS if other != name})
    if label in taken:
        raise ValueError(f"label {label!r} already names the reward term {taken[label]!r}")
    REWARD_TERMS[name] = RewardTerm(name, label, low, high, fn=fn, weight=weight)


def unregister_reward_term(name: str) -> None:
    """Undo :func:`register_reward_term` (tests, notebooks); environments built before keep the term.

    Raises
    ------
    ValueError
        For a built-in term.
    """
    term = REWARD_TERMS.get(name)
    if term is not None and term.builtin:
        raise ValueError(f"name {name!r} is a built-in reward term and cannot be unregistered")
    REWARD_TERMS.pop(name, None)


def reward_term_label(name: str) -> str:
    """The label of a reward term (its name when not registered)."""
    term = REWARD_TERMS.get(name)
    return name if term is None else term.label


def check_reward_weights(
    weights: Mapping[str, float] | tuple[tuple[str, float], ...], field: str = "reward_weights"
) -> tuple[tuple[str, float], ...]:
    """Validated per-environment weights of registered terms as sorted ``(name, weight)`` pairs (hashable).

    Raises ``ValueError`` naming ``field`` for a name that is not a registered term (a built-in's weight is
    its ``k_*`` field) and for a weight that is not a finite number.
    """
    if isinstance(weights, Mapping):
        pairs = list(weights.items())
    else:
        try:
            pairs = [(key, value) for key, value in weights]
        except (TypeError, ValueError):
            raise ValueError(f"{field} must map reward term names to weights, got {weights!r}") from None
    registered = sorted(name for name, term in REWARD_TERMS.items() if not term.builtin)
    checked = {}
    for key, value in pairs:
        term = REWARD_TERMS.get(key)
        if term is not None and term.builtin:
            raise ValueError(f"{field}: {key!r} is a built-in term, weighted by {term.weight_field}")
        if term is None:
            raise ValueError(f"{field}: unknown reward term {key!r}; registered terms: {registered}")
        if not is_real(value) or not math.isfinite(value):
            raise ValueError(f"{field}: the weight of {key!r} must be a finite number, got {value!r}")
        checked[key] = float(value)
    return tuple(sorted(checked.items()))
