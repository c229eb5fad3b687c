"""ProMP learning, decoding and Bayesian conditioning on via points (thesis section 2.1.2, eqs. 2.5-2.18)."""

import pytest
import torch

import hvmp
from hvmp import VMP, ProDMP, ProMP

F64 = torch.float64
Z = torch.linspace(0.0, 1.0, 41, dtype=F64)
#: how close a conditioned mean must come to its via points: the solve carries a relative jitter of 1e-10
#: (float64) / 1e-6 (float32) of the prior variance, times residuals of order one in canonical units
VIA_TOL = {torch.float32: 1e-4, F64: 1e-8}
#: a batch beyond the dense small-batch path: conditioning takes the batch-last one (FastGain, unrolled solver)
BIG = (hvmp.promp.DENSE_MAX_BATCH + 1,)


def observation_matrix(phi, n_dof=2):
    """``H`` of eq. 2.9 for via phases: ``H[(v, d), (e, k)] = delta_de phi[v, k]``, phi [V, K] -> [V*D, D*K]."""
    n_via, k = phi.shape
    eye = torch.eye(n_dof, dtype=phi.dtype)
    return torch.einsum("vk,de->vdek", phi, eye).reshape(n_via * n_dof, n_dof * k)


def dense_condition(promp, z_via, y_via, cov_via):
    """eqs. 2.16-2.18 written out with dense matrices (the textbook form), for one set of via points."""
    h = observation_matrix(promp.basis(z_via))
    sigma, mu = promp.cov_w, promp.mean_w.reshape(-1)
    gain = sigma @ h.T @ torch.linalg.inv(torch.block_diag(*cov_via) + h @ sigma @ h.T)  # L, eq. 2.18
    mean = mu + gain @ (y_via.reshape(-1) - h @ mu)  # eq. 2.16
    cov = sigma - gain @ h @ sigma  # eq. 2.17
    return mean.reshape(promp.mean_w.shape), cov


def separated_vias(batch, generator):
    """Via phases [*batch, 2], one in (0.05, 0.45) and one in (0.55, 0.95): well apart, so exact via points
    are reachable and conditioning is well posed."""
    u = torch.rand(*batch, 2, dtype=F64, generator=generator)
    return torch.stack([0.05 + 0.4 * u[..., 0], 0.55 + 0.4 * u[..., 1]], -1)


def offsets(promp, z_via, scale, generator):
    """Via positions: the prior mean plus ``scale`` prior standard deviations in random directions."""
    std = promp.cov(z_via).diagonal(dim1=-2, dim2=-1).sqrt()
    return promp.mean(z_via) + scale * std * torch.randn(std.shape, dtype=F64, generator=generator)


# -- learning and decoding ------------------------------------------------------------------------------
def test_from_demos_is_ridge_regression_then_sample_moments(demos, promp):
    k, lam, reg = promp.basis.n_basis, 1e-6, 1e-4  # from_demos defaults
    phi = promp.basis(demos.phases)  # [T, K]
    # eq. 2.6 per demo and DoF, written out
    w = torch.linalg.inv(phi.T @ phi + lam * torch.eye(k, dtype=F64)) @ phi.T @ demos.positions  # [N, K, D]
    w = w.transpose(1, 2).reshape(demos.n_demos, -1)  # dof-major [N, D*K]
    cov = torch.cov(w.T) + reg * torch.eye(2 * k, dtype=F64)
    # the same regression solved two ways: agreement to ~1e-12 of weights of order one
    torch.testing.assert_close(promp.mean_w, w.mean(0).reshape(2, k), atol=1e-10, rtol=0)
    torch.testing.assert_close(promp.cov_w, cov, atol=1e-10, rtol=0)
    resid = demos.positions - torch.einsum("tk,ndk->ntd", phi, w.reshape(-1, 2, k))
    torch.testing.assert_close(promp.obs_cov, torch.diag(resid.square().mean((0, 1))), atol=1e-12, rtol=0)
    assert promp.batch_shape == () and promp.dtype == F64 and promp.n_dof == 2


def test_mean_reproduces_the_demonstration_mean(demos, promp):
    # the mean weights decode to the mean of the per-demo fits, so its squared error, averaged over steps,
    # is at most the average squared fit residual, trace(obs_cov) (Jensen); rounding aside
    err = promp.mean(demos.phases) - demos.positions.mean(0)
    assert float(err.square().sum(-1).mean()) <= float(promp.obs_cov.trace()) + 1e-12
    # and 10 basis functions keep even the l-shape's corner within a tenth of the unit standard deviation
    assert float(err.abs().max()) < 0.1


def test_from_tensor_equals_from_demonstrations(demos, promp):
    again = ProMP.from_demos(demos.positions, n_basis=promp.basis.n_basis)
    assert torch.equal(again.mean_w, promp.mean_w) and torch.equal(again.cov_w, promp.cov_w)


def test_marginal_is_eq_2_10(promp):
    phi = promp.basis(Z)
    for i in (0, 17, 40):
        h = observation_matrix(phi[i : i + 1])  # [D, D*K]
        torch.testing.assert_close(promp.mean(Z)[i], h @ promp.mean_w.reshape(-1), atol=1e-14, rtol=0)
        cov = h @ promp.cov_w @ h.T
        torch.testing.assert_close(promp.cov(Z, observation_noise=False)[i], cov, atol=1e-14, rtol=0)
        torch.testing.assert_close(promp.cov(Z)[i], cov + promp.obs_cov, atol=1e-14, rtol=0)


def test_sample_moments_match_mean_and_cov(promp):
    gen = torch.Generator().manual_seed(0)
    y = promp.sample(20000, Z[::8], generator=gen)  # [n, 6, 2]
    assert y.shape == (20000, 6, 2) and y.dtype == F64
    var = promp.cov(Z[::8], observation_noise=False)  # samples are noise-free mean functions
    std = var.diagonal(dim1=-2, dim2=-1).sqrt()
    # 20000 samples: the sample mean's standard error is std / 141; allow 5 of them
    assert bool(((y.mean(0) - promp.mean(Z[::8])).abs() <= 5 * std / 141).all())
    emp = torch.einsum("nzd,nze->zde", y - y.mean(0), y - y.mean(0)) / (20000 - 1)
    # a variance estimate's relative standard error is sqrt(2 / n) = 1 %; allow 5 %
    scale = std[..., :, None] * std[..., None, :]
    assert bool(((emp - var).abs() <= 0.05 * scale).all())


def _moments_agree(samples, mean, cov):
    """Monte-Carlo agreement: the sample mean within 5 standard errors, each (co)variance within 5 % of the
    product of standard deviations (a variance estimate's relative standard error at n = 20000 is 1 %)."""
    n = samples.shape[0]
    std = cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    assert bool(((samples.mean(0) - mean).abs() <= 5 * std / n**0.5 + 1e-9).all())
    centred = samples - samples.mean(0)
    emp = torch.einsum("...zd,...ze->...zde", centred, centred).sum(0) / (n - 1)
    assert bool(((emp - cov).abs() <= 0.05 * std[..., :, None] * std[..., None, :] + 1e-9).all())


@pytest.mark.parametrize("noisy", [False, True], ids=["exact", "cov_via"])
def test_conditioned_samples_have_the_conditioned_moments(promp, noisy):
    """Pathwise conditioning (Matheron's rule) samples exactly the conditioned distribution: Monte-Carlo
    agreement with mean() and cov() for exact and uncertain via points, chained conditionings included."""
    gen = torch.Generator().manual_seed(1)
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = offsets(promp, z_via, 1.0, gen)
    cov_via = 0.05 * torch.eye(2, dtype=F64).expand(2, 2, 2) if noisy else None
    once = promp.condition(z_via, y_via, cov_via)
    chained = promp.condition(z_via[:1], y_via[:1], None if cov_via is None else cov_via[:1]).condition(
        z_via[1:], y_via[1:], None if cov_via is None else cov_via[1:]
    )
    z = Z[::8]
    for model in (once, chained):
        _moments_agree(
            model.sample(20000, z, generator=gen), model.mean(z), model.cov(z, observation_noise=False)
        )


def test_sampling_replays_every_conditioning_whatever_was_computed_before(promp):
    """A chained conditioning, or a covariance read before sampling, must not drop the record that sampling
    replays: the same generator gives the same, reparameterized samples either way (1e-12)."""
    gen = torch.Generator().manual_seed(5)
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = offsets(promp, z_via, 1.0, gen)

    def chained():
        return promp.condition(z_via[:1], y_via[:1]).condition(z_via[1:], y_via[1:])

    untouched = chained().sample(4, Z, generator=torch.Generator().manual_seed(6))
    touched = chained()
    touched.cov(Z)  # resolves the covariance downdate
    torch.testing.assert_close(
        touched.sample(4, Z, generator=torch.Generator().manual_seed(6)), untouched, atol=1e-12, rtol=0
    )


def test_sampling_accepts_semidefinite_via_noise(promp):
    cov_via = torch.tensor([[1.0, 1.0], [1.0, 1.0]]).expand(1, 2, 2)  # exact along one direction
    model = promp.to(dtype=torch.float32).condition(torch.tensor([0.5]), torch.zeros(1, 2), cov_via)
    assert torch.isfinite(model.sample(3, torch.linspace(0, 1, 5))).all()


def test_samples_pass_through_exact_via_points(promp):
    gen = torch.Generator().manual_seed(2)
    z_via = separated_vias((4,), gen)  # [4, 2]
    y_via = offsets(promp, z_via, 2.0, gen)
    y = promp.condition(z_via, y_via).sample(8, z_via, generator=gen)  # [8, 4, 2, 2]
    torch.testing.assert_close(y, y_via.expand_as(y), atol=1e-5, rtol=0)
    # batch elements draw their own random numbers: away from the via points the samples differ
    away = promp.condition(z_via, y_via).sample(1, torch.full((4, 1), 0.5, dtype=F64), generator=gen)
    deviation = away - promp.condition(z_via, y_via).mean(torch.full((4, 1), 0.5, dtype=F64))
    assert len(set(deviation.reshape(4, -1)[:, 0].tolist())) == 4


def test_samples_are_reparameterized_in_the_via_points(promp):
    """With a fixed generator, samples are smooth in z_via and y_via: gradcheck (float64) passes, which an
    eigendecomposition-based square root of the conditioned covariance does not."""
    z = torch.linspace(0.0, 1.0, 7, dtype=F64)

    def draw(z_via, y_via):
        return promp.condition(z_via, y_via).sample(2, z, generator=torch.Generator().manual_seed(3))

    z_via = torch.tensor([0.25, 0.6], dtype=F64, requires_grad=True)
    y_via = offsets(promp, z_via.detach(), 1.0, torch.Generator().manual_seed(4)).requires_grad_(True)
    assert torch.autograd.gradcheck(draw, (z_via, y_via), eps=1e-6, atol=1e-5)


def test_sample_is_reproducible_with_a_generator(promp):
    a = promp.sample(3, Z, generator=torch.Generator().manual_seed(7))
    b = promp.sample(3, Z, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


def test_mahalanobis_method_uses_the_marginal(promp):
    z = torch.tensor([0.2, 0.6], dtype=F64)
    y = promp.mean(z) + torch.tensor([[0.1, -0.2], [0.05, 0.3]], dtype=F64)
    cov = promp.cov(z)
    expected = torch.stack(
        [(y - promp.mean(z))[i] @ torch.linalg.inv(cov[i]) @ (y - promp.mean(z))[i] for i in (0, 1)]
    )
    torch.testing.assert_close(promp.mahalanobis(z, y), expected, atol=1e-10, rtol=1e-10)
    extra = 0.01 * torch.eye(2, dtype=F64).expand(2, 2, 2)
    assert bool((promp.mahalanobis(z, y, cov_extra=extra) < promp.mahalanobis(z, y)).all())


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_to_converts_dtype(promp, dtype):
    moved = promp.to(dtype=dtype)
    assert moved.dtype == dtype and moved.mean(Z.to(dtype)).dtype == dtype
    # float32 keeps ~7 digits of the weights
    tol = 1e-6 if dtype == torch.float32 else 0
    torch.testing.assert_close(moved.mean(Z.to(dtype)).double(), promp.mean(Z), atol=tol, rtol=tol)


# -- conditioning ----------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
# (5,): the dense path (LAPACK); BIG: the batch-last path with the unrolled solver
@pytest.mark.parametrize("batch", [(), (5,), BIG])
def test_conditioned_mean_passes_through_vias_and_cov_collapses(promp, dtype, batch):
    gen = torch.Generator().manual_seed(1)
    z_via = separated_vias(batch, gen)
    y_via = offsets(promp, z_via, 2.0, gen)
    model = promp.to(dtype=dtype)
    cond = model.condition(z_via.to(dtype), y_via.to(dtype))
    assert cond.batch_shape == batch and cond.dtype == dtype
    err = (cond.mean(z_via.to(dtype)) - y_via.to(dtype)).abs().max()
    assert err <= VIA_TOL[dtype]
    prior = promp.cov(z_via, observation_noise=False).diagonal(dim1=-2, dim2=-1)
    post = cond.cov(z_via.to(dtype), observation_noise=False).diagonal(dim1=-2, dim2=-1).double()
    # an exact via point leaves only the jitter's share of the prior variance (1e-10 / 1e-6) plus rounding
    assert bool((post.abs() <= {torch.float32: 1e-5, F64: 1e-8}[dtype] * prior).all())
    # with observation noise the marginal there is back to Sigma_y (eq. 2.10)
    torch.testing.assert_close(
        cond.cov(z_via.to(dtype))[..., 0, :, :].double(),
        promp.obs_cov.expand(*batch, 2, 2),
        atol=1e-5 * float(prior.max()),
        rtol=0,
    )


def test_condition_matches_dense_equations(promp):
    z_via = torch.tensor([0.25, 0.7], dtype=F64)
    y_via = promp.mean(z_via) + torch.tensor([[0.2, -0.1], [-0.15, 0.3]], dtype=F64)
    cov_via = torch.stack(
        [0.01 * torch.eye(2, dtype=F64), torch.tensor([[0.02, 0.005], [0.005, 0.01]], dtype=F64)]
    )
    cond = promp.condition(z_via, y_via, cov_via)
    mean_w, cov_w = dense_condition(promp, z_via, y_via, cov_via)
    # factored vs dense algebra in float64; the 1e-10 relative jitter is negligible next to cov_via = 1e-2
    torch.testing.assert_close(cond.mean_w, mean_w, atol=1e-9, rtol=0)
    torch.testing.assert_close(cond.cov_w, cov_w, atol=1e-9, rtol=0)
    torch.testing.assert_close(cond.cov_w, cond.cov_w.T, atol=0, rtol=0)
    assert float(torch.linalg.eigvalsh(cond.cov_w).min()) > -1e-12


def test_shared_cov_via_broadcasts_over_via_points(promp):
    z_via = torch.tensor([0.25, 0.7], dtype=F64)
    y_via = promp.mean(z_via) + 0.1
    cov = 0.01 * torch.eye(2, dtype=F64)
    a = promp.condition(z_via, y_via, cov)
    b = promp.condition(z_via, y_via, cov.expand(2, 2, 2))
    torch.testing.assert_close(a.mean(Z), b.mean(Z), atol=1e-15, rtol=0)


@pytest.mark.parametrize("cov_via_std", [None, 0.05])
def test_condition_agrees_with_regression_on_prior_samples(promp, cov_via_std):
    """Monte-Carlo: the empirical conditional Gaussian of 200k prior draws (a linear regression of the
    trajectory at test phases on the observed via values) equals condition(), whatever the basis."""
    n = 200_000
    gen = torch.Generator().manual_seed(0)
    chol = torch.linalg.cholesky(promp.cov_w)
    w = promp.mean_w.reshape(-1) + torch.randn(n, promp.n_weights, dtype=F64, generator=gen) @ chol.T
    z_via, z_test = torch.tensor([0.3, 0.7], dtype=F64), torch.tensor([0.1, 0.5, 0.9], dtype=F64)
    y = torch.einsum("zk,ndk->nzd", promp.basis(torch.cat([z_via, z_test])), w.reshape(n, 2, -1))
    obs, target = y[:, :2].reshape(n, 4), y[:, 2:].reshape(n, 6)
    cov_via = None
    if cov_via_std is not None:
        cov_via = cov_via_std**2 * torch.eye(2, dtype=F64).expand(2, 2, 2)
        obs = obs + cov_via_std * torch.randn(n, 4, dtype=F64, generator=gen)
    y_via = promp.mean(z_via) + torch.tensor([[0.2, -0.1], [0.1, 0.15]], dtype=F64)

    centered = torch.cat([obs, target], 1) - torch.cat([obs, target], 1).mean(0)
    c = centered.T @ centered / (n - 1)
    c_oo, c_to, c_tt = c[:4, :4], c[4:, :4], c[4:, 4:]
    gain = c_to @ torch.linalg.inv(c_oo)  # least-squares regression coefficients of target on obs
    residual = y_via.reshape(-1) - obs.mean(0)
    mc_mean = target.mean(0) + gain @ residual
    mc_cov = c_tt - gain @ c_to.T

    cond = promp.condition(z_via, y_via, cov_via)
    mean = cond.mean(z_test).reshape(6)
    cov = torch.block_diag(*cond.cov(z_test, observation_noise=False))  # the per-phase blocks of mc_cov
    mask = torch.block_diag(*torch.ones(3, 2, 2, dtype=torch.bool))
    # standard errors of a regression on n samples: mean sqrt(P_ii (1 + d2) / n) with d2 the via
    # residual's squared Mahalanobis distance, covariance sqrt((P_ii P_jj + P_ij^2) / n); allow 6 of them
    d2 = residual @ torch.linalg.solve(c_oo, residual)
    p = cov.diagonal()
    assert bool(((mc_mean - mean).abs() <= 6 * (p * (1 + d2) / n).sqrt()).all())
    se_cov = ((p[:, None] * p[None, :] + cov.square()) / n).sqrt()
    assert bool(((mc_cov - cov).abs()[mask] <= 6 * se_cov[mask]).all())


def test_sequential_conditioning_equals_joint(promp):
    # Bayes' rule: conditioning on one via point, then the other, is conditioning on both at once
    z_via = torch.tensor([0.2, 0.65], dtype=F64)
    y_via = promp.mean(z_via) + torch.tensor([[0.1, 0.2], [-0.2, 0.05]], dtype=F64)
    cov_via = 1e-3 * torch.eye(2, dtype=F64).expand(2, 2, 2)
    joint = promp.condition(z_via, y_via, cov_via)
    seq = promp.condition(z_via[:1], y_via[:1], cov_via[:1]).condition(z_via[1:], y_via[1:], cov_via[1:])
    # float64; the jitters (1e-10 of the prior vs posterior variance) differ by far less than cov_via
    torch.testing.assert_close(seq.mean(Z), joint.mean(Z), atol=1e-9, rtol=0)
    torch.testing.assert_close(seq.cov(Z), joint.cov(Z), atol=1e-9, rtol=0)
    torch.testing.assert_close(seq.cov_w, joint.cov_w, atol=1e-9, rtol=0)


def test_factored_prior_equals_dense_prior(promp):
    # from_demos keeps Sigma_w = F F^T + lam I factored; a ProMP built from the dense matrix must agree
    dense = ProMP(promp.basis, promp.mean_w, promp.cov_w, promp.obs_cov)
    gen = torch.Generator().manual_seed(3)
    for batch in [(), (70,)]:
        z_via = separated_vias(batch, gen)
        y_via = offsets(promp, z_via, 1.5, gen)
        a, b = promp.condition(z_via, y_via), dense.condition(z_via, y_via)
        # two exact algebraic routes in float64; the exact via points amplify rounding by 1 / jitter
        torch.testing.assert_close(a.mean(Z), b.mean(Z), atol=1e-8, rtol=0)
        torch.testing.assert_close(a.cov(Z), b.cov(Z), atol=1e-8, rtol=0)


# -- batching -----------------------------------------------------------------------------------------
def test_batched_conditioning_equals_separate_calls(promp):
    gen = torch.Generator().manual_seed(2)
    # the batched call takes the batch-last path and the unrolled solver, the separate calls LAPACK
    b = BIG[0]
    z_via = separated_vias((b,), gen)
    y_via = offsets(promp, z_via, 2.0, gen)
    cov_via = 1e-4 * torch.eye(2, dtype=F64).expand(b, 2, 2, 2)
    batched = promp.condition(z_via, y_via, cov_via)
    for i in range(0, b, 53):
        single = promp.condition(z_via[i], y_via[i], cov_via[i])
        # same math, different solvers, float64
        torch.testing.assert_close(batched.mean(Z)[i], single.mean(Z), atol=1e-10, rtol=0)
        torch.testing.assert_close(batched.cov(Z)[i], single.cov(Z), atol=1e-10, rtol=0)
        torch.testing.assert_close(batched[i].mean(Z), single.mean(Z), atol=1e-10, rtol=0)


@pytest.mark.parametrize("kind", ["promp", "vmp", "prodmp"])
def test_the_dense_small_batch_path_equals_the_batch_last_path(request, kind, monkeypatch):
    # small CPU batches without autograd condition densely (U^T = H Sigma_w, LAPACK); the same batch forced
    # through the batch-last low-rank path must give the same primitive, samples included
    demos = request.getfixturevalue("demos")
    model = {"promp": ProMP, "vmp": VMP, "prodmp": ProDMP}[kind].from_demos(demos).to(dtype=torch.float32)
    gen = torch.Generator().manual_seed(5)
    z_via = separated_vias((24,), gen).float()
    shape = model if kind == "promp" else model.shape
    y_via = model.mean(z_via) + 0.5 * torch.randn(24, 2, 2, generator=gen)
    cov_via = 1e-3 * torch.eye(2).expand(24, 2, 2, 2)
    z = Z.float()
    results = []
    for limit in (hvmp.promp.DENSE_MAX_BATCH, 0):
        monkeypatch.setattr(hvmp.promp, "DENSE_MAX_BATCH", limit)
        assert shape._small_cpu_batch(z_via.to(shape._wide().dtype)) == (limit > 0)
        with torch.no_grad():
            exact, noisy = model.condition(z_via, y_via), model.condition(z_via, y_via, cov_via)
            results.append([exact.mean(z), noisy.mean(z), noisy.cov(z)])
            results[-1].append(noisy.sample(3, z, generator=torch.Generator().manual_seed(0)))
    for dense, batch_last in zip(*results):
        # float32 results of two float64 solves; the exact via points amplify rounding by 1 / jitter
        torch.testing.assert_close(dense, batch_last, atol=2e-5, rtol=0)


@pytest.mark.parametrize("batch", [5, BIG[0]], ids=["dense", "batch_last"])
def test_via_positions_broadcast_over_a_batch_of_via_phases(promp, batch):
    gen = torch.Generator().manual_seed(6)
    z_via = separated_vias((batch,), gen)
    y_via = offsets(promp, z_via[:1], 1.0, gen)  # [1, 2, 2]: the same positions for every trajectory
    broadcast = promp.condition(z_via, y_via)
    expanded = promp.condition(z_via, y_via.expand(batch, 2, 2))
    assert broadcast.batch_shape == (batch,)
    torch.testing.assert_close(broadcast.mean(Z), expanded.mean(Z), atol=1e-12, rtol=0)


def test_cov_via_gradient_does_not_depend_on_the_batch_size(promp):
    """A gradient in cov_via goes through the unrolled factorization at every batch size: LAPACK's backward,
    which the dense small-batch path uses without autograd, would symmetrize it."""
    grads = []
    for batch in (5, BIG[0]):
        z_via = torch.tensor([0.3, 0.7], dtype=F64).expand(batch, 2)
        cov_via = (0.01 * torch.eye(2, dtype=F64)).expand(batch, 2, 2, 2).clone().requires_grad_()
        promp.condition(z_via, promp.mean(z_via) + 0.3, cov_via).mean(Z).sum().backward()
        grads.append(cov_via.grad[0])
    assert float(grads[0][..., 0, 1].abs().max()) == 0.0  # the lower triangle's gradient, as unrolled
    torch.testing.assert_close(grads[0], grads[1], atol=1e-12, rtol=0)


def test_leading_batch_dims(promp):
    gen = torch.Generator().manual_seed(4)
    z_via = separated_vias((3, 4), gen)
    y_via = offsets(promp, z_via, 1.0, gen)
    cond = promp.condition(z_via, y_via)
    flat = promp.condition(z_via.reshape(12, 2), y_via.reshape(12, 2, 2))
    assert cond.batch_shape == (3, 4)
    assert cond.mean(Z).shape == (3, 4, 41, 2) and cond.cov(Z).shape == (3, 4, 41, 2, 2)
    assert cond.sample(5, Z).shape == (5, 3, 4, 41, 2)
    torch.testing.assert_close(cond.mean(Z).reshape(12, 41, 2), flat.mean(Z), atol=1e-12, rtol=0)
    torch.testing.assert_close(cond[2, 1].mean(Z), flat[9].mean(Z), atol=1e-12, rtol=0)
    # a phase grid per batch element, [*B, n_z]
    grid = torch.rand(3, 4, 6, dtype=F64, generator=gen)
    per_element = cond.mean(grid)
    assert per_element.shape == (3, 4, 6, 2)
    torch.testing.assert_close(per_element[1, 3], cond[1, 3].mean(grid[1, 3]), atol=1e-12, rtol=0)


def test_conditioned_samples_pass_through_exact_vias(promp):
    z_via = torch.tensor([[0.3, 0.8], [0.2, 0.5]], dtype=F64)
    y_via = promp.mean(z_via) + 0.2
    y = promp.condition(z_via, y_via).sample(50, z_via, generator=torch.Generator().manual_seed(0))
    assert y.shape == (50, 2, 2, 2)
    # sample spread there is sqrt(jitter) ~ 1e-5 of the prior standard deviation (~0.2)
    assert float((y - y_via).abs().max()) < 1e-4


# -- gradients ------------------------------------------------------------------------------------
def test_gradcheck_conditioned_mean_wrt_vias(promp):
    z_test = torch.tensor([0.1, 0.45, 0.9], dtype=F64)

    def mean(z_via, y_via):
        return promp.condition(z_via, y_via).mean(z_test)

    z_via = torch.tensor([[0.3, 0.7], [0.25, 0.6]], dtype=F64, requires_grad=True)
    y_via = (promp.mean(z_via.detach()) + 0.3).requires_grad_()
    assert torch.autograd.gradcheck(mean, (z_via, y_via))


def test_unrolled_solver_gradients_equal_lapack_gradients(promp):
    gen = torch.Generator().manual_seed(5)
    z_via = separated_vias((64,), gen).requires_grad_()
    y_via = offsets(promp, z_via.detach(), 1.0, gen).requires_grad_()
    weights = torch.randn(41, 2, dtype=F64, generator=gen)
    grads = torch.autograd.grad((promp.condition(z_via, y_via).mean(Z) * weights).sum(), (z_via, y_via))
    for i in (0, 31, 63):
        zi, yi = z_via[i].detach().requires_grad_(), y_via[i].detach().requires_grad_()
        single = torch.autograd.grad((promp.condition(zi, yi).mean(Z) * weights).sum(), (zi, yi))
        # the two solvers differentiate the same function; float64
        torch.testing.assert_close(grads[0][i], single[0], atol=1e-8, rtol=1e-8)
        torch.testing.assert_close(grads[1][i], single[1], atol=1e-8, rtol=1e-8)


# -- hard but valid via points (issue section 3) --------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("batch", [(), (5,), BIG])
def test_vias_at_start_and_goal(promp, dtype, batch):
    # the environment's first step conditions on the start position at z = 0
    model = promp.to(dtype=dtype)
    z_via = torch.tensor([0.0, 1.0], dtype=dtype).expand(*batch, 2)
    y_via = model.mean(z_via) + torch.tensor([[0.3, -0.2], [-0.1, 0.25]], dtype=dtype)
    cond = model.condition(z_via, y_via)
    assert bool(torch.isfinite(cond.mean(Z.to(dtype))).all() and torch.isfinite(cond.cov(Z.to(dtype))).all())
    assert float((cond.mean(z_via) - y_via).abs().max()) <= VIA_TOL[dtype]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("batch", [(), (5,), BIG])
def test_two_vias_at_nearly_the_same_phase(promp, dtype, batch):
    model = promp.to(dtype=dtype)
    z_via = torch.tensor([0.4, 0.4 + 1e-6], dtype=dtype).expand(*batch, 2)
    # consistent targets (the same offset from the mean at both phases) are reachable
    y_via = model.mean(z_via) + torch.tensor([0.2, -0.3], dtype=dtype)
    cond = model.condition(z_via, y_via)
    assert bool(torch.isfinite(cond.mean(Z.to(dtype))).all() and torch.isfinite(cond.cov(Z.to(dtype))).all())
    # the nearly singular pair amplifies rounding by up to 1 / jitter: measured 2e-7 (float64), 5e-6 (float32)
    assert float((cond.mean(z_via) - y_via).abs().max()) <= {torch.float32: 1e-4, F64: 1e-5}[dtype]
    # conflicting targets 1e-6 apart cannot both be met exactly; the jitter keeps the solve regular, so the
    # answer is finite (though large: an exact ProMP needs a huge slope between them)
    clash = model.condition(z_via, y_via + torch.tensor([[0.0, 0.0], [0.5, 0.5]], dtype=dtype))
    assert bool(
        torch.isfinite(clash.mean(Z.to(dtype))).all() and torch.isfinite(clash.cov(Z.to(dtype))).all()
    )


@pytest.mark.parametrize("batch", [(), (5,), BIG])
def test_far_via_point_float32_is_finite(promp, batch):
    model = promp.to(dtype=torch.float32)
    z_via = torch.tensor([0.5], dtype=torch.float32).expand(*batch, 1)
    std = model.cov(z_via).diagonal(dim1=-2, dim2=-1).sqrt()
    y_via = model.mean(z_via) + 10.0 * std  # 10 standard deviations away
    cond = model.condition(z_via, y_via)
    z = Z.to(torch.float32)
    assert bool(torch.isfinite(cond.mean(z)).all() and torch.isfinite(cond.cov(z)).all())
    assert bool(torch.isfinite(cond.sample(4, z, generator=torch.Generator().manual_seed(0))).all())
    # float32 relative to the via point's magnitude
    assert float((cond.mean(z_via) - y_via).abs().max()) <= 1e-4 * (1 + float(y_via.abs().max()))


def test_repr_names_batch_and_dtype(promp):
    text = repr(promp.condition(torch.rand(3, 1, dtype=F64), torch.zeros(3, 1, 2, dtype=F64)))
    assert "batch_shape=(3,)" in text and "float64" in text and isinstance(promp, hvmp.ProMP)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_refused_naming_the_dtype(demos, dtype):
    """Half precision cannot hold the primitives' constants (phase clip 1 - 1e-4, jitter): a clear error, for
    learning, converting and the VMP built on top alike."""
    promp = ProMP.from_demos(demos, n_basis=10)
    with pytest.raises(TypeError, match=rf"float32 or float64, got {dtype}"):
        promp.to(dtype=dtype)
    with pytest.raises(TypeError, match=rf"float32 or float64, got {dtype}"):
        ProMP.from_demos(demos.positions.to(dtype), n_basis=10)
    with pytest.raises(TypeError, match=rf"float32 or float64, got {dtype}"):
        VMP.from_demos(demos.positions.to(dtype), n_basis=10)


@pytest.mark.parametrize("gap", [1e-2, 1e-3])
@pytest.mark.parametrize("kind", ["promp", "vmp"])
def test_float32_hits_via_points_close_in_phase(request, kind, gap):
    """Two via points 1e-3 apart in phase near the goal (the sigmoid and exponential phases' last macro steps)
    and 0.3 apart in space: float32 primitives hit both as float64 does, in one call and chained. The solve
    runs in hvmp.promp.SOLVE_DTYPE; solving in float32 missed the second point by 0.14 at gap 1e-3 (float64
    misses by 2e-6: the relative jitter against an eigenvalue ~ gap^2)."""
    model = request.getfixturevalue(kind).to(dtype=torch.float32)
    z = torch.tensor([0.99, 0.99 + gap], dtype=torch.float32).expand(16, 2)
    y = model.mean(z) + torch.tensor([[0.0, 0.0], [0.3, -0.2]])
    at_once = model.condition(z, y)
    chained = model.condition(z[:, :1], y[:, :1]).condition(z[:, 1:], y[:, 1:])
    for cond in (at_once, chained):
        assert cond.dtype == torch.float32 and cond.mean(z).dtype == torch.float32
        assert float((cond.mean(z) - y).abs().max()) < 1e-4
        cov = cond.cov(z, observation_noise=False)
        assert cov.dtype == torch.float32 and float(cov.diagonal(dim1=-2, dim2=-1).abs().max()) < 1e-4
    samples = at_once.sample(8, z, generator=torch.Generator().manual_seed(0))
    assert samples.dtype == torch.float32 and float((samples - y).abs().max()) < 1e-3


def test_solve_dtype_is_a_floor_not_a_cast(promp, monkeypatch):
    """SOLVE_DTYPE = float32 solves float32 primitives in float32 again (the close via point is missed, the
    trade-off its docstring names) and never narrows a float64 one."""
    monkeypatch.setattr(hvmp.promp, "SOLVE_DTYPE", torch.float32)
    z = torch.tensor([0.99, 0.991])
    y = promp.mean(z.to(F64)) + torch.tensor([[0.0, 0.0], [0.3, -0.2]], dtype=F64)
    narrow = promp.to(dtype=torch.float32).condition(z, y.float())
    assert float((narrow.mean(z) - y.float()).abs().max()) > 1e-2
    wide = promp.condition(z.to(F64), y)
    assert wide.dtype == F64 and float((wide.mean(z.to(F64)) - y).abs().max()) < 1e-5


def test_conditioned_float32_copies_slices_and_states_condition_and_sample_again(promp):
    """A conditioned float32 ProMP moved (.to()), sliced, widened to float64 or saved and loaded keeps its
    factor as solved: each conditions again to a finite mean through every via point and samples (review of
    the float64 solve: .to() refused the float64 factor, sampling a slice mixed dtypes, and a widened copy's
    rounded covariance next to the float64 factor gave inf means)."""
    model = promp.to(dtype=torch.float32)
    gen = torch.Generator().manual_seed(3)
    z_via = separated_vias((256,), gen).float()
    y_via = model.mean(z_via) + 0.05 * torch.randn(256, 2, 2, generator=gen)
    cond = model.condition(z_via, y_via)
    z_new = torch.full((256, 1), 0.3)
    y_new = cond.mean(z_new) + 0.05
    copies = {
        "to()": cond.to(),
        "to(float64)": cond.to(dtype=F64),
        "slice": cond[:128],
        "state_dict": ProMP.from_state_dict(cond.state_dict()),
    }
    for name, copy in copies.items():
        rows = 128 if name == "slice" else 256
        again = copy.condition(z_new[:rows].to(copy.dtype), y_new[:rows].to(copy.dtype))
        z_all = torch.cat([z_via[:rows], z_new[:rows]], -1).to(copy.dtype)
        y_all = torch.cat([y_via[:rows], y_new[:rows]], -2).to(copy.dtype)
        assert bool(torch.isfinite(again.mean_w).all()), name
        assert float((again.mean(z_all) - y_all).abs().max()) < 1e-3, name
        assert again.sample(2, z_all, generator=gen).dtype == copy.dtype, name


def test_conditioning_follows_in_place_updates_and_passes_gradients(demos):
    """The solve's float64 copy is rebuilt when the primitive's tensors change in place (an optimizer step) and
    carries gradients to them; a cached copy froze the loss of this fit."""
    base = ProMP.from_demos(demos, n_basis=10).to(dtype=torch.float32)
    mean_w = torch.nn.Parameter(base.mean_w.clone())
    model = ProMP(base.basis, mean_w, base.prior_cov_w, base.obs_cov)
    z_via, z = torch.tensor([[0.3]]), torch.linspace(0, 1, 11)
    target = model.mean(z).detach() + 0.2
    optimizer = torch.optim.SGD([mean_w], lr=0.5)
    losses = []
    for _ in range(3):
        loss = (model.condition(z_via, model.mean(z_via).detach()).mean(z) - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        assert mean_w.grad is not None and bool(mean_w.grad.abs().sum() > 0)
        optimizer.step()
        losses.append(float(loss))
    assert losses[2] < losses[1] < losses[0]


def test_mean_on_a_grid_per_trajectory_without_autograd_equals_the_one_shot_decode(promp):
    """Without autograd a grid per trajectory is decoded a chunk of trajectories at a time (its basis built
    per chunk); over several chunks and a ragged last one that equals the one-shot differentiable decode,
    leading batch dimensions and a broadcast grid included."""
    from hvmp._conditioning import ROW_CHUNK, decode

    g = torch.Generator().manual_seed(6)
    n_z = 150
    batch = 2 * ROW_CHUNK // (n_z * promp.basis.n_basis) + 5
    z_via = torch.rand(batch, 2, generator=g, dtype=torch.float64)
    cond = promp.condition(z_via, promp.mean(z_via) + 0.1)
    z = torch.rand(batch, n_z, generator=g, dtype=torch.float64).sort(-1).values
    with torch.no_grad():
        fast = cond.mean(z)
        folded = cond[None].mean(z.reshape(1, batch, n_z))  # [1, B, n_z]: a leading batch dimension
        broadcast = cond.mean(z[:1])  # [1, n_z] against B trajectories
    reference = decode(promp.basis(z.clone().requires_grad_()), cond.mean_w).detach()
    torch.testing.assert_close(fast, reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(folded[0], reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(broadcast, decode(promp.basis(z[:1]), cond.mean_w), rtol=1e-12, atol=1e-12)


def test_fast_paths_fall_back_for_a_trainable_basis_and_handle_empty_grids(demos):
    """A basis with trainable tensors needs the differentiable decode even when z and the weights need no
    gradient (the chunked path's ``out=`` matmul cannot record it); an empty phase grid decodes to an empty
    mean on every layout, as the one-shot path does."""
    from hvmp._conditioning import ROW_CHUNK

    class TrainableRBF:
        n_basis = 4

        def __init__(self):
            self.centers = torch.linspace(0.0, 1.0, 4, dtype=torch.float64).requires_grad_()

        def __call__(self, z):
            return torch.softmax(-50.0 * (z[..., None] - self.centers) ** 2, -1)

        def derivatives(self, z, order=1):
            raise NotImplementedError

    basis = TrainableRBF()
    promp = ProMP(basis, torch.randn(2, 4, dtype=torch.float64), torch.eye(8, dtype=torch.float64))
    batch = 2 * ROW_CHUNK // (100 * 4) + 1  # more than one chunk
    mean = promp.mean(torch.rand(batch, 100, dtype=torch.float64))
    mean.sum().backward()
    assert basis.centers.grad is not None and basis.centers.grad.abs().sum() > 0
    for model in (promp, VMP.from_demos(demos, n_basis=6), ProDMP.from_demos(demos, n_basis=6)):
        for z, shape in (((3, 0), (3, 0, 2)), ((0,), (0, 2))):
            with torch.no_grad():
                assert model.mean(torch.rand(*z, dtype=torch.float64)).shape == shape


@pytest.mark.parametrize("layout", ["transposed", "expanded"])
def test_a_non_contiguous_prior_mean_conditions(layout):
    """A prior mean that is a transposed or expanded view conditions as its contiguous copy does."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(12, 12, dtype=torch.float64, generator=g)
    cov = a @ a.T / 12 + torch.eye(12, dtype=torch.float64)
    if layout == "transposed":
        mean_w = torch.randn(6, 2, dtype=torch.float64, generator=g).T
    else:
        mean_w = torch.randn(1, 6, dtype=torch.float64, generator=g).expand(2, 6)
    z = torch.tensor([[0.3, 0.6]] * 3, dtype=torch.float64)
    y = torch.randn(3, 2, 2, dtype=torch.float64, generator=g)
    view = hvmp.ProMP(hvmp.NormalizedRBF(6), mean_w, cov).condition(z, y)
    copy = hvmp.ProMP(hvmp.NormalizedRBF(6), mean_w.contiguous(), cov).condition(z, y)
    torch.testing.assert_close(view.mean_w, copy.mean_w, atol=1e-14, rtol=0)
