"""The figure style: the thesis's colour code, the draw order, label wording and the merged legend.

One colour code runs through every figure, the legend of thesis section 4.2: demonstrations light green with
a dark green mean, conditioned primitives blue and dashed, via points pink, the 95 % confidence ellipse of
the nominal primitive light blue, the start a hollow circle and the goal a red star. ``COLORS`` holds it, so
the environment render and the training curves built on these helpers speak the same language.

What belongs here: colours and line styles by role, the z-order of the layers, band transparency and the
default figure size, how labels are worded, :func:`legend`, and the look of a task-space panel (axis labels,
equal aspect, legend outside). Nothing here draws data.
"""

from __future__ import annotations

import textwrap

from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple

__all__ = ["COLORS", "legend"]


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
# labels and legends
# ---------------------------------------------------------------------------------------------------------
def _fmt_n_std(n_std: float) -> str:
    return f"{n_std:g}σ"


def _merged_entries(axes) -> tuple[list, list[str]]:
    """Legend handles of ``axes`` with every group of artists sharing a label merged into one tuple."""
    merged: dict[str, list] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            merged.setdefault(label, []).append(handle)
    return [tuple(h) if len(h) > 1 else h[0] for h in merged.values()], list(merged)


def legend(ax: Axes | Figure, axes=None, wrap: int | None = None, **kwargs):
    """A legend that merges every artist sharing a label into one entry, drawn on top of each other.

    A band and its mean line labelled alike (``"nominal MP: mean ± 2σ"``) thus show as one swatch with the
    line across it, which halves the entries of a busy figure.

    Parameters
    ----------
    ax : Axes or Figure
        Where the legend goes. For a figure, ``axes`` says whose artists it lists (default: all of its axes),
        and each label appears once however many panels repeat it.
    wrap : int, optional
        Break labels longer than this many characters into lines (at spaces), so that a legend of long
        labels stays as wide as the figure instead of being clipped by it.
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
    if wrap is not None:
        labels = [textwrap.fill(label, wrap, break_on_hyphens=False) for label in labels]
    kwargs.setdefault("fontsize", "small")
    kwargs.setdefault("framealpha", 0.9)
    return ax.legend(handles, labels, handler_map={tuple: HandlerTuple(ndivide=1)}, **kwargs)


# ---------------------------------------------------------------------------------------------------------
# task-space axes
# ---------------------------------------------------------------------------------------------------------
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
