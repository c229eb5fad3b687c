"""Regenerate the primitive and phase figures of the docs: ``.venv/bin/python docs/figures/make_figures.py``.

Each figure redraws one of the thesis (numbers in the file names) with :mod:`hvmp.plot`, on LASA "Angle" in
the canonical (standardized) space.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import torch

import hvmp
import hvmp.plot as hp

OUT = Path(__file__).resolve().parent


def save(fig, name: str) -> None:
    path = OUT / name
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)
    print(f"{path.relative_to(OUT.parent.parent)}  {path.stat().st_size / 1024:.0f} KB")


def main() -> None:
    demos = hvmp.data.load_dataset("angle").standardize()
    promp, vmp = hvmp.ProMP.from_demos(demos), hvmp.VMP.from_demos(demos)
    z = torch.tensor([0.5])
    mean = promp.mean(z)  # [1, 2]
    near = mean + torch.tensor([[0.25, -0.2]])  # inside the 95 % ellipse
    far = mean + torch.tensor([[0.8, -0.8]])  # well outside it

    # Fig. 2.1: ProMP through a via point near the demonstrations
    cond = promp.condition(z, near)
    ax = hp.plot_demos(demos)
    hp.plot_mp(cond, ax)
    hp.plot_via(near, ax, z_via=z, nominal=promp)
    ax.set_title("ProMP conditioned on a near via point")
    save(ax.figure, "fig2_1_promp_via.png")

    # Fig. 2.2: the same, per DoF over phase
    axes = hp.plot_dofs(cond, demos, nominal=promp, z_via=z, y_via=near)
    save(axes[0].figure, "fig2_2_promp_dofs.png")

    # Fig. 2.3: a far via point: ProMP collapses, VMP keeps the shape
    axes = hp.compare_promp_vmp(demos, z, far, promp=promp, vmp=vmp)
    save(axes[0].figure, "fig2_3_promp_vs_vmp.png")

    # Fig. 2.4: the far via point in VMP's two parts
    axes = hp.plot_vmp_parts(vmp.condition(z, far), demos)
    save(axes[0].figure, "fig2_4_vmp_parts.png")

    # Fig. 2.5: per DoF, ProMP vs VMP's shape term
    axes = hp.compare_dofs(demos, z, far, promp=promp, vmp=vmp)
    save(axes[0, 0].figure, "fig2_5_promp_vs_vmp_dofs.png")

    # Fig. 3.2: phase functions for several speeds, and a speed switch at t = 0.3
    axes = hp.plot_phases()
    save(axes[0, 0].figure, "fig3_2_phases.png")


if __name__ == "__main__":
    main()
