"""Artists: functions that draw one thing on one Axes.

Demonstrations (:func:`plot_demos`), a primitive's mean and band (:func:`plot_mp`), via points with the
nominal confidence ellipses (:func:`plot_via`), and the pieces they are made of: :func:`task_band` (the
region a trajectory distribution covers), :func:`line_band` (a line with a band over a 1-D axis),
:func:`confidence_ellipse`, :func:`plot_points` and :func:`plot_start_goal`. Each draws into ``ax`` when
given (else into a new figure) and returns it; ``show_legend=False`` leaves the legend to a figure recipe
that composes several of them.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.patches import Ellipse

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
from hvmp.plot._style import (
    _BAND_ALPHA,
    _ROLES,
    _TASK_FIGSIZE,
    _Z_BAND,
    _Z_DEMO,
    _Z_ELLIPSE,
    _Z_MARKER,
    _Z_MEAN,
    COLORS,
    _fmt_n_std,
    _task_axes,
    _task_legend,
)
from hvmp.promp import ProMP
from hvmp.similarity import chi2_quantile, mahalanobis
from hvmp.vmp import VMP

__all__ = [
    "confidence_ellipse",
    "line_band",
    "plot_demos",
    "plot_mp",
    "plot_points",
    "plot_start_goal",
    "plot_via",
    "task_band",
]


def _new_axes(ax: Axes | None, figsize=_TASK_FIGSIZE) -> Axes:
    if ax is not None:
        return ax
    _, ax = plt.subplots(figsize=figsize, layout="constrained")
    return ax


# ---------------------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------------------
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
    mp : ProMP, VMP, ProDMP or any hvmp.LowerLayer, unbatched (or a batch of one)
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
    nominal : ProMP, VMP, ProDMP or any hvmp.LowerLayer, optional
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
        # from the moments, which any lower layer has (the primitives' own mahalanobis agrees)
        with torch.no_grad():
            mean_t, cov_t = nominal.mean(z), nominal.cov(z)
            d2 = _numpy(mahalanobis(y_t, mean_t, cov_t, squared=True))
        mean, cov = _numpy(mean_t), _numpy(cov_t)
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
