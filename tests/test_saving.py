"""Saving and loading primitives (state_dict style, weights_only) and fine-tuning one as an nn.Module."""

import pytest
import torch

import hvmp
from hvmp import VMP, ProMP, ProMPModule

F64 = torch.float64
Z = torch.linspace(0.0, 1.0, 50, dtype=F64)


def roundtrip(state, tmp_path):
    path = tmp_path / "primitive.pt"
    torch.save(state, path)
    return torch.load(path, weights_only=True)


def assert_same_distribution(a, b):
    torch.testing.assert_close(a.mean(Z), b.mean(Z), rtol=0, atol=0)
    torch.testing.assert_close(a.cov(Z), b.cov(Z), rtol=0, atol=0)


def test_fitted_and_conditioned_promps_load_exactly(promp, tmp_path):
    z_via = torch.tensor([[0.3, 0.7]], dtype=F64)
    y_via = promp.mean(z_via[0])[None] + 0.2
    conditioned = promp.condition(z_via, y_via)  # batched, with a pending posterior factor
    for original in (promp, conditioned):
        loaded = ProMP.from_state_dict(roundtrip(original.state_dict(), tmp_path))
        assert_same_distribution(original, loaded)
        # conditioning the loaded one again behaves like conditioning the original
        again = (z_via, y_via - 0.1)
        assert_same_distribution(original.condition(*again), loaded.condition(*again))


@pytest.mark.parametrize("offset", [0.05, 3.0], ids=["inside", "outside"])
def test_conditioned_vmps_load_exactly_with_their_branch(vmp, tmp_path, offset):
    z_via = torch.tensor([0.4], dtype=F64)
    conditioned = vmp.condition(z_via, vmp.mean(z_via) + offset)
    loaded = VMP.from_state_dict(roundtrip(conditioned.state_dict(), tmp_path))
    assert_same_distribution(conditioned, loaded)
    assert bool(loaded.inside) == bool(conditioned.inside) == (offset < 1)
    torch.testing.assert_close(loaded.via_d2, conditioned.via_d2, rtol=0, atol=0)
    torch.testing.assert_close(loaded.knot_z, conditioned.knot_z, rtol=0, atol=0)


def test_loaded_primitives_move_with_to(vmp, tmp_path):
    loaded = VMP.from_state_dict(roundtrip(vmp.state_dict(), tmp_path)).to(dtype=torch.float32)
    assert loaded.dtype == torch.float32
    torch.testing.assert_close(loaded.mean(Z.float()), vmp.mean(Z).float(), rtol=0, atol=1e-5)


def test_incomplete_state_dicts_fail_naming_the_missing_entries(promp, vmp):
    state = promp.state_dict()
    del state["mean_w"]
    with pytest.raises(KeyError, match=r"not a ProMP state_dict: missing \['mean_w'\]"):
        ProMP.from_state_dict(state)
    with pytest.raises(KeyError, match=r"not a VMP state_dict: missing \['knot_z', 'knot_y'\]"):
        VMP.from_state_dict({"shape": promp.state_dict(), "confidence": 0.95})


def test_the_module_starts_as_its_promp_and_fine_tunes_by_gradient(promp):
    module = ProMPModule(promp)
    torch.testing.assert_close(module().mean(Z), promp.mean(Z), rtol=0, atol=1e-12)
    torch.testing.assert_close(module().cov(Z), promp.cov(Z), rtol=1e-6, atol=1e-8)
    # gradients reach both parameters through conditioning and decoding
    z_via = torch.tensor([0.5], dtype=F64)
    target = promp.mean(Z) + 0.3
    loss = (module().condition(z_via, target[25:26]).mean(Z) - target).square().mean()
    loss.backward()
    assert module.mean_w.grad.abs().sum() > 0 and module.cov_factor.grad.abs().sum() > 0
    # a few Adam steps move the mean to a shifted target
    optimizer = torch.optim.Adam(module.parameters(), lr=0.05)
    first = None
    for _ in range(60):
        optimizer.zero_grad()
        loss = (module().mean(Z) - target).square().mean()
        first = float(loss.detach()) if first is None else first
        loss.backward()
        optimizer.step()
    assert float(loss.detach()) < 0.01 * first


def test_the_module_saves_with_its_basis_and_loads_weights_only(promp, tmp_path):
    module = ProMPModule(promp)
    with torch.no_grad():
        module.mean_w.add_(0.5)
    other = ProMPModule(
        ProMP.from_demos(
            promp.mean(Z)[None].expand(3, -1, -1) + torch.randn(3, 50, 2, dtype=F64) * 0.1,
            n_basis=promp.basis.n_basis,
            width=1.0,
        )
    )
    other.load_state_dict(roundtrip(module.state_dict(), tmp_path))
    assert other.basis.width == promp.basis.width
    torch.testing.assert_close(other().mean(Z), module().mean(Z), rtol=0, atol=0)


def test_the_module_refuses_batched_primitives(promp):
    with pytest.raises(ValueError, match="promp must be unbatched"):
        batched = promp.condition(torch.tensor([[0.5], [0.6]], dtype=F64), torch.zeros(2, 1, 2, dtype=F64))
        ProMPModule(batched)
    with pytest.raises(TypeError, match=r"promp must be an hvmp\.ProMP"):
        ProMPModule(hvmp.VMP)
