"""Batch shapes, indexing, caches and saving, alike for the three lower layers.

Each test here pins a contract a user relies on when a batch comes from only one of the inputs (the via
points' targets, VMP's knots of ``h``, ProDMP's initial state), when a primitive's tensors are replaced or
changed in place after its first use, and when a primitive is indexed or saved.
"""

import pytest
import torch

import hvmp
from hvmp import VMP, ProDMP, ProMP

F64 = torch.float64
Z = torch.linspace(0.0, 1.0, 41, dtype=F64)
TOL = {"rtol": 1e-9, "atol": 1e-9}


@pytest.fixture(scope="module")
def prodmp(demos):
    return ProDMP.from_demos(demos, n_basis=8)


@pytest.mark.parametrize("with_cov", [False, True], ids=["exact", "cov_via"])
def test_vmp_newest_wins_over_a_batch_only_the_targets_carry(vmp, with_cov):
    """Two via points at one phase, z_via [1, 2], targets [4, 2, D]: four conditionings, each through its own
    newest target (before the fix the gather kept the first row only, or failed with cov_via)."""
    z_via = torch.tensor([[0.3, 0.3]], dtype=F64)
    y_via = vmp.mean(z_via[0]) + torch.linspace(-0.2, 0.2, 8, dtype=F64).reshape(4, 2, 1)  # [4, 2, D]
    cov_via = 1e-3 * torch.eye(2, dtype=F64).expand(4, 2, 2, 2) if with_cov else None
    batched = vmp.condition(z_via, y_via, cov_via)
    assert batched.batch_shape == (4,)
    for i in range(4):
        alone = vmp.condition(z_via, y_via[i : i + 1], None if cov_via is None else cov_via[i : i + 1])
        torch.testing.assert_close(batched.mean(Z)[i], alone.mean(Z)[0], **TOL)
    if not with_cov:  # exact via points: each mean passes through its newest target
        torch.testing.assert_close(batched.mean(z_via[0, :1])[:, 0], y_via[:, 1], rtol=0, atol=1e-7)


def test_a_float32_promp_conditions_its_replaced_mean(promp):
    """The float64 working copy of a float32 ProMP is rebuilt when mean_w is replaced, not only when it is
    changed in place (a replaced tensor starts at version 0 again)."""
    p = promp.to(dtype=torch.float32)
    z_via, y_via = torch.tensor([[0.5]]), torch.zeros(1, 1, 2)
    p.condition(z_via, y_via)  # builds the working copy
    p.mean_w = p.mean_w + 1.0
    fresh = ProMP(p.basis, p.mean_w, p.prior_cov_w, p.obs_cov, prior_factor=p._prior_factor)
    z = Z.float()
    torch.testing.assert_close(p.condition(z_via, y_via).mean(z), fresh.condition(z_via, y_via).mean(z))


def test_vmp_knots_changed_after_first_use(vmp):
    """h follows knots changed in place (tracked by torch's version counter) or replaced after the prior's
    segments were cached by a first conditioning."""
    v = VMP(vmp.shape, vmp.knot_z.clone(), vmp.knot_y.clone())
    z_via = torch.tensor([[0.4]], dtype=F64)
    y_via = v.mean(z_via[0])[None] + 0.01

    def same_as_fresh():
        fresh = VMP(v.shape, v.knot_z.clone(), v.knot_y.clone())
        ca, cb = v.condition(z_via, y_via), fresh.condition(z_via, y_via)
        torch.testing.assert_close(ca.via_d2, cb.via_d2, **TOL)
        torch.testing.assert_close(ca.mean(Z), cb.mean(Z), **TOL)

    same_as_fresh()  # caches the prior's segments
    with torch.no_grad():
        v.knot_y[1] += 0.05  # in place
    same_as_fresh()
    v.knot_y = v.knot_y - 0.1  # replaced
    same_as_fresh()
    v.knot_z = torch.tensor([0.0, 0.5, 1.0], dtype=F64)  # replaced by more knots
    v.knot_y = torch.cat([v.knot_y[:1], v.knot_y.mean(0, keepdim=True) + 0.2, v.knot_y[1:]])
    same_as_fresh()


def test_samples_keep_their_axis_apart_from_a_deterministic_batch(vmp, prodmp):
    """A batch from VMP's knots or ProDMP's initial state only: samples are [n, *B, n_z, D] for every n, and
    each draw is the batch's deterministic part plus one shared shape-term sample."""
    knots = vmp.knot_y + torch.linspace(-0.5, 0.5, 5, dtype=F64).reshape(5, 1, 1)  # [5, 2, D]
    cases = {
        "vmp": (VMP(vmp.shape, vmp.knot_z, knots), lambda m: m.elementary(Z)),
        "prodmp": (prodmp.condition_initial(prodmp.y0 + torch.randn(5, 2, dtype=F64)), lambda m: m.offset(Z)),
    }
    for name, (model, deterministic) in cases.items():
        assert model.batch_shape == (5,), name
        for n in (1, 3, 5):
            draws = model.sample(n, Z, generator=torch.Generator().manual_seed(0))
            assert draws.shape == (n, 5, len(Z), 2), (name, n)
            shape_part = draws - deterministic(model)  # [n, 5, n_z, D]: the same for every batch element
            torch.testing.assert_close(shape_part, shape_part[:, :1].expand_as(shape_part), **TOL)


def test_vmp_covariances_carry_the_batch_of_its_knots(vmp):
    batched = VMP(vmp.shape, vmp.knot_z, vmp.knot_y.expand(5, 2, 2))
    assert batched.mean(Z).shape == (5, len(Z), 2)
    assert batched.cov(Z).shape == (5, len(Z), 2, 2)
    assert batched.time_derivative(Z)[1].shape == (5, len(Z), 2, 2)
    torch.testing.assert_close(batched.cov(Z)[3], vmp.cov(Z), rtol=0, atol=0)


def _conditioned(model, generator_seed=0):
    g = torch.Generator().manual_seed(generator_seed)
    z_via = 0.1 + 0.8 * torch.rand(2, 3, 1, generator=g, dtype=F64)
    y_via = model.mean(z_via.reshape(-1, 1)).reshape(2, 3, 1, 2) + 0.05 * torch.randn(
        2, 3, 1, 2, generator=g, dtype=F64
    )
    return model.condition(z_via, y_via)


@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
def test_indexing_with_an_ellipsis_spans_batch_dimensions_only(name, promp, vmp, prodmp):
    c = _conditioned({"promp": promp, "vmp": vmp, "prodmp": prodmp}[name])  # batch (2, 3)
    assert c.batch_shape == (2, 3)
    torch.testing.assert_close(c[..., 0].mean(Z), c[:, 0].mean(Z), rtol=0, atol=0)
    torch.testing.assert_close(c[1, ...].mean(Z), c[1].mean(Z), rtol=0, atol=0)
    torch.testing.assert_close(c[1, 2].mean(Z), c.mean(Z)[1, 2][None].squeeze(0), **TOL)
    torch.testing.assert_close(c[..., 0].cov(Z), c.cov(Z)[:, 0], **TOL)
    with pytest.raises(IndexError, match="too many indices for this"):
        c[0, 1, 0]


def test_prodmp_saves_loads_and_indexes_like_the_others(prodmp, tmp_path):
    c = _conditioned(prodmp)
    for original in (prodmp, c):
        path = tmp_path / "prodmp.pt"
        torch.save(original.state_dict(), path)
        loaded = ProDMP.from_state_dict(torch.load(path, weights_only=True))
        assert loaded.basis == original.basis
        torch.testing.assert_close(loaded.mean(Z), original.mean(Z), rtol=0, atol=0)
        torch.testing.assert_close(loaded.cov(Z), original.cov(Z), rtol=0, atol=0)
    z_via, y_via = torch.tensor([[0.6]], dtype=F64), torch.zeros(1, 1, 2, dtype=F64)
    torch.testing.assert_close(
        loaded.condition(z_via, y_via).mean(Z), c.condition(z_via, y_via).mean(Z), rtol=0, atol=0
    )
    with pytest.raises(KeyError, match=r"not a ProDMP state_dict: missing \['dy0'\]"):
        ProDMP.from_state_dict({"shape": prodmp.shape.state_dict(), "y0": prodmp.y0})


def test_unregistered_bases_are_refused_by_name(promp):
    class Shifted(hvmp.NormalizedRBF):
        pass

    odd = ProMP(Shifted(promp.basis.n_basis, width=promp.basis.width), promp.mean_w, promp.prior_cov_w)
    with pytest.raises(TypeError, match="Shifted bases are not saved by value"):
        odd.state_dict()
    with pytest.raises(KeyError, match="basis type 'Shifted' is not registered"):
        hvmp.basis.basis_from_state({"type": "Shifted", "n_basis": 3})


def test_prodmp_initial_state_has_one_shape_whatever_the_via_phases(prodmp):
    """y0 of a conditioned ProDMP has the via points' batch whether or not one of them is at z = 0."""
    y_via = torch.zeros(1, 2, 2, dtype=F64)
    off_zero = prodmp.condition(torch.tensor([[0.2, 0.5]], dtype=F64), y_via)
    at_zero = prodmp.condition(torch.tensor([[0.0, 0.5]], dtype=F64), y_via)
    assert off_zero.y0.shape == at_zero.y0.shape == (1, 2)
    # a batch from the phases alone: z_via [B, 2] against one target set [1, 2, D]
    phases = torch.tensor([[0.2, 0.5], [0.3, 0.6], [0.0, 0.7]], dtype=F64)
    assert prodmp.condition(phases[:2], y_via).y0.shape == (2, 2)  # none at z = 0
    assert prodmp.condition(phases, y_via).y0.shape == (3, 2)
    torch.testing.assert_close(off_zero.y0[0], prodmp.y0, rtol=0, atol=0)
    torch.testing.assert_close(at_zero.y0[0], y_via[0, 0], rtol=0, atol=0)


def test_one_covariance_for_every_via_point_with_coinciding_phases(vmp):
    """cov_via with a via axis of 1 broadcasts over the via points, also where two phases coincide and the
    newest-wins gather runs (it indexed past the size-1 axis)."""
    z_via = torch.tensor([[0.3, 0.3], [0.2, 0.6]], dtype=F64)
    y_via = vmp.mean(torch.tensor([0.3, 0.3], dtype=F64)).expand(2, 2, 2) + 0.01
    for cov_via in (1e-3 * torch.eye(2, dtype=F64)[None], 1e-3 * torch.eye(2, dtype=F64).expand(2, 1, 2, 2)):
        broadcast = vmp.condition(z_via, y_via, cov_via)
        full = vmp.condition(z_via, y_via, cov_via.expand(2, 2, 2, 2))
        torch.testing.assert_close(broadcast.mean(Z), full.mean(Z), **TOL)


def test_numpy_indices_index_the_batch(promp):
    import numpy as np

    c = _conditioned(promp)[0]  # batch (3,)
    torch.testing.assert_close(c[np.array([0, 2])].mean(Z), c.mean(Z)[[0, 2]], **TOL)
    torch.testing.assert_close(c[np.array([True, False, True])].mean(Z), c.mean(Z)[[0, 2]], **TOL)
    torch.testing.assert_close(c[np.int64(1), ...].mean(Z), c.mean(Z)[1], **TOL)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
def test_primitives_work_under_inference_mode(name, dtype, demos, promp, vmp, prodmp):
    """Inference tensors have no version counter: the caches keyed on it step aside (they raised)."""
    model = {"promp": promp, "vmp": vmp, "prodmp": prodmp}[name]
    z_via = torch.tensor([[0.3, 0.7]], dtype=dtype)
    with torch.inference_mode():
        fresh = type(model).from_demos(demos.to(dtype=dtype), n_basis=8)
        for m in (model.to(dtype=dtype), fresh):
            y_via = m.mean(z_via[0])[None] + 0.05
            mean = m.condition(z_via, y_via).mean(z_via[0])
            torch.testing.assert_close(mean, y_via, rtol=0, atol=1e-4)


@pytest.mark.parametrize("grid_batch", [(1,), (1, 1)], ids=["[1, n_z]", "[1, 1, n_z]"])
@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
def test_a_grid_with_leading_ones_decodes_as_the_shared_grid(name, grid_batch, promp, vmp, prodmp):
    """One grid with leading ones (the environment's [1, n_z] at one trajectory) takes the shared grid's path
    on a batch of three conditionings: the same means as the shared grid, with the grid's dimensions in the
    batch shape, and as the grid expanded to one row per trajectory (the path it took before)."""
    model = {"promp": promp, "vmp": vmp, "prodmp": prodmp}[name]
    z_via = torch.tensor([[0.2, 0.6], [0.3, 0.7], [0.4, 0.8]], dtype=F64)
    y_via = model.mean(z_via) + torch.tensor([0.05, 0.8, -0.4], dtype=F64)[:, None, None]  # both VMP branches
    conditioned = model.condition(z_via, y_via)
    with torch.no_grad(), hvmp.validation(False):
        shared = conditioned.mean(Z)  # [3, n_z, D]
        ones = conditioned.mean(Z.reshape(*grid_batch, -1))
        per_row = conditioned.mean(Z.expand(3, -1))
    assert ones.shape == (*grid_batch[:-1], 3, Z.numel(), model.n_dof)
    torch.testing.assert_close(ones.reshape(shared.shape), shared, **TOL)
    torch.testing.assert_close(per_row, shared, **TOL)


@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
def test_a_subclass_constructor_runs_on_conditioning_results(name, promp, vmp, prodmp):
    """Conditioning skips the constructor's checks for hvmp's own classes; a subclass that defines its own
    ``__init__`` still gets it called on every result, and keeps its type."""
    model = {"promp": promp, "vmp": vmp, "prodmp": prodmp}[name]
    base = type(model)

    class Tagged(base):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.tag = "mine"

    state = model.state_dict()
    tagged = (
        Tagged.from_state_dict(state) if name != "promp" else Tagged(model.basis, model.mean_w, model.cov_w)
    )
    z_via = torch.tensor([[0.3, 0.7]], dtype=F64)
    conditioned = tagged.condition(z_via, model.mean(z_via) + 0.1)
    assert type(conditioned) is Tagged and conditioned.tag == "mine"
    torch.testing.assert_close(
        conditioned.mean(Z), model.condition(z_via, model.mean(z_via) + 0.1).mean(Z), **TOL
    )


@pytest.mark.parametrize("dense", [True, False], ids=["dense", "batch_last"])
@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
def test_an_empty_batch_conditions_decodes_and_samples(name, dense, promp, vmp, prodmp, monkeypatch):
    """Zero trajectories (an environment step where no row needs a new segment) are a batch like any other:
    conditioning, chained conditioning, means on both grid layouts, covariances and samples give empty results
    of the right shapes, on the small-batch dense path and on the batch-last path (a reshape with -1 used to be
    ambiguous there)."""
    if not dense:
        monkeypatch.setattr(hvmp.promp, "DENSE_MAX_BATCH", -1)
    model = {"promp": promp, "vmp": vmp, "prodmp": prodmp}[name]
    d, n_z = model.n_dof, Z.numel()
    conditioned = model.condition(torch.empty(0, 2, dtype=F64), torch.empty(0, 2, d, dtype=F64))
    again = conditioned.condition(torch.empty(0, 1, dtype=F64), torch.empty(0, 1, d, dtype=F64))
    for m in (conditioned, again):
        assert m.batch_shape == (0,)
        assert m.mean(Z).shape == m.mean(Z.expand(0, -1)).shape == (0, n_z, d)
        assert m.cov(Z).shape == (0, n_z, d, d)
        assert m.sample(3, Z).shape == (3, 0, n_z, d)
