"""Figure recipes: functions that build a whole figure of several panels from the artists.

Most redraw a figure of the thesis: :func:`plot_dofs` (Fig. 2.2), :func:`compare_promp_vmp` (Fig. 2.3),
:func:`plot_vmp_parts` (Fig. 2.4), :func:`compare_dofs` (Fig. 2.5) and :func:`plot_phases` (Fig. 3.2).
Each draws into a given grid of ``axes`` (else a new figure) and returns it as an array.
:func:`figure_to_array` renders a finished figure to pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.figure import Figure

from hvmp.phase import Phase, make_phase
from hvmp.plot._artists import line_band, plot_demos, plot_mp, plot_points, plot_via
from hvmp.plot._inputs import (
    _grid,
    _is_conditioned,
    _moments,
    _numpy,
    _positions,
    _require_2d,
    _single,
    _thin,
    _via_arrays,
)
from hvmp.plot._style import _ROLES, _Z_DEMO, _Z_MARKER, _Z_MEAN, COLORS, _fmt_n_std, _task_legend, legend
from hvmp.promp import ProMP
from hvmp.vmp import VMP

__all__ = [
    "compare_dofs",
    "compare_promp_vmp",
    "figure_to_array",
    "plot_dofs",
    "plot_phases",
    "plot_vmp_parts",
]


def _new_grid(axes, nrows: int, ncols: int, figsize) -> np.ndarray:
    """``axes`` as an ``[nrows, ncols]`` array, or a new figure of that shape."""
    if axes is None:
        _, axes = plt.subplots(nrows, ncols, figsize=figsize, layout="constrained", squeeze=False)
        return axes
    axes = np.asarray(axes, dtype=object)
    if axes.size != nrows * ncols:
        raise ValueError(f"axes must hold {nrows * ncols} axes ({nrows} x {ncols}), got {axes.size}")
    return axes.reshape(nrows, ncols)


# ---------------------------------------------------------------------------------------------------------
# primitives in task space, side by side
# ---------------------------------------------------------------------------------------------------------
def compare_promp_vmp(
    demos, z_via, y_via, axes=None, *, promp: ProMP | None = None, vmp: VMP | None = None, n_std: float = 2.0
) -> np.ndarray:
    """ProMP and VMP conditioned on the same via points, side by side (thesis Figure 2.3).

    For a via point outside the demonstrations the ProMP's conditioned mean collapses (its weights are
    dragged far from any demonstration), while the VMP bends its elementary trajectory ``h`` and keeps the
    demonstrated shape.

    Parameters
    ----------
    demos : Demonstrations or tensor, shape (n_demos, n_steps, 2)
    z_via : array-like, shape (n_via,)
    y_via : array-like, shape (n_via, 2)
    axes : two Axes, optional
    promp, vmp : optional
        Learned primitives to use; default: learned from ``demos`` with the default settings.

    Returns
    -------
    axes : ndarray of Axes, shape (2,)
    """
    pos = torch.as_tensor(_positions(demos), dtype=torch.get_default_dtype())
    axes = _new_grid(axes, 1, 2, (10.0, 4.6)).reshape(-1)
    promp = ProMP.from_demos(pos) if promp is None else _single(promp)
    vmp = VMP.from_demos(pos) if vmp is None else _single(vmp)
    z, y = _via_arrays(vmp, z_via, y_via)
    for ax, mp in zip(axes, (promp, vmp)):
        cond = mp.condition(z, y)
        plot_demos(pos, ax, show_legend=False)
        plot_mp(cond, ax, n_std=n_std, show_legend=False)
        plot_via(y, ax, z_via=z, nominal=mp, confidence=vmp.confidence, show_legend=False)
        if isinstance(mp, VMP):
            ax.set_title("VMP: f conditioned" if bool(cond.inside) else "VMP: h bent, f keeps its shape")
        else:
            ax.set_title("ProMP")
    # the panels share their content: one legend under both, and the same limits
    _share_limits(axes)
    legend(axes[0].figure, axes, loc="outside lower center", ncols=4)
    return axes


def _share_limits(axes) -> None:
    """Give task-space panels the union of their limits, so the same point sits at the same place."""
    boxes = np.array([[*ax.get_xlim(), *ax.get_ylim()] for ax in axes])
    x0, x1, y0, y1 = boxes[:, 0].min(), boxes[:, 1].max(), boxes[:, 2].min(), boxes[:, 3].max()
    for ax in axes:
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)


# ---------------------------------------------------------------------------------------------------------
# primitives per DoF over phase
# ---------------------------------------------------------------------------------------------------------
def plot_dofs(
    mp: ProMP | VMP,
    demos=None,
    axes=None,
    *,
    nominal: ProMP | VMP | None = None,
    z_via=None,
    y_via=None,
    n_std: float = 2.0,
    dof_names: Sequence[str] | None = None,
    show_legend: bool = True,
) -> np.ndarray:
    """One panel per DoF over phase: demonstrations, the nominal and the conditioned band (thesis Figure 2.2).

    Parameters
    ----------
    mp : ProMP or VMP, unbatched
        Drawn blue and dashed when conditioned, green otherwise.
    demos : Demonstrations or tensor, shape (n_demos, n_steps, n_dof), optional
        Drawn as thin light green lines over their phase grid.
    axes : n_dof Axes, optional
    nominal : ProMP or VMP, optional
        The unconditioned primitive, drawn green under ``mp``.
    z_via, y_via : array-like, shapes (n_via,) and (n_via, n_dof), optional
        Via points, drawn pink.
    dof_names : sequence of str, optional
        Axis labels (default: x, y, z for up to three DoF, else q1, q2, ...).

    Returns
    -------
    axes : ndarray of Axes, shape (n_dof,)
    """
    mp = _single(mp)
    d = mp.n_dof
    default_names = list("xyz")[:d] if d <= 3 else [f"q{i + 1}" for i in range(d)]
    names = default_names if dof_names is None else list(dof_names)
    if len(names) != d:
        raise ValueError(f"dof_names must name {d} DoF, got {len(names)}")
    axes = _new_grid(axes, 1, d, (4.2 * d, 3.2)).reshape(-1)
    z = _grid(mp, 200)
    zs = _numpy(z)
    if demos is not None:
        pos = _positions(demos)
        if pos.shape[-1] != d:
            raise ValueError(f"demos have {pos.shape[-1]} DoF but mp has {d}")
        steps = _thin(pos.shape[1], 300)
        phase = np.linspace(0.0, 1.0, pos.shape[1])[steps]
        for dof, ax in enumerate(axes):
            for i, demo in enumerate(pos[:, steps, dof]):
                ax.plot(
                    phase,
                    demo,
                    color=COLORS["demo"],
                    lw=0.9,
                    zorder=_Z_DEMO,
                    label="demonstrations" if i == 0 else None,
                )
    layers = [(mp, "conditioned" if _is_conditioned(mp) else "nominal")]
    if nominal is not None:
        layers.insert(0, (_single(nominal), "nominal"))
    for prim, role in layers:
        mean, cov = _moments(prim, z)
        std = np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0.0, None))
        color, band_color, linestyle, name = _ROLES[role]
        for dof, ax in enumerate(axes):
            line_band(
                zs,
                mean[:, dof],
                n_std * std[:, dof],
                ax,
                color=color,
                band_color=band_color,
                edgecolor=color if role != "nominal" else None,
                linestyle=linestyle,
                label=f"{name}: mean ± {_fmt_n_std(n_std)}",
            )
    if y_via is not None:
        if z_via is None:
            raise ValueError("z_via is needed to place y_via on the phase axis")
        zv, yv = (_numpy(a) for a in _via_arrays(mp, z_via, y_via))
        for dof, ax in enumerate(axes):
            plot_points(np.stack([zv, yv[:, dof]], -1), ax, COLORS["via"], label="via point")
    for ax, name in zip(axes, names):
        ax.set_xlabel("phase z")
        ax.set_ylabel(name)
        ax.set_xlim(0.0, 1.0)
    if show_legend:
        legend(axes[0])
    return axes


def compare_dofs(
    demos, z_via, y_via, axes=None, *, promp: ProMP | None = None, vmp: VMP | None = None, n_std: float = 2.0
) -> np.ndarray:
    """Per-DoF panels of ProMP (top row) and of VMP's shape term f (bottom row) for the same via points.

    Thesis Figure 2.5: for a far via point the ProMP's conditioned distribution leaves the demonstrations,
    while VMP's f stays at the demonstrated shape (only its variance shrinks). The bottom row shows ``f``
    alone, the demonstrations minus the nominal elementary trajectory ``h``, as the thesis does.

    Parameters
    ----------
    demos, z_via, y_via, promp, vmp, n_std
        As for :func:`compare_promp_vmp`.
    axes : 2 x n_dof Axes, optional

    Returns
    -------
    axes : ndarray of Axes, shape (2, n_dof)
    """
    pos = torch.as_tensor(_positions(demos), dtype=torch.get_default_dtype())
    d = pos.shape[-1]
    axes = _new_grid(axes, 2, d, (4.2 * d, 6.0))
    promp = ProMP.from_demos(pos) if promp is None else _single(promp)
    vmp = VMP.from_demos(pos) if vmp is None else _single(vmp)
    z, y = _via_arrays(vmp, z_via, y_via)
    phases = torch.linspace(0.0, 1.0, pos.shape[1], dtype=vmp.dtype, device=vmp.device)
    with torch.no_grad():
        cond_promp, cond_vmp = promp.condition(z, y), vmp.condition(z, y)
        f_demos = pos.to(vmp.device, vmp.dtype) - vmp.elementary(phases)
        f_via = cond_vmp.shape.mean(z)  # what f was conditioned on: through the via point, or its own mean
    plot_dofs(cond_promp, pos, axes[0], nominal=promp, z_via=z, y_via=y, n_std=n_std)
    plot_dofs(
        cond_vmp.shape,
        f_demos,
        axes[1],
        nominal=vmp.shape,
        z_via=z,
        y_via=f_via,
        n_std=n_std,
        show_legend=False,
    )
    for ax in axes[0]:
        ax.set_title(f"ProMP: {ax.get_ylabel()}")
    for ax in axes[1]:
        ax.set_title(f"VMP shape term f: {ax.get_ylabel()}")
        ax.set_ylabel(f"f, {ax.get_ylabel()}")
    return axes


def plot_vmp_parts(conditioned: VMP, demos, axes=None, *, n_std: float = 2.0) -> np.ndarray:
    """A conditioned VMP split into its two parts (thesis Figure 2.4), in task space.

    Left, the shape term ``f``: the demonstrations minus the nominal straight-line ``h`` and the conditioned
    ``f``. Right, the elementary trajectory ``h``: the nominal line from the mean start to the mean goal and
    the conditioned ``h`` through its knots. For a via point outside the demonstrations ``h`` bends through
    ``h_via = y_via - f(z_via)`` while ``f`` keeps its shape and only narrows; inside, ``h`` stays straight
    and ``f`` bends.

    Parameters
    ----------
    conditioned : VMP
        Unbatched, from :meth:`VMP.condition`; its via points are the interior knots of ``h``.
    demos : Demonstrations or tensor, shape (n_demos, n_steps, 2)
        The demonstrations it was learned from.

    Returns
    -------
    axes : ndarray of Axes, shape (2,)
    """
    if not isinstance(conditioned, VMP) or conditioned.inside is None:
        raise TypeError("conditioned must be a VMP returned by VMP.condition (it has via points)")
    cond = _single(conditioned)
    _require_2d(cond.n_dof, "conditioned")
    pos = _positions(demos)
    axes = _new_grid(axes, 1, 2, (10.0, 4.6)).reshape(-1)
    # the nominal h as VMP.from_demos builds it: the straight line from the mean start to the mean goal
    start, goal = pos[:, 0].mean(0), pos[:, -1].mean(0)
    phase = np.linspace(0.0, 1.0, pos.shape[1])[:, None]
    h_nominal = start + phase * (goal - start)  # [n_steps, 2]
    knot_y = _numpy(cond.knot_y)
    z_via = cond.knot_z[1:-1]
    with torch.no_grad():
        y_via = _numpy(cond.mean(z_via))  # the conditioned mean passes through every via point
        f_via = _numpy(cond.shape.mean(z_via))
    band = f"mean ± {_fmt_n_std(n_std)}"

    ax_f, ax_h = axes
    plot_demos(pos - h_nominal, ax_f, band=True, n_std=n_std, start_goal=False, label="f of demonstrations",
               show_legend=False)  # fmt: skip
    plot_mp(
        cond.shape, ax_f, n_std=n_std, role="conditioned", label=f"conditioned f: {band}", show_legend=False
    )
    plot_points(f_via, ax_f, COLORS["via"], edge_width=1.0, label="f at the via phase")
    ax_f.set_title("shape term f = y − h")
    # f is narrow next to the whole motion: widen its limits, not its box, so both panels keep their size
    ax_f.set_aspect("equal", adjustable="datalim")

    plot_demos(pos, ax_h, mean=False, show_legend=False)
    ax_h.plot(*h_nominal.T, color=COLORS["demo_mean"], lw=2.0, zorder=_Z_MEAN, label="nominal h")
    ax_h.plot(*knot_y.T, color=COLORS["conditioned"], ls="--", lw=2.0, marker="s", ms=5, zorder=_Z_MEAN,
              label="conditioned h (knots)")  # fmt: skip
    arrow = {"arrowstyle": "->", "color": "0.35", "lw": 1.2}
    for h_point, y_point in zip(knot_y[1:-1], y_via):
        # what f adds on top of h at the via phase to reach the via point
        ax_h.annotate("", xy=y_point, xytext=h_point, arrowprops=arrow, zorder=_Z_MARKER)
    if len(y_via):
        ax_h.plot([], [], color=arrow["color"], lw=arrow["lw"], label="+ f at the via phase")
    plot_via(y_via, ax_h, show_legend=False)
    ax_h.set_title("elementary trajectory h, " + ("unchanged" if bool(cond.inside) else "bent"))
    for ax in axes:
        _task_legend(ax, below=True)
    return axes


# ---------------------------------------------------------------------------------------------------------
# phases
# ---------------------------------------------------------------------------------------------------------
_PHASE_TITLES = {"linear": "linear", "relu": "ReLU", "sigmoid": "sigmoid", "exp": "exponential"}


def _speed_label(factor: float) -> str:
    return "α = α_s" if factor == 1 else f"α = {factor:g} α_s"


def plot_phases(
    speeds: Sequence[float] = (0.5, 1.0, 2.0),
    axes=None,
    *,
    phases: Sequence[str | Phase] = ("linear", "relu", "sigmoid", "exp"),
    switch_time: float = 0.3,
    t_max: float = 2.2,
) -> np.ndarray:
    """The phase functions for several speeds (top row) and with the speed switched mid-way (bottom row).

    Thesis Figure 3.2. Speeds are multiples of each phase's standard speed ``alpha_s``, the one that
    reaches phase 0.99 at t = 1, so the columns compare like with like. In the bottom row every curve runs at
    ``alpha_s`` until ``switch_time`` and then at its own speed, with the offset ``t0`` of eqs. 3.14, 3.16
    and 3.18 keeping the phase continuous. The linear phase ignores alpha (``z = t``), drawn once.

    Parameters
    ----------
    speeds : sequence of float
        Speed factors, ``alpha = factor * alpha_s``.
    axes : Axes, 2 x len(phases), optional
    phases : sequence of str or Phase
    switch_time : float
        When the bottom row switches speed, in demonstration durations.
    t_max : float
        End of the time axis.

    Returns
    -------
    axes : ndarray of Axes, shape (2, len(phases))
    """
    speeds = [float(s) for s in speeds]
    if not speeds or min(speeds) <= 0:
        raise ValueError(f"speeds must be positive factors of alpha_s, got {speeds!r}")
    if not 0.0 < switch_time < t_max:
        raise ValueError(f"switch_time must lie in (0, t_max={t_max}), got {switch_time!r}")
    phases = [make_phase(p) for p in phases]
    axes = _new_grid(axes, 2, len(phases), (3.2 * len(phases), 5.6))
    t = torch.linspace(0.0, t_max, 400, dtype=torch.float64)
    colors = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(speeds)))
    for col, phase in enumerate(phases):
        a_s = phase.alpha_standard
        top, bottom = axes[0, col], axes[1, col]
        z_switch = phase.phase(torch.tensor(switch_time, dtype=torch.float64), 0.0, a_s)
        for factor, color in zip(
            speeds if phase.uses_alpha else [1.0], colors if phase.uses_alpha else ["k"]
        ):
            label = _speed_label(factor) if phase.uses_alpha else "z = t (α ignored)"
            alpha = factor * a_s
            top.plot(t, phase.phase(t, 0.0, alpha), color=color, lw=1.8, label=label)
            # run at alpha_s up to the switch, then at alpha from an offset that continues the phase
            t0 = phase.offset(z_switch, switch_time, alpha)
            switched = torch.where(t < switch_time, phase.phase(t, 0.0, a_s), phase.phase(t, t0, alpha))
            bottom.plot(t, switched, color=color, lw=1.8, label=label)
        bottom.axvline(switch_time, color="0.5", ls=":", lw=1.2, label="speed switch")
        top.set_title(_PHASE_TITLES.get(phase.name, phase.name))
        bottom.set_title("modified " + _PHASE_TITLES.get(phase.name, phase.name))
        for ax in (top, bottom):
            ax.set_xlim(0.0, t_max)
            ax.set_ylim(-0.02, 1.05)
            ax.axhline(1.0, color="0.85", lw=0.8, zorder=0)
            ax.set_xlabel("time t (demonstration durations)")
        top.set_ylabel("phase z")
        bottom.set_ylabel("phase z")
    for ax in axes[:, 1:].flat:  # one y label per row is enough when the axes are the same
        ax.set_ylabel("")
    legend(axes[0, 0].figure, list(axes.flat), loc="outside lower center", ncols=len(speeds) + 2)
    return axes


# ---------------------------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------------------------
def figure_to_array(fig: Figure) -> np.ndarray:
    """The rendered figure as an RGBA image ``[height, width, 4]`` of uint8 (for tests and GIF frames)."""
    if not hasattr(fig.canvas, "buffer_rgba"):  # a non-Agg canvas: render through Agg instead
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba()).copy()
