"""VMP: elementary trajectory h plus shape term f, and its two via-point modulations (thesis section 2.1.3)."""

import numpy as np
import pytest
import torch

import hvmp
from hvmp import VMP, ProMP, chi2_quantile

F64 = torch.float64
Z = torch.linspace(0.0, 1.0, 101, dtype=F64)
#: conditioned mean vs via point: the f solve carries a relative jitter of 1e-10 (float64) / 1e-6 (float32)
VIA_TOL = {torch.float32: 1e-4, F64: 1e-8}


def via_at(vmp, z_via, d2):
    """Via positions at squared Mahalanobis distance ``d2`` [*B, n_via] from the nominal marginal, in a fixed
    direction: ``y = mean + sqrt(d2) L u`` with ``L L^T`` the marginal covariance and ``u`` a unit vector."""
    chol = torch.linalg.cholesky(vmp.cov(z_via))
    u = torch.tensor([0.6, 0.8], dtype=F64)
    return vmp.mean(z_via) + torch.as_tensor(d2, dtype=F64).sqrt()[..., None] * (chol @ u)


def piecewise_linear_residual(values, knot_z):
    """How far ``values`` [n_z, D] on ``Z`` are from the piecewise-linear curve through them at ``knot_z``."""
    idx = [int((Z - k).abs().argmin()) for k in knot_z]
    interp = torch.stack([torch.from_numpy(np.interp(Z, Z[idx], values[idx, d])) for d in (0, 1)], -1)
    return float((values - interp).abs().max())


# -- learning -----------------------------------------------------------------------------------------
def test_from_demos_splits_line_and_shape(demos, vmp):
    torch.testing.assert_close(vmp.knot_z, torch.tensor([0.0, 1.0], dtype=F64), atol=0, rtol=0)
    torch.testing.assert_close(vmp.knot_y, torch.stack([demos.mean_start, demos.mean_goal]), atol=0, rtol=0)
    # h: the straight line from the mean start (z = 0) to the mean goal (z = 1), eq. 2.25 in our phase
    line = demos.mean_start + Z[:, None] * (demos.mean_goal - demos.mean_start)
    torch.testing.assert_close(vmp.elementary(Z), line, atol=1e-15, rtol=0)
    # f: a ProMP learned on y - h
    shape = ProMP.from_demos(demos.positions - vmp.elementary(demos.phases), n_basis=vmp.shape.basis.n_basis)
    torch.testing.assert_close(vmp.shape.mean_w, shape.mean_w, atol=1e-12, rtol=0)
    torch.testing.assert_close(vmp.shape.cov_w, shape.cov_w, atol=1e-12, rtol=0)
    # marginal, eq. 2.20
    torch.testing.assert_close(vmp.mean(Z), line + vmp.shape.mean(Z), atol=1e-14, rtol=0)
    torch.testing.assert_close(vmp.cov(Z), vmp.shape.cov(Z), atol=0, rtol=0)
    assert vmp.batch_shape == () and vmp.n_dof == 2 and vmp.dtype == F64


def test_threshold_is_the_95_percent_chi_square_quantile(vmp):
    assert vmp.confidence == 0.95
    assert vmp.threshold == pytest.approx(5.991464547, abs=1e-8)  # chi2.ppf(0.95, 2) = -2 ln 0.05
    assert VMP(vmp.shape, vmp.knot_z, vmp.knot_y, confidence=0.99).threshold == pytest.approx(9.210340372)


# -- the two modulations ------------------------------------------------------------------------------
def test_inside_via_points_condition_f(vmp):
    z_via = torch.tensor([0.3, 0.75], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([1.0, 2.5]))
    cond = vmp.condition(z_via, y_via)
    assert bool(cond.inside) and cond.inside.shape == ()
    # ProMP-on-f (eqs. 2.22-2.24): condition f on y_via - h(z_via), keep h
    f = vmp.shape.condition(z_via, y_via - vmp.elementary(z_via))
    torch.testing.assert_close(cond.mean(Z), f.mean(Z) + vmp.elementary(Z), atol=1e-12, rtol=0)
    torch.testing.assert_close(cond.cov(Z), f.cov(Z), atol=1e-12, rtol=0)
    torch.testing.assert_close(cond.elementary(Z), vmp.elementary(Z), atol=1e-15, rtol=0)
    assert float((cond.mean(z_via) - y_via).abs().max()) <= VIA_TOL[F64]


def test_outside_via_point_bends_h_and_keeps_the_shape(vmp, promp):
    """Figure 2.3: a via point 5 std. off. VMP moves h and keeps f; ProMP's conditioned trajectory deforms."""
    z_via = torch.tensor([0.5], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([25.0]))
    cond = vmp.condition(z_via, y_via)
    assert not bool(cond.inside)
    assert float((cond.mean(z_via) - y_via).abs().max()) <= VIA_TOL[F64]
    # y - h equals the nominal f mean: f was conditioned on its own mean, so only rounding moves it
    torch.testing.assert_close(cond.mean(Z) - cond.elementary(Z), vmp.shape.mean(Z), atol=1e-10, rtol=0)
    # h: piecewise linear through the start, h_via = y_via - f(z_via) and the goal (eq. 2.29)
    h_via = y_via - vmp.shape.mean(z_via)
    torch.testing.assert_close(cond.elementary(z_via), h_via, atol=1e-12, rtol=0)
    torch.testing.assert_close(cond.elementary(Z[[0, -1]]), vmp.knot_y, atol=1e-12, rtol=0)
    assert piecewise_linear_residual(cond.elementary(Z), [0.0, 0.5, 1.0]) < 1e-12
    # the deformation against the nominal trajectory: VMP's is piecewise linear (only h moved), ProMP's is
    # a bump that changes the shape; both pass through the same via point
    promp_cond = promp.condition(z_via, y_via)
    assert float((promp_cond.mean(z_via) - y_via).abs().max()) <= VIA_TOL[F64]
    vmp_bend = piecewise_linear_residual(cond.mean(Z) - vmp.mean(Z), [0.0, 0.5, 1.0])
    promp_bend = piecewise_linear_residual(promp_cond.mean(Z) - promp.mean(Z), [0.0, 0.5, 1.0])
    offset = float((y_via - vmp.mean(z_via)).norm())
    assert vmp_bend < 1e-10 and promp_bend > 0.1 * offset


def test_outside_branch_only_shrinks_the_variance_of_f(vmp):
    """Figure 2.4: for a far via point f keeps its mean and its variance shrinks, most at the via phase."""
    z_via = torch.tensor([0.4], dtype=F64)
    cond = vmp.condition(z_via, via_at(vmp, z_via, torch.tensor([40.0])))
    assert not bool(cond.inside)
    torch.testing.assert_close(cond.shape.mean(Z), vmp.shape.mean(Z), atol=1e-10, rtol=0)
    prior = vmp.cov(Z, observation_noise=False)
    post = cond.cov(Z, observation_noise=False)
    # prior - posterior is positive semi-definite at every phase (up to float64 rounding)
    assert float(torch.linalg.eigvalsh(prior - post).min()) > -1e-12
    at_via = cond.cov(z_via, observation_noise=False).diagonal(dim1=-2, dim2=-1)
    assert bool((at_via <= 1e-8 * vmp.cov(z_via, observation_noise=False).diagonal(dim1=-2, dim2=-1)).all())


def test_any_outside_via_point_switches_to_h(vmp):
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([0.5, 30.0]))  # the first inside, the second outside
    cond = vmp.condition(z_via, y_via)
    assert not bool(cond.inside)
    assert float((cond.mean(z_via) - y_via).abs().max()) <= VIA_TOL[F64]
    torch.testing.assert_close(cond.mean(Z) - cond.elementary(Z), vmp.shape.mean(Z), atol=1e-10, rtol=0)


def test_via_d2_is_the_distance_from_the_nominal_marginal(vmp):
    z_via = torch.tensor([[0.2, 0.6], [0.35, 0.9]], dtype=F64)
    d2 = torch.tensor([[1.0, 3.0], [8.0, 0.2]], dtype=F64)
    cond = vmp.condition(z_via, via_at(vmp, z_via, d2))
    torch.testing.assert_close(cond.via_d2, d2, atol=1e-9, rtol=0)
    torch.testing.assert_close(
        cond.via_d2, vmp.mahalanobis(z_via, via_at(vmp, z_via, d2)), atol=1e-10, rtol=0
    )
    assert cond.inside.tolist() == [True, False]


def test_confidence_sets_the_threshold(vmp, demos):
    z_via = torch.tensor([0.5], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([4.6]))  # between chi2 quantiles 0.80 (3.22) and 0.95 (5.99)
    assert bool(vmp.condition(z_via, y_via).inside)
    strict = VMP.from_demos(demos, n_basis=vmp.shape.basis.n_basis, confidence=0.8)
    assert strict.threshold == pytest.approx(chi2_quantile(0.8, 2))
    assert not bool(strict.condition(z_via, y_via).inside)


def test_via_uncertainty_widens_the_inside_test(vmp):
    # eq. 2.30: Sigma_via adds to the marginal covariance of the test
    z_via = torch.tensor([0.5], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([12.0]))
    assert not bool(vmp.condition(z_via, y_via).inside)
    cov_via = vmp.cov(z_via)  # doubles the covariance: d2 halves to 6, a hair above 5.99
    assert vmp.condition(z_via, y_via, cov_via).via_d2.item() == pytest.approx(6.0, abs=1e-9)
    loose = vmp.condition(z_via, y_via, 1.5 * cov_via)
    assert bool(loose.inside) and loose.via_d2.item() == pytest.approx(12.0 / 2.5, abs=1e-9)


# -- batching -----------------------------------------------------------------------------------------
def test_batched_branches_equal_separate_calls(vmp):
    b = hvmp.promp.DENSE_MAX_BATCH + 1  # the batch-last path and the unrolled solver; separate calls: LAPACK
    gen = torch.Generator().manual_seed(0)
    u = torch.rand(b, 2, dtype=F64, generator=gen)
    z_via = torch.stack([0.05 + 0.4 * u[:, 0], 0.55 + 0.4 * u[:, 1]], -1)
    d2 = torch.where(torch.arange(b)[:, None] % 2 == 0, 1.0, 20.0) * torch.tensor([1.0, 0.5])
    y_via = via_at(vmp, z_via, d2)
    cond = vmp.condition(z_via, y_via)
    assert cond.batch_shape == (b,)
    assert cond.inside.tolist() == [i % 2 == 0 for i in range(b)]
    for i in [*range(0, 40, 5), b - 2, b - 1]:
        single = vmp.condition(z_via[i], y_via[i])
        assert bool(single.inside) == bool(cond.inside[i])
        # the same math in float64, different solvers
        torch.testing.assert_close(cond.mean(Z)[i], single.mean(Z), atol=1e-10, rtol=0)
        torch.testing.assert_close(cond.cov(Z)[i], single.cov(Z), atol=1e-10, rtol=0)
        torch.testing.assert_close(cond.via_d2[i], single.via_d2, atol=1e-10, rtol=0)
        torch.testing.assert_close(cond[i].mean(Z), single.mean(Z), atol=1e-10, rtol=0)


def test_leading_batch_dims(vmp):
    z_via = torch.tensor([0.25, 0.7], dtype=F64).expand(3, 4, 2)
    d2 = torch.linspace(0.5, 30.0, 12, dtype=F64).reshape(3, 4, 1).expand(3, 4, 2)
    cond = vmp.condition(z_via, via_at(vmp, z_via, d2))
    assert cond.batch_shape == (3, 4) and cond.inside.shape == (3, 4) and cond.via_d2.shape == (3, 4, 2)
    assert cond.mean(Z).shape == (3, 4, 101, 2) and cond.cov(Z).shape == (3, 4, 101, 2, 2)
    assert cond.sample(2, Z).shape == (2, 3, 4, 101, 2)
    flat = vmp.condition(z_via.reshape(12, 2), via_at(vmp, z_via, d2).reshape(12, 2, 2))
    torch.testing.assert_close(cond.mean(Z).reshape(12, 101, 2), flat.mean(Z), atol=1e-12, rtol=0)
    torch.testing.assert_close(cond[1, 2].mean(Z), flat[6].mean(Z), atol=1e-12, rtol=0)
    assert bool(cond.inside[0, 0]) and not bool(cond.inside[2, 3])
    # a phase grid per batch element, [*B, n_z]
    grid = torch.rand(3, 4, 6, dtype=F64, generator=torch.Generator().manual_seed(0))
    assert cond.mean(grid).shape == (3, 4, 6, 2)
    torch.testing.assert_close(cond.mean(grid)[2, 3], cond[2, 3].mean(grid[2, 3]), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        cond.elementary(grid)[0, 1], cond[0, 1].elementary(grid[0, 1]), atol=1e-12, rtol=0
    )


def test_sequential_conditioning_keeps_earlier_via_points(vmp):
    # an environment conditions step by step: the start at z = 0 first, later via points one at a time
    start = via_at(vmp, torch.tensor([0.0], dtype=F64), torch.tensor([0.5]))
    first = vmp.condition(torch.tensor([0.0], dtype=F64), start)
    for d2 in (0.5, 40.0):  # then an inside and an outside via point
        z_next = torch.tensor([0.6], dtype=F64)
        y_next = via_at(vmp, z_next, torch.tensor([d2]))
        second = first.condition(z_next, y_next)
        assert float((second.mean(z_next) - y_next).abs().max()) <= VIA_TOL[F64]
        assert float((second.mean(torch.zeros(1, dtype=F64)) - start).abs().max()) <= VIA_TOL[F64]


def test_samples_pass_through_via_points_in_both_branches(vmp):
    z_via = torch.tensor([[0.3], [0.3]], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([[1.0], [30.0]]))
    cond = vmp.condition(z_via, y_via)
    assert cond.inside.tolist() == [True, False]
    y = cond.sample(64, z_via, generator=torch.Generator().manual_seed(0))
    assert y.shape == (64, 2, 1, 2)
    # sample spread at the via phase is sqrt(jitter) ~ 1e-5 of the prior standard deviation (~0.2)
    assert float((y - y_via).abs().max()) < 1e-4


# -- gradients ------------------------------------------------------------------------------------
@pytest.mark.parametrize("d2", [0.5, 40.0], ids=["inside", "outside"])
def test_gradcheck_conditioned_mean_wrt_vias(vmp, d2):
    # test phases away from the via phases, where the bent h has kinks; d2 far from the threshold so the
    # branch does not flip under gradcheck's perturbations
    z_test = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
    z_via = torch.tensor([0.3, 0.7], dtype=F64, requires_grad=True)
    y_via = via_at(vmp, z_via.detach(), torch.tensor([d2, d2])).requires_grad_()
    assert bool(vmp.condition(z_via, y_via).inside) == (d2 < vmp.threshold)
    assert torch.autograd.gradcheck(lambda z, y: vmp.condition(z, y).mean(z_test), (z_via, y_via))


# -- hard but valid via points (issue section 3) --------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("d2", [0.5, 40.0], ids=["inside", "outside"])
@pytest.mark.parametrize("batch", [(), (5,), (hvmp.promp.DENSE_MAX_BATCH + 1,)])
def test_vias_at_start_and_goal(vmp, dtype, d2, batch):
    z_via = torch.tensor([0.0, 1.0], dtype=F64).expand(*batch, 2)
    y_via = via_at(vmp, z_via, torch.full((*batch, 2), d2))
    model = vmp.to(dtype=dtype)
    cond = model.condition(z_via.to(dtype), y_via.to(dtype))
    assert bool((cond.inside == (d2 < vmp.threshold)).all())
    z = Z.to(dtype)
    assert bool(torch.isfinite(cond.mean(z)).all() and torch.isfinite(cond.cov(z)).all())
    assert float((cond.mean(z_via.to(dtype)) - y_via.to(dtype)).abs().max()) <= VIA_TOL[dtype]
    # the start and goal knots were replaced, not kept beside the via knot as a jump: over 1e-6 of phase
    # the mean moves by slope (< 10 per unit phase) * 1e-6, a jump by the via offset (> 0.05)
    edges = cond.mean(torch.tensor([0.0, 1e-6, 1 - 1e-6, 1.0], dtype=dtype))
    assert float((edges[..., 1, :] - edges[..., 0, :]).abs().max()) < 1e-3
    assert float((edges[..., 3, :] - edges[..., 2, :]).abs().max()) < 1e-3


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("d2", [0.5, 40.0], ids=["inside", "outside"])
def test_two_vias_at_nearly_the_same_phase(vmp, dtype, d2):
    z_via = torch.tensor([0.4, 0.4 + 1e-6], dtype=F64)
    y_via = via_at(vmp, z_via, torch.tensor([d2, d2]))  # a consistent pair, reachable
    model = vmp.to(dtype=dtype)
    cond = model.condition(z_via.to(dtype), y_via.to(dtype))
    z = Z.to(dtype)
    assert bool(torch.isfinite(cond.mean(z)).all() and torch.isfinite(cond.cov(z)).all())
    # the nearly singular pair amplifies rounding by up to 1 / jitter (see test_promp)
    assert (
        float((cond.mean(z_via.to(dtype)) - y_via.to(dtype)).abs().max())
        <= {torch.float32: 1e-4, F64: 1e-5}[dtype]
    )


def test_far_via_point_float32_is_finite(vmp):
    model = vmp.to(dtype=torch.float32)
    z_via = torch.tensor([[0.5], [0.0], [1.0]], dtype=F64)
    y_via = via_at(vmp, z_via, torch.full((3, 1), 100.0))  # 10 standard deviations
    cond = model.condition(z_via.float(), y_via.float())
    assert not bool(cond.inside.any())
    z = Z.float()
    assert bool(torch.isfinite(cond.mean(z)).all() and torch.isfinite(cond.cov(z)).all())
    assert bool(torch.isfinite(cond.sample(3, z, generator=torch.Generator().manual_seed(0))).all())
    assert float((cond.mean(z_via.float()) - y_via.float()).abs().max()) <= 1e-4 * (
        1 + float(y_via.abs().max())
    )


def test_to_and_repr(vmp):
    moved = vmp.to(dtype=torch.float32)
    assert moved.dtype == torch.float32 and moved.knot_y.dtype == torch.float32
    cond = moved.condition(torch.tensor([0.5]), torch.zeros(1, 2))
    assert cond.inside.dtype == torch.bool and cond.to(dtype=F64).inside.dtype == torch.bool
    assert "n_knots=3" in repr(cond)


# -- derivatives at knots and the newest via point (issue 12) -------------------------------------------------
def one_sided(fn, z, side, eps=1e-6):
    """The left (side 0) or right (side 1) finite difference of ``fn`` (a scalar function of a phase) at ``z``."""
    return (fn(z) - fn(z - eps)) / eps if side == 0 else (fn(z + eps) - fn(z)) / eps


@pytest.mark.parametrize("d2", [0.5, 40.0], ids=["inside", "outside"])
def test_derivative_at_a_via_phase_is_the_left_one_sided_one(vmp, d2):
    """At a knot of h the derivative in phase is the slope of the segment that ends there (the left one);
    between knots it is the ordinary one. Finite differences of 1e-6 in float64: agreement to 1e-4."""
    z_via = torch.tensor([0.4], dtype=F64)
    cond = vmp.condition(z_via, via_at(vmp, z_via, torch.tensor([d2])))

    def mean_x(z):
        return float(cond.mean(torch.tensor([z], dtype=F64))[0, 0])

    for z, side in ((0.4, 0), (0.0, 1), (0.25, 0), (0.25, 1)):  # the knot, the start (right), and between
        phase = torch.tensor([z], dtype=F64, requires_grad=True)
        (grad,) = torch.autograd.grad(cond.mean(phase)[0, 0], phase)
        expected = one_sided(mean_x, z, side)
        assert abs(float(grad) - expected) < 1e-4 * max(1.0, abs(expected)), (z, float(grad), expected)
    if d2 > 1:  # h bends at the via point: the two one-sided slopes differ, so the test above could fail
        assert abs(one_sided(mean_x, 0.4, 0) - one_sided(mean_x, 0.4, 1)) > 0.1


def test_jacobian_wrt_the_via_phase_on_a_grid_that_contains_it(vmp):
    """d mean(grid) / d z_via, with the via phase itself on the grid, against one-sided differences of the via
    phase. h depends on z - z_via, so the left derivative in z at the knot is the right one in z_via: moving
    the via phase up leaves the grid point on the segment that ends at the via point."""
    grid = torch.linspace(0.0, 1.0, 11, dtype=F64)  # holds 0.4
    y_via = via_at(vmp, torch.tensor([0.4], dtype=F64), torch.tensor([40.0]))

    def mean_at(z):
        return vmp.condition(z, y_via).mean(grid)

    z = torch.tensor([0.4], dtype=F64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(mean_at, z)[..., 0]  # [11, 2]
    eps = 1e-7
    right = (mean_at(z.detach() + eps) - mean_at(z.detach())) / eps
    torch.testing.assert_close(jac, right, atol=1e-4, rtol=1e-4)
    left = (mean_at(z.detach()) - mean_at(z.detach() - eps)) / eps
    assert (left - right).abs().max() > 0.1  # a kink: the convention is what is tested


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("first, second", [(0.5, 0.5), (40.0, 40.0), (0.5, 40.0), (40.0, 0.5)])
def test_the_newest_via_point_wins_at_a_shared_phase(vmp, dtype, first, second):
    """Two via points at one interior phase, chained or in one call, inside or outside: the conditioned mean
    passes through the newer one."""
    model = vmp.to(dtype=dtype)
    z = torch.tensor([0.4], dtype=F64)
    older = via_at(vmp, z, torch.tensor([first])).to(dtype)
    newer = (2 * vmp.mean(z) - via_at(vmp, z, torch.tensor([second]))).to(dtype)  # on the other side
    zz = z.to(dtype)
    chained = model.condition(zz, older).condition(zz, newer)
    at_once = model.condition(torch.cat([zz, zz]), torch.cat([older, newer]))
    for cond in (chained, at_once):
        torch.testing.assert_close(cond.mean(zz), newer, atol=VIA_TOL[dtype] * 10, rtol=0)


@pytest.mark.parametrize("batch", [3, 40], ids=["few phases", "many phases"])
def test_the_newest_via_point_wins_in_a_batch_with_and_without_ties(vmp, batch):
    """Ties are found in Python at a few via points and by tensor operations beyond: in a batch where some
    rows have two via points at one phase, or one at the goal, those rows pass through the newer one, and
    the rows without ties equal their own conditioning."""
    g = torch.Generator().manual_seed(7)
    z_via = torch.rand(batch, 2, dtype=F64, generator=g) * 0.8 + 0.1
    z_via[0, 1] = z_via[0, 0]  # two via points at one phase
    z_via[1, 1] = 1.0  # a via point on the goal knot
    y_via = vmp.mean(z_via) + 0.3 * torch.randn(batch, 2, 2, dtype=F64, generator=g)
    cond = vmp.condition(z_via, y_via)
    torch.testing.assert_close(cond.mean(z_via[:, 1:]), y_via[:, 1:], atol=VIA_TOL[F64], rtol=0)
    torch.testing.assert_close(cond.mean(z_via)[2:], y_via[2:], atol=VIA_TOL[F64], rtol=0)
    for i in (0, 1, batch - 1):
        one = vmp.condition(z_via[i], y_via[i])
        torch.testing.assert_close(cond[i].mean(Z), one.mean(Z), atol=1e-10, rtol=0)


def test_conditioning_first_met_under_inference_mode_still_backpropagates(vmp, monkeypatch):
    """What a conditioning caches for later calls (the knots' merge order) is made outside inference mode: a
    first call under ``torch.inference_mode()`` (an evaluation) must not break a later one with autograd."""
    import hvmp.vmp

    monkeypatch.setattr(hvmp.vmp, "_ORDERS", {})
    z_via = torch.tensor([[0.3, 0.6]], dtype=F64)
    with torch.inference_mode():
        vmp.condition(z_via, vmp.mean(z_via))
    y_via = vmp.mean(z_via).requires_grad_()
    vmp.condition(z_via, y_via).mean(Z).sum().backward()
    assert y_via.grad is not None and bool(torch.isfinite(y_via.grad).all())


@pytest.mark.parametrize("layout", ["shared", "per trajectory"])
def test_mean_without_autograd_equals_the_autograd_path(vmp, layout):
    """Without autograd ``f`` is decoded and ``h`` added in place a chunk of trajectories at a time; over
    several chunks (and a ragged last one) that equals the differentiable one-shot path."""
    from hvmp._conditioning import ROW_CHUNK

    g = torch.Generator().manual_seed(5)
    n_z = 200
    batch = 3 * ROW_CHUNK // (n_z * vmp.shape.basis.n_basis) + 11  # three full chunks and a ragged one
    z0 = 0.5 * torch.rand(batch, generator=g, dtype=F64)
    z_via = torch.stack([z0, z0 + 0.1 + 0.4 * torch.rand(batch, generator=g, dtype=F64)], -1)
    scale = torch.where(torch.arange(batch) % 2 == 0, 1e-3, 1.0).to(F64)[:, None, None]  # both branches
    y_via = vmp.mean(z_via) + scale * torch.randn(batch, 2, 2, generator=g, dtype=F64)
    cond = vmp.condition(z_via, y_via)
    assert 0 < cond.inside.sum() < batch
    grid = torch.linspace(0.0, 1.0, n_z, dtype=F64)
    z = grid if layout == "shared" else grid.expand(batch, -1).contiguous()
    with torch.no_grad():
        fast = cond.mean(z)
    slow = cond.mean(z.clone().requires_grad_()).detach()
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
