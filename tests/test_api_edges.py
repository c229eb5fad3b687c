"""Edges a user of the primitives meets through the public API, each found by an audit that used hvmp as a
library (session 16) and each failing before its fix: batches carried by the positions alone, copies that
must keep sampling pathwise, a via point at phase 0, covariances that are no covariances, chained ProDMP
conditioning at the start, the nn.Module wrapper, and errors that name the argument.
"""

import pytest
import torch

import hvmp
from hvmp import VMP, ProDMP, ProMP, ProMPModule

F64 = torch.float64


@pytest.fixture(scope="module")
def prodmp(demos):
    return ProDMP.from_demos(demos, n_basis=8)


@pytest.fixture(params=["promp", "vmp", "prodmp"])
def layer(request, promp, vmp, prodmp):
    return {"promp": promp, "vmp": vmp, "prodmp": prodmp}[request.param]


def _vias(layer, batch=()):
    z_via = torch.tensor([0.3, 0.7], dtype=F64).expand(*batch, 2)
    return z_via, layer.mean(z_via) + 0.2


# -- batches --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("grad", [False, True], ids=["no-grad", "grad"])
@pytest.mark.parametrize("carrier", ["y_via", "cov_via"])
def test_a_batch_carried_by_the_positions_alone_conditions_on_every_path(layer, grad, carrier):
    """z_via [1, V] with y_via (or cov_via) [5, ...]: batch (5,), the same means as z_via expanded, also on
    the batch-last path autograd takes (it expanded y_via to z_via's batch of 1 and raised)."""
    z_via, y_via = _vias(layer, (1,))
    shift = torch.linspace(0.0, 0.4, 5, dtype=F64)[:, None, None]
    cov_via = None
    if carrier == "y_via":
        y_via = y_via + shift
    else:
        y_via = y_via.expand(5, 2, 2)
        cov_via = (1e-3 + shift[..., None]) * torch.eye(2, dtype=F64)  # [5, 1, 2, 2]
    z = torch.linspace(0, 1, 11, dtype=F64)
    expected = layer.condition(z_via.expand(5, 2), y_via, cov_via).mean(z)
    z_in = z_via.clone().requires_grad_(grad)
    got = layer.condition(z_in, y_via, cov_via)
    assert got.batch_shape == (5,)
    torch.testing.assert_close(got.mean(z), expected, atol=1e-9, rtol=0)


@pytest.mark.parametrize("case", ["z_via [V], y_via [B, V, D]", "z_via [B, V], y_via [V, D]"])
def test_via_points_broadcast_across_ranks(layer, case):
    """Batch dimensions broadcast as in torch, across ranks too: phases shared by a batch of positions, or one
    set of positions at a batch of phases; the same as the explicitly expanded inputs."""
    z_via, y_via = _vias(layer)
    if case.startswith("z_via [V]"):
        y_b = y_via + torch.linspace(0.0, 0.3, 3, dtype=F64)[:, None, None]
        args, expanded = (z_via, y_b), (z_via.expand(3, 2), y_b)
    else:
        z_b = torch.stack([z_via, z_via + 0.05, z_via - 0.05])
        args, expanded = (z_b, y_via), (z_b, y_via.expand(3, 2, 2))
    z = torch.linspace(0, 1, 9, dtype=F64)
    got = layer.condition(*args)
    assert got.batch_shape == (3,)
    torch.testing.assert_close(got.mean(z), layer.condition(*expanded).mean(z), atol=1e-10, rtol=0)


# -- copies of a conditioned primitive sample pathwise --------------------------------------------------
@pytest.mark.parametrize(
    "copy",
    [lambda c: c[1], lambda c: c.to(dtype=F64), lambda c: c[...], lambda c: c.to(torch.float64)],
    ids=["index", "to(dtype=)", "ellipsis", "to(dtype) positional"],
)
def test_indexed_and_moved_conditioned_primitives_sample_pathwise(promp, vmp, copy):
    """Samples of ``copy(cond)`` with a fixed generator are smooth in z_via, so their gradient is exact
    (gradcheck, float64). Copies used to keep only the resolved downdate and sampled through an eigh root
    of the covariance, whose repeated eigenvalues make samples jump under tiny changes of z_via."""
    z = torch.linspace(0, 1, 7, dtype=F64)
    for layer in (promp, vmp):
        y_via = layer.mean(torch.tensor([[0.3, 0.6], [0.4, 0.8]], dtype=F64)) + 0.1

        def sampled(z_via, layer=layer, y_via=y_via):
            generator = torch.Generator().manual_seed(3)
            return copy(layer.condition(z_via, y_via)).sample(2, z, generator=generator)

        z_via = torch.tensor([[0.3, 0.6], [0.4, 0.8]], dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(sampled, (z_via,), eps=1e-6, atol=1e-5, rtol=1e-4)


# -- VMP at phase 0 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset", [0.0, 0.5], ids=["inside", "outside"])
def test_vmp_velocity_at_phase_zero_with_a_via_point_there(vmp, offset):
    """A via point at z = 0 duplicates the start knot of h; the slope at 0 is the first segment of positive
    length's (the right derivative), from time_derivative and from autograd alike, not the zero-length
    segment's zero."""
    z_via = torch.tensor([0.0, 0.6], dtype=F64)
    cond = vmp.condition(z_via, vmp.mean(z_via) + offset)
    z0 = torch.zeros(1, dtype=F64)
    h = 1e-7
    forward = (cond.mean(z0 + h) - cond.mean(z0)) / h
    velocity, _ = cond.time_derivative(z0)
    torch.testing.assert_close(velocity, forward, atol=1e-4, rtol=1e-5)
    z_grad = z0.clone().requires_grad_(True)
    autograd = torch.stack(
        [torch.autograd.grad(cond.mean(z_grad)[0, i], z_grad, retain_graph=True)[0] for i in range(2)], -1
    )
    torch.testing.assert_close(autograd, forward, atol=1e-4, rtol=1e-5)


# -- covariances of via points ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("cov", "match"),
    [
        (-torch.eye(2, dtype=F64), "cov_via must be positive semi-definite"),
        (torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64), "cov_via must be positive semi-definite"),
        (torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64), "cov_via must be symmetric"),
    ],
    ids=["negative", "indefinite", "asymmetric"],
)
def test_a_covariance_that_is_none_is_refused_naming_cov_via(layer, cov, match):
    """ProMP and ProDMP returned NaN means for an indefinite cov_via; VMP named an internal ``cov``."""
    z_via, y_via = _vias(layer)
    with pytest.raises(ValueError, match=match):
        layer.condition(z_via, y_via, cov)


def test_a_semi_definite_covariance_is_a_covariance(promp):
    """Exact along one direction, uncertain along the other: accepted, and the mean passes the via point
    along the exact direction."""
    z_via, y_via = _vias(promp)
    cov = torch.tensor([[0.0, 0.0], [0.0, 0.5]], dtype=F64)
    mean = promp.condition(z_via, y_via, cov).mean(z_via)
    torch.testing.assert_close(mean[..., 0], y_via[..., 0], atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "cov_shape", [(3, 2, 2), (4, 3, 2, 2)], ids=["via axis 3 for 2 via points", "batch 4 against 2"]
)
def test_a_covariance_for_other_via_points_is_refused_naming_cov_via(promp, cov_shape):
    z_via, y_via = _vias(promp, (2,))
    cov = 0.01 * torch.eye(2, dtype=F64).expand(*cov_shape)
    with pytest.raises(ValueError, match=r"cov_via \(.*\) does not match the via points"):
        promp.condition(z_via, y_via, cov)


# -- ProDMP chained at the start ---------------------------------------------------------------------------
def test_prodmp_chained_via_point_at_zero_that_moves_the_start_is_refused(prodmp):
    """y0 is a parameter, not part of the weight distribution: a later via point at 0 that moves it would move
    the trajectory under the earlier via points (it missed one by 0.26 in the audit). Joint conditioning, the
    start first, or a via point at 0 that keeps the start are fine."""
    z1, z0 = torch.tensor([0.4], dtype=F64), torch.zeros(1, dtype=F64)
    y1, y0 = prodmp.mean(z1) + 0.3, prodmp.mean(z0) + 0.4
    with pytest.raises(ValueError, match=r"z_via has a via point at z = 0.*conditioned already"):
        prodmp.condition(z1, y1).condition(z0, y0)
    joint = prodmp.condition(torch.cat([z0, z1]), torch.cat([y0, y1]))
    start_first = prodmp.condition(z0, y0).condition(z1, y1)
    for cond in (joint, start_first):
        torch.testing.assert_close(cond.mean(z1), y1, atol=1e-8, rtol=0)
        torch.testing.assert_close(cond.mean(z0), y0, atol=1e-8, rtol=0)
    kept = prodmp.condition(z1, y1).condition(z0, prodmp.mean(z0))  # the same start: nothing moves
    torch.testing.assert_close(kept.mean(z1), y1, atol=1e-8, rtol=0)


# -- the nn.Module wrapper ---------------------------------------------------------------------------------
def test_module_state_dict_keeps_a_prodmp_basis(prodmp, tmp_path):
    module = ProMPModule(prodmp.shape)
    torch.save(module.state_dict(), tmp_path / "module.pt")
    other = ProMPModule(
        ProMP(hvmp.NormalizedRBF(prodmp.basis.n_basis), prodmp.shape.mean_w, prodmp.shape.cov_w)
    )
    other.load_state_dict(torch.load(tmp_path / "module.pt", weights_only=True))
    assert type(other.basis) is type(prodmp.basis)
    z = torch.linspace(0, 1, 9, dtype=F64)
    torch.testing.assert_close(other().mean(z), module().mean(z))


def test_module_from_a_float32_promp_conditioned_on_many_exact_via_points(promp):
    """Rounded to float32, the posterior covariance of eight exact via points is indefinite by ~1e-8; the
    factor comes from the float64 one, so the module starts from the posterior."""
    conditioned = promp.to(dtype=torch.float32)
    z_via = torch.linspace(0.1, 0.9, 8)
    conditioned = conditioned.condition(z_via, conditioned.mean(z_via) + 0.1)
    module = ProMPModule(conditioned)
    z = torch.linspace(0, 1, 21)
    torch.testing.assert_close(module().mean(z), conditioned.mean(z))
    torch.testing.assert_close(module().cov(z), conditioned.cov(z), atol=1e-5, rtol=1e-3)


# -- errors that name the argument -------------------------------------------------------------------------
def test_a_grid_for_another_batch_is_refused_naming_z(layer):
    z_via, y_via = _vias(layer, (3,))
    cond = layer.condition(z_via, y_via)
    with pytest.raises(ValueError, match=r"z has shape \(4, 5\): its batch \(4,\) does not broadcast"):
        cond.mean(torch.linspace(0, 1, 5, dtype=F64).expand(4, 5))


@pytest.mark.parametrize(
    ("rate", "match"),
    [(torch.ones(3, dtype=F64), r"rate has shape \(3,\)"), (float("nan"), "rate contains NaN")],
    ids=["shape", "nan"],
)
def test_a_phase_rate_that_does_not_fit_is_refused_naming_rate(promp, vmp, rate, match):
    for layer in (promp, vmp):
        with pytest.raises(ValueError, match=match):
            layer.time_derivative(torch.tensor([0.2, 0.5], dtype=F64), rate=rate)


def test_to_takes_a_dtype_first_as_torch_does(layer):
    moved = layer.to(torch.float32)
    assert moved.dtype == torch.float32
    with pytest.raises(TypeError, match="two dtypes"):
        layer.to(torch.float32, torch.float64)


def test_vmp_is_refused_as_a_module_source(vmp):
    """Only the ProMP of a VMP (its shape term) is a module; the error says what is expected."""
    with pytest.raises(TypeError, match=r"promp must be an hvmp\.ProMP"):
        ProMPModule(vmp)
    assert isinstance(VMP(ProMPModule(vmp.shape)(), vmp.knot_z, vmp.knot_y), VMP)


def test_mahalanobis_refuses_mixed_dtypes_as_the_primitives_do():
    """A float64 point against float32 marginals came back float64, silently."""
    y, mean, cov = torch.zeros(3, 2), torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2)
    with pytest.raises(TypeError, match="must share a dtype and device"):
        hvmp.mahalanobis(y.double(), mean, cov)
