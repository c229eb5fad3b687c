"""Pictures of primitives and phases in the thesis's figure language (matplotlib only).

Import it explicitly (``import hvmp.plot``): ``import hvmp`` stays free of matplotlib. One colour code runs
through every figure, the legend of thesis section 4.2: demonstrations light green with a dark green mean,
conditioned primitives blue and dashed, via points pink, the 95 % confidence ellipse of the nominal primitive
light blue, the start a hollow circle and the goal a red star. ``COLORS`` holds it, so the environment
render and the training curves built on these helpers speak the same language.

=========================  ================================================================  ==========
function                   draws                                                             thesis
=========================  ================================================================  ==========
:func:`plot_demos`         demonstrations, their mean and (optionally) their band            Fig. 2.1
:func:`plot_mp`            a primitive's mean and its +/- n_std band in task space           Fig. 2.1
:func:`plot_via`           via points, with the nominal confidence ellipse at each           Fig. 4.4
:func:`plot_dofs`          one panel per DoF over phase: nominal vs conditioned              Fig. 2.2
:func:`compare_promp_vmp`  ProMP and VMP conditioned on the same via points, side by side    Fig. 2.3
:func:`plot_vmp_parts`     a conditioned VMP split into its shape term f and elementary h    Fig. 2.4
:func:`compare_dofs`       per-DoF ProMP vs the shape term f of VMP                          Fig. 2.5
:func:`plot_phases`        the phase functions for several speeds, and a speed switch        Fig. 3.2
=========================  ================================================================  ==========

Building blocks for other figures: :func:`task_band` (the region a trajectory distribution covers),
:func:`line_band` (a line with a band over a 1-D axis), :func:`confidence_ellipse`, :func:`plot_start_goal`,
:func:`legend` (merges a band and its line into one entry) and :func:`figure_to_array`.

Every function draws into ``ax``/``axes`` when given (else into a new figure), returns the axes, and never
calls ``plt.show()``; all of them work with the Agg backend.

>>> import matplotlib
>>> matplotlib.use("Agg")
>>> import hvmp, hvmp.plot
>>> demos = hvmp.data.load_dataset("angle").standardize()
>>> axes = hvmp.plot.compare_promp_vmp(demos, z_via=[0.5], y_via=[[0.9, 0.3]])
>>> [ax.get_title() for ax in axes]
['ProMP', 'VMP: h bent, f keeps its shape']
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.patches import Ellipse

from hvmp.data import Demonstrations
from hvmp.phase import Phase, make_phase
from hvmp.promp import ProMP
from hvmp.similarity import chi2_quantile
from hvmp.vmp import VMP

__all__ = [
    "COLORS",
    "compare_dofs",
    "compare_promp_vmp",
    "confidence_ellipse",
    "figure_to_array",
    "legend",
    "line_band",
    "plot_demos",
    "plot_dofs",
    "plot_mp",
    "plot_phases",
    "plot_points",
    "plot_start_goal",
    "plot_via",
    "plot_vmp_parts",
    "task_band",
]

#: The colours of the thesis's figure legend (section 4.2), by role.
COLORS: dict[str, str] = {
    "demo": "#a1d99b",  # demonstration trajectories, light green
    "demo_band": "#74c476",  # their distribution, light green area (drawn translucent)
    "demo_mean": "#006d2c",  # their mean, dark green
    "conditioned": "#2166ac",  # conditioned mean, blue (dashed)
    "conditioned_band": "#4393c3",  # conditioned distribution, blue area
    "imagined": "#807dba",  # the not yet executed rest of a conditioned distribution, purple
    "via": "#f768a1",  # via points, pink
    "via_outside": "#7a0177",  # the edge of a via point outside the confidence ellipse
    "confidence": "#5ec8f0",  # 95 % confidence ellipse of the nominal MP, light blue
    "start": "black",  # hollow circle
    "goal": "#e31a1c",  # red star
    "obstacle": "#e31a1c",  # red ellipse
    "particle": "#99000d",  # the robot, deep red
    "arena": "#cb181d",  # environment boundary; the obstacle start box is dashed
}

#: How a primitive is drawn in each role: line colour, band colour, line style, legend name.
_ROLES = {
    "nominal": (COLORS["demo_mean"], COLORS["demo_band"], "-", "nominal MP"),
    "conditioned": (COLORS["conditioned"], COLORS["conditioned_band"], "--", "conditioned MP"),
    "imagined": (COLORS["imagined"], COLORS["imagined"], "--", "planned rest"),
}

# draw order, back to front: bands under demonstrations under means under markers
_Z_BAND, _Z_DEMO, _Z_MEAN, _Z_ELLIPSE, _Z_MARKER = 1.0, 2.0, 3.0, 4.0, 5.0
_BAND_ALPHA = 0.3
_TASK_FIGSIZE = (7.5, 4.5)


# ---------------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------------
def _numpy(x) -> np.ndarray:
    """Any tensor or array-like as a float64 numpy array (detached, on the CPU)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _new_axes(ax: Axes | None, figsize=_TASK_FIGSIZE) -> Axes:
    if ax is not None:
        return ax
    _, ax = plt.subplots(figsize=figsize, layout="constrained")
    return ax


def _new_grid(axes, nrows: int, ncols: int, figsize) -> np.ndarray:
    """``axes`` as an ``[nrows, ncols]`` array, or a new figure of that shape."""
    if axes is None:
        _, axes = plt.subplots(nrows, ncols, figsize=figsize, layout="constrained", squeeze=False)
        return axes
    axes = np.asarray(axes, dtype=object)
    if axes.size != nrows * ncols:
        raise ValueError(f"axes must hold {nrows * ncols} axes ({nrows} x {ncols}), got {axes.size}")
    return axes.reshape(nrows, ncols)


def _task_legend(ax: Axes, below: bool = False) -> None:
    # outside the axes: a task-space picture has no corner free of trajectories
    if below:
        legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=2)
    else:
        legend(ax, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def _task_axes(ax: Axes) -> None:
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    # equal units, so a distance (and an ellipse) looks the same in every direction; the box adapts
    # rather than the limits, which keeps the view on the data
    ax.set_aspect("equal", adjustable="box")


def _positions(demos) -> np.ndarray:
    """Demonstrations (object, tensor or array) as a numpy array ``[n_demos, n_steps, n_dof]``."""
    pos = _numpy(demos.positions if isinstance(demos, Demonstrations) else demos)
    if pos.ndim != 3:
        raise ValueError(f"demos must have shape [n_demos, n_steps, n_dof], got {pos.shape}")
    return pos


def _require_2d(n_dof: int, what: str) -> None:
    if n_dof != 2:
        raise ValueError(
            f"{what} has {n_dof} DoF; task-space plots need 2 (use plot_dofs for per-DoF panels)"
        )


def _thin(n: int, at_most: int) -> np.ndarray:
    """Indices of at most ``at_most`` evenly spread steps out of ``n``, first and last included."""
    return np.unique(np.linspace(0, n - 1, min(n, at_most)).round().astype(int))


def _single(mp: ProMP | VMP) -> ProMP | VMP:
    """An unbatched primitive: a batch of one is squeezed, a larger batch is refused."""
    if not isinstance(mp, (ProMP, VMP)):
        raise TypeError(f"mp must be a hvmp.ProMP or hvmp.VMP, got {type(mp).__name__}")
    batch = mp.batch_shape
    if len(batch) == 0:
        return mp
    if batch.numel() != 1:
        raise ValueError(f"mp has batch shape {tuple(batch)}; plot one primitive at a time, e.g. mp[0]")
    return mp[(0,) * len(batch)]


def _grid(mp: ProMP | VMP, n_z: int) -> torch.Tensor:
    return torch.linspace(0.0, 1.0, n_z, dtype=mp.dtype, device=mp.device)


def _moments(mp: ProMP | VMP, z: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[n_z, D]`` and marginal covariance ``[n_z, D, D]`` (with observation noise, as in eq. 2.10)."""
    with torch.no_grad():
        return _numpy(mp.mean(z)), _numpy(mp.cov(z))


def _is_conditioned(mp: ProMP | VMP) -> bool:
    return mp.inside is not None if isinstance(mp, VMP) else mp.downdate is not None


def _via_arrays(mp: ProMP | VMP, z_via, y_via) -> tuple[torch.Tensor, torch.Tensor]:
    """Unbatched via points as tensors in the primitive's dtype: ``z [n_via]``, ``y [n_via, D]``."""
    z = torch.as_tensor(_numpy(z_via), dtype=mp.dtype, device=mp.device).reshape(-1)
    y = torch.as_tensor(_numpy(y_via), dtype=mp.dtype, device=mp.device)
    if y.shape != (z.numel(), mp.n_dof):
        raise ValueError(
            f"y_via must have shape [n_via, {mp.n_dof}] = [{z.numel()}, {mp.n_dof}], got {tuple(y.shape)}"
        )
    return z, y


def _fmt_n_std(n_std: float) -> str:
    return f"{n_std:g}σ"


# ---------------------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------------------
def _merged_entries(axes) -> tuple[list, list[str]]:
    """Legend handles of ``axes`` with every group of artists sharing a label merged into one tuple."""
    merged: dict[str, list] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            merged.setdefault(label, []).append(handle)
    return [tuple(h) if len(h) > 1 else h[0] for h in merged.values()], list(merged)


def legend(ax: Axes | Figure, axes=None, **kwargs):
    """A legend that merges every artist sharing a label into one entry, drawn on top of each other.

    A band and its mean line labelled alike (``"nominal MP: mean ± 2σ"``) thus show as one swatch with the
    line across it, which halves the entries of a busy figure.

    Parameters
    ----------
    ax : Axes or Figure
        Where the legend goes. For a figure, ``axes`` says whose artists it lists (default: all of its axes),
        and each label appears once however many panels repeat it.
    kwargs
        Passed to ``legend``; ``fontsize`` defaults to ``"small"``.

    Returns
    -------
    The legend, or None when nothing is labelled.
    """
    if axes is None:
        axes = ax.axes if isinstance(ax, Figure) else [ax]
    handles, labels = _merged_entries(axes)
    if not handles:
        return None
    kwargs.setdefault("fontsize", "small")
    kwargs.setdefault("framealpha", 0.9)
    return ax.legend(handles, labels, handler_map={tuple: HandlerTuple(ndivide=1)}, **kwargs)


def line_band(
    x,
    mean,
    spread,
    ax: Axes | None = None,
    *,
    color=None,
    band_color=None,
    edgecolor=None,
    linestyle="-",
    label=None,
    alpha=_BAND_ALPHA,
    zorder=_Z_MEAN,
) -> Axes:
    """A line with a band of ``mean +/- spread`` over a 1-D axis (a DoF over phase, a curve over seeds).

    Parameters
    ----------
    x, mean, spread : array-like, shape (n,)
        The band is ``[mean - spread, mean + spread]``; pass ``n_std * std`` for a standard-deviation band.
    color, band_color, edgecolor : colour, optional
        Line colour (default: the conditioned blue), band colour (default: the line colour) and an optional
        outline of the band.
    label : str, optional
        One legend entry for both line and band (see :func:`legend`).
    """
    ax = _new_axes(ax)
    x, mean, spread = _numpy(x), _numpy(mean), _numpy(spread)
    if not (x.shape == mean.shape == spread.shape and x.ndim == 1):
        raise ValueError(
            f"x, mean and spread must share one 1-D shape, got {x.shape}, {mean.shape}, {spread.shape}"
        )
    color = COLORS["conditioned"] if color is None else color
    band_color = color if band_color is None else band_color
    ax.fill_between(
        x, mean - spread, mean + spread, color=band_color, alpha=alpha, lw=0, zorder=_Z_BAND, label=label
    )
    if edgecolor is not None:
        for bound in (mean - spread, mean + spread):
            ax.plot(x, bound, color=edgecolor, lw=0.8, alpha=0.7, zorder=_Z_BAND)
    ax.plot(x, mean, color=color, ls=linestyle, lw=1.8, zorder=zorder, label=label)
    return ax


def task_band(
    mean,
    cov,
    ax: Axes | None = None,
    *,
    n_std: float = 2.0,
    color=None,
    edgecolor=None,
    alpha=_BAND_ALPHA,
    label=None,
    resolution: int = 400,
    zorder=_Z_BAND,
) -> Axes:
    """The task-space region a 2-D trajectory distribution covers: the union of its ``n_std`` ellipses.

    Each phase contributes the ellipse ``(y - mean)^T cov^-1 (y - mean) <= n_std^2``; the union is filled
    as one region on a ``resolution``-cell grid, so overlapping ellipses do not stack their transparency
    the way a pile of translucent patches would, and the band keeps a clean outline through sharp turns where
    a +/- offset along the normal would fold over itself.

    Parameters
    ----------
    mean : array-like, shape (n_z, 2)
    cov : array-like, shape (n_z, 2, 2)
    n_std : float
        Mahalanobis radius of each ellipse (2: the +/- 2 std band along every direction).
    color, edgecolor : colour, optional
        Fill (default: the conditioned blue) and an optional outline.
    resolution : int
        Grid cells along the longer side of the band's bounding box. Ellipses thinner than a cell are drawn
        one cell wide rather than vanishing.
    """
    ax = _new_axes(ax)
    mean, cov = _numpy(mean), _numpy(cov)
    if mean.ndim != 2 or mean.shape[-1] != 2 or cov.shape != (*mean.shape, 2):
        raise ValueError(f"mean must be [n_z, 2] and cov [n_z, 2, 2], got {mean.shape} and {cov.shape}")
    if not n_std > 0:
        raise ValueError(f"n_std must be positive, got {n_std!r}")
    spread = np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0.0, None))  # [n_z, 2]
    lo, hi = (mean - n_std * spread).min(0), (mean + n_std * spread).max(0)
    cell = max(float((hi - lo).max()), 1e-9) / resolution
    lo, hi = lo - 3 * cell, hi + 3 * cell
    xs = np.arange(lo[0], hi[0] + cell, cell)
    ys = np.arange(lo[1], hi[1] + cell, cell)
    # a floor of one cell on the covariance keeps ellipses thinner than the grid visible
    cov = cov + (cell / n_std) ** 2 * np.eye(2)
    precision = np.linalg.inv(cov)
    reach = n_std * np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1)) + cell  # half-extent of each ellipse's box
    first = np.floor((mean - reach - lo) / cell).astype(int).clip(0)
    last = np.ceil((mean + reach - lo) / cell).astype(int) + 1
    # cells outside every ellipse's box keep a finite "outside" value, which contouring handles cleanly
    d2 = np.full((len(ys), len(xs)), 2.0 * n_std**2)
    # each ellipse only touches the cells of its bounding box: O(ellipse area), not O(grid) per phase
    for m, p, (j0, i0), (j1, i1) in zip(mean, precision, first, last):
        dx, dy = xs[None, j0:j1] - m[0], ys[i0:i1, None] - m[1]
        q = p[0, 0] * dx * dx + 2.0 * p[0, 1] * dx * dy + p[1, 1] * dy * dy
        np.minimum(d2[i0:i1, j0:j1], q, out=d2[i0:i1, j0:j1])
    color = COLORS["conditioned_band"] if color is None else color
    ax.contourf(
        xs,
        ys,
        d2,
        levels=[-1.0, n_std**2],
        colors=[color],
        alpha=alpha,
        zorder=zorder,
        antialiased=True,
    )
    if edgecolor is not None:
        ax.contour(
            xs, ys, d2, levels=[n_std**2], colors=[edgecolor], linewidths=0.8, alpha=0.7, zorder=zorder
        )
    if label is not None:
        # contour sets have no legend entry of their own: an empty patch carries the label
        ax.fill([], [], color=color, alpha=alpha, lw=0, label=label)
    return ax


def confidence_ellipse(
    mean, cov, ax: Axes | None = None, *, confidence: float = 0.95, color=None, label=None, **kwargs
) -> Axes:
    """The ``confidence`` region of a 2-D Gaussian: ``d^2 <= chi2_quantile(confidence, 2)`` (5.99 for 0.95).

    A via point outside this ellipse of the nominal primitive at its phase is "out of statistics" (thesis
    section 4.2): the VMP then bends ``h`` instead of conditioning ``f``.

    Parameters
    ----------
    mean : array-like, shape (2,)
    cov : array-like, shape (2, 2)
    kwargs
        Passed to :class:`matplotlib.patches.Ellipse` (default: a light blue outline, no fill).
    """
    ax = _new_axes(ax)
    mean, cov = _numpy(mean), _numpy(cov)
    if mean.shape != (2,) or cov.shape != (2, 2):
        raise ValueError(f"mean must be [2] and cov [2, 2], got {mean.shape} and {cov.shape}")
    evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
    radius = np.sqrt(chi2_quantile(confidence, 2))
    width, height = 2.0 * radius * np.sqrt(np.clip(evals[::-1], 0.0, None))
    angle = np.degrees(np.arctan2(evecs[1, -1], evecs[0, -1]))  # the major axis
    style = {
        "facecolor": "none",
        "edgecolor": COLORS["confidence"] if color is None else color,
        "lw": 1.8,
        "zorder": _Z_ELLIPSE,
    }
    ax.add_patch(Ellipse(tuple(mean), width, height, angle=angle, label=label, **{**style, **kwargs}))
    ax.update_datalim([mean - radius * np.sqrt(evals.max()), mean + radius * np.sqrt(evals.max())])
    ax.autoscale_view()
    return ax


def plot_points(
    points,
    ax: Axes,
    color: str,
    *,
    marker: str = "o",
    size: float = 8,
    edge: str = "white",
    edge_width: float = 1.2,
    face: str | None = None,
    above: float = 0.0,
    label: str | None = None,
):
    """Point markers in the figures' one style (a white rim keeps them visible on bands), ``points [n, 2]``
    or ``[2]``; ``above`` lifts them over other markers. Returns the line artist."""
    xy = _numpy(points).reshape(-1, 2).T
    (line,) = ax.plot(*xy, ls="none", marker=marker, ms=size, color=color, mfc=face, mec=edge, mew=edge_width,
                      zorder=_Z_MARKER + above, label=label)  # fmt: skip
    return line


def plot_start_goal(start, goal, ax: Axes | None = None, *, labels: bool = True) -> Axes:
    """The start as a hollow circle and the goal as a red star (thesis section 4.2)."""
    ax = _new_axes(ax)
    plot_points(start, ax, COLORS["start"], size=9, face="white", edge=COLORS["start"], edge_width=1.6,
                label="start" if labels else None)  # fmt: skip
    plot_points(
        goal, ax, COLORS["goal"], marker="*", size=15, edge_width=0.6, label="goal" if labels else None
    )
    return ax


# ---------------------------------------------------------------------------------------------------------
# primitives in task space
# ---------------------------------------------------------------------------------------------------------
def plot_demos(
    demos,
    ax: Axes | None = None,
    *,
    lines: bool = True,
    mean: bool = True,
    band: bool = False,
    n_std: float = 2.0,
    start_goal: bool = True,
    label: str = "demonstrations",
    show_legend: bool = True,
) -> Axes:
    """Demonstrations in task space: light green lines, their dark green mean and their distribution band.

    Parameters
    ----------
    demos : Demonstrations, or tensor/array of shape (n_demos, n_steps, 2)
    lines, mean, band : bool
        Draw each demonstration, their per-step mean, and the :func:`task_band` of their per-step sample
        covariance (``n_std`` ellipses; needs at least 3 demonstrations for a full-rank 2x2 covariance).
    start_goal : bool
        Mark the mean start (hollow circle) and mean goal (red star).
    label : str
        Legend name of the demonstrations.
    show_legend : bool
        Draw the legend (off when composing a figure whose legend is drawn once at the end).
    """
    ax = _new_axes(ax)
    pos = _positions(demos)
    _require_2d(pos.shape[-1], "demos")
    steps = _thin(pos.shape[1], 300)  # more vertices than pixels only slow the renderer down
    avg = pos.mean(0)
    if lines:
        for i, demo in enumerate(pos[:, steps]):
            ax.plot(
                demo[:, 0],
                demo[:, 1],
                color=COLORS["demo"],
                lw=1.0,
                zorder=_Z_DEMO,
                label=label if i == 0 else None,
            )
    name = f"{label}: mean ± {_fmt_n_std(n_std)}" if band else f"{label}: mean"
    if band:
        if pos.shape[0] < 3:
            raise ValueError(f"band needs at least 3 demonstrations for a 2x2 covariance, got {pos.shape[0]}")
        sub = pos[:, _thin(pos.shape[1], 250)]
        centred = sub - sub.mean(0)
        cov = np.einsum("nti,ntj->tij", centred, centred) / (pos.shape[0] - 1)
        task_band(sub.mean(0), cov, ax, n_std=n_std, color=COLORS["demo_band"], label=name)
    if mean:
        ax.plot(avg[steps, 0], avg[steps, 1], color=COLORS["demo_mean"], lw=2.2, zorder=_Z_MEAN, label=name)
    if start_goal:
        plot_start_goal(pos[:, 0].mean(0), pos[:, -1].mean(0), ax)
    _task_axes(ax)
    if show_legend:
        _task_legend(ax)
    return ax


def plot_mp(
    mp: ProMP | VMP,
    ax: Axes | None = None,
    *,
    z=None,
    n_std: float = 2.0,
    role: str | None = None,
    band: bool = True,
    label: str | None = None,
    show_legend: bool = True,
) -> Axes:
    """A 2-D primitive in task space: its mean line and the :func:`task_band` of its marginals.

    Parameters
    ----------
    mp : ProMP or VMP, unbatched (or a batch of one)
        Index a batch first, ``mp[i]``. For a VMP's shape term alone pass ``vmp.shape``.
    z : tensor, shape (n_z,), optional
        Phases to draw (default: 200 over [0, 1]); a sub-range draws part of the motion.
    n_std : float
        Band radius in standard deviations of the marginal at each phase, observation noise included.
    role : {"nominal", "conditioned", "imagined"}, optional
        Colour and line style (green solid, blue dashed, purple dashed). Default: "conditioned" when the
        primitive was conditioned on via points, else "nominal".
    label : str, optional
        Legend name (default: the role's, e.g. ``"conditioned MP: mean ± 2σ"``).
    """
    mp = _single(mp)
    _require_2d(mp.n_dof, "mp")
    role = role or ("conditioned" if _is_conditioned(mp) else "nominal")
    if role not in _ROLES:
        raise ValueError(f"role must be one of {sorted(_ROLES)}, got {role!r}")
    ax = _new_axes(ax)
    color, band_color, linestyle, name = _ROLES[role]
    z = _grid(mp, 200) if z is None else torch.as_tensor(_numpy(z), dtype=mp.dtype, device=mp.device)
    mean, cov = _moments(mp, z)
    if label is None:
        label = f"{name}: mean ± {_fmt_n_std(n_std)}" if band else f"{name}: mean"
    if band:
        # an outline keeps a conditioned band readable where it lies over the demonstrations' band
        edge = color if role != "nominal" else None
        task_band(mean, cov, ax, n_std=n_std, color=band_color, edgecolor=edge, label=label)
    ax.plot(mean[:, 0], mean[:, 1], color=color, ls=linestyle, lw=2.0, zorder=_Z_MEAN, label=label)
    _task_axes(ax)
    if show_legend:
        _task_legend(ax)
    return ax


def plot_via(
    y_via,
    ax: Axes | None = None,
    *,
    z_via=None,
    nominal: ProMP | VMP | None = None,
    confidence: float = 0.95,
    show_legend: bool = True,
) -> Axes:
    """Via points as pink circles; with ``nominal`` and ``z_via``, the nominal confidence ellipse at each.

    The legend then gives each via point's squared Mahalanobis distance ``d²`` from the nominal marginal and
    whether it lies inside that ellipse (``d²`` at most the chi-square quantile of ``confidence``, 5.99 for
    0.95), the test a VMP's conditioning branches on.

    Parameters
    ----------
    y_via : array-like, shape (n_via, 2)
    z_via : array-like, shape (n_via,), optional
        Their phases (needed for the ellipses).
    nominal : ProMP or VMP, optional
        The unconditioned primitive the via points are judged against.
    """
    ax = _new_axes(ax)
    y = _numpy(y_via).reshape(-1, 2)
    labels = ["via point"] * len(y)
    outside = [False] * len(y)
    if nominal is not None:
        if z_via is None:
            raise ValueError("z_via is needed to draw the confidence ellipses of nominal")
        nominal = _single(nominal)
        z, y_t = _via_arrays(nominal, z_via, y_via)
        mean, cov = _moments(nominal, z)
        with torch.no_grad():
            d2 = _numpy(nominal.mahalanobis(z, y_t))
        outside = list(d2 > chi2_quantile(confidence, 2))
        labels = [
            f"via point (d² = {d:.1f}, {'outside' if out else 'inside'})" for d, out in zip(d2, outside)
        ]
        for i in range(len(z)):
            confidence_ellipse(
                mean[i],
                cov[i],
                ax,
                confidence=confidence,
                label=f"nominal {confidence:.0%} ellipse at via phase",
            )
    for point, label, out in zip(y, labels, outside):
        plot_points(point, ax, COLORS["via"], size=9, edge=COLORS["via_outside"] if out else "white",
                    edge_width=1.5, label=label)  # fmt: skip
    _task_axes(ax)
    if show_legend:
        _task_legend(ax)
    return ax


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
