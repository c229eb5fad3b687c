"""The upper level of HVMP as a batched TorchRL environment: a semi-MDP whose actions are via points.

Everything happens in canonical space, the demonstrations standardized to zero mean and unit variance
(thesis section 3.1). A particle starts near the demonstrations' mean start; an elliptic obstacle spawns inside
a box over the middle of the demonstrations and drifts with a constant velocity; the arena is the
demonstrations' bounding box plus a margin (Figure 4.2). Each action is one *macro step*: the next via point's
shift from the nominal mean, the time until it is reached and the phase speed on the way. The lower layer, a
ProMP or VMP learned from the demonstrations, is conditioned on the particle's position and the via point, and
the particle follows the conditioned mean through ``n_samples`` points of the segment, each checked for
collisions against the arena and against the obstacle at that instant.

The lower layer (any :class:`hvmp.LowerLayer`: :class:`hvmp.ProMP`, :class:`hvmp.VMP` or your own) and the
phase (:mod:`hvmp.phase`) are injected: every MP x phase combination of the thesis is this one class with
different parts. :func:`make_env` builds them by name (:func:`register_lower_layer` adds names).
docs/environment.md describes the task, the reward and the calibration of the defaults.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

import hvmp
from envs import rewards
from envs.rewards import TERM_KEYS, MacroStep, is_real
from hvmp.data import Demonstrations
from hvmp.phase import Phase

__all__ = [
    "LOWER_LAYERS",
    "OBSERVATION_LAYOUT",
    "PATH_KEYS",
    "SCENE_KEYS",
    "TERM_KEYS",
    "ViaPointConfig",
    "ViaPointEnv",
    "lower_layer_label",
    "make_env",
    "register_lower_layer",
]

#: what each column of ``"observation"`` holds (positions in canonical units, times in demo durations)
OBSERVATION_LAYOUT = (
    "robot_x",
    "robot_y",
    "t",  # time since the episode started
    "z",  # phase, 0 = start, 1 = goal
    "t0",  # phase offset: z = psi(alpha (t - t0)), eqs. 3.13-3.18
    "alpha_ratio",  # current phase speed / alpha_standard (1 for the linear phase)
    "obstacle_x",  # obstacle centre at time t
    "obstacle_y",
    "obstacle_vx",  # its constant velocity
    "obstacle_vy",
)

#: state that describes the last macro step; meaningless before an episode's first step (n_via == 0)
LAST_SEGMENT_KEYS = ("via_z", "via_y", "segment", "segment_t")

#: phases at which the nominal mean and covariance are tabulated (spacing 2.5e-4)
NOMINAL_TABLE_SIZE = 4001

#: the executed path's similarity to the demonstrations, per macro step (see ``ViaPointEnv._path_similarity``)
PATH_KEYS = ("path_inside", "path_mahalanobis", "path_points")

#: the state that decides an episode's future (the rest of the state only describes the last segment)
SCENE_KEYS = ("position", "t", "t0", "z", "alpha", "obstacle_start", "obstacle_velocity", "n_via")


def _pair(value, name: str) -> tuple[float, float]:
    # a string is a sequence too: "12" would become (1.0, 2.0)
    if isinstance(value, (str, bytes)) or not all(is_real(v) for v in _iterable(value)):
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return lo, hi


def _is_integer(value) -> bool:
    """An integer (Python's, NumPy's or a 0-d integer tensor), not a bool."""
    if isinstance(value, torch.Tensor):
        return value.dim() == 0 and not value.is_floating_point() and value.dtype != torch.bool
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _seeds(seed) -> list[int | None]:
    """``seed`` (None, an integer or a sequence of integers) as a list; ValueError naming it otherwise (a
    string would be a sequence of its characters, a float silently truncated)."""
    if seed is None or _is_integer(seed):
        values = [seed]
    else:
        values = (
            [] if isinstance(seed, (str, bytes)) else _iterable(seed)
        )  # listed once: an iterator is consumed
        if not values or not all(_is_integer(value) for value in values):
            raise ValueError(f"seed must be an integer or a sequence of integers, got {seed!r}")
    # torch.Generator.manual_seed's range (its own error names no argument)
    if any(value is not None and not -(2**63) <= int(value) < 2**64 for value in values):
        raise ValueError(f"seed must lie in [-2**63, 2**64), got {seed!r}")
    return [None if value is None else int(value) for value in values]


def _iterable(value):
    try:
        return list(value)
    except TypeError:
        return [None]  # not a sequence: refused by the caller


@dataclasses.dataclass(frozen=True)
class ViaPointConfig:
    """Geometry, action mapping and reward of the via-point task; every length is in canonical units (the
    demonstrations' standard deviation), every time in demonstration durations.

    The defaults are calibrated so that following the nominal motion (the zero action) collides in most
    episodes (docs/environment.md reports the rates). Invalid values raise ``ValueError`` naming the field.
    """

    # -- start and arena ---------------------------------------------------------------------------
    #: the particle starts uniformly inside a disc of this radius around the demonstrations' mean start
    start_radius: float = 0.1
    #: the arena is the demonstrations' bounding box grown by this margin; leaving it is a collision
    arena_margin: float = 0.5

    # -- obstacle ------------------------------------------------------------------------------------
    #: semi-axes (x, y) of the axis-aligned elliptic obstacle
    obstacle_radii: tuple[float, float] = (0.5, 0.4)
    #: the spawn box is the bounding box of the mean demonstration between these phases ...
    obstacle_box_phases: tuple[float, float] = (0.45, 0.55)
    #: ... grown by this margin
    obstacle_box_margin: float = 0.2
    #: the obstacle moves in a uniformly random direction with a speed uniform in [0, obstacle_speed_max]
    obstacle_speed_max: float = 0.3

    # -- action mapping: a in [-1, 1]^4 -> (dp_x, dp_y, dt, alpha) ---------------------------------
    #: via point = nominal mean at its phase + offset, the offset mapped from a[0:2] in ``dp_units``:
    #: "canonical": dp_scale * a[0:2] (canonical units: the same box at every phase);
    #: "covariance": dp_scale * L a[0:2] + dp_floor * a[0:2], L the Cholesky factor of the nominal covariance at
    #: the via phase (so "inside the demonstrations" is the same share of the action box at every phase; the
    #: floor keeps far via points reachable where the demonstrations barely vary)
    dp_units: str = "canonical"
    dp_scale: float = 1.0
    #: see ``dp_units`` (covariance units only)
    dp_floor: float = 0.0
    #: dt = dt_min + (a[2] + 1) / 2 * (dt_max - dt_min); the zero action takes the mid duration
    dt_min: float = 0.05
    dt_max: float = 1.0
    #: alpha = alpha_standard * m with m log-linear in a[3]: lo at -1, 1 at 0, hi at +1 (lo <= 1 <= hi)
    alpha_range: tuple[float, float] = (0.5, 2.0)

    # -- execution and episode end -----------------------------------------------------------------
    #: points of each segment the particle visits and that are checked for collisions
    n_samples: int = 16
    #: phase at which the motion counts as finished (success, if nothing was hit)
    goal_phase: float = 0.99
    #: episodes still running at this time are truncated
    t_max: float = 3.0

    # -- reward r = k_sim r_sim + k_col r_col + k_goal r_goal + k_speed r_speed (eq. 3.1) ------------
    k_sim: float = 1.0
    k_col: float = 10.0
    k_goal: float = 1.0
    k_speed: float = 0.1
    #: weights of registered reward terms (:func:`envs.register_reward_term`; each adds w r to the reward)
    #: by name, replacing their registration defaults; given as a mapping
    #: (``env.overrides.reward_weights={r_height: 0.5}``), stored as sorted ``(name, weight)`` pairs so the
    #: config stays hashable (``dict(config.reward_weights)`` reads it)
    reward_weights: Mapping[str, float] | tuple[tuple[str, float], ...] = ()
    #: a via point is inside the demonstrations when its squared Mahalanobis distance is at most the
    #: chi-square quantile of this confidence (eq. 3.2; 0.95: 5.99 for two dof)
    confidence: float = 0.95
    #: length scale of the outside similarity: r_sim = exp(-e^2 / (2 l^2)) - 1 for a Euclidean distance e
    sim_length_scale: float = 0.5

    # -- input checks --------------------------------------------------------------------------------
    #: reject NaN/inf actions, and non-finite values of registered reward terms (one host-device sync per step
    #: on a GPU each; the terms' only where some are registered); shape checks always run
    check_actions: bool = True

    def __post_init__(self):
        def positive(name):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")

        def non_negative(name):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be non-negative and finite, got {value!r}")

        def finite(name):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")

        if self.dp_units not in ("canonical", "covariance"):
            raise ValueError(f"dp_units must be 'canonical' or 'covariance', got {self.dp_units!r}")
        for name in (
            "start_radius",
            "arena_margin",
            "obstacle_box_margin",
            "obstacle_speed_max",
            "dp_scale",
            "dp_floor",
        ):
            non_negative(name)
        for name in ("dt_min", "dt_max", "t_max", "sim_length_scale"):
            positive(name)
        for name in ("k_sim", "k_col", "k_goal", "k_speed"):
            finite(name)
        object.__setattr__(self, "reward_weights", rewards.check_reward_weights(self.reward_weights))
        # hydra hands over lists; store tuples so the config stays hashable and immutable
        radii = _pair(self.obstacle_radii, "obstacle_radii")
        if min(radii) <= 0:
            raise ValueError(f"obstacle_radii must be positive, got {self.obstacle_radii!r}")
        object.__setattr__(self, "obstacle_radii", radii)
        phases = _pair(self.obstacle_box_phases, "obstacle_box_phases")
        if not 0.0 <= phases[0] <= phases[1] <= 1.0:
            raise ValueError(f"obstacle_box_phases must satisfy 0 <= lo <= hi <= 1, got {phases!r}")
        object.__setattr__(self, "obstacle_box_phases", phases)
        alpha = _pair(self.alpha_range, "alpha_range")
        if not 0.0 < alpha[0] <= 1.0 <= alpha[1]:
            raise ValueError(
                "alpha_range holds multiples of alpha_standard and must contain it: 0 < lo <= 1 <= hi, "
                f"got {alpha!r}"
            )
        object.__setattr__(self, "alpha_range", alpha)
        if self.dt_min > self.dt_max:
            raise ValueError(f"dt_min must not exceed dt_max, got dt_min={self.dt_min}, dt_max={self.dt_max}")
        if not (_is_integer(self.n_samples) and self.n_samples >= 1):
            raise ValueError(f"n_samples must be a positive integer, got {self.n_samples!r}")
        object.__setattr__(self, "n_samples", int(self.n_samples))  # a NumPy integer as the others are
        if not (is_real(self.goal_phase) and 0.0 < self.goal_phase <= 1.0):
            raise ValueError(f"goal_phase must lie in (0, 1], got {self.goal_phase!r}")
        if not (is_real(self.confidence) and 0.0 < self.confidence < 1.0):
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence!r}")
        if not isinstance(self.check_actions, bool):
            raise ValueError(f"check_actions must be a bool, got {self.check_actions!r}")

    @classmethod
    def from_overrides(cls, **overrides) -> ViaPointConfig:
        """A config with some fields changed; an unknown field raises ``ValueError`` naming it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown ViaPointConfig field(s) {unknown}; valid fields: {sorted(known)}")
        return cls(**overrides)


class ViaPointEnv(EnvBase):
    """The via-point semi-MDP over a batch of ``N`` independent episodes.

    Parameters
    ----------
    mp : hvmp.LowerLayer
        The nominal lower layer (hvmp.ProMP, hvmp.VMP or any object with the protocol), learned from ``demos``; the environment conditions it on two via points
        (the particle and the next via point) every step. Its dtype is the dtype of the dynamics.
    phase : hvmp.phase.Phase or str
        Time-to-phase map; ``"linear"`` fixes the speed (z = t) and ignores the action's alpha.
    demos : hvmp.data.Demonstrations
        Two-dimensional demonstrations in the space of ``mp`` (usually ``load_dataset(...).standardize()``);
        they define the start, the arena and the obstacle's spawn box.
    config : ViaPointConfig, optional
    batch_size : int or sequence of one int
        Number of parallel episodes ``N``.
    device : torch.device or str, optional
        Where the dynamics run; default: the device of ``mp``.
    seed : int or sequence of int, optional
        Seed of the environment's generator (start, obstacle); None draws one. See also :meth:`set_seed`. A
        sequence of ``k`` seeds splits the ``N`` rows into ``k`` equal blocks, each with a generator of its own:
        block ``i`` then draws the episodes an environment of ``N / k`` rows seeded ``seed[i]`` would, given the
        same actions (several training runs stepped as one environment keep their own scenes).

    Notes
    -----
    TensorDict keys, all with batch dims ``[N]`` (under ``"next"`` after a step):

    ``"observation"`` float32 ``[N, 10]``, columns :data:`OBSERVATION_LAYOUT`; ``"action"`` float32 ``[N, 4]``
    in [-1, 1], mapped as documented in :class:`ViaPointConfig`; reward keys (``reward_spec``, a Composite, so
    TorchRL's ``RewardSum`` sums any of them): ``"reward"`` float32 ``[N, 1]`` and the unweighted terms below;
    ``"done"``/``"terminated"``/``"truncated"`` bool ``[N, 1]``; the unweighted reward terms ``"r_sim"`` in
    [-1, 1], ``"r_col"`` in {-1, 0}, ``"r_goal"`` in [-1, 1], ``"r_speed"`` in [-max |alpha - alpha_s|, 0],
    float32 ``[N, 1]``, then every term registered (:func:`envs.register_reward_term`) when the environment
    was built, float32 ``[N, 1]`` within its registered bounds (:attr:`term_keys` lists them all, in order,
    :attr:`reward_weights` their weights); ``"success"``/``"collision"`` bool ``[N, 1]``; ``"n_via"`` int64
    ``[N, 1]``, macro steps in the current episode so far; ``"dt"`` float32 ``[N, 1]``, the duration of the step just taken (0 after
    a reset), for a semi-MDP discount gamma^dt (docs/environment.md gives the recipe).

    Termination: a collision (failure) or the phase reaching ``goal_phase`` without one (success); truncation:
    time reaching ``t_max``. Stepping an episode that is done continues it from its final state; collectors
    reset it instead (partial resets through ``"_reset"`` leave the other episodes untouched).

    Examples
    --------
    >>> from envs import make_env
    >>> env = make_env("angle", mp="vmp", phase="relu", num_envs=64, seed=0)
    >>> rollout = env.rollout(10, break_when_any_done=False)
    >>> rollout["next", "r_sim"].shape
    torch.Size([64, 10, 1])
    """

    def __init__(
        self,
        mp: hvmp.LowerLayer,
        phase: Phase | str,
        demos: Demonstrations,
        config: ViaPointConfig | None = None,
        batch_size: int | Sequence[int] = 1,
        device: torch.device | str | None = None,
        seed: int | Sequence[int] | None = None,
    ):
        if not isinstance(mp, hvmp.LowerLayer):
            missing = [name for name in _LOWER_LAYER_MEMBERS if not hasattr(mp, name)]
            raise TypeError(
                f"mp must be a lower layer (hvmp.LowerLayer: ProMP, VMP or your own), got {type(mp).__name__} "
                f"without {missing}"
            )
        if mp.batch_shape != torch.Size():
            raise ValueError(
                f"mp must be a nominal (unbatched) primitive, got batch_shape {tuple(mp.batch_shape)}"
            )
        if mp.n_dof != 2:
            raise ValueError(f"the via-point task is planar: mp must have 2 dof, got {mp.n_dof}")
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be an hvmp.data.Demonstrations, got {type(demos).__name__}")
        if demos.n_dof != 2:
            raise ValueError(f"the via-point task is planar: demos must have 2 dof, got {demos.n_dof}")
        config = ViaPointConfig() if config is None else config
        if not isinstance(config, ViaPointConfig):
            raise TypeError(f"config must be a ViaPointConfig, got {type(config).__name__}")
        if isinstance(batch_size, bool) or not (_is_integer(batch_size) or isinstance(batch_size, Sequence)):
            raise ValueError(f"batch_size must be [N] with N >= 1, got {batch_size!r}")
        if _is_integer(batch_size):  # NumPy integers too
            batch_size = (int(batch_size),)
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [N] with N >= 1, got {list(batch_size)}")
        seeds = _seeds(seed)
        if not seeds or batch_size[0] % len(seeds):
            raise ValueError(f"seed: {len(seeds)} seeds cannot split {batch_size[0]} rows into equal blocks")
        device = mp.device if device is None else torch.device(device)
        super().__init__(device=device, batch_size=batch_size)

        self.mp = mp.to(device=self.device)
        self.phase = hvmp.make_phase(phase)
        self.demos = demos
        self.config = config
        self._take_reward_terms()
        self._build_constants()
        self._build_specs()
        self._rngs = [torch.Generator(device=self.device) for _ in seeds]
        for block, block_seed in enumerate(seeds):
            self._seed_block(block, block_seed)
        self._dynamics = ViaPointEnv._transition  # eager until compile(); called with the environment
        # zeros until the first reset(), which draws the first episodes: a seed fixes them wherever it is set;
        # stepping before it (TorchRL's rand_step on a fresh environment) is refused, not run from zeros
        self._allocate_state()
        self._started = False

    # -- construction --------------------------------------------------------------------------------
    def _take_reward_terms(self) -> None:
        """Snapshot the registry of reward terms: one registered later does not change this environment."""
        terms = dict(rewards.REWARD_TERMS)
        # the config was validated against the registry when it was made; a term may have gone since
        weights = dict(self.config.reward_weights)
        gone = sorted(set(weights) - set(terms))
        if gone:
            raise ValueError(f"reward_weights: reward term(s) {gone} are no longer registered")
        #: the unweighted reward terms this environment writes, in order: :data:`TERM_KEYS`, then the
        #: terms registered when it was built (:func:`envs.register_reward_term`)
        self.term_keys = tuple(terms)
        self._reward_terms = terms
        self._weights = {
            name: getattr(self.config, term.weight_field) if term.builtin else weights.get(name, term.weight)
            for name, term in terms.items()
        }
        # the registered terms, computed after the built-ins (which stay inline): (name, fn, weight)
        self._extra_terms = tuple(
            (name, term.fn, self._weights[name]) for name, term in terms.items() if not term.builtin
        )

    @property
    def reward_weights(self) -> dict[str, float]:
        """Every term's weight in the reward by name, in :attr:`term_keys` order (built-ins: ``config.k_*``)."""
        return dict(self._weights)

    def _build_constants(self) -> None:
        cfg, dtype, dev = self.config, self.mp.dtype, self.device
        pos = self.demos.positions.to(device=dev, dtype=dtype)  # [n_demos, n_steps, 2]
        flat = pos.reshape(-1, 2)
        #: arena box [2] (low, high corners); leaving it counts as a collision
        self.arena_low = flat.amin(0) - cfg.arena_margin
        self.arena_high = flat.amax(0) + cfg.arena_margin
        self._arena_centre = (0.5 * (self.arena_low + self.arena_high)).tolist()
        self._arena_half = (0.5 * (self.arena_high - self.arena_low)).tolist()
        lo, hi = cfg.obstacle_box_phases
        grid = torch.linspace(0.0, 1.0, pos.shape[1], dtype=dtype, device=dev)
        # around the mean demonstration, not all of them: the obstacle should block the nominal motion
        mean_path = pos.mean(0)  # [n_steps, 2]
        middle = mean_path[(grid >= lo) & (grid <= hi)]
        if middle.shape[0] == 0:  # a phase window narrower than the demonstrations' sampling
            middle = mean_path[(grid - 0.5 * (lo + hi)).abs().argmin()][None]
        #: spawn box [2] of the obstacle's centre
        self.obstacle_box_low = middle.amin(0) - cfg.obstacle_box_margin
        self.obstacle_box_high = middle.amax(0) + cfg.obstacle_box_margin
        self.obstacle_radii = torch.tensor(cfg.obstacle_radii, dtype=dtype, device=dev)
        self.start_mean = pos[:, 0].mean(0)
        #: squared-Mahalanobis threshold T of eq. 3.2
        self.threshold = hvmp.chi2_quantile(cfg.confidence, 2)
        # The nominal marginal (mean, covariance) is needed at one arbitrary phase per step: tabulate it and
        # interpolate linearly (error ~1e-6 in canonical units) instead of decoding the basis every step.
        # Columns: mean x, mean y, cov xx, cov xy, cov yy; a convex mix of covariances stays positive definite.
        table_z = torch.linspace(0.0, 1.0, NOMINAL_TABLE_SIZE, dtype=dtype, device=dev)
        with hvmp.validation(False):
            mean, cov = self.mp.mean(table_z), self.mp.cov(table_z)
        self._nominal_table = torch.cat([mean, cov[:, 0], cov[:, 1, 1:]], -1)  # [G, 5]
        # each interval's start and slope side by side: one row gather per lookup instead of two (3.6x faster
        # lookups at the tens of thousands of phases a step of path metrics asks for)
        self._nominal_packed = torch.cat(
            [self._nominal_table[:-1], self._nominal_table[1:] - self._nominal_table[:-1]], -1
        )  # [G - 1, 10]
        k = cfg.n_samples
        #: fractions k / K, k = 1..K, of a segment's duration at which the particle is sampled
        self._fractions = torch.arange(1, k + 1, dtype=dtype, device=dev) / k
        self._sample_index = torch.arange(k, device=dev)
        alpha_s = self.phase.alpha_standard
        self._log_alpha_range = (math.log(cfg.alpha_range[0]), math.log(cfg.alpha_range[1]))
        self._speed_bound = alpha_s * max(1.0 - cfg.alpha_range[0], cfg.alpha_range[1] - 1.0)

    def _build_specs(self) -> None:
        n, dev, cfg = self.batch_size[0], self.device, self.config

        def scalar(low, high, dtype=torch.float32):
            return Bounded(low=low, high=high, shape=(n, 1), dtype=dtype, device=dev)

        def flag():
            return Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)

        speed_low = -self._speed_bound if self.phase.uses_alpha else 0.0
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, len(OBSERVATION_LAYOUT)), dtype=torch.float32, device=dev),
            success=flag(),
            collision=flag(),
            n_via=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            dt=scalar(0.0, cfg.dt_max),
            path_inside=scalar(0.0, 1.0),
            path_mahalanobis=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            path_points=scalar(0.0, float(cfg.n_samples)),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, 4), dtype=torch.float32, device=dev)
        # the reward and its unweighted terms: reward keys, so TorchRL's RewardSum and friends accept the terms
        terms = {
            # a half-bounded term keeps its one bound in a Bounded spec (TorchRL has no half-bounded one), whose
            # rand() samples NaN: the bound is what RewardSum and readers of the spec use, rand() nothing here
            name: Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
            if math.isinf(term.low) and math.isinf(term.high)
            else scalar(term.low, term.high)
            for name, term in self._reward_terms.items()
            if not term.builtin
        }
        self.reward_spec = Composite(
            reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            r_sim=scalar(-1.0, 1.0),
            r_col=scalar(-1.0, 0.0),
            r_goal=scalar(-1.0, 1.0),
            r_speed=scalar(speed_low, 0.0),
            **terms,
            shape=(n,),
            device=dev,
        )
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,), device=dev)

    def _allocate_state(self) -> None:
        n, k = self.batch_size[0], self.config.n_samples
        dtype, dev = self.mp.dtype, self.device

        def zeros(*shape, dtype=dtype):
            return torch.zeros(n, *shape, dtype=dtype, device=dev)

        # Everything a step reads or a renderer redraws, one row per episode.
        self._s = {
            "position": zeros(2),
            "t": zeros(),
            "t0": zeros(),
            "z": zeros(),
            "alpha": zeros(),
            "obstacle_start": zeros(2),  # obstacle centre at t = 0
            "obstacle_velocity": zeros(2),
            "n_via": zeros(dtype=torch.int64),
            "via_z": zeros(2),  # the last segment's via points: (start, target)
            "via_y": zeros(2, 2),
            "segment": zeros(k, 2),  # the last segment's sample points (visited up to the first hit)
            "segment_t": zeros(k),
            "dt": zeros(),
            **{key: zeros() for key in (*self.term_keys, *PATH_KEYS)},
            "reward": zeros(),
            "success": zeros(dtype=torch.bool),
            "collision": zeros(dtype=torch.bool),
            "terminated": zeros(dtype=torch.bool),
            "truncated": zeros(dtype=torch.bool),
        }

    # -- dynamics (shared with the gymnasium view) ---------------------------------------------------
    def _reset_state(self, mask: torch.Tensor | None) -> None:
        """Start new episodes where ``mask [N]`` is True (everywhere if None); other rows stay as they are."""
        s, cfg, n = self._s, self.config, self.batch_size[0]
        dtype, dev, rngs = self.mp.dtype, self.device, self._rngs
        rows = n // len(rngs)
        # nothing to start: no draw either, so that one generator advances as each block's does below (a host
        # read, only on partial resets, which TorchRL makes only once it has read that some episode ended)
        if mask is not None and len(rngs) == 1 and not bool(mask.any()):
            return
        # A block's generator advances only when one of its rows starts an episode, as the generator of an
        # environment of its own would (one host read per reset, and only with several blocks).
        drawing = (
            [True] * len(rngs) if mask is None or len(rngs) == 1 else mask.reshape(-1, rows).any(-1).tolist()
        )

        def uniform(*shape):
            if len(rngs) == 1:
                return torch.rand(n, *shape, dtype=dtype, device=dev, generator=rngs[0])
            return torch.cat(
                [
                    torch.rand(rows, *shape, dtype=dtype, device=dev, generator=rng)
                    if draws
                    else torch.zeros(rows, *shape, dtype=dtype, device=dev)  # masked out below
                    for rng, draws in zip(rngs, drawing)
                ]
            )

        # Draw for every row, keep the masked ones: no host sync, and the stream does not depend on the mask.
        angle, radius = 2.0 * math.pi * uniform(), cfg.start_radius * uniform().sqrt()  # uniform in a disc
        start = self.start_mean + radius[:, None] * torch.stack([angle.cos(), angle.sin()], -1)
        box_low, box_high = self.obstacle_box_low, self.obstacle_box_high
        obstacle = box_low + (box_high - box_low) * uniform(2)
        heading, speed = 2.0 * math.pi * uniform(), cfg.obstacle_speed_max * uniform()
        velocity = speed[:, None] * torch.stack([heading.cos(), heading.sin()], -1)
        fresh = {
            "position": start,
            "obstacle_start": obstacle,
            "obstacle_velocity": velocity,
            "alpha": torch.full((n,), self.phase.alpha_standard, dtype=dtype, device=dev),
        }
        # State tensors are replaced, never written in place: tensordicts returned earlier may alias them.
        for key, value in s.items():
            if key in LAST_SEGMENT_KEYS:
                continue  # rewritten by the episode's first step; the largest tensors, so not touched here
            new = fresh.get(key)
            if new is None:
                new = torch.zeros_like(value)
            if mask is None:
                s[key] = new.expand_as(value).clone()
            else:
                s[key] = torch.where(mask.reshape(n, *([1] * (value.dim() - 1))), new, value)

    def _action_to_controls(self, action: torch.Tensor):
        """Map ``action [N, 4]`` in [-1, 1] to the duration dt [N] and speed alpha [N] (the via shift needs the
        via phase: :meth:`_via_offset`)."""
        cfg = self.config
        dt = (cfg.dt_min + 0.5 * (action[:, 2] + 1.0) * (cfg.dt_max - cfg.dt_min)).clamp(
            cfg.dt_min, cfg.dt_max
        )
        alpha_s = self.phase.alpha_standard
        if self.phase.uses_alpha:
            u = action[:, 3]
            # log-linear on each side of 0, so the zero action is the standard speed even for lo * hi != 1
            log_lo, log_hi = self._log_alpha_range
            alpha = alpha_s * torch.exp(u.clamp_min(0.0) * log_hi - u.clamp_max(0.0) * log_lo)
        else:
            alpha = torch.full_like(dt, alpha_s)
        return dt, alpha

    def _via_offset(self, a: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        """The via point's offset ``[M, 2]`` from the nominal mean for ``a = action[:, :2]``, given the nominal
        covariance entries ``cov [M, 3]`` (xx, xy, yy) at the via phase (see ``ViaPointConfig.dp_units``)."""
        cfg = self.config
        if cfg.dp_units == "canonical":
            return cfg.dp_scale * a
        xx, xy, yy = cov.unbind(-1)
        l11 = xx.sqrt()
        l21 = xy / l11
        l22 = (yy - l21 * l21).clamp_min(0.0).sqrt()
        ax, ay = a.unbind(-1)
        scaled = torch.stack([l11 * ax, l21 * ax + l22 * ay], -1)
        return cfg.dp_scale * scaled + cfg.dp_floor * a

    def _nominal(self, z: torch.Tensor) -> torch.Tensor:
        """The nominal marginal at phases ``z [N]``: ``[N, 5]``, columns mean x, mean y, cov xx, xy, yy."""
        x = z * (NOMINAL_TABLE_SIZE - 1)
        i = x.detach().floor().clamp(0, NOMINAL_TABLE_SIZE - 2).long()
        w = (x - i)[:, None]
        row = self._nominal_packed.index_select(0, i)  # [N, 10]: the interval's start, then its slope
        return torch.addcmul(row[:, :5], w, row[:, 5:])

    def _similarity(self, diff: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        """r_sim of eq. 3.2 for offsets ``diff [N, 2]`` from a nominal mean with covariance entries ``cov [N, 3]``
        (xx, xy, yy).

        Inside (d^2 <= T): ``exp(-d^2 / 2)`` in (0, 1], the Gaussian kernel of the Mahalanobis form (eqs. 3.3,
        3.5); outside: ``exp(-e^2 / (2 l^2)) - 1`` in (-1, 0), the Euclidean form (eqs. 3.4, 3.6).
        """
        a, b, c = cov.unbind(-1)
        x, y = diff.unbind(-1)
        # closed-form 2 x 2 inverse: cheaper than a batched Cholesky, and no host sync for its failure check
        d2 = ((c * x * x - 2.0 * b * x * y + a * y * y) / (a * c - b * b)).clamp_min(0.0)
        e2 = x * x + y * y
        inside = d2 <= self.threshold
        outside = torch.expm1(-0.5 * e2 / self.config.sim_length_scale**2)
        return torch.where(inside, torch.exp(-0.5 * d2), outside)

    def _advance(self, action: torch.Tensor) -> None:
        """One macro step for every episode, from an already validated ``action [N, 4]`` in the MP's dtype."""
        out = self._dynamics(self, self._s, action, path_metrics=True)
        self._check_terms(out, len(action))  # before the state moves on: a refused step changes nothing
        self._s = out

    def _check_terms(self, out: dict, m: int) -> None:
        """ValueError naming the registered reward terms that returned NaN or inf (they would enter the reward
        unnoticed); the built-in terms are finite by construction."""
        if not (self._extra_terms and self.config.check_actions):
            return
        names = [name for name, _, _ in self._extra_terms]
        finite = torch.stack([torch.isfinite(out[name]).all() for name in names]).tolist()  # one host read
        bad = [name for name, ok in zip(names, finite) if not ok]
        if bad:
            raise ValueError(f"reward term(s) {bad} returned NaN or inf for some of the {m} rows")

    def compile(self, **options) -> ViaPointEnv:
        """Compile the dynamics of this environment's own steps with ``torch.compile(**options)``, in place.

        A macro step is about a thousand small tensor operations (condition the lower layer on two via points,
        decode the segment, test it for collisions, score it), so at small ``N`` it is bound by per-operation
        overhead; compiled, they fuse into a few kernels: ``benchmarks/bench_env.py --threads 1 --compile`` on
        the 2-core CI machine measured VMP 3.16x as many macro steps per second at ``N = 1`` and 2.98x at 64,
        but 0.88x at 1024 and 0.77x at 16,384, where a step is memory-bound and inductor's CPU code is slower
        than eager torch's (ProMP: 1.93x, 3.28x, 0.77x, 0.59x). Compile small batches only (the trainer's
        ``compile.env`` does, up to 256 rows). The lower layer compiles without graph breaks (hvmp's
        primitives take branch-free paths under ``torch.compile``). Compiling takes seconds at the first step,
        and again for another device; :meth:`simulate` stays eager, and so does the scene drawing at resets.
        Needs what ``torch.compile`` needs (a C++ compiler on the CPU, Triton on CUDA). ``options`` default to
        ``dynamic=False`` (the batch size is fixed). To step eager where compiling fails instead of raising,
        step under ``torch._dynamo.config.patch(suppress_errors=True)``, as the trainer's ``auto`` does.
        Returns ``self``.
        """
        options.setdefault("dynamic", False)
        # the function, not the bound method: a copy of the environment then steps itself, not this one
        self._dynamics = torch.compile(ViaPointEnv._transition, **options)
        return self

    def _transition(self, s: dict, action: torch.Tensor, *, path_metrics: bool) -> dict:
        """The dynamics: state dict ``s`` (any batch ``[M]``) and ``action [M, 4]`` -> the next state dict.

        Pure (``s`` is not modified) so that :meth:`simulate` can run it on states that are not the
        environment's own. ``path_metrics`` adds the executed path's similarity to the demonstrations
        (``path_inside``, ``path_mahalanobis``, ``path_points``), which the reward does not need.
        """
        cfg, phase, mp = self.config, self.phase, self.mp
        n, k = action.shape[0], cfg.n_samples
        action = action.clamp(-1.0, 1.0)
        dt, alpha = self._action_to_controls(action)
        t, z, position = s["t"], s["z"], s["position"]
        times = t[:, None] + dt[:, None] * self._fractions  # [M, K]
        with hvmp.validation(False):
            # New speed from now on, same phase now (eqs. 3.14, 3.16, 3.18): the trajectory stays continuous.
            t0 = phase.offset(z, t, alpha)
            phases = phase.phase(times, t0[:, None], alpha[:, None])  # [M, K]
            z_next = phases[:, -1]  # [M]
            nominal = self._nominal(z_next)  # [M, 5]
            dp = self._via_offset(action[:, :2], nominal[:, 2:])  # [M, 2]
            y_next = nominal[:, :2] + dp  # [M, 2]
            via_z = torch.stack([z, z_next], -1)  # [M, 2]
            via_y = torch.stack([position, y_next], -2)  # [M, 2, 2]
            segment = mp.condition(via_z, via_y).mean(phases)  # [M, K, 2]
        # the via point's offset from the nominal mean is dp itself
        r_sim = self._similarity(dp, nominal[:, 2:])

        # collisions at every sample point: the arena, and the obstacle where it is at that instant
        # (per coordinate on [M, K] tensors with Python-float constants: broadcasting against a trailing
        # dimension of 2 is several times slower in torch)
        hit = torch.zeros_like(times, dtype=torch.bool)  # [M, K]
        distance = torch.zeros_like(times)  # squared elliptic distance to the obstacle's centre
        for d in range(2):
            coordinate = segment[..., d]
            centre = s["obstacle_start"][:, d : d + 1] + s["obstacle_velocity"][:, d : d + 1] * times
            distance += ((coordinate - centre) * (1.0 / self.config.obstacle_radii[d])).square()
            hit |= (coordinate - self._arena_centre[d]).abs() > self._arena_half[d]
        hit |= distance <= 1.0
        collision = hit.any(-1)
        # the particle stops at the first hit, or at the last sample point when nothing was hit
        stop = torch.where(hit, self._sample_index, k).amin(-1).clamp_max(k - 1)[:, None]  # [M, 1]
        position_new = segment.gather(1, stop[..., None].expand(n, 1, 2))[:, 0]
        t_new = times.gather(1, stop)[:, 0]
        z_new = phases.gather(1, stop)[:, 0]

        success = ~collision & (z_next >= cfg.goal_phase)
        goal = self._nominal_table[-1]  # the nominal marginal at z = 1
        r_goal_value = self._similarity(position_new - goal[:2], goal[2:].expand(n, 3))
        r_goal = torch.where(success, r_goal_value, torch.zeros_like(r_goal_value))
        r_col = -collision.to(r_sim.dtype)
        # eq. 3.9; the clamp only absorbs float rounding of the log-linear map at |a| = 1
        r_speed = (alpha - phase.alpha_standard).abs().neg().clamp_min(-self._speed_bound)
        reward = cfg.k_sim * r_sim + cfg.k_col * r_col + cfg.k_goal * r_goal + cfg.k_speed * r_speed
        terminated = collision | success
        extra = {}
        if self._extra_terms:
            step = MacroStep(
                env=self,
                s=MappingProxyType({key: s[key] for key in SCENE_KEYS}),
                action=action,
                dt=dt,
                alpha=alpha,
                t0=t0,
                dp=dp,
                nominal=nominal,
                via_z=via_z,
                via_y=via_y,
                segment=segment,
                times=times,
                phases=phases,
                visited=self._sample_index <= stop,
                position=position_new,
                t=t_new,
                z=z_new,
                success=success,
                collision=collision,
                terms=MappingProxyType(
                    {"r_sim": r_sim, "r_col": r_col, "r_goal": r_goal, "r_speed": r_speed}
                ),
            )
            for name, fn, weight in self._extra_terms:
                extra[name] = value = self._term_value(name, fn(step), n, reward)
                reward = reward + weight * value

        out = dict(s)
        out["position"], out["t"], out["t0"], out["z"], out["alpha"] = position_new, t_new, t0, z_new, alpha
        out["n_via"] = s["n_via"] + 1
        out["via_z"], out["via_y"], out["segment"], out["segment_t"], out["dt"] = (
            via_z,
            via_y,
            segment,
            times,
            dt,
        )
        out["r_sim"], out["r_col"], out["r_goal"], out["r_speed"] = r_sim, r_col, r_goal, r_speed
        out.update(extra)
        out["reward"] = reward
        out["success"], out["collision"], out["terminated"] = success, collision, terminated
        out["truncated"] = ~terminated & (t_new >= cfg.t_max)
        if path_metrics:
            visited = self._sample_index <= stop  # [M, K]: the path points the particle went through
            out.update(self._path_similarity(segment, phases, visited))
        return out

    def _term_value(self, name: str, value, m: int, like: torch.Tensor) -> torch.Tensor:
        """A registered term's ``value`` as a ``[M]`` tensor like ``like``, or an error naming the term."""
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            kind = f"dtype {value.dtype}" if isinstance(value, torch.Tensor) else type(value).__name__
            raise TypeError(f"reward term {name!r} must return a floating-point tensor, got {kind}")
        if value.shape != (m,):
            raise ValueError(f"reward term {name!r} must return shape [{m}], got {list(value.shape)}")
        if value.device != like.device:
            raise ValueError(
                f"reward term {name!r} must return a tensor on {like.device}, got {value.device}"
            )
        return value.to(like.dtype)

    def _path_similarity(self, segment: torch.Tensor, phases: torch.Tensor, visited: torch.Tensor) -> dict:
        """How the executed path ``segment [M, K, 2]`` at ``phases [M, K]`` relates to the demonstrations.

        Each visited point is compared with the nominal marginal at its own phase: ``path_inside`` is the
        share of the visited points inside the nominal 95 % band (squared Mahalanobis distance within the
        chi-square threshold of eq. 3.2), ``path_mahalanobis`` their mean Mahalanobis distance and
        ``path_points`` how many there were (all ``[M]``; points after a collision are not executed).
        """
        m, k = phases.shape
        nominal = self._nominal(phases.reshape(-1)).reshape(m, k, 5)
        x, y = (segment - nominal[..., :2]).unbind(-1)
        a, b, c = nominal[..., 2:].unbind(-1)
        d2 = ((c * x * x - 2.0 * b * x * y + a * y * y) / (a * c - b * b)).clamp_min(0.0)
        weight = visited.to(d2.dtype)
        points = weight.sum(-1)
        return {
            "path_inside": ((d2 <= self.threshold) * weight).sum(-1) / points,
            "path_mahalanobis": (d2.sqrt() * weight).sum(-1) / points,
            "path_points": points,
        }

    def _observation(self) -> torch.Tensor:
        """The observation ``[N, 10]`` (float32) of the current state, columns :data:`OBSERVATION_LAYOUT`."""
        s = self._s
        obstacle = s["obstacle_start"] + s["obstacle_velocity"] * s["t"][:, None]
        scalars = torch.stack([s["t"], s["z"], s["t0"], s["alpha"] / self.phase.alpha_standard], -1)
        obs = torch.cat([s["position"], scalars, obstacle, s["obstacle_velocity"]], -1)
        return obs.to(torch.float32)

    def _check_action(self, action) -> torch.Tensor:
        """The action as a ``[N, 4]`` tensor in the MP's dtype, or a ``ValueError`` saying what is wrong."""
        expected = (*self.batch_size, 4)
        if not isinstance(action, torch.Tensor):
            raise TypeError(
                f"action must be a torch.Tensor of shape {list(expected)}, got {type(action).__name__}"
            )
        if tuple(action.shape) != expected:
            raise ValueError(f"action must have shape {list(expected)}, got {list(action.shape)}")
        if not action.is_floating_point():
            raise ValueError(f"action must be a floating-point tensor, got dtype {action.dtype}")
        if self.config.check_actions and not bool(torch.isfinite(action).all()):
            raise ValueError(
                "action contains NaN or inf (values outside [-1, 1] are clipped, non-finite ones are rejected)"
            )
        # detached: the dynamics are not differentiated (see MacroStep), and a policy acting outside no_grad
        # would otherwise thread its graph through the state, which partial resets keep: it grew every step
        return action.detach().to(device=self.device, dtype=self.mp.dtype)

    # -- TorchRL interface ----------------------------------------------------------------------------
    def _outputs(self) -> TensorDict:
        # Fresh tensors, never views of the state: a caller writing into an output in place (an episode
        # counter, a mask) must not change what the next step reads. One stack per dtype copies them.
        s = self._s
        floats = torch.stack([s[key] for key in (*PATH_KEYS, "dt")]).to(torch.float32)  # [4, N]
        flags = torch.stack([s["success"], s["collision"], s["terminated"], s["truncated"]])  # [4, N]
        out = {
            "observation": self._observation(),
            **{key: floats[i, :, None] for i, key in enumerate((*PATH_KEYS, "dt"))},
            "success": flags[0, :, None],
            "collision": flags[1, :, None],
            "n_via": s["n_via"][:, None].clone(),
            "terminated": flags[2, :, None],
            "truncated": flags[3, :, None],
            "done": (flags[2] | flags[3])[:, None],
        }
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        if kwargs:  # e.g. gymnasium's reset(seed=...): silently ignored, it would not fix the scenes
            raise TypeError(
                f"ViaPointEnv.reset() got unexpected keyword arguments {sorted(kwargs)}; "
                "seed the scenes with env.set_seed(seed) before reset() (TorchRL's way)"
            )
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and mask.dtype != torch.bool:
            raise ValueError(f"_reset must be a bool mask of shape [N] or [N, 1], got dtype {mask.dtype}")
        self._started = True
        self._reset_state(None if mask is None else mask.reshape(self.batch_size[0]).to(self.device))
        return self._outputs()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._started:
            raise RuntimeError("ViaPointEnv.step() before the first reset(): call env.reset() first")
        self._advance(self._check_action(tensordict.get("action")))
        out = self._outputs()
        rewards = torch.stack([self._s[key] for key in ("reward", *self.term_keys)]).to(torch.float32)
        for i, key in enumerate(("reward", *self.term_keys)):
            out.set(key, rewards[i, :, None])
        return out

    def _seed_block(self, block: int, seed: int | None) -> None:
        if seed is None:
            self._rngs[block].seed()
        else:
            self._rngs[block].manual_seed(int(seed))

    def _set_seed(self, seed: int | None) -> None:
        # checked before any block is seeded: a float used to seed the first block, then fail on the next
        if seed is not None and not _is_integer(seed):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        if seed is not None:  # every block's seed in range, the last one seed + k - 1
            _seeds([int(seed), int(seed) + len(self._rngs) - 1])
        # with k blocks of rows (a sequence of seeds at construction), block i is seeded seed + i
        for block in range(len(self._rngs)):
            self._seed_block(block, None if seed is None else int(seed) + block)

    def rng_state(self, block: int = 0) -> torch.Tensor:
        """The state of the environment's generator (start positions, obstacles), for checkpoints; with
        several blocks of rows (see ``seed``), that of ``block``'s."""
        return self._rngs[block].get_state()

    def set_rng_state(self, state: torch.Tensor, block: int = 0) -> None:
        """Restore what :meth:`rng_state` returned: the next resets draw the same episodes again."""
        self._rngs[block].set_state(state)

    # -- planning ------------------------------------------------------------------------------------
    def get_state(self) -> TensorDict:
        """Copies of what decides every episode's future (:data:`SCENE_KEYS`), batch ``[N]``.

        With :meth:`set_state` and :meth:`simulate` this is what planners use: the task is deterministic given
        this state, and the observation shows all of it (the obstacle's start is its position minus velocity
        times ``t``).
        """
        return TensorDict(
            {key: self._s[key].clone() for key in SCENE_KEYS}, batch_size=self.batch_size, device=self.device
        )

    def _scene(self, state: TensorDictBase, name: str) -> dict[str, torch.Tensor]:
        """``state``'s :data:`SCENE_KEYS` as a state dict on this environment's device and dtypes."""
        if not isinstance(state, TensorDictBase):
            raise TypeError(f"{name} must be a TensorDict from get_state(), got {type(state).__name__}")
        missing = [key for key in SCENE_KEYS if key not in state.keys()]
        if missing or state.batch_dims != 1:
            raise ValueError(
                f"{name} must be a TensorDict with batch [M] and keys {list(SCENE_KEYS)} (as get_state() "
                f"returns), got batch {list(state.batch_size)}" + (f", missing {missing}" if missing else "")
            )
        like = self._s
        return {key: state.get(key).to(device=self.device, dtype=like[key].dtype) for key in SCENE_KEYS}

    def set_state(self, state: TensorDictBase) -> None:
        """Continue every episode from ``state`` (batch ``[N]``, as :meth:`get_state` returns it).

        The episodes count as running: the flags and reward terms of the last step are cleared. The observation
        returned by the last ``reset``/``step`` is stale; :meth:`observation` gives the new one.
        """
        scene = self._scene(state, "state")
        if scene["t"].shape != self._s["t"].shape:
            raise ValueError(f"state must have batch {list(self.batch_size)}, got {list(state.batch_size)}")
        self._started = True
        for key in ("success", "collision", "terminated", "truncated"):
            self._s[key] = torch.zeros_like(self._s[key])
        for key in (*self.term_keys, *PATH_KEYS, "reward", "dt"):
            self._s[key] = torch.zeros_like(self._s[key])
        self._s.update({key: value.clone() for key, value in scene.items()})

    def observation(self) -> torch.Tensor:
        """The observation ``[N, 10]`` of the current state (what ``reset``/``step`` return as ``"observation"``)."""
        return self._observation()

    @torch.no_grad()
    def simulate(self, state: TensorDictBase, actions: torch.Tensor) -> TensorDict:
        """Run open-loop action sequences from given states; the environment's own episodes are not touched.

        Parameters
        ----------
        state : TensorDict, batch [M]
            Start states, as :meth:`get_state` returns them (any ``M``: e.g. each scene repeated per candidate).
        actions : tensor, shape (M, H, 4)
            Row ``m`` is played from ``state[m]`` until its episode ends or its ``H`` actions are used up.

        Returns
        -------
        TensorDict, batch [M]
            ``"return"`` (the undiscounted sum of rewards), every reward term summed (:attr:`term_keys`),
            ``"steps"`` (macro steps taken), ``"success"``, ``"collision"``, ``"done"`` (the episode ended within
            ``H`` steps), all in the MP's dtype or bool. Finished rows are dropped from the batch as they end,
            so a sequence that ends early costs only its own steps.
        """
        scene = self._scene(state, "state")
        m = scene["t"].shape[0]
        if not (
            isinstance(actions, torch.Tensor)
            and actions.dim() == 3
            and actions.shape[0] == m
            and actions.shape[2] == 4
        ):
            shape = tuple(actions.shape) if isinstance(actions, torch.Tensor) else type(actions).__name__
            raise ValueError(f"actions must be a tensor of shape [{m}, H, 4], got {shape}")
        # what a step checks of its action (docs/environment.md): the planner's sequences alike
        if not actions.is_floating_point():
            raise ValueError(f"actions must be a floating-point tensor, got dtype {actions.dtype}")
        if self.config.check_actions and not bool(torch.isfinite(actions).all()):
            raise ValueError(
                "actions contain NaN or inf (values outside [-1, 1] are clipped, non-finite ones are rejected)"
            )
        actions = actions.to(device=self.device, dtype=self.mp.dtype)
        dtype, dev = self.mp.dtype, self.device
        keys = self.term_keys
        sums = torch.zeros(m, 1 + len(keys), dtype=dtype, device=dev)
        steps = torch.zeros(m, dtype=torch.int64, device=dev)
        flags = torch.zeros(m, 3, dtype=torch.bool, device=dev)  # success, collision, done
        rows = torch.arange(m, device=dev)
        current = scene
        for h in range(actions.shape[1]):
            out = self._transition(current, actions[rows, h], path_metrics=False)
            self._check_terms(out, rows.numel())
            sums.index_add_(0, rows, torch.stack([out["reward"], *(out[key] for key in keys)], -1))
            steps[rows] += 1
            done = out["terminated"] | out["truncated"]
            flags[rows] |= torch.stack([out["success"], out["collision"], done], -1)
            running = ~done
            rows = rows[running]
            if rows.numel() == 0:
                break
            current = {key: out[key][running] for key in SCENE_KEYS}
        result = {"return": sums[:, 0], **{key: sums[:, i + 1] for i, key in enumerate(keys)}}
        result.update(steps=steps, success=flags[:, 0], collision=flags[:, 1], done=flags[:, 2])
        return TensorDict(result, batch_size=[m], device=dev)

    def to(self, device) -> ViaPointEnv:
        """Move the environment, its state and its primitive; the random stream continues from a drawn seed."""
        device = torch.device(device)
        # "cpu:0" is the CPU: a no-op move must not reseed (the one CPU device has no index that matters)
        if device == self.device or (device.type == "cpu" and self.device.type == "cpu"):
            return self
        seeds = [int(torch.randint(2**62, (), generator=rng, device=self.device)) for rng in self._rngs]
        super().to(device)
        self.mp = self.mp.to(device=self.device)
        for name in ("arena_low", "arena_high", "obstacle_box_low", "obstacle_box_high", "obstacle_radii"):
            setattr(self, name, getattr(self, name).to(self.device))
        self.start_mean, self._fractions = self.start_mean.to(self.device), self._fractions.to(self.device)
        self._sample_index = self._sample_index.to(self.device)
        self._nominal_table = self._nominal_table.to(self.device)
        self._nominal_packed = self._nominal_packed.to(self.device)
        self._s = {key: value.to(self.device) for key, value in self._s.items()}
        self._rngs = [torch.Generator(device=self.device) for _ in seeds]
        for block, seed in enumerate(seeds):
            self._seed_block(block, seed)
        return self

    # -- scripted scenarios -------------------------------------------------------------------------------
    def set_obstacle(self, position, velocity=None) -> None:
        """Place the obstacle by hand, for scripted scenarios, figures and tests.

        Parameters
        ----------
        position : tensor, shape (N, 2) or (2,)
            Obstacle centre at each episode's current time.
        velocity : tensor, shape (N, 2) or (2,), optional
            Its constant velocity; default: at rest.

        The observation returned by the last ``reset``/``step`` still shows the old obstacle; the next step's
        observation shows the new one (``envs.render.run_episode`` patches its first observation itself).
        """
        s, n = self._s, self.batch_size[0]
        like = s["obstacle_start"]
        position = torch.as_tensor(position, dtype=like.dtype, device=like.device)
        velocity = torch.zeros_like(position) if velocity is None else velocity
        velocity = torch.as_tensor(velocity, dtype=like.dtype, device=like.device)
        for name, value in (("position", position), ("velocity", velocity)):
            if value.shape not in ((2,), (n, 2)) or not bool(torch.isfinite(value).all()):
                raise ValueError(
                    f"{name} must be a finite tensor of shape [2] or [{n}, 2], got {tuple(value.shape)}"
                )
        s["obstacle_velocity"] = velocity.expand(n, 2).clone()
        s["obstacle_start"] = position - s["obstacle_velocity"] * s["t"][:, None]

    # -- inspection -------------------------------------------------------------------------------------
    def render(self, i: int = 0, ax=None, **kwargs):
        """Draw episode ``i``'s current state in the thesis's legend (see :func:`envs.render.render_state`)."""
        from envs.render import render_state  # matplotlib is imported only when drawing

        return render_state(self, self.snapshot(i), ax, **kwargs)

    def snapshot(self, i: int = 0) -> dict[str, torch.Tensor]:
        """What a renderer needs to redraw the last step of episode ``i`` (copies, on the env's device).

        Returns
        -------
        dict of tensors
            ``position [2]``, ``t``, ``t0``, ``z``, ``alpha`` (scalars), ``via_z [2]`` and ``via_y [2, 2]`` (the
            last segment's start and target via points; ``self.mp.condition(via_z[None], via_y[None])`` rebuilds
            its conditioned distribution), ``segment [K, 2]`` and ``segment_t [K]`` (the segment's sample points
            and their times; after a collision the particle stopped at the first that hit, ``position``),
            ``obstacle_position [2]`` (at time ``t``), ``obstacle_velocity [2]``,
            ``obstacle_radii [2]``, ``arena_low [2]``, ``arena_high [2]``, ``n_via``, ``success``,
            ``collision``. Before an episode's first step (``n_via == 0``) the via points and the segment
            are those of the previous episode on that row (zeros on a fresh environment).
        """
        n = self.batch_size[0]
        if not -n <= i < n:
            raise IndexError(f"episode index {i} out of range for {n} environments")
        s = self._s
        keys = ("position", "t", "t0", "z", "alpha", "via_z", "via_y", "segment", "segment_t", "n_via")
        out = {key: s[key][i].clone() for key in (*keys, "success", "collision", "obstacle_velocity")}
        out["obstacle_position"] = s["obstacle_start"][i] + s["obstacle_velocity"][i] * s["t"][i]
        out["obstacle_radii"] = self.obstacle_radii.clone()
        out["arena_low"], out["arena_high"] = self.arena_low.clone(), self.arena_high.clone()
        return out

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(demos={self.demos.name!r}, mp={type(self.mp).__name__}, "
            f"phase={self.phase.name!r}, batch_size={list(self.batch_size)}, device={self.device})"
        )


#: the members :class:`hvmp.LowerLayer` asks for, named in the error for an object that lacks some
_LOWER_LAYER_MEMBERS = (
    "from_demos",
    "mean",
    "cov",
    "condition",
    "to",
    "n_dof",
    "batch_shape",
    "dtype",
    "device",
)

#: lower layers by config name -> (class, label in tables and figures)
LOWER_LAYERS: dict[str, tuple[type, str]] = {
    "promp": (hvmp.ProMP, "ProMP"),
    "vmp": (hvmp.VMP, "VMP"),
    "prodmp": (hvmp.ProDMP, "ProDMP"),
}


def register_lower_layer(name: str, cls: type, label: str | None = None) -> None:
    """Make ``cls`` (a class with the :class:`hvmp.LowerLayer` protocol) available as ``mp=name`` to
    :func:`make_env` and so to training (``mp.name=name``), evaluation, sweep tables and plots.

    Parameters
    ----------
    name : str
        The config name, lower case.
    cls : type
        Its ``from_demos(demos, n_basis=...)`` learns the nominal lower layer (a ``confidence`` argument, if it
        takes one, receives the environment's).
    label : str, optional
        How tables and figures name it; default ``name``.
    """
    if not isinstance(name, str) or not name or name != name.lower():
        raise ValueError(f"name must be a non-empty lower-case string, got {name!r}")
    missing = [member for member in _LOWER_LAYER_MEMBERS if not hasattr(cls, member)]
    if missing:
        raise TypeError(f"{getattr(cls, '__name__', cls)!r} is not a lower layer: it lacks {missing}")
    LOWER_LAYERS[name] = (cls, label or name)


def lower_layer_label(name: str) -> str:
    """The label of a registered lower layer (its name when not registered)."""
    return LOWER_LAYERS.get(name, (None, name))[1]


def make_env(
    dataset: str | Demonstrations = "angle",
    mp: str | hvmp.LowerLayer = "vmp",
    phase: str | Phase = "relu",
    num_envs: int = 1,
    device: torch.device | str = "cpu",
    seed: int | Sequence[int] | None = None,
    n_basis: int = 20,
    **overrides,
) -> ViaPointEnv:
    """The via-point environment by name.

    Parameters
    ----------
    dataset : str or Demonstrations
        ``"lshape"``, ``"angle"``, ``"sine"``, ``"bendedline"`` or any LASA shape name (loaded and standardized to
        canonical space); or your own demonstrations, used as given.
    mp : {"promp", "vmp", "prodmp"}, a name given to :func:`register_lower_layer`, or an hvmp.LowerLayer
        The lower layer, learned from ``dataset`` with ``n_basis`` basis functions per dof, or your own
        primitive (then it must live in the space of ``dataset``).
    phase : {"linear", "relu", "sigmoid", "exp"} or Phase
    num_envs : int
        Parallel episodes (the batch size N).
    device : torch.device or str
    seed : int or sequence of int, optional
        Seeds the environment's generator: the same seed gives the same episodes. A sequence: one generator per
        equal block of rows (see :class:`ViaPointEnv`).
    **overrides
        Fields of :class:`ViaPointConfig`; an unknown field raises ``ValueError``.
    """
    config = ViaPointConfig.from_overrides(**overrides)
    # what the environment checks too, checked before a lower layer is fitted and named as passed here
    if not _is_integer(num_envs) or int(num_envs) < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    seeds = _seeds(seed)
    seed = seeds[0] if len(seeds) == 1 else seeds  # checked and listed: the environment reads it again
    if isinstance(dataset, Demonstrations):
        demos = dataset
    else:
        demos = hvmp.data.load_dataset(dataset).standardize()
    if demos.n_dof != 2:
        raise ValueError(f"the via-point task is planar: dataset must have 2 dof, got {demos.n_dof}")
    if isinstance(mp, str):
        if mp.lower() not in LOWER_LAYERS:
            raise ValueError(f"unknown mp {mp!r}; choose one of {sorted(LOWER_LAYERS)}")
        cls = LOWER_LAYERS[mp.lower()][0]
        takes_confidence = "confidence" in inspect.signature(cls.from_demos).parameters
        kwargs = {"confidence": config.confidence} if takes_confidence else {}
        mp = cls.from_demos(demos, n_basis=n_basis, **kwargs)
    return ViaPointEnv(mp, phase, demos, config=config, batch_size=int(num_envs), device=device, seed=seed)
