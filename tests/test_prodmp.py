"""ProDMP (Li et al., RA-L 2023): the closed-form DMP solution as a linear basis, its Gaussian over weights and
goal, conditioning, the initial state, agreement with mp-pytorch and use as the environment's lower layer."""

import logging

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs
import hvmp
from hvmp import ProDMP, ProDMPBasis, ProMP

F64 = torch.float64
Z = torch.linspace(0.0, 1.0, 101, dtype=F64)
BASIS = ProDMPBasis(10)
#: the spacing of the basis's integration grid: finite differences on its nodes see no interpolation error
H = 1.0 / (BASIS.n_grid - 1)


@pytest.fixture(scope="module")
def prodmp(demos):
    return ProDMP.from_demos(demos, n_basis=20)


def random_prodmp(seed=0, batch=()):
    """A ProDMP with random weights, goal and initial state (weights of order one: the basis is scaled)."""
    g = torch.Generator().manual_seed(seed)
    k = BASIS.n_basis
    w = torch.randn(*batch, 2, k, dtype=F64, generator=g)
    cov = torch.eye(2 * k, dtype=F64) * 0.1
    y0 = torch.randn(*batch, 2, dtype=F64, generator=g)
    dy0 = torch.randn(*batch, 2, dtype=F64, generator=g)
    return ProDMP(ProMP(BASIS, w, cov), y0, dy0)


# -- the dynamical system -----------------------------------------------------------------------------
def test_mean_solves_the_dmp_with_its_initial_state():
    """``y'' + alpha y' + k^2 y = k^2 g + sum_i w_i s_i f_i`` (tau = 1, alpha beta = k^2), the DMP with the
    scaled forcing basis, checked with central differences of ``mean`` on the integration grid's nodes: the
    O(H^2) difference error (2e-5 relative here) dominates, the trapezoid rule's is smaller."""
    p = random_prodmp()
    w = p.shape.mean_w  # [2, K + 1], the goal last
    z = torch.arange(BASIS.n_grid, dtype=F64) * H
    y = p.mean(z)  # [n_grid, 2]
    d1 = (y[2:] - y[:-2]) / (2 * H)
    d2 = (y[2:] - 2 * y[1:-1] + y[:-2]) / H**2
    k = BASIS.k
    rhs = k**2 * w[:, -1] + BASIS.forcing(z[1:-1]) @ w[:, :-1].T
    lhs = d2 + BASIS.alpha * d1 + k**2 * y[1:-1]
    assert float((lhs - rhs).abs().max() / rhs.abs().max()) < 1e-4
    # the analytic derivatives satisfy it to rounding
    vel, _ = p.time_derivative(z, 1)
    acc, _ = p.time_derivative(z, 2)
    torch.testing.assert_close(
        acc + BASIS.alpha * vel + k**2 * y, k**2 * w[:, -1] + BASIS.forcing(z) @ w[:, :-1].T
    )
    zero = torch.zeros(1, dtype=F64)
    torch.testing.assert_close(p.mean(zero)[0], p.y0, atol=1e-14, rtol=0)
    torch.testing.assert_close(p.time_derivative(zero, 1)[0][0], p.dy0, atol=1e-13, rtol=0)
    # second-order one-sided difference: O(H^2 y''' / 3), y''' ~ 5e4 at the start
    torch.testing.assert_close((-3 * y[0] + 4 * y[1] - y[2]) / (2 * H), p.dy0, atol=1e-2, rtol=0)


def test_basis_vanishes_at_the_start_and_the_goal_basis_is_closed_form():
    phi = BASIS(Z)  # [101, K + 1]
    assert phi.shape == (101, 11)
    torch.testing.assert_close(phi[0], torch.zeros(11, dtype=F64), atol=0, rtol=0)
    torch.testing.assert_close(BASIS.derivatives(Z[:1], 1)[0], torch.zeros(11, dtype=F64), atol=1e-14, rtol=0)
    k = BASIS.k
    torch.testing.assert_close(phi[:, -1], 1 - (1 + k * Z) * torch.exp(-k * Z), atol=1e-15, rtol=0)
    # scaled to peak at 1 on [0, 1] (evaluated on the grid's nodes, where the maximum is taken)
    nodes = torch.arange(BASIS.n_grid, dtype=F64) * H
    torch.testing.assert_close(BASIS(nodes)[:, :-1].amax(0), torch.ones(10, dtype=F64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("order", [1, 2])
def test_derivatives_match_central_differences(order):
    """On grid nodes (steps of one grid spacing): the O(H^2) difference error is ~4e-5 relative."""
    j = torch.randint(2, BASIS.n_grid - 2, (200,), generator=torch.Generator().manual_seed(1))
    z = j.to(F64) * H
    if order == 1:
        fd = (BASIS(z + H) - BASIS(z - H)) / (2 * H)
    else:
        fd = (BASIS(z + H) - 2 * BASIS(z) + BASIS(z - H)) / H**2
    exact = BASIS.derivatives(z, order)
    assert exact.shape == (200, 11)
    assert float((fd - exact).abs().max() / exact.abs().max()) < 1e-4
    # the initial-state functions are analytic everywhere: off-grid phases, a small step
    z = torch.rand(50, dtype=F64, generator=torch.Generator().manual_seed(2))
    e = 1e-5
    lower = BASIS.initial(z, order - 1)
    fd = (BASIS.initial(z + e, order - 1) - BASIS.initial(z - e, order - 1)) / (2 * e)
    torch.testing.assert_close(fd, BASIS.initial(z, order), atol=1e-6 * float(lower.abs().max() + 1), rtol=0)


def test_phase_gradient_flows_through_the_interpolation():
    z = torch.tensor([0.3, 0.61], dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(BASIS(z).sum(), z)
    # the slope of the linear interpolation between nodes: the derivative up to O(H)
    torch.testing.assert_close(grad, BASIS.derivatives(z.detach(), 1).sum(-1), rtol=1e-2, atol=1e-2)


# -- learning -----------------------------------------------------------------------------------------
def test_from_demos_reproduces_the_demonstrations(demos, prodmp):
    assert isinstance(prodmp, hvmp.LowerLayer)
    assert prodmp.batch_shape == () and prodmp.n_dof == 2 and prodmp.dtype == F64
    assert prodmp.shape.mean_w.shape == (2, 21)
    torch.testing.assert_close(prodmp.y0, demos.positions[:, 0].mean(0), atol=1e-14, rtol=0)
    step = demos.positions[:, 1] - demos.positions[:, 0]
    torch.testing.assert_close(prodmp.dy0, step.mean(0) * (demos.n_steps - 1), atol=1e-12, rtol=0)
    # the l-shape's corner limits the fit, as it limits a ProMP's (both ~0.03 here)
    error = (prodmp.mean(demos.phases) - demos.positions.mean(0)).norm(dim=-1)
    assert float(error.max()) < 0.05
    eig = torch.linalg.eigvalsh(prodmp.cov(Z))
    assert float(eig.min()) > 0
    assert float(torch.linalg.eigvalsh(prodmp.cov(Z, observation_noise=False)).min()) > -1e-12
    # the initial state is deterministic: at z = 0 only the observation noise is left
    torch.testing.assert_close(prodmp.cov(Z[:1])[0], prodmp.shape.obs_cov, atol=1e-15, rtol=0)


def test_sample_is_the_offset_plus_the_shapes_sample(prodmp):
    samples = prodmp.sample(3, Z, generator=torch.Generator().manual_seed(0))
    shape = prodmp.shape.sample(3, Z, generator=torch.Generator().manual_seed(0))
    assert samples.shape == (3, 101, 2)
    torch.testing.assert_close(samples, prodmp.offset(Z) + shape, atol=0, rtol=0)
    torch.testing.assert_close(samples[:, 0], prodmp.y0.expand(3, 2), atol=1e-14, rtol=0)


def test_float32_copy_agrees(prodmp):
    low = prodmp.to(dtype=torch.float32)
    assert low.dtype == torch.float32 and low.y0.dtype == torch.float32
    z = Z.to(torch.float32)
    torch.testing.assert_close(low.mean(z).double(), prodmp.mean(Z), atol=1e-4, rtol=0)
    cond = low.condition(torch.tensor([0.4]), low.mean(torch.tensor([0.4])) + 0.2)
    torch.testing.assert_close(
        cond.mean(torch.tensor([0.4])), low.mean(torch.tensor([0.4])) + 0.2, atol=1e-3, rtol=0
    )


# -- conditioning -------------------------------------------------------------------------------------
def test_conditioned_mean_passes_through_the_via_points(prodmp):
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = prodmp.mean(z_via) + torch.tensor([[0.3, -0.2], [-0.25, 0.15]], dtype=F64)
    cond = prodmp.condition(z_via, y_via)
    torch.testing.assert_close(cond.mean(z_via), y_via, atol=1e-6, rtol=0)
    # linear in the weights: exactly the shape conditioned on the via points minus the initial-state term
    shape = prodmp.shape.condition(z_via, y_via - prodmp.offset(z_via))
    torch.testing.assert_close(cond.shape.mean_w, shape.mean_w, atol=1e-12, rtol=0)
    # the start stays, the variance shrinks at the via points
    torch.testing.assert_close(cond.mean(Z[:1])[0], prodmp.y0, atol=1e-14, rtol=0)
    assert bool((cond.cov(z_via, observation_noise=False).diagonal(dim1=-2, dim2=-1) < 1e-6).all())


def test_batched_conditioning_equals_one_by_one(prodmp):
    g = torch.Generator().manual_seed(3)
    z_via = torch.sort(torch.rand(5, 2, dtype=F64, generator=g) * 0.9 + 0.05, -1).values  # [5, 2]
    y_via = prodmp.mean(z_via) + 0.3 * torch.randn(5, 2, 2, dtype=F64, generator=g)  # [5, 2, 2]
    cond = prodmp.condition(z_via, y_via)
    assert cond.batch_shape == (5,)
    mean, cov = cond.mean(Z), cond.cov(Z)  # [5, 101, 2], [5, 101, 2, 2]
    for i in range(5):
        one = prodmp.condition(z_via[i], y_via[i])
        torch.testing.assert_close(mean[i], one.mean(Z), atol=1e-10, rtol=0)
        torch.testing.assert_close(cov[i], one.cov(Z), atol=1e-10, rtol=0)
    torch.testing.assert_close(cond.mean(z_via), y_via, atol=1e-6, rtol=0)


def test_a_batch_of_initial_velocities_conditions_row_by_row(prodmp):
    """A batch from the initial velocity alone (``dy0 [B, D]``, ``y0 [D]``) broadcasts in the via points'
    initial-state term: each row passes through the via points and equals its own ProDMP conditioned."""
    dy0 = prodmp.dy0 + 0.2 * torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(4))
    batched = hvmp.ProDMP(prodmp.shape, prodmp.y0, dy0)
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = prodmp.mean(z_via) + 0.25
    cond = batched.condition(z_via, y_via)
    assert cond.batch_shape == (3,)
    torch.testing.assert_close(cond.mean(z_via), y_via.expand(3, 2, 2), atol=1e-6, rtol=0)
    for i in range(3):
        one = hvmp.ProDMP(prodmp.shape, prodmp.y0, dy0[i]).condition(z_via, y_via)
        torch.testing.assert_close(cond.mean(Z)[i], one.mean(Z), atol=1e-10, rtol=0)


def test_initial_states_batched_beyond_the_via_points_condition_row_by_row():
    """A ProDMP batched [2, 2] in its weights and initial state, conditioned on via points batched [2]: the
    initial-state term has more batch dimensions than the via points (no single bmm), and each row equals
    its own conditioning."""
    model = random_prodmp(seed=6, batch=(2, 2))
    z_via = torch.tensor([[0.3, 0.6], [0.2, 0.7]], dtype=F64)
    y_via = torch.randn(2, 2, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    cond = model.condition(z_via, y_via)
    assert cond.batch_shape == (2, 2)
    torch.testing.assert_close(cond.mean(z_via), y_via.expand(2, 2, 2, 2), atol=1e-6, rtol=0)
    one = ProDMP(
        ProMP(BASIS, model.shape.mean_w[1, 0], model.shape.prior_cov_w), model.y0[1, 0], model.dy0[1, 0]
    )
    torch.testing.assert_close(
        cond.mean(Z)[1, 0], one.condition(z_via[0], y_via[0]).mean(Z), atol=1e-10, rtol=0
    )


@pytest.mark.parametrize("n_z", [5, 200])
def test_a_grid_with_leading_ones_decodes_as_the_shared_grid(n_z):
    """``[1, n_z]`` (the environment's layout at one trajectory) gives the shared grid's numbers bit for bit,
    for a batch of weights too."""
    model = random_prodmp(seed=2, batch=(4,)).to(dtype=torch.float32)
    grid = torch.linspace(0.0, 1.0, n_z)
    with torch.no_grad():
        assert torch.equal(model.mean(grid[None]), model.mean(grid))
        assert torch.equal(model[:1].mean(grid[None]), model[:1].mean(grid))


def test_a_via_point_at_the_start_sets_the_initial_position(prodmp):
    """Every basis function is zero at z = 0, so a via point there (the environment's particle at the start of
    an episode) becomes the initial position; the other via points are still hit from there. Batched: only
    the rows with a via point at z = 0 move their start."""
    z_via = torch.tensor([[0.0, 0.5], [0.2, 0.5]], dtype=F64)  # [2, 2]: row 1 has no via point at the start
    y_via = prodmp.mean(z_via) + 0.2
    cond = prodmp.condition(z_via, y_via)
    mean = cond.mean(Z)  # [2, n_z, 2]
    assert bool(mean.isfinite().all())
    torch.testing.assert_close(mean[0, 0], y_via[0, 0], atol=1e-12, rtol=0)
    torch.testing.assert_close(mean[1, 0], prodmp.y0, atol=1e-12, rtol=0)
    torch.testing.assert_close(cond.mean(z_via), y_via, atol=1e-6, rtol=0)


def test_condition_initial_moves_the_start_and_keeps_the_weights(prodmp):
    y0 = torch.tensor([[0.0, 0.0], [1.0, -1.0], [-0.5, 0.3]], dtype=F64)  # [3, 2]
    dy0 = torch.tensor([[0.0, 0.0], [2.0, 1.0], [-1.0, 0.5]], dtype=F64)
    moved = prodmp.condition_initial(y0, dy0)
    assert moved.batch_shape == (3,)
    zero = torch.zeros(1, dtype=F64)
    torch.testing.assert_close(moved.mean(zero)[:, 0], y0, atol=1e-14, rtol=0)
    torch.testing.assert_close(moved.time_derivative(zero, 1)[0][:, 0], dy0, atol=1e-12, rtol=0)
    assert moved.shape is prodmp.shape  # the weights' distribution is untouched
    assert moved.cov(Z).shape == (3, 101, 2, 2)
    torch.testing.assert_close(moved.cov(Z), prodmp.cov(Z).expand(3, -1, -1, -1), atol=0, rtol=0)
    # the trajectory differs by the initial-state term only, decayed by the goal to (1 + k) e^-k ~ 5e-5 of it
    delta = moved.mean(Z) - prodmp.mean(Z)
    torch.testing.assert_close(delta, BASIS.offset(Z, y0 - prodmp.y0, dy0 - prodmp.dy0), atol=1e-12, rtol=0)
    assert float(delta[:, -1].abs().max()) < 1e-3
    # velocity kept when not given; a conditioned ProDMP keeps its via points
    kept = prodmp.condition_initial(y0[1])
    torch.testing.assert_close(kept.dy0, prodmp.dy0, atol=0, rtol=0)
    cond = prodmp.condition(torch.tensor([0.6], dtype=F64), prodmp.mean(torch.tensor([0.6], dtype=F64)) + 0.3)
    torch.testing.assert_close(cond.condition_initial(y0[1]).shape.mean_w, cond.shape.mean_w, atol=0, rtol=0)


def test_time_derivative_scales_with_the_phase_rate(prodmp):
    z = torch.tensor([0.2, 0.5, 0.8], dtype=F64)
    vel, cov = prodmp.time_derivative(z, 1, rate=2.0)
    unit, unit_cov = prodmp.time_derivative(z, 1)
    torch.testing.assert_close(vel, 2.0 * unit, atol=1e-12, rtol=0)
    torch.testing.assert_close(cov, 4.0 * unit_cov, atol=1e-12, rtol=0)
    acc, _ = prodmp.time_derivative(z, 2, rate=2.0, rate_derivative=0.5)
    unit_acc, _ = prodmp.time_derivative(z, 2)
    torch.testing.assert_close(acc, 4.0 * unit_acc + 0.5 * unit, atol=1e-10, rtol=0)


# -- mp-pytorch ---------------------------------------------------------------------------------------
def test_agrees_with_mp_pytorch():
    """The same DMP in mp-pytorch (``mp_pytorch.mp.ProDMP``), float64, a batch of 3.

    Mapping: its ``ExpDecayPhaseGenerator(tau=1, alpha_phase=3)`` and ``ProDMPBasisGenerator(num_basis=10,
    basis_bandwidth_factor=3, alpha=25)`` are our defaults (same centres, bandwidths, forcing ``x psi / sum
    psi``, goal basis); its pre-computation grid ``dt = 1 / 2000`` over ``pre_compute_length_factor = 1`` is our
    2001-point grid; ``auto_scale_basis=True`` is our column scaling, except that it also divides the goal
    column by its maximum on the grid (``1 - e^-12.5 (1 + 12.5)``), so its goal parameter is ours times that
    maximum; ``init_time = 0``; ``init_vel`` is per unit time, ours per unit phase, equal for ``tau = 1``.

    On the grid's nodes both integrate with the same trapezoid rule: agreement to rounding (1e-10). Between
    nodes mp-pytorch interpolates ``y1``, ``y2`` and the basis linearly where we evaluate ``y1``, ``y2``
    exactly, an O(H^2 k^2 / 8) difference (~6e-5 here, trajectories of size ~4): 1e-3 at the demos' phases.
    """
    pytest.importorskip("mp_pytorch")
    from mp_pytorch.basis_gn import ProDMPBasisGenerator
    from mp_pytorch.mp import ProDMP as TheirProDMP
    from mp_pytorch.phase_gn import ExpDecayPhaseGenerator

    logging.getLogger().setLevel(logging.ERROR)  # its warnings about scaled goals
    phase = ExpDecayPhaseGenerator(tau=1.0, alpha_phase=3.0, dtype=F64)
    basis = ProDMPBasisGenerator(
        phase,
        num_basis=10,
        basis_bandwidth_factor=3,
        dt=H,
        alpha=25.0,
        pre_compute_length_factor=1,
        dtype=F64,
    )
    theirs = TheirProDMP(basis, num_dof=2, dtype=F64, auto_scale_basis=True)
    ours = random_prodmp(seed=4, batch=(3,))
    params = ours.shape.mean_w.clone()  # [3, 2, K + 1]
    goal_max = basis.pc_pos_basis[:, -1].max()
    params[..., -1] *= goal_max
    scale = torch.ones(11, dtype=F64)
    scale[-1] = goal_max
    cov = ours.shape.cov_w * torch.cat([scale, scale]).outer(torch.cat([scale, scale]))
    for z, tol in (
        (torch.arange(BASIS.n_grid, dtype=F64) * H, 1e-10),
        (torch.linspace(0, 1, 100, dtype=F64), 1e-3),
    ):
        theirs.update_inputs(
            times=z.expand(3, -1),
            params=params.reshape(3, -1),
            params_L=torch.linalg.cholesky(cov).expand(3, -1, -1),
            init_time=torch.zeros(3, dtype=F64),
            init_pos=ours.y0,
            init_vel=ours.dy0,
        )
        torch.testing.assert_close(theirs.get_traj_pos(), ours.mean(z), atol=tol, rtol=0)
        torch.testing.assert_close(
            theirs.get_traj_vel(), ours.time_derivative(z, 1)[0], atol=10 * tol, rtol=0
        )
        # their [D * T, D * T] covariance (dof-major) against our per-phase [T, D, D] blocks
        full = theirs.get_traj_pos_cov(reg=0.0).reshape(3, 2, z.shape[0], 2, z.shape[0])
        blocks = full.diagonal(dim1=2, dim2=4).permute(0, 3, 1, 2)  # [3, T, D, D]
        torch.testing.assert_close(blocks, ours.cov(z, observation_noise=False), atol=tol, rtol=0)


# -- the environment ------------------------------------------------------------------------------------
def test_environment_runs_on_a_prodmp():
    assert envs.LOWER_LAYERS["prodmp"] == (ProDMP, "ProDMP")
    env = envs.make_env(dataset="lshape", mp="prodmp", phase="relu", num_envs=4, seed=0)
    assert isinstance(env.mp, ProDMP) and env.mp.shape.mean_w.shape == (2, 21)
    check_env_specs(env, break_when_any_done="both", seed=1)
    rollout = env.rollout(5, break_when_any_done=False)
    assert rollout["next", "observation"].shape == (4, 5, 10)
    assert bool(rollout["next", "observation"].isfinite().all())
    assert bool(rollout["next", "reward"].isfinite().all())


# -- bad input ------------------------------------------------------------------------------------------
def test_bad_input_names_the_argument(prodmp):
    shape = prodmp.shape
    with pytest.raises(ValueError, match=r"y0 must have shape \[\*B, 2\]"):
        ProDMP(shape, torch.zeros(3, dtype=F64), prodmp.dy0)
    with pytest.raises(ValueError, match=r"dy0 must have shape \[\*B, 2\]"):
        ProDMP(shape, prodmp.y0, torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match="do not broadcast"):
        ProDMP(shape, torch.zeros(3, 2, dtype=F64), torch.zeros(4, 2, dtype=F64))
    with pytest.raises(TypeError, match=r"y0 has dtype torch\.float32"):
        ProDMP(shape, prodmp.y0.float(), prodmp.dy0)
    with pytest.raises(ValueError, match="y0 contains NaN"):
        prodmp.condition_initial(torch.tensor([float("nan"), 0.0], dtype=F64))
    with pytest.raises(TypeError, match="shape must be a ProMP"):
        ProDMP(prodmp, prodmp.y0, prodmp.dy0)
    rbf = ProMP(hvmp.NormalizedRBF(21), shape.mean_w, shape.prior_cov_w)
    with pytest.raises(TypeError, match="ProDMPBasis"):
        ProDMP(rbf, prodmp.y0, prodmp.dy0)
    with pytest.raises(ValueError, match="n_forcing must be an integer >= 2"):
        ProDMPBasis(1)
    with pytest.raises(ValueError, match="alpha_phase must be positive"):
        ProDMPBasis(10, alpha_phase=0.0)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        BASIS.derivatives(Z, 3)
    with pytest.raises(ValueError, match="order must be 1"):
        prodmp.time_derivative(Z, 3)
    with pytest.raises(ValueError, match="y_via must have shape"):
        prodmp.condition(torch.tensor([0.5], dtype=F64), torch.zeros(1, 3, dtype=F64))
    with pytest.raises(ValueError, match="z must lie in"):
        prodmp.mean(torch.tensor([1.5], dtype=F64))
    with pytest.raises(ValueError, match="at least 2 steps"):
        ProDMP.from_demos(torch.zeros(3, 1, 2, dtype=F64))


def test_float32_basis_keeps_gradients_at_exact_zeros():
    """Flushing float32 subnormals must not block the gradient of exact zeros (the basis at z = 0)."""
    basis = hvmp.prodmp.ProDMPBasis()
    for dtype in (torch.float32, torch.float64):
        z = torch.zeros(1, dtype=dtype, requires_grad=True)
        (grad,) = torch.autograd.grad(basis(z)[..., :-1].sum() + basis.initial(z)[..., 1].sum(), z)
        assert abs(float(grad)) > 0.5, dtype  # z e^{-kz} alone has derivative 1 there


# -- the chunked paths without autograd -----------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_basis_and_mean_without_autograd_equal_the_autograd_path(dtype):
    """Without a gradient to ``z`` the basis is built in chunks of phases (and a per-trajectory mean a chunk of
    trajectories at a time); across several chunks it equals the one-shot, differentiable path to within the
    subnormal range (phases below eps / (n_grid - 1) decode as 0: float32 1e-10, where the basis is ~1e-12)."""
    g = torch.Generator().manual_seed(3)
    batch, n_z = 5 * ProDMPBasis._CHUNK // 200 + 7, 200  # 5 full chunks and a ragged one
    z = torch.rand(batch, n_z, dtype=dtype, generator=g)
    z[0, :4] = torch.tensor([0.0, 1e-30, 1.0, 0.5])
    model = random_prodmp(seed=4, batch=(batch,)).to(dtype=dtype)
    assert ProDMPBasis._CHUNK < batch * n_z
    tol = 1e-11 if dtype == torch.float32 else 1e-20
    with torch.no_grad():
        phi, mean = BASIS.with_initial(z), model.mean(z)
    zg = z.clone().requires_grad_()
    torch.testing.assert_close(phi, BASIS.with_initial(zg).detach(), rtol=0, atol=tol)
    torch.testing.assert_close(BASIS(z), phi[..., :-2], rtol=0, atol=0)
    reference = model.offset(zg) + hvmp._conditioning.decode(BASIS(zg), model.shape.mean_w)
    torch.testing.assert_close(
        mean, reference.detach(), rtol=1e-6 if dtype == torch.float32 else 1e-12, atol=1e-6
    )
    if dtype == torch.float32:
        info = torch.finfo(dtype)
        assert not ((phi != 0) & (phi.abs() < info.tiny)).any(), "a subnormal reached the GEMM"


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("initial", [False, True], ids=["basis", "with_initial"])
def test_few_phases_take_the_short_path_to_the_same_numbers(dtype, initial, monkeypatch):
    """A few phases (via points, one grid) skip the chunked buffers: bit for bit the chunked path's numbers,
    at the edges of the table and in the float32 subnormal range as well, and no subnormal reaches a GEMM."""
    z = torch.cat(
        [
            torch.tensor([0.0, 1.0, 1e-30, 1e-12, 1e-7, 0.5, 1.0 - 1e-7]),
            torch.rand(300, generator=torch.Generator().manual_seed(5)),
        ]
    ).to(dtype)
    call = BASIS.with_initial if initial else BASIS
    assert z.numel() <= ProDMPBasis._SMALL
    short = call(z.reshape(-1, 1))  # a shape beyond one axis comes back in it
    monkeypatch.setattr(ProDMPBasis, "_SMALL", -1)
    chunked = call(z.reshape(-1, 1))
    assert short.shape == (z.numel(), 1, BASIS.n_forcing + 1 + 2 * initial)
    assert torch.equal(short, chunked)
    if dtype == torch.float32:
        assert not ((short != 0) & (short.abs() < torch.finfo(dtype).tiny)).any()
