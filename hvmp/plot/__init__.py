"""Pictures of primitives and phases in the thesis's figure language (matplotlib only).

Import it explicitly (``import hvmp.plot``): ``import hvmp`` stays free of matplotlib. One colour code, the
legend of thesis section 4.2, runs through every figure; ``COLORS`` holds it (see :mod:`hvmp.plot._style`),
so the environment render and the training curves built on these helpers speak the same language.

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

The package holds one idea per module, each importing only from those above it:

- :mod:`hvmp.plot._inputs`: what the functions accept, converted and checked (no matplotlib);
- :mod:`hvmp.plot._style`: the colour code, draw order, label wording, the merged legend;
- :mod:`hvmp.plot._artists`: functions that draw one thing on one Axes;
- :mod:`hvmp.plot._figures`: recipes that build a whole figure (the thesis's) from the artists.

>>> import matplotlib
>>> matplotlib.use("Agg")
>>> import hvmp, hvmp.plot
>>> demos = hvmp.data.load_dataset("angle").standardize()
>>> axes = hvmp.plot.compare_promp_vmp(demos, z_via=[0.5], y_via=[[0.9, 0.3]])
>>> [ax.get_title() for ax in axes]
['ProMP', 'VMP: h bent, f keeps its shape']
"""

from hvmp.plot._artists import (
    confidence_ellipse,
    line_band,
    plot_demos,
    plot_mp,
    plot_points,
    plot_start_goal,
    plot_via,
    task_band,
)
from hvmp.plot._figures import (
    compare_dofs,
    compare_promp_vmp,
    figure_to_array,
    plot_dofs,
    plot_phases,
    plot_vmp_parts,
)
from hvmp.plot._style import COLORS, legend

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
