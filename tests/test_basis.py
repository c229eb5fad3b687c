"""Normalized Gaussian RBF basis over phase (thesis eqs. 2.13, 2.14)."""

import math

import pytest
import torch

import hvmp
from hvmp import NormalizedRBF

F64 = torch.float64


def reference_basis(z, centers, width):
    """eqs. 2.13/2.14 written out: b_i = exp(-(z - c_i)^2 / (2 h)), phi_i = b_i / sum_j b_j."""
    b = torch.exp(-((z[:, None] - centers[None, :]) ** 2) / (2 * width))
    return b / b.sum(-1, keepdim=True)


@pytest.mark.parametrize(("n_basis", "margin"), [(5, 0.0), (12, 0.0), (12, 0.1)])
def test_matches_thesis_formula(n_basis, margin):
    basis = NormalizedRBF(n_basis, margin=margin)
    z = torch.linspace(0.0, 1.0, 57, dtype=F64)
    centers = torch.linspace(-margin, 1 + margin, n_basis, dtype=F64)
    # documented default width: (0.7 * spacing)^2
    width = (0.7 * (1 + 2 * margin) / (n_basis - 1)) ** 2
    assert basis.width == pytest.approx(width, rel=1e-15)
    torch.testing.assert_close(basis.centers(z), centers, atol=0, rtol=0)
    # the exponent clamp at -80 drops terms below e^-80 ~ 2e-35 relative to the nearest center's ~1
    torch.testing.assert_close(basis(z), reference_basis(z, centers, width), atol=1e-15, rtol=0)


def test_explicit_width_is_the_variance():
    h = 0.004
    basis = NormalizedRBF(8, width=h)
    z = torch.linspace(0.0, 1.0, 33, dtype=F64)
    torch.testing.assert_close(basis(z), reference_basis(z, basis.centers(z), h), atol=1e-15, rtol=0)


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-6), (F64, 1e-14)])
def test_partition_of_unity(dtype, tol):
    z = torch.rand(4, 3, 50, dtype=dtype)
    phi = NormalizedRBF(15)(z)
    assert phi.shape == (4, 3, 50, 15) and phi.dtype == dtype
    assert bool((phi >= 0).all())
    # a sum of 15 terms in [0, 1]: a few ulps of 1
    torch.testing.assert_close(phi.sum(-1), torch.ones(4, 3, 50, dtype=dtype), atol=tol, rtol=0)


def test_peaks_at_its_centers():
    basis = NormalizedRBF(6)
    z = torch.linspace(0.0, 1.0, 6, dtype=F64)  # exactly the centers
    assert torch.equal(basis(z).argmax(-1), torch.arange(6))


def test_grad_and_no_grad_paths_agree():
    # the no-grad path works in place; the autograd path must give the same numbers
    basis = NormalizedRBF(10)
    z = torch.rand(200, dtype=F64)
    with torch.no_grad():
        fast = basis(z)
    slow = basis(z.clone().requires_grad_())
    torch.testing.assert_close(slow.detach(), fast, atol=1e-16, rtol=0)


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-6), (F64, 1e-15)])
@pytest.mark.parametrize("n_basis", [1, 7, 20])
def test_few_phases_take_the_short_path_to_the_same_basis(dtype, tol, n_basis, monkeypatch):
    """At most ``_FEW`` phases without autograd (via points) take softmin of the scaled distances: the thesis's
    normalized Gaussians, at the edges and between centers, as the long path computes them."""
    basis = NormalizedRBF(n_basis, margin=0.05)
    z = torch.cat(
        [torch.tensor([0.0, 1.0, 1e-12, 0.5]), torch.rand(40, generator=torch.Generator().manual_seed(2))]
    )
    z = z.to(dtype).reshape(11, 4)
    assert z.shape[-1] <= NormalizedRBF._FEW
    short = basis(z)
    monkeypatch.setattr(NormalizedRBF, "_FEW", -1)
    long = basis(z)
    assert short.shape == (11, 4, n_basis) and short.dtype == dtype
    torch.testing.assert_close(short, long, atol=tol, rtol=0)
    reference = reference_basis(z.reshape(-1).double(), basis.centers(z).double(), basis.width).reshape(
        short.shape
    )
    torch.testing.assert_close(short.double(), reference, atol=tol, rtol=0)


@pytest.mark.parametrize("n_phases", [2, 200], ids=["via points", "grid"])
def test_a_rows_activations_do_not_depend_on_the_rows_beside_it(n_phases):
    """Bit for bit, whatever the batch: the environment's runs stepped as one rely on it."""
    z = torch.rand(100, n_phases, generator=torch.Generator().manual_seed(3))
    basis = NormalizedRBF(20)
    with torch.no_grad():
        assert torch.equal(basis(z[:2]), basis(z)[:2])
        assert torch.equal(basis(z[0]), basis(z)[0])


def test_many_short_rows_take_the_long_path():
    """Past ``_FEW_TOTAL`` phases in all, short rows take the long path (softmax's per-row kernel is slower
    there); the two agree to rounding."""
    z = torch.rand(4096, 8, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert z.numel() > NormalizedRBF._FEW_TOTAL
    basis = NormalizedRBF(20)
    with torch.no_grad():
        torch.testing.assert_close(basis(z)[:2], basis(z[:2]), atol=1e-15, rtol=0)
        assert torch.equal(basis(z)[:2], basis(z[:2].repeat(512, 1))[:2])


def test_gradcheck_wrt_phase():
    z = torch.tensor([0.03, 0.31, 0.5, 0.77, 0.99], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(NormalizedRBF(7), (z,))


def test_phases_far_outside_stay_finite():
    # far outside the centers every Gaussian underflows; the basis must normalize in log space instead of
    # returning 0/0 (with value checks on; under validation(False) callers promise z in [0, 1])
    phi = NormalizedRBF(10)(torch.tensor([-40.0, 50.0], dtype=F64))
    assert bool(torch.isfinite(phi).all())
    torch.testing.assert_close(phi.sum(-1), torch.ones(2, dtype=F64), atol=1e-12, rtol=0)
    # the nearest edge basis takes all the weight
    torch.testing.assert_close(phi[:, [0, 9]], torch.eye(2, dtype=F64), atol=1e-12, rtol=0)


def test_equality_and_hash():
    assert NormalizedRBF(10) == NormalizedRBF(10)
    assert hash(NormalizedRBF(10, margin=0.1)) == hash(NormalizedRBF(10, margin=0.1))
    assert NormalizedRBF(10) != NormalizedRBF(11)
    assert NormalizedRBF(10) != NormalizedRBF(10, width=0.5)


def test_one_basis_function_is_constant():
    basis = NormalizedRBF(1)
    assert math.isfinite(basis.width)
    torch.testing.assert_close(basis(torch.rand(7, dtype=F64)), torch.ones(7, 1, dtype=F64), atol=0, rtol=0)


class Bernstein:
    """Bernstein polynomials of degree K - 1 on [0, 1]: a basis with the hvmp.Basis protocol, not an RBF."""

    def __init__(self, n_basis: int):
        self.n_basis = n_basis

    def _at(self, z, degree):
        z = torch.as_tensor(z).unsqueeze(-1)
        i = torch.arange(degree + 1, dtype=z.dtype, device=z.device)
        coeff = torch.exp(
            torch.lgamma(torch.tensor(degree + 1.0)) - torch.lgamma(i + 1) - torch.lgamma(degree - i + 1)
        )
        return coeff * z**i * (1 - z) ** (degree - i)

    def __call__(self, z):
        return self._at(z, self.n_basis - 1)

    def derivatives(self, z, order=1):
        n = self.n_basis - 1
        lower = self._at(z, n - 1)
        pad = torch.zeros_like(lower[..., :1])
        first = n * (torch.cat([pad, lower], -1) - torch.cat([lower, pad], -1))
        if order == 1:
            return first
        raise NotImplementedError


@pytest.mark.parametrize("cls", [hvmp.ProMP, hvmp.VMP], ids=["ProMP", "VMP"])
def test_primitives_learn_and_condition_on_any_basis_with_the_protocol(demos, cls):
    basis = Bernstein(20)
    assert isinstance(basis, hvmp.Basis)
    mp = cls.from_demos(demos, basis=basis)
    z = torch.linspace(0, 1, 50, dtype=torch.float64)
    fit = mp.mean(torch.linspace(0, 1, demos.positions.shape[1], dtype=torch.float64)) - demos.positions.mean(
        0
    )
    assert fit.abs().max() < 0.1  # degree 19 polynomials round the corner of the mean l-shape a little
    z_via = torch.tensor([0.3, 0.8], dtype=torch.float64)
    y_via = mp.mean(z_via) + 0.2
    torch.testing.assert_close(mp.condition(z_via, y_via).mean(z_via), y_via, atol=1e-6, rtol=0)
    assert mp.cov(z).shape == (50, 2, 2)


def test_a_basis_without_the_protocol_is_refused(demos):
    with pytest.raises(TypeError, match=r"hvmp\.Basis protocol"):
        hvmp.ProMP(object(), torch.zeros(2, 3), torch.eye(6))
