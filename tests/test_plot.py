"""hvmp.plot: every entry point draws a non-blank image of the expected size with labelled axes and a legend,
and the geometry it draws (bands, ellipses, phase curves) is the one the primitives define."""

import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

import hvmp
import hvmp.plot as hp

CHI2_95_2D = 5.991464547107979


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def demos():
    return hvmp.data.load_dataset("angle", n_steps=200).standardize()


@pytest.fixture(scope="module")
def promp(demos):
    return hvmp.ProMP.from_demos(demos)


@pytest.fixture(scope="module")
def vmp(demos):
    return hvmp.VMP.from_demos(demos)


@pytest.fixture(scope="module")
def via(promp):
    """A via point at mid-phase, near (inside the 95 % ellipse) and far (outside)."""
    z = torch.tensor([0.5])
    mean = promp.mean(z)  # [1, 2]
    return {"z": z, "near": mean + torch.tensor([[0.1, -0.1]]), "far": mean + torch.tensor([[0.8, -0.8]])}


def assert_image(fig, width_px, height_px):
    """The figure renders to an RGBA image of the given size that is not blank."""
    image = hp.figure_to_array(fig)
    assert image.shape == (height_px, width_px, 4)
    assert image.dtype == np.uint8
    assert image[..., :3].std() > 10.0
    assert (image[..., :3] < 200).any(-1).mean() > 0.01  # more than 1 % of the pixels carry ink


def labelled(ax, label):
    """The one line of ``ax`` with this legend label."""
    (line,) = [line for line in ax.lines if line.get_label() == label]
    return line


def legend_texts(ax_or_fig):
    leg = ax_or_fig.get_legend() if hasattr(ax_or_fig, "get_legend") else ax_or_fig.legends[-1]
    assert leg is not None
    return [t.get_text() for t in leg.texts]


# -- building blocks --------------------------------------------------------------------------------------
def test_figure_to_array_size_follows_figsize_and_dpi():
    fig = plt.figure(figsize=(3.0, 2.0), dpi=50)
    fig.add_subplot().plot([0, 1], [0, 1])
    assert_image(fig, 150, 100)


def test_legend_merges_artists_with_one_label():
    _, ax = plt.subplots()
    ax.fill_between([0, 1], [0, 0], [1, 1], label="band and line")
    ax.plot([0, 1], [0.5, 0.5], label="band and line")
    ax.plot([0, 1], [0, 1], label="other")
    leg = hp.legend(ax)
    assert [t.get_text() for t in leg.texts] == ["band and line", "other"]
    assert isinstance(leg.legend_handles, list) and len(leg.legend_handles) == 2


def test_legend_without_labels_returns_none():
    _, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    assert hp.legend(ax) is None


def test_task_band_fills_exactly_the_n_std_ellipse():
    # one phase, std 1 along x and 0.5 along y: the band is the ellipse of Mahalanobis radius 2
    ax = hp.task_band(np.zeros((1, 2)), np.diag([1.0, 0.25])[None], n_std=2.0)
    (filled,) = [c for c in ax.collections if len(c.get_paths())]
    path = filled.get_paths()[0]
    inside = [(1.95, 0.0), (-1.95, 0.0), (0.0, 0.97), (0.0, -0.97), (1.35, 0.69)]  # d = 1.95, 1.94, 1.93
    outside = [(2.05, 0.0), (0.0, 1.03), (1.45, 0.75)]  # d = 2.05, 2.06, 2.08
    assert path.contains_points(inside).all()
    assert not path.contains_points(outside).any()


def test_task_band_is_the_union_over_phases():
    mean = np.array([[0.0, 0.0], [3.0, 0.0]])
    cov = np.stack([np.eye(2) * 0.01] * 2)  # radius 0.2 at 2 std
    ax = hp.task_band(mean, cov, n_std=2.0)
    paths = [p for c in ax.collections for p in c.get_paths()]
    contains = lambda pt: any(p.contains_point(pt) for p in paths)  # noqa: E731
    assert contains((0.15, 0.0)) and contains((2.85, 0.0))
    assert not contains((1.5, 0.0))  # between the two ellipses


def test_task_band_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"mean must be \[n_z, 2\]"):
        hp.task_band(np.zeros((5, 3)), np.zeros((5, 3, 3)))
    with pytest.raises(ValueError, match="n_std must be positive"):
        hp.task_band(np.zeros((1, 2)), np.eye(2)[None], n_std=0.0)


def test_confidence_ellipse_has_chi_square_radius_and_major_axis_angle():
    r = np.sqrt(CHI2_95_2D)
    ax = hp.confidence_ellipse([1.0, 2.0], np.diag([4.0, 1.0]))
    (ellipse,) = ax.patches
    assert ellipse.center == pytest.approx((1.0, 2.0))
    assert ellipse.width == pytest.approx(2 * r * 2.0, rel=1e-9)
    assert ellipse.height == pytest.approx(2 * r * 1.0, rel=1e-9)
    assert ellipse.angle % 180 == pytest.approx(0.0, abs=1e-9)
    # rotated by 45 degrees: the major axis points along (1, 1)
    rot = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2)
    ax = hp.confidence_ellipse([0.0, 0.0], rot @ np.diag([4.0, 1.0]) @ rot.T, confidence=0.5)
    ellipse = ax.patches[0]
    assert ellipse.angle % 180 == pytest.approx(45.0, abs=1e-6)
    assert ellipse.width == pytest.approx(2 * np.sqrt(hvmp.chi2_quantile(0.5, 2)) * 2.0, rel=1e-9)


def test_confidence_ellipse_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"mean must be \[2\]"):
        hp.confidence_ellipse([0.0, 0.0, 0.0], np.eye(3))


def test_line_band_fills_mean_plus_minus_spread():
    x = np.linspace(0, 1, 5)
    ax = hp.line_band(x, x, 0.1 * np.ones(5), label="curve")
    (line,) = ax.lines
    np.testing.assert_allclose(line.get_ydata(), x)
    verts = ax.collections[0].get_paths()[0].vertices
    assert verts[:, 1].max() == pytest.approx(1.1) and verts[:, 1].min() == pytest.approx(-0.1)
    with pytest.raises(ValueError, match="share one 1-D shape"):
        hp.line_band(x, x[:3], x)


# -- task-space views of primitives -----------------------------------------------------------------------
def test_plot_demos_draws_each_demo_mean_start_and_goal(demos):
    ax = hp.plot_demos(demos, band=True)
    assert_image(ax.figure, 750, 450)
    assert ax.get_xlabel() == "x" and ax.get_ylabel() == "y"
    assert legend_texts(ax) == ["demonstrations", "demonstrations: mean ± 2σ", "start", "goal"]
    light = [line for line in ax.lines if line.get_color() == hp.COLORS["demo"]]
    assert len(light) == demos.n_demos
    start = labelled(ax, "start")
    np.testing.assert_allclose(np.ravel(start.get_xydata()), demos.mean_start.numpy(), atol=1e-6)


def test_plot_demos_rejects_too_few_demos_for_a_band_and_non_2d(demos):
    with pytest.raises(ValueError, match="at least 3 demonstrations"):
        hp.plot_demos(demos.positions[:2], band=True)
    with pytest.raises(ValueError, match="task-space plots need 2"):
        hp.plot_demos(torch.zeros(3, 10, 3))


def test_plot_mp_role_follows_conditioning(promp, via):
    ax = hp.plot_mp(promp)
    (nominal,) = ax.lines
    assert nominal.get_color() == hp.COLORS["demo_mean"] and nominal.get_linestyle() == "-"
    cond = promp.condition(via["z"], via["near"])
    hp.plot_mp(cond, ax)
    dashed = ax.lines[-1]
    assert dashed.get_color() == hp.COLORS["conditioned"] and dashed.get_linestyle() == "--"
    assert legend_texts(ax) == ["nominal MP: mean ± 2σ", "conditioned MP: mean ± 2σ"]
    # the drawn mean is the primitive's mean on 200 phases, through the via point at z = 0.5
    np.testing.assert_allclose(dashed.get_xydata(), cond.mean(torch.linspace(0, 1, 200)).numpy(), atol=1e-6)
    assert_image(ax.figure, 750, 450)


def test_plot_mp_accepts_a_batch_of_one_and_refuses_larger(promp, via):
    z = via["z"].expand(3, 1)
    batch = promp.condition(z, via["near"].expand(3, 1, 2))
    with pytest.raises(ValueError, match=r"batch shape \(3,\); plot one primitive at a time"):
        hp.plot_mp(batch)
    ax = hp.plot_mp(batch[:1])
    assert len(ax.lines) == 1
    with pytest.raises(ValueError, match="role must be one of"):
        hp.plot_mp(promp, role="future")
    with pytest.raises(TypeError, match=r"mp must be a lower layer \(hvmp\.ProMP, VMP, ProDMP or one with"):
        hp.plot_mp(np.zeros((10, 2)))


def test_plot_via_judges_each_point_against_the_nominal_ellipse(promp, via):
    y = torch.cat([via["near"], via["far"]])
    z = torch.tensor([0.5, 0.5])
    ax = hp.plot_via(y, z_via=z, nominal=promp)
    assert len(ax.patches) == 2
    d2 = promp.mahalanobis(z, y)
    assert float(d2[0]) < CHI2_95_2D < float(d2[1])
    assert legend_texts(ax) == [
        "nominal 95% ellipse at via phase",
        f"via point (d² = {float(d2[0]):.1f}, inside)",
        f"via point (d² = {float(d2[1]):.1f}, outside)",
    ]
    with pytest.raises(ValueError, match="z_via is needed"):
        hp.plot_via(y, nominal=promp)


def test_compare_promp_vmp_far_via_bends_h(demos, promp, vmp, via):
    axes = hp.compare_promp_vmp(demos, via["z"], via["far"], promp=promp, vmp=vmp)
    fig = axes[0].figure
    assert_image(fig, 1000, 460)
    assert [ax.get_title() for ax in axes] == ["ProMP", "VMP: h bent, f keeps its shape"]
    assert axes[0].get_xlim() == axes[1].get_xlim() and axes[0].get_ylim() == axes[1].get_ylim()
    assert any(text.endswith(", outside)") for text in legend_texts(fig))
    # each panel's dashed mean passes through the via point
    for ax in axes:
        dashed = next(line for line in ax.lines if line.get_linestyle() == "--")
        gap = np.linalg.norm(dashed.get_xydata() - via["far"].numpy(), axis=1).min()
        assert gap < 0.05


def test_compare_promp_vmp_near_via_conditions_f(demos, via):
    axes = hp.compare_promp_vmp(demos, [0.5], via["near"].tolist())
    assert axes[1].get_title() == "VMP: f conditioned"
    assert any(text.endswith(", inside)") for text in legend_texts(axes[0].figure))


def test_plot_vmp_parts_shows_bent_h_through_its_knots(demos, vmp, via):
    cond = vmp.condition(via["z"], via["far"])
    axes = hp.plot_vmp_parts(cond, demos)
    assert_image(axes[0].figure, 1000, 460)
    assert axes[1].get_title() == "elementary trajectory h, bent"
    h_line = labelled(axes[1], "conditioned h (knots)")
    np.testing.assert_allclose(h_line.get_xydata(), cond.knot_y.numpy(), atol=1e-6)
    assert "+ f at the via phase" in legend_texts(axes[1])
    assert "conditioned f: mean ± 2σ" in legend_texts(axes[0])
    with pytest.raises(TypeError, match=r"VMP returned by VMP\.condition"):
        hp.plot_vmp_parts(vmp, demos)


# -- per-DoF views ----------------------------------------------------------------------------------------
def test_plot_dofs_one_panel_per_dof_with_via_points(demos, promp, via):
    cond = promp.condition(via["z"], via["near"])
    axes = hp.plot_dofs(cond, demos, nominal=promp, z_via=via["z"], y_via=via["near"])
    assert axes.shape == (2,)
    assert_image(axes[0].figure, 840, 320)
    assert [ax.get_xlabel() for ax in axes] == ["phase z", "phase z"]
    assert [ax.get_ylabel() for ax in axes] == ["x", "y"]
    assert legend_texts(axes[0]) == [
        "demonstrations",
        "nominal MP: mean ± 2σ",
        "conditioned MP: mean ± 2σ",
        "via point",
    ]
    for dof, ax in enumerate(axes):
        marker = labelled(ax, "via point")
        assert marker.get_xydata()[0] == pytest.approx([0.5, float(via["near"][0, dof])])
    with pytest.raises(ValueError, match="z_via is needed"):
        hp.plot_dofs(cond, y_via=via["near"])
    with pytest.raises(ValueError, match="dof_names must name 2 DoF"):
        hp.plot_dofs(cond, dof_names=["x"])


def test_compare_dofs_bottom_row_is_f_through_its_target(demos, promp, vmp, via):
    axes = hp.compare_dofs(demos, via["z"], via["far"], promp=promp, vmp=vmp)
    assert axes.shape == (2, 2)
    assert_image(axes[0, 0].figure, 840, 600)
    assert [ax.get_title() for ax in axes.flat] == [
        "ProMP: x",
        "ProMP: y",
        "VMP shape term f: x",
        "VMP shape term f: y",
    ]
    # outside: f is conditioned on its own mean, so f's via marker sits on the nominal f mean
    f_nominal = vmp.shape.mean(via["z"]).numpy()[0]
    for dof, ax in enumerate(axes[1]):
        marker = labelled(ax, "via point")
        assert marker.get_xydata()[0, 1] == pytest.approx(f_nominal[dof], abs=1e-4)


def test_grid_functions_check_the_number_of_axes(demos, via):
    _, axes = plt.subplots(1, 3)
    with pytest.raises(ValueError, match=r"axes must hold 2 axes \(1 x 2\), got 3"):
        hp.compare_promp_vmp(demos, via["z"], via["far"], axes)


# -- phases ---------------------------------------------------------------------------------------------
def test_plot_phases_curves_match_phase_functions_and_stay_continuous():
    speeds, switch = (0.5, 1.0, 2.0), 0.3
    axes = hp.plot_phases(speeds, switch_time=switch)
    assert axes.shape == (2, 4)
    fig = axes[0, 0].figure
    assert_image(fig, 1280, 560)
    assert [ax.get_title() for ax in axes[0]] == ["linear", "ReLU", "sigmoid", "exponential"]
    assert legend_texts(fig) == ["z = t (α ignored)", "α = 0.5 α_s", "α = α_s", "α = 2 α_s", "speed switch"]
    assert (
        axes[1, 0].get_xlabel() == "time t (demonstration durations)" and axes[0, 0].get_ylabel() == "phase z"
    )
    for col, name in enumerate(["linear", "relu", "sigmoid", "exp"]):
        phase = hvmp.make_phase(name)
        top = [line for line in axes[0, col].lines if line.get_label().startswith(("α", "z"))]
        bottom = [line for line in axes[1, col].lines if line.get_label().startswith(("α", "z"))]
        assert len(top) == len(bottom) == (3 if phase.uses_alpha else 1)
        for factor, line in zip(speeds if phase.uses_alpha else [1.0], top):
            t = torch.as_tensor(line.get_xdata())
            expected = phase.phase(t, 0.0, factor * phase.alpha_standard)
            np.testing.assert_allclose(line.get_ydata(), expected.numpy(), atol=1e-12)
        for line in bottom:
            t, z = line.get_xdata(), line.get_ydata()
            # shared until the switch (everyone at alpha_s), and no jump after it: a step is at most
            # the fastest rate times the time step
            before = t < switch
            np.testing.assert_allclose(z[before], phase.phase(torch.as_tensor(t[before])).numpy(), atol=1e-12)
            max_step = max(speeds) * phase.alpha_standard * (t[1] - t[0])
            assert np.abs(np.diff(z)).max() <= max_step + 1e-9


def test_plot_phases_rejects_bad_arguments():
    with pytest.raises(ValueError, match="speeds must be positive"):
        hp.plot_phases((0.0, 1.0))
    with pytest.raises(ValueError, match=r"switch_time must lie in \(0, t_max"):
        hp.plot_phases(switch_time=3.0)
    with pytest.raises(ValueError, match="unknown phase"):
        hp.plot_phases(phases=("cosine",))


def test_import_hvmp_does_not_import_matplotlib():
    code = "import sys, hvmp; assert 'matplotlib' not in sys.modules, 'hvmp imported matplotlib'"
    subprocess.run([sys.executable, "-c", code], check=True)
