"""hvmp's conditioned means against the plain batched torch implementations that bench_lower_layers.py times
(benchmarks/plain_torch.py): written from the equations, without hvmp's machinery (explicit observation matrix,
``torch.linalg.solve``, ``searchsorted``), so agreement checks both and keeps the benchmark honest."""

import pytest
import torch

import hvmp
from benchmarks import plain_torch


@pytest.mark.parametrize("layout", ["shared", "per trajectory"])
def test_hvmp_means_equal_the_plain_torch_reference(demos, layout):
    models = {
        cls.__name__: cls.from_demos(demos, n_basis=12).to(dtype=torch.float32)
        for cls in (hvmp.ProMP, hvmp.VMP, hvmp.ProDMP)
    }
    grid = torch.linspace(0.0, 1.0, 50)
    plain_torch.check_against_hvmp(models, grid if layout == "shared" else grid.expand(64, -1), atol=1e-3)


def test_hvmp_solving_in_float32_equals_the_plain_reference(demos, monkeypatch):
    """bench_lower_layers.py's 'hvmp float32 solve' row (SOLVE_DTYPE = float32, the plain versions' dtype)
    computes the same means: it is like for like with the plain rows."""
    monkeypatch.setattr(hvmp.promp, "SOLVE_DTYPE", torch.float32)
    models = {
        cls.__name__: cls.from_demos(demos, n_basis=12).to(dtype=torch.float32)
        for cls in (hvmp.ProMP, hvmp.VMP, hvmp.ProDMP)
    }
    # 5e-3 of the standardized data's unit spread: two float32 solves in different orders part by up to
    # ~2e-3 on ProDMP's worse-conditioned system (against float64's solve they agree within 1e-3, above)
    plain_torch.check_against_hvmp(models, torch.linspace(0.0, 1.0, 50), atol=5e-3)


def test_the_check_catches_a_wrong_mean(demos):
    """The check must be able to fail: a plain ProMP that ignores its via points is caught."""
    models = {"ProMP": hvmp.ProMP.from_demos(demos, n_basis=12).to(dtype=torch.float32)}
    wrong = dict(
        plain_torch.MEANS, ProMP=lambda model, z_via, y_via, z: model.mean(z).expand(len(z_via), -1, -1)
    )
    original, plain_torch.MEANS = plain_torch.MEANS, wrong
    try:
        with pytest.raises(AssertionError, match="plain ProMP differs"):
            plain_torch.check_against_hvmp(models, torch.linspace(0.0, 1.0, 50))
    finally:
        plain_torch.MEANS = original
