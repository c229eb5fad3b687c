"""Mahalanobis distance (eq. 2.33) and the chi-square threshold of the inside test (section 2.2)."""

import math

import pytest
import torch
from scipy import stats

import hvmp
from hvmp import chi2_quantile, mahalanobis

F64 = torch.float64


def random_spd(*batch, d=3, generator=None):
    a = torch.randn(*batch, d, d, dtype=F64, generator=generator)
    return a @ a.transpose(-1, -2) + 0.1 * torch.eye(d, dtype=F64)


def test_matches_the_definition():
    gen = torch.Generator().manual_seed(0)
    y, mean = torch.randn(2, 5, 3, dtype=F64, generator=gen)
    cov = random_spd(5, generator=gen)
    d = mahalanobis(y, mean, cov)
    expected = torch.stack(
        [((y - mean)[i] @ torch.linalg.inv(cov[i]) @ (y - mean)[i]).sqrt() for i in range(5)]
    )
    # Cholesky solve vs explicit inverse, float64
    torch.testing.assert_close(d, expected, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(
        mahalanobis(y, mean, cov, squared=True), expected.square(), atol=1e-12, rtol=1e-12
    )
    assert hvmp.mahalanobis is mahalanobis and hvmp.similarity.mahalanobis is mahalanobis


def test_identity_covariance_is_euclidean():
    y = torch.tensor([[3.0, 4.0], [1.0, 0.0]], dtype=F64)
    d = mahalanobis(y, torch.zeros(2, dtype=F64), torch.eye(2, dtype=F64))
    torch.testing.assert_close(d, torch.tensor([5.0, 1.0], dtype=F64), atol=1e-15, rtol=0)


def test_broadcasts_leading_dims():
    gen = torch.Generator().manual_seed(1)
    y = torch.randn(4, 6, 2, dtype=F64, generator=gen)  # [4, 6, D]
    mean = torch.randn(6, 2, dtype=F64, generator=gen)  # [6, D]
    cov = random_spd(4, 1, d=2, generator=gen)  # [4, 1, D, D]
    d2 = mahalanobis(y, mean, cov, squared=True)
    assert d2.shape == (4, 6)
    torch.testing.assert_close(
        d2[2, 3], mahalanobis(y[2, 3], mean[3], cov[2, 0], squared=True), atol=1e-13, rtol=0
    )


def test_semidefinite_covariance_gets_jitter_and_stays_finite():
    cov = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)  # rank one
    d2 = mahalanobis(torch.tensor([1.0, 1.0], dtype=F64), torch.zeros(2, dtype=F64), cov, squared=True)
    # along the spanned direction the point is at distance^2 = |(1, 1)|^2 / 2 = 1; jitter changes that by ~1e-12
    assert float(d2) == pytest.approx(1.0, abs=1e-6)


def test_chi_square_threshold_keeps_the_stated_share_of_samples():
    # the inside test's meaning: a fraction `confidence` of draws from the Gaussian fall inside
    gen = torch.Generator().manual_seed(2)
    cov = random_spd(d=2, generator=gen)
    n = 100_000
    y = torch.randn(n, 2, dtype=F64, generator=gen) @ torch.linalg.cholesky(cov).T
    inside = mahalanobis(y, torch.zeros(2, dtype=F64), cov, squared=True) <= chi2_quantile(0.95, 2)
    # binomial standard error sqrt(0.95 * 0.05 / n) = 7e-4; allow 5 of them
    assert float(inside.double().mean()) == pytest.approx(0.95, abs=5 * 7e-4)


def test_gradcheck():
    gen = torch.Generator().manual_seed(3)
    y = torch.randn(4, 2, dtype=F64, generator=gen).requires_grad_()
    mean = torch.randn(4, 2, dtype=F64, generator=gen).requires_grad_()
    # differentiate through a factor: perturbing one entry of cov itself would break its symmetry
    root = torch.randn(4, 2, 2, dtype=F64, generator=gen).requires_grad_()

    def d2(y, mean, root):
        return mahalanobis(
            y, mean, root @ root.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=F64), squared=True
        )

    assert torch.autograd.gradcheck(d2, (y, mean, root))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_dtype_is_preserved(dtype):
    d = mahalanobis(torch.ones(3, 2, dtype=dtype), torch.zeros(2, dtype=dtype), torch.eye(2, dtype=dtype))
    assert d.dtype == dtype


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("confidence", [0.5, 0.8, 0.95, 0.99])
def test_chi2_quantile_matches_scipy(confidence, dof):
    # bisection stops at a relative width of 1e-12
    assert chi2_quantile(confidence, dof) == pytest.approx(stats.chi2.ppf(confidence, dof), rel=1e-10)


def test_chi2_quantile_two_dof_closed_form():
    # chi-square with 2 dof is exponential with mean 2: the quantile is -2 ln(1 - p); 5.991 for 0.95
    for p in (0.1, 0.95, 0.999):
        assert chi2_quantile(p, 2) == pytest.approx(-2 * math.log(1 - p), rel=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_validation_switch_only_checks(dtype):
    """hvmp.validation(False) skips checks but computes the same numbers: positive-definite and
    semi-definite (rank-deficient) covariances alike, where jittered LAPACK and the unrolled factorization
    used to disagree."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(64, 2, 1, generator=gen, dtype=dtype)
    semi = a @ a.transpose(-1, -2)  # rank one
    full = semi + 0.5 * torch.eye(2, dtype=dtype)
    y, mean = torch.randn(64, 2, generator=gen, dtype=dtype), torch.zeros(2, dtype=dtype)
    for cov in (full, semi):
        checked = hvmp.mahalanobis(y, mean, cov, squared=True)
        with hvmp.validation(False):
            unchecked = hvmp.mahalanobis(y, mean, cov, squared=True)
        torch.testing.assert_close(checked, unchecked, rtol=0, atol=0)


def test_mahalanobis_gradient_in_the_covariance_does_not_depend_on_the_batch_size():
    """Small CPU batches factor with LAPACK only without gradients: LAPACK's backward symmetrizes the gradient
    in the covariance, the unrolled factorization's reads its lower triangle, and the gradient one gets must
    not change between a batch of 64 and one of 65."""
    from hvmp._linalg import LAPACK_MAX_BATCH

    a = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
    grads = []
    for batch in (LAPACK_MAX_BATCH, LAPACK_MAX_BATCH + 1):
        cov = a.expand(batch, 2, 2).clone().requires_grad_()
        y = torch.ones(batch, 2, dtype=torch.float64)
        mahalanobis(y, torch.zeros_like(y), cov).sum().backward()
        grads.append(cov.grad[0])
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-14)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mahalanobis_of_a_small_batch_by_lapack_equals_the_unrolled_factorization(dtype, monkeypatch):
    """Small CPU batches without autograd take one LAPACK factor and a triangular solve, the same numbers as
    the unrolled batch-last factorization every other batch takes; a batch with a semi-definite covariance
    (which LAPACK refuses) falls back, whole, to the unrolled factor's clamped pivots."""
    from hvmp import _linalg

    unrolled_calls = []
    real = _linalg.cholesky_bl
    monkeypatch.setattr(_linalg, "cholesky_bl", lambda s: unrolled_calls.append(1) or real(s))
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(40, 3, 3, generator=gen, dtype=dtype)
    full = a @ a.transpose(-1, -2) + 0.3 * torch.eye(3, dtype=dtype)
    mixed = full.clone()
    mixed[7] = torch.ones(3, 3, dtype=dtype)  # rank one: LAPACK reports it
    y, zero = torch.randn(40, 3, generator=gen, dtype=dtype), torch.zeros(3, dtype=dtype)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    for cov, lapack_taken in ((full, True), (mixed, False)):
        unrolled_calls.clear()
        small = mahalanobis(y, zero, cov, squared=True)
        assert (not unrolled_calls) == lapack_taken
        monkeypatch.setattr(_linalg, "LAPACK_SOLVE_MAX_BATCH", 0)
        unrolled = mahalanobis(y, zero, cov, squared=True)
        monkeypatch.setattr(_linalg, "LAPACK_SOLVE_MAX_BATCH", 1024)
        assert bool(torch.isfinite(small).all())
        torch.testing.assert_close(small, unrolled, rtol=tol, atol=tol)
