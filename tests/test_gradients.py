"""Derivatives a user takes through the primitives match finite differences (float64, central differences
with step 1e-6 unless stated; one-sided where the function has a kink), including after the primitives'
internal caches were filled under ``torch.no_grad()``: an audit found gradients that were silently wrong."""

import pytest
import torch

import hvmp
from hvmp.data import load_dataset

F64 = torch.float64
Z = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
STEP = 1e-6


@pytest.fixture(scope="module")
def demos():
    return load_dataset("angle").standardize().to(dtype=F64)


def central_difference(f, x: torch.Tensor, step: float = STEP) -> torch.Tensor:
    """d f(x).sum() / dx by central differences, entry by entry."""
    grad = torch.zeros_like(x)
    with torch.no_grad():
        for i in range(x.numel()):
            e = torch.zeros_like(x).view(-1)
            e[i] = step
            e = e.view_as(x)
            grad.view(-1)[i] = (f(x + e).sum() - f(x - e).sum()) / (2 * step)
    return grad


def gradient(f, x: torch.Tensor) -> torch.Tensor:
    x = x.detach().clone().requires_grad_()
    (g,) = torch.autograd.grad(f(x).sum(), x)
    return g


LOSSES = {
    "chained mean": lambda cond: cond.condition(
        torch.tensor([0.5], dtype=F64), torch.zeros(1, 2, dtype=F64)
    ).mean(Z),
    "mean and cov": lambda cond: cond.mean(Z).sum() + cond.cov(Z).sum(),
    "samples": lambda cond: cond.sample(2, Z, generator=torch.Generator().manual_seed(0)),
}
TOUCHES = {
    "cov": lambda cond: cond.cov(Z),
    "sample": lambda cond: cond.sample(1, Z, generator=torch.Generator().manual_seed(1)),
    "chained": lambda cond: cond.condition(torch.tensor([0.6], dtype=F64), torch.zeros(1, 2, dtype=F64)),
}


@pytest.mark.parametrize("batched", [False, True], ids=["one", "batch"])
@pytest.mark.parametrize("touch", list(TOUCHES))
@pytest.mark.parametrize("loss", list(LOSSES))
@pytest.mark.parametrize("layer", ["ProMP", "VMP", "ProDMP"])
def test_a_conditioned_primitive_used_under_no_grad_keeps_its_gradients(demos, layer, loss, touch, batched):
    """Logging a covariance or drawing an action under no_grad cached graph-less posterior factors, which
    later losses silently reused: d loss / d z_via was off by up to a factor of 2 with its sign flipped.
    The via phases lie off ProDMP's table nodes, where its derivative is one-sided (documented)."""
    prior = getattr(hvmp, layer).from_demos(demos, n_basis=6)
    z_via = torch.tensor([0.3123, 0.6877], dtype=F64)
    offset = (
        torch.tensor([[[0.3]], [[-0.2]]], dtype=F64) if batched else 0.3
    )  # VMP: inside the demonstrations
    y_via = prior.mean(z_via) + 0.1 * offset

    def after_touch(zv):
        cond = prior.condition(zv, y_via)
        with torch.no_grad():
            TOUCHES[touch](cond)
        return LOSSES[loss](cond)

    expected = central_difference(lambda zv: LOSSES[loss](prior.condition(zv, y_via)), z_via)
    torch.testing.assert_close(gradient(after_touch, z_via), expected, rtol=1e-6, atol=1e-6)


def test_gradients_reach_a_prior_covariance_made_trainable(demos):
    """from_demos keeps a low-rank factor of its prior covariance for speed; assigned a covariance of their own
    (or while it needs gradients) the primitives condition on that covariance itself, with autograd and without
    (the factor's products used to ignore it: no gradient for the mean, 35 % off for the covariance)."""
    base = hvmp.ProMP.from_demos(demos, n_basis=6)
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    y_via = base.mean(z_via) + 0.3
    direction = torch.randn(base.prior_cov_w.shape, dtype=F64, generator=torch.Generator().manual_seed(0))
    direction = direction + direction.T

    def conditioned(cov):
        promp = hvmp.ProMP.from_demos(demos, n_basis=6)
        promp.prior_cov_w = cov
        return promp.condition(z_via, y_via)

    for output in (lambda c: c.mean(Z), lambda c: c.cov(Z)):
        cov = base.prior_cov_w.detach().clone().requires_grad_()
        (grad,) = torch.autograd.grad(output(conditioned(cov)).sum(), cov)
        with torch.no_grad():
            plus = output(conditioned(base.prior_cov_w + STEP * direction)).sum()
            minus = output(conditioned(base.prior_cov_w - STEP * direction)).sum()
        torch.testing.assert_close(
            (grad * direction).sum(), (plus - minus) / (2 * STEP), rtol=1e-6, atol=1e-8
        )
    # another covariance written in place: the factor of the old one is no longer used
    promp = hvmp.ProMP.from_demos(demos, n_basis=6)
    with torch.no_grad():
        promp.prior_cov_w.add_(1e-2 * direction)
        expected = conditioned(base.prior_cov_w + 1e-2 * direction).mean(Z)
    torch.testing.assert_close(promp.condition(z_via, y_via).mean(Z), expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("inside", [True, False])
def test_a_vmp_via_point_at_the_goal_phase_has_its_left_derivative(demos, inside):
    """A via point at z = 1 replaces the goal knot; its phase can only move left, and d mean / d z_via is the
    left difference (its gradient used to go into a zero-length segment: 0.9 off inside, the sign flipped
    outside)."""
    vmp = hvmp.VMP.from_demos(demos, n_basis=8)
    z = torch.tensor([0.7, 0.95], dtype=F64)
    y_via = vmp.mean(torch.tensor([0.5, 1.0], dtype=F64)) + (0.02 if inside else 1.5)

    def mean(last):
        return vmp.condition(torch.stack([torch.tensor(0.5, dtype=F64), last]), y_via).mean(z)

    last = torch.tensor(1.0, dtype=F64)
    assert bool(vmp.condition(torch.tensor([0.5, 1.0], dtype=F64), y_via).inside) == inside
    with torch.no_grad():
        left = (mean(last) - mean(last - 1e-7)) / 1e-7
    torch.testing.assert_close(gradient(mean, last), left.sum(), rtol=1e-5, atol=1e-6)


def test_mahalanobis_distance_of_a_point_on_its_mean_has_a_zero_gradient():
    """The distance itself (not squared) at y = mean: a zero subgradient, as torch.linalg.vector_norm's, not
    NaN, which reached a covariance shared by the batch from that one point."""
    mean = torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    y = (mean + torch.tensor([[0.0], [0.5], [0.5]], dtype=F64)).requires_grad_()
    root = torch.eye(2, dtype=F64).requires_grad_()
    distance = hvmp.mahalanobis(y, mean, root @ root.T, squared=False)
    grad_y, grad_root = torch.autograd.grad(distance.sum(), (y, root))
    assert torch.isfinite(grad_root).all()
    torch.testing.assert_close(grad_y[0], torch.zeros(2, dtype=F64))
    torch.testing.assert_close(grad_y[1:], (y - mean)[1:].detach() / distance[1:, None].detach())
    # a NaN distance stays NaN with autograd, as without it
    nan = hvmp.mahalanobis(
        y, mean + torch.tensor([[float("nan")], [0.0], [0.0]], dtype=F64), root @ root.T, squared=False
    )
    assert nan.isnan().tolist() == [True, False, False]


def test_the_relu_phase_rate_at_its_stop_is_autograds_left_derivative():
    """At t = t0 + 1 / alpha the phase reaches 1: rate() and autograd both give the left derivative alpha (as
    at t0 both give the right one), so time_derivative(rate=rate(t)) equals d mean(phase(t)) / dt there."""
    phase = hvmp.ReLUPhase()
    alpha, t0 = 1.3, 0.2
    t = torch.tensor([t0, t0 + 0.5 / alpha, t0 + 1.0 / alpha], dtype=F64)
    autograd = torch.stack([gradient(lambda s: phase.phase(s, t0=t0, alpha=alpha), x) for x in t])
    torch.testing.assert_close(phase.rate(t, t0=t0, alpha=alpha), autograd)
    torch.testing.assert_close(autograd, torch.full_like(t, alpha))


def test_a_very_narrow_basis_keeps_its_values_and_derivatives():
    """Exponents are clamped at -80 on the fast paths; for a basis ~1000x narrower than the default that
    clamp changed the activations (0.41 instead of 0.5) and parted them from their derivatives."""
    basis = hvmp.NormalizedRBF(5, width=1e-4)
    z = torch.tensor([0.125, 0.3, 0.61], dtype=F64)
    centers = torch.linspace(0.0, 1.0, 5, dtype=F64)
    expected = torch.softmax(-((z[:, None] - centers) ** 2) / (2 * 1e-4), dim=-1)
    torch.testing.assert_close(basis(z), expected, rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(basis.batch_last(z), expected.T, rtol=1e-12, atol=1e-300)
    fd = (basis(z + STEP) - basis(z - STEP)) / (2 * STEP)
    torch.testing.assert_close(basis.derivatives(z), fd, rtol=1e-4, atol=1e-6)


def test_a_factor_conditioned_without_autograd_is_cached_where_it_cannot_carry_gradients(demos):
    """Rebuilt only where autograd would record the rebuild: a cov_via that requires grad but was used under
    no_grad gives a factor that never can, and checking the covariance's inputs too rebuilt it every access."""
    prior = hvmp.ProMP.from_demos(demos, n_basis=6)
    z_via = torch.tensor([0.3, 0.7], dtype=F64)
    cov_via = (1e-2 * torch.eye(2, dtype=F64)).expand(2, 2, 2).clone().requires_grad_()
    with torch.no_grad():
        cond = prior.condition(z_via, prior.mean(z_via) + 0.3, cov_via)
    assert cond.cov_w is cond.cov_w
