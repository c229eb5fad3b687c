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
