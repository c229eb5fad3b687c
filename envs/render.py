"""Pictures of the via-point task in the thesis's figure language: one state, an episode grid, an animation.

Import it explicitly (``import envs.render``): the environment itself stays free of matplotlib. The colours
and building blocks come from :mod:`hvmp.plot`, so a state looks like the primitives' figures (thesis section
4.2): the arena in red with the obstacle's start box dashed, the obstacle a red ellipse, the demonstrations'
mean dark green over their light green band, the start a hollow circle and the goal a red star, the two via
points of the step pink, the conditioned primitive blue and dashed where the particle executed it and purple
where it is only planned, the particle deep red, and the nominal 95 % ellipse at the target via point light
blue. A collision is marked with a black cross where the particle stopped.

=========================  ===============================================================  ==============
function                   does                                                             thesis
=========================  ===============================================================  ==============
:func:`render_state`       one state: the last macro step, or an instant inside it          Fig. 4.4 panel
:func:`run_episode`        runs one episode of a policy and records every macro step        --
:func:`plot_episode`       an episode at four chosen times as a 2 x 2 grid                  Figs. 4.4-4.19
:func:`plot_episode_path`  a whole episode in one panel: path, via points, obstacle track    --
:func:`save_gif`           an episode as an animated GIF (matplotlib's PillowWriter)        --
:func:`episode_frames`     the GIF's frames as an RGB array [T, 3, H, W] (logged videos)    --
:func:`episode_times`      the instants a GIF shows                                         --
=========================  ===============================================================  ==============

>>> import matplotlib
>>> matplotlib.use("Agg")
>>> import torch
>>> from envs import make_env
>>> from envs.render import plot_episode, run_episode
>>> env = make_env("angle", mp="vmp", phase="relu", seed=0)
>>> episode = run_episode(env, lambda obs: torch.zeros(1, 4))  # follow the nominal motion
>>> episode.n_steps, bool(episode.collision)
(1, True)
>>> axes = plot_episode(env, episode)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Rectangle
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

import hvmp
import hvmp.plot as hp
from envs.episodes import run_first_episodes
from envs.viapoint import OBSERVATION_LAYOUT, ViaPointEnv

__all__ = [
    "Episode",
    "episode_frames",
    "episode_times",
    "plot_episode",
    "plot_episode_path",
    "render_state",
    "run_episode",
    "save_gif",
]

C = hp.COLORS
# draw order (the values hvmp.plot uses): obstacle and path with the means, markers on top of everything
_Z_LINE, _Z_MARKER = 3.0, 5.0
_STATE_FIGSIZE = (9.0, 5.2)
_GRID_FIGSIZE = (10.0, 10.6)
#: phases drawn per unit of phase for the conditioned mean and band
_Z_PER_UNIT = 200


# ---------------------------------------------------------------------------------------------------------
# one state
# ---------------------------------------------------------------------------------------------------------
def _numpy(x) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _phases(z_from: float, z_to: float, mp) -> torch.Tensor:
    n = max(2, int(np.ceil((z_to - z_from) * _Z_PER_UNIT)) + 1)
    return torch.linspace(z_from, z_to, n, dtype=mp.dtype, device=mp.device)


def _recondition(env: ViaPointEnv, snapshot: dict[str, torch.Tensor]):
    """The conditioned primitive of the snapshot's last macro step, or None before the first step."""
    if int(snapshot["n_via"]) == 0:
        return None
    with torch.no_grad():
        return env.mp.condition(snapshot["via_z"].to(env.mp.dtype), snapshot["via_y"].to(env.mp.dtype))


def _status(env: ViaPointEnv, snapshot: dict[str, torch.Tensor], at_end: bool, cond) -> str:
    """The panel title's second line: how the step's target via point relates to the demonstrations."""
    if cond is None:
        return "before the first via point"
    z_next, y_next = snapshot["via_z"][1:].to(env.mp.dtype), snapshot["via_y"][1:].to(env.mp.dtype)
    with torch.no_grad():
        d2 = float(hvmp.mahalanobis(y_next, env.mp.mean(z_next), env.mp.cov(z_next), squared=True)[0])
    where = "inside" if d2 <= env.threshold else "outside"
    text = f"target d² = {d2:.1f} ({where})"
    if getattr(cond, "inside", None) is not None:  # a VMP says which modulation it took
        text += ", f conditioned" if bool(cond.inside) else ", h bent"
    if at_end and bool(snapshot["collision"]):
        position = _numpy(snapshot["position"])
        left = (position < _numpy(snapshot["arena_low"])).any() or (
            position > _numpy(snapshot["arena_high"])
        ).any()
        text += " · COLLISION: " + ("left the arena" if left else "hit the obstacle")
    elif at_end and bool(snapshot["success"]):
        text += " · goal reached"
    return text


def _draw_background(env: ViaPointEnv, snapshot: dict[str, torch.Tensor], ax: Axes, n_std: float) -> None:
    """What stays put during an episode: arena, obstacle start box, demonstrations, start and goal."""
    low, high = _numpy(snapshot["arena_low"]), _numpy(snapshot["arena_high"])
    ax.add_patch(Rectangle(tuple(low), *(high - low), fill=False, ec=C["arena"], lw=2.0, label="arena"))
    box_low, box_high = _numpy(env.obstacle_box_low), _numpy(env.obstacle_box_high)
    ax.add_patch(
        Rectangle(tuple(box_low), *(box_high - box_low), fill=False, ec=C["arena"], lw=1.2, ls="--",
                  label="obstacle start box")
    )  # fmt: skip
    # a fixed view, the arena plus a rim, so every panel and frame of an episode lines up
    rim = 0.06 * (high - low).max()
    ax.set_xlim(low[0] - rim, high[0] + rim)
    ax.set_ylim(low[1] - rim, high[1] + rim)
    hp.plot_demos(env.demos, ax, lines=False, band=True, n_std=n_std, show_legend=False)


def _instant(
    env: ViaPointEnv, snapshot: dict[str, torch.Tensor], t: float | None, cond
) -> tuple[float, float]:
    """Time and phase of an instant of the snapshot's last step (its end for None), checked against it.

    ``cond`` is the step's conditioned primitive (:func:`_recondition`), None before the first step.
    """
    mp, t_end = env.mp, float(snapshot["t"])
    z_from, z_end = float(snapshot["via_z"][0]), float(snapshot["z"])
    if t is None or abs(float(t) - t_end) <= 1e-9 * max(1.0, t_end):
        return t_end, z_end
    t = float(t)
    if cond is None:
        raise ValueError(f"t must be the snapshot's time {t_end:g} before the first step, got {t!r}")
    phase, t0, alpha = env.phase, snapshot["t0"].to(mp.dtype), snapshot["alpha"].to(mp.dtype)
    with torch.no_grad():
        # the step started when the phase, running at this step's speed from t0, was at z_from
        t_from = float(phase.time_at(torch.tensor(z_from, dtype=mp.dtype, device=mp.device), t0, alpha))
        z = float(phase.phase(torch.tensor(t, dtype=mp.dtype, device=mp.device), t0, alpha))
    if not t_from - 1e-6 <= t <= t_end:
        raise ValueError(
            f"t ({t!r}) lies outside the last macro step, which ran from time {t_from:g} to {t_end:g}"
        )
    return t, min(max(z, z_from), z_end)


def _draw_instant(env, snapshot, ax: Axes, t: float, z: float, cond, trail, n_std: float) -> None:
    """What moves: obstacle, particle, the step's via points and conditioned primitive, the title."""
    mp, t_end = env.mp, float(snapshot["t"])
    at_end = t == t_end
    # the obstacle where it is at time t: it moves with a constant velocity
    velocity = _numpy(snapshot["obstacle_velocity"])
    centre = _numpy(snapshot["obstacle_position"]) + velocity * (t - t_end)
    radii = _numpy(snapshot["obstacle_radii"])
    ax.add_patch(
        Ellipse(tuple(centre), *(2.0 * radii), fc=C["obstacle"], ec=C["obstacle"], alpha=0.35, lw=1.5,
                zorder=_Z_LINE, label="obstacle")
    )  # fmt: skip
    if np.hypot(*velocity) > 0:
        # where it will be one demonstration duration later, so its drift reads from a still picture
        ax.annotate("", xy=tuple(centre + velocity), xytext=tuple(centre), zorder=_Z_MARKER,
                    arrowprops={"arrowstyle": "-|>", "color": C["obstacle"], "lw": 2.0})  # fmt: skip
        ax.plot([], [], color=C["obstacle"], lw=2.0, label="obstacle motion in the next time unit")
    if trail is not None:
        ax.plot(*_numpy(trail).reshape(-1, 2).T, color=C["particle"], lw=1.3, zorder=_Z_LINE,
                label="path so far")  # fmt: skip

    if cond is None:
        position = _numpy(snapshot["position"])
    else:
        z_from = float(snapshot["via_z"][0])
        if z > z_from:
            hp.plot_mp(cond, ax, z=_phases(z_from, z, mp), n_std=n_std, role="conditioned",
                       label=f"conditioned MP, executed: mean ± {n_std:g}σ", show_legend=False)  # fmt: skip
        if z < 1.0:
            hp.plot_mp(cond, ax, z=_phases(z, 1.0, mp), n_std=n_std, role="imagined",
                       label=f"conditioned MP, planned rest: mean ± {n_std:g}σ", show_legend=False)  # fmt: skip
        z_next = snapshot["via_z"][1:].to(mp.dtype)
        with torch.no_grad():
            position = _numpy(cond.mean(torch.tensor([z], dtype=mp.dtype, device=mp.device))[0])
            nominal_mean, nominal_cov = mp.mean(z_next)[0], mp.cov(z_next)[0]
        confidence = env.config.confidence
        hp.confidence_ellipse(nominal_mean, nominal_cov, ax, confidence=confidence,
                              label=f"nominal {confidence:.0%} ellipse at the target's phase")  # fmt: skip
        hp.plot_points(snapshot["via_y"], ax, C["via"], label="via points: step start, target")
    hp.plot_points(position, ax, C["particle"], size=7, edge_width=0.8, above=0.1, label="particle")
    if at_end and bool(snapshot["collision"]):
        hp.plot_points(position, ax, "black", marker="X", size=15, above=0.2, label="collision")
    ax.set_title(f"t = {t:.3f}, z = {z:.2f}, via point {int(snapshot['n_via'])}\n"
                 f"{_status(env, snapshot, at_end, cond)}", fontsize="medium")  # fmt: skip


def render_state(
    env: ViaPointEnv,
    snapshot: dict[str, torch.Tensor] | None = None,
    ax: Axes | None = None,
    *,
    t: float | None = None,
    trail=None,
    n_std: float = 2.0,
    show_legend: bool = True,
) -> Axes:
    """Draw one state of the via-point task in the legend of thesis section 4.2.

    The last macro step's primitive is conditioned again on the snapshot's two via points (the particle's
    position at the step's start and the target), exactly as the environment did, and split at the drawn
    instant: blue up to it (executed), purple after it (the planned rest).

    Parameters
    ----------
    env : ViaPointEnv
        Supplies the demonstrations, the nominal primitive, the phase and the obstacle's start box.
    snapshot : dict of tensors, optional
        What :meth:`ViaPointEnv.snapshot` returns; default: ``env.snapshot(0)``, the current state.
    ax : Axes, optional
    t : float, optional
        An instant inside the last macro step, in demonstration durations: the particle is drawn on the
        conditioned mean at that instant's phase and the obstacle where it was then. Default: the snapshot's
        time, the end of the step (where a collision, if any, is marked).
    trail : array-like, shape (n, 2), optional
        The particle's path before this step, drawn as a thin line (:meth:`Episode.trail` gives it).
    n_std : float
        Band radius of the demonstrations and of the conditioned primitive, in standard deviations.
    show_legend : bool
        Draw the legend right of the axes (off when a figure draws one legend for several panels).

    Returns
    -------
    ax : Axes
        Its title gives the time, the phase and the via point's number; the second line whether the target
        lies inside the nominal 95 % ellipse (and, for a VMP, whether f was conditioned or h bent), and a
        collision or success at the end of the step. The collision marker is the line labelled
        ``"collision"``.
    """
    if not isinstance(env, ViaPointEnv):
        raise TypeError(f"env must be a ViaPointEnv, got {type(env).__name__}")
    snapshot = env.snapshot(0) if snapshot is None else snapshot
    cond = _recondition(env, snapshot)
    t, z = _instant(env, snapshot, t, cond)
    if ax is None:
        _, ax = plt.subplots(figsize=_STATE_FIGSIZE, layout="constrained")
    _draw_background(env, snapshot, ax, n_std)
    _draw_instant(env, snapshot, ax, t, z, cond, trail, n_std)
    if show_legend:
        hp.legend(ax, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    return ax


# ---------------------------------------------------------------------------------------------------------
# episodes
# ---------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Episode:
    """One recorded episode of a single environment.

    Attributes
    ----------
    snapshots : tuple of dict
        ``n_steps + 1`` :meth:`ViaPointEnv.snapshot` s: after the reset, then after every macro step.
    actions : tensor, shape (n_steps, 4)
        The actions taken, in [-1, 1] as the environment clipped them.
    rewards : dict of str to tensor
        ``"reward"`` (the weighted sum of eq. 3.1) and the unweighted terms ``"r_sim"``, ``"r_col"``,
        ``"r_goal"``, ``"r_speed"`` and any registered ones (the environment's ``term_keys``), each
        ``[n_steps]``.
    """

    snapshots: tuple[dict[str, torch.Tensor], ...]
    actions: torch.Tensor
    rewards: dict[str, torch.Tensor]

    @property
    def n_steps(self) -> int:
        """Macro steps, one via point each."""
        return len(self.snapshots) - 1

    @property
    def duration(self) -> float:
        """Time at the end, in demonstration durations."""
        return float(self.snapshots[-1]["t"])

    @property
    def success(self) -> bool:
        return bool(self.snapshots[-1]["success"])

    @property
    def collision(self) -> bool:
        return bool(self.snapshots[-1]["collision"])

    @property
    def outcome(self) -> str:
        """``"success"``, ``"collision"`` or ``"unfinished"`` (cut off by ``max_steps`` or the time limit)."""
        return "success" if self.success else "collision" if self.collision else "unfinished"

    @property
    def episode_return(self) -> float:
        return float(self.rewards["reward"].sum())

    def trail(self, step: int) -> np.ndarray:
        """The particle's path before macro step ``step`` (1-based): ``[n, 2]``, the sample points it visited."""
        points = [_numpy(self.snapshots[0]["position"])[None]]
        for snap in self.snapshots[1:step]:
            visited = snap["segment_t"] <= snap["t"]  # a collision stops the particle at its first hit
            points.append(_numpy(snap["segment"][visited]))
        return np.concatenate(points)

    def locate(self, t: float) -> int:
        """The snapshot to draw at time ``t``: 0 at the start, else the first step ending at or after ``t``."""
        if not 0.0 <= t <= self.duration + 1e-9:
            raise ValueError(f"t ({t!r}) must lie in [0, {self.duration:g}], the episode's duration")
        if t <= 0.0:
            return 0
        ends = np.array([float(snap["t"]) for snap in self.snapshots[1:]])
        return 1 + int(np.searchsorted(ends, t - 1e-9))


def _as_policy(policy) -> Callable[[TensorDictBase], TensorDictBase]:
    """A TorchRL actor as it is (:func:`run_first_episodes` runs it deterministically on its device), or a plain
    ``obs [1, 10] -> action`` callable as a TensorDict policy."""
    if isinstance(policy, TensorDictModuleBase):
        return policy
    if not callable(policy):
        raise TypeError(
            f"policy must be callable (obs -> action) or a TorchRL actor, got {type(policy).__name__}"
        )

    def act(td: TensorDictBase) -> TensorDictBase:
        action = torch.as_tensor(policy(td["observation"]))
        if action.numel() != 4:
            raise ValueError(f"policy must return 4 action values, got shape {tuple(action.shape)}")
        return td.set("action", action.reshape(1, 4).to(torch.float32))

    return act


def _with_obstacle(td: TensorDictBase, snapshot: dict[str, torch.Tensor]) -> TensorDictBase:
    """``td`` with its observation showing the obstacle that ``set_obstacle`` placed after the reset."""
    observation = td["observation"].clone()
    for column, value in (
        ("obstacle_x", snapshot["obstacle_position"]),
        ("obstacle_vx", snapshot["obstacle_velocity"]),
    ):
        first = OBSERVATION_LAYOUT.index(column)  # x, then y
        observation[:, first : first + 2] = value.to(observation)
    return td.set("observation", observation)


def run_episode(
    env: ViaPointEnv,
    policy,
    *,
    max_steps: int = 50,
    seed: int | None = None,
    obstacle: tuple | None = None,
) -> Episode:
    """Reset ``env`` and run ``policy`` until the episode ends or ``max_steps`` macro steps have passed.

    The loop is :func:`envs.episodes.run_first_episodes`, the one the trainers' evaluation runs; this adds a
    snapshot after the reset and after every step.

    Parameters
    ----------
    env : ViaPointEnv
        A single environment, ``batch_size=[1]`` (``make_env(..., num_envs=1)``).
    policy : callable or TensorDictModule
        ``obs [1, 10] -> action [1, 4]`` in [-1, 1] (e.g. ``lambda obs: torch.zeros(1, 4)``, the nominal
        motion), or a TorchRL actor such as the trainer's, which is run in deterministic mode.
    max_steps : int
        Macro steps at most; the environment truncates at its ``t_max`` anyway.
    seed : int, optional
        Reseeds ``env`` before the reset, so the same seed gives the same start and obstacle.
    obstacle : (position, velocity), optional
        Places the obstacle by hand after the reset (see :meth:`ViaPointEnv.set_obstacle`); velocity may be
        None for a resting obstacle.

    Returns
    -------
    Episode
    """
    if not isinstance(env, ViaPointEnv):
        raise TypeError(f"env must be a ViaPointEnv, got {type(env).__name__}")
    if env.batch_size != torch.Size([1]):
        raise ValueError(
            f"run_episode records one episode: env must have batch_size [1] (make_env(..., num_envs=1)), "
            f"got {list(env.batch_size)}"
        )
    policy = _as_policy(policy)
    snapshots = []

    def start(td: TensorDictBase) -> TensorDictBase:
        if obstacle is not None:
            env.set_obstacle(*obstacle)
            td = _with_obstacle(td, env.snapshot(0))
        snapshots.append(env.snapshot(0))
        return td

    rollout = run_first_episodes(
        env,
        policy,
        max_steps=max_steps,
        seed=seed,
        on_reset=start,
        on_step=lambda transition: snapshots.append(env.snapshot(0)),
    )[0]  # [n_steps]: one environment, which stops at its first episode's end
    return Episode(
        snapshots=tuple(snapshots),
        actions=rollout["action"].clamp(-1.0, 1.0),
        rewards={key: rollout["next", key][:, 0] for key in ("reward", *env.term_keys)},
    )


def _check_episode(env, episode) -> None:
    if not isinstance(env, ViaPointEnv):
        raise TypeError(f"env must be a ViaPointEnv, got {type(env).__name__}")
    if not isinstance(episode, Episode):
        raise TypeError(
            f"episode must be an envs.render.Episode (from run_episode), got {type(episode).__name__}"
        )


def _moment(episode: Episode, t: float):
    """The step (its snapshot's index), trail and instant to draw for time ``t`` of ``episode``."""
    step = episode.locate(t)
    return step, (episode.trail(step) if step > 0 else None), (t if step > 0 else None)


def _outcome(episode: Episode) -> str:
    vias = f"{episode.n_steps} via point{'s' * (episode.n_steps != 1)}"
    return f"{episode.outcome} after {vias}, return {episode.episode_return:.2f}"


def plot_episode(
    env: ViaPointEnv,
    episode: Episode,
    times: Sequence[float] | None = None,
    axes=None,
    *,
    n_std: float = 2.0,
    title: str | None = None,
) -> np.ndarray:
    """An episode at four instants as a 2 x 2 grid (thesis Figures 4.4-4.19).

    Parameters
    ----------
    env : ViaPointEnv
        The environment the episode ran in.
    episode : Episode
        From :func:`run_episode`.
    times : four floats, optional
        Instants in demonstration durations, within ``[0, episode.duration]``; default: a quarter, half and
        three quarters of the episode, and its end.
    axes : 2 x 2 Axes, optional
    title : str, optional
        Figure title; default: the primitive, the phase, the demonstrations and the episode's outcome.

    Returns
    -------
    axes : ndarray of Axes, shape (2, 2)
    """
    _check_episode(env, episode)
    times = [episode.duration * f for f in (0.25, 0.5, 0.75, 1.0)] if times is None else list(times)
    if len(times) != 4:
        raise ValueError(f"times must hold 4 instants for the 2 x 2 grid, got {len(times)}")
    if axes is None:
        _, axes = plt.subplots(2, 2, figsize=_GRID_FIGSIZE, layout="constrained")
    axes = np.asarray(axes, dtype=object).reshape(2, 2)
    for t, ax in zip(times, axes.flat):
        step, trail, instant = _moment(episode, float(t))
        render_state(env, episode.snapshots[step], ax, t=instant, trail=trail, n_std=n_std, show_legend=False)
    for ax in axes[0]:  # the panels share their axes: label the outer ones only
        ax.set_xlabel("")
    for ax in axes[:, 1]:
        ax.set_ylabel("")
    fig = axes[0, 0].figure
    if title is None:
        title = f"{type(env.mp).__name__}, {env.phase.name} phase, {env.demos.name}: {_outcome(episode)}"
    fig.suptitle(title)
    hp.legend(fig, list(axes.flat), loc="outside lower center", ncols=3)
    return axes


def plot_episode_path(
    env: ViaPointEnv,
    episode: Episode,
    ax: Axes | None = None,
    *,
    n_std: float = 2.0,
    title: str | None = None,
) -> Axes:
    """A whole episode in one panel: the path, every target via point, the obstacle at the start and end.

    The compact view for comparing cells side by side (one panel per MP x phase on the same scene); the
    obstacle is drawn hollow where it started, filled where it was when the episode ended, and its track
    between them dotted. Via points outside the nominal 95 % ellipse at their phase (r_sim < 0) are drawn hollow.

    Parameters
    ----------
    env : ViaPointEnv
        The environment the episode ran in.
    episode : Episode
        From :func:`run_episode`, at least one macro step.
    ax : Axes, optional
    n_std : float
        Band radius of the demonstrations, in standard deviations.
    title : str, optional
        Default: the outcome, the number of via points and the return.

    Returns
    -------
    ax : Axes
    """
    _check_episode(env, episode)
    if episode.n_steps == 0:
        raise ValueError("episode has no macro step to draw; run_episode records at least one")
    if ax is None:
        _, ax = plt.subplots(figsize=_STATE_FIGSIZE, layout="constrained")
    first, last = episode.snapshots[0], episode.snapshots[-1]
    _draw_background(env, last, ax, n_std)
    radii = _numpy(last["obstacle_radii"])
    start, end = _numpy(first["obstacle_position"]), _numpy(last["obstacle_position"])
    ax.add_patch(Ellipse(tuple(start), *(2.0 * radii), fill=False, ec=C["obstacle"], lw=1.2, ls="--",
                         zorder=_Z_LINE, label="obstacle at the start"))  # fmt: skip
    ax.add_patch(Ellipse(tuple(end), *(2.0 * radii), fc=C["obstacle"], ec=C["obstacle"], alpha=0.35,
                         lw=1.5, zorder=_Z_LINE, label="obstacle at the end"))  # fmt: skip
    ax.plot(*np.stack([start, end]).T, color=C["obstacle"], ls=":", lw=1.5, zorder=_Z_LINE)
    ax.plot(*episode.trail(episode.n_steps + 1).T, color=C["particle"], lw=1.5, zorder=_Z_LINE, label="path")
    targets = torch.stack([snap["via_y"][1] for snap in episode.snapshots[1:]])  # [n_steps, 2]
    phases = torch.stack([snap["via_z"][1] for snap in episode.snapshots[1:]])  # [n_steps]
    with torch.no_grad():
        phases, targets = phases.to(env.mp.dtype), targets.to(env.mp.dtype)
        d2 = hvmp.mahalanobis(targets, env.mp.mean(phases), env.mp.cov(phases), squared=True)
        inside = d2 <= env.threshold
    for mask, face, edge, where in (
        (inside, None, "white", "inside"),
        (~inside, "white", C["via"], "outside"),
    ):
        if bool(mask.any()):
            hp.plot_points(targets[mask], ax, C["via"], face=face, edge=edge, edge_width=1.6,
                           label=f"via points {where} the nominal {env.config.confidence:.0%} ellipse")  # fmt: skip
    if episode.collision:
        hp.plot_points(last["position"], ax, "black", marker="X", size=15, above=0.2, label="collision")
    ax.set_title(_outcome(episode) if title is None else title, fontsize="medium")
    return ax


def episode_times(episode: Episode, frames_per_step: int) -> list[float]:
    """The instants a GIF shows: the start, then ``frames_per_step`` evenly spaced ones per macro step, the
    last at the step's end."""
    if isinstance(frames_per_step, bool) or not isinstance(frames_per_step, int) or frames_per_step < 1:
        raise ValueError(f"frames_per_step must be a positive integer, got {frames_per_step!r}")
    times = [0.0]
    for before, after in zip(episode.snapshots[:-1], episode.snapshots[1:]):
        t0, t1 = float(before["t"]), float(after["t"])
        times += [t0 + (t1 - t0) * (f + 1) / frames_per_step for f in range(frames_per_step - 1)] + [t1]
    return times


def _animation(
    env: ViaPointEnv, episode: Episode, frames_per_step: int, dpi: float, n_std: float
) -> tuple[Figure, list[float], Callable[[float], None]]:
    """The animation's figure on an Agg canvas (whatever pyplot's backend), its instants, and ``show(t)``,
    which redraws what moves for instant ``t``.

    The background (arena, demonstrations) and the legend are drawn once, the layout is then fixed, so the axes
    keep still from frame to frame while the title changes.
    """
    times = episode_times(episode, frames_per_step)
    fig = Figure(figsize=_STATE_FIGSIZE, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _draw_background(env, episode.snapshots[0], ax, n_std)
    background = set(ax.get_children())
    conditioned = [_recondition(env, snapshot) for snapshot in episode.snapshots]

    def dynamic() -> list:
        return [artist for artist in ax.get_children() if artist not in background]

    def draw(t: float) -> list:
        """Draw instant ``t`` over the background; returns the artists it added."""
        step, trail, instant = _moment(episode, t)
        snapshot, cond = episode.snapshots[step], conditioned[step]
        _draw_instant(env, snapshot, ax, *_instant(env, snapshot, instant, cond), cond, trail, n_std)
        return dynamic()

    # One legend for the whole animation, from instants that between them show every kind of artist (the
    # last step's planned rest can vanish at its end, a collision shows only there), each label taken from
    # one instant only; then the layout is fixed.
    for t in sorted({times[1], times[-frames_per_step], times[-1]}):
        kept = set(dynamic())
        seen = {artist.get_label() for artist in kept}
        for artist in draw(t):
            if artist not in kept and artist.get_label() in seen:
                artist.remove()
    background.add(hp.legend(ax, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0))
    fig.canvas.draw()
    fig.set_layout_engine("none")

    def show(t: float) -> None:
        for artist in dynamic():
            artist.remove()
        draw(t)

    return fig, times, show


def episode_frames(
    env: ViaPointEnv,
    episode: Episode,
    *,
    frames_per_step: int = 4,
    dpi: float = 60.0,
    n_std: float = 2.0,
) -> np.ndarray:
    """An episode's animation as RGB frames, e.g. for a logger's video (TorchRL's ``log_video``).

    The frames are those of :func:`save_gif` without its pause, each drawn on an Agg canvas and read from its
    pixel buffer.

    Parameters
    ----------
    env, episode
        As for :func:`plot_episode`.
    frames_per_step : int
        Instants per macro step (:func:`episode_times`).
    dpi : float
        Resolution: a frame is ``9 x 5.2`` inches, 540 x 312 pixels at 60 dpi.
    n_std : float
        Band radius of the demonstrations and the conditioned primitive, in standard deviations.

    Returns
    -------
    frames : ndarray of uint8, shape (1 + frames_per_step * episode.n_steps, 3, H, W)
        Time, channel (RGB), height, width: the start, then ``frames_per_step`` instants per macro step.
    """
    _check_episode(env, episode)
    fig, times, show = _animation(env, episode, frames_per_step, dpi, n_std)
    frames = []
    for t in times:
        show(t)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())  # [H, W, RGB]; drop alpha
    return np.stack(frames).transpose(0, 3, 1, 2)


def save_gif(
    env: ViaPointEnv,
    episode: Episode,
    path: str | Path,
    *,
    frames_per_step: int = 6,
    fps: float = 6.0,
    pause: float = 1.0,
    dpi: float = 80.0,
    n_std: float = 2.0,
) -> Path:
    """Animate an episode and write it as a GIF with matplotlib's ``PillowWriter``.

    The background (arena, demonstrations) is drawn once; each frame redraws what moves.

    Parameters
    ----------
    env, episode
        As for :func:`plot_episode`.
    path : str or Path
        Where the GIF goes.
    frames_per_step : int
        Instants per macro step (:func:`episode_times`); with the start, the GIF holds
        ``1 + frames_per_step * episode.n_steps`` frames.
    fps : float
        Frames per second.
    pause : float
        Seconds the last frame is held before the GIF loops (Pillow stores it as one longer frame).
    dpi : float
        Resolution: a frame is ``9 x 5.2`` inches, 720 x 416 pixels at 80 dpi.

    Returns
    -------
    Path
        ``path``.
    """
    _check_episode(env, episode)
    if not (fps > 0 and pause >= 0):
        raise ValueError(f"fps must be positive and pause non-negative, got fps={fps!r}, pause={pause!r}")
    path = Path(path)
    fig, times, show = _animation(env, episode, frames_per_step, dpi, n_std)
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, path, dpi):
        for t in times:
            show(t)
            writer.grab_frame()
        # repeats of the last frame hold it: Pillow merges identical frames and adds up their durations
        for _ in range(round(pause * fps)):
            writer.grab_frame()
    return path
