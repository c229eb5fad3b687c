"""Bad input gets a clear error naming the argument, never a silent wrong answer (issue section 3).

Hard but valid inputs (via points at phase 0 or 1, nearly coinciding via phases, a via point 10 standard
deviations out in float32) are tested beside the primitives in test_promp.py and test_vmp.py.
"""

import math

import numpy as np
import pytest
import torch

import hvmp
from hvmp import VMP, NormalizedRBF, ProMP, chi2_quantile, mahalanobis, make_phase, validation
from hvmp.data import Demonstrations, lasa_names, load_dataset, load_lasa, make_lshape

F64 = torch.float64
META = torch.device("meta")  # tensors without data: a stand-in for "another device" on a CPU-only machine


@pytest.fixture(params=["promp", "vmp"])
def model(request, promp, vmp):
    return {"promp": promp, "vmp": vmp}[request.param]


@pytest.fixture(params=[ProMP, VMP], ids=["ProMP", "VMP"])
def cls(request):
    return request.param


def two_demos(n_steps=20):
    return torch.randn(2, n_steps, 2, dtype=F64, generator=torch.Generator().manual_seed(0))


# -- data ---------------------------------------------------------------------------------------------
def test_unknown_lasa_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown LASA shape 'Angel'") as info:
        load_lasa("Angel")
    assert all(name in str(info.value) for name in lasa_names())


def test_unknown_dataset_lists_the_choices():
    with pytest.raises(ValueError, match=r"unknown dataset 'circle'.*'lshape'.*Angle"):
        load_dataset("circle")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_demonstrations(bad):
    positions = torch.zeros(2, 10, 2)
    positions[1, 4, 0] = bad
    with pytest.raises(ValueError, match="positions contains NaN or inf"):
        Demonstrations(positions)


@pytest.mark.parametrize(
    ("positions", "match"),
    [
        (torch.zeros(10, 2), r"positions must have shape \[n_demos, n_steps, n_dof\]"),
        (torch.zeros(3, 1, 2), "2 steps"),
    ],
)
def test_demonstrations_shape(positions, match):
    with pytest.raises(ValueError, match=match):
        Demonstrations(positions)


def test_ragged_resampling_arguments():
    with pytest.raises(ValueError, match="demos is empty"):
        Demonstrations.from_ragged([])
    with pytest.raises(ValueError, match="one n_dof"):
        Demonstrations.from_ragged([np.zeros((5, 2)), np.zeros((6, 3))])
    with pytest.raises(ValueError, match="n_steps must be an integer >= 2"):
        make_lshape(n_demos=2).resample(1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"n_demos": 1}, "n_demos"), ({"n_steps": 5}, "n_steps"), ({"spread": -0.1}, "spread")],
)
def test_lshape_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_lshape(**kwargs)


# -- learning -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_demos_for_learning(cls, bad):
    demos = two_demos()
    demos[0, 3, 1] = bad
    with pytest.raises(ValueError, match="demos contains NaN or inf"):
        cls.from_demos(demos, n_basis=5)


def test_single_demo_explains_the_covariance(cls):
    with pytest.raises(ValueError, match="single demonstration; the weight covariance needs at least two"):
        cls.from_demos(two_demos()[:1], n_basis=5)


def test_ragged_demos_without_resampling(cls):
    ragged = [torch.zeros(20, 2, dtype=F64), torch.zeros(25, 2, dtype=F64)]
    with pytest.raises(ValueError, match=r"ragged \(lengths \[20, 25\]\).*from_ragged"):
        cls.from_demos(ragged, n_basis=5)
    # the remedy the message names works
    assert cls.from_demos(Demonstrations.from_ragged(ragged), n_basis=5).n_dof == 2


def test_demos_rank_and_dtype(cls):
    with pytest.raises(ValueError, match=r"demos must have shape \[n_demos, n_steps, n_dof\]"):
        cls.from_demos(torch.zeros(20, 2, dtype=F64), n_basis=5)
    with pytest.raises(TypeError, match="demos must be a floating-point tensor"):
        cls.from_demos(torch.zeros(2, 20, 2, dtype=torch.int64), n_basis=5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ridge": -1.0}, "ridge must be non-negative"),
        ({"cov_reg": -1e-4}, "cov_reg must be non-negative"),
        ({"n_basis": 0}, "n_basis must be a positive integer"),
        ({"n_basis": 2.5}, "n_basis must be a positive integer"),
        ({"width": 0.0}, "width must be positive"),
        ({"width_factor": -1.0}, "width_factor must be positive"),
        ({"margin": -0.1}, "margin must be non-negative"),
    ],
)
def test_learning_hyperparameters(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls.from_demos(two_demos(), **{"n_basis": 5, **kwargs})


def test_promp_constructor_shapes(promp):
    basis, mean_w, cov_w = promp.basis, promp.mean_w, promp.cov_w
    with pytest.raises(TypeError, match=r"basis must have the hvmp\.Basis protocol"):
        ProMP("rbf", mean_w, cov_w)
    with pytest.raises(ValueError, match=r"mean_w must have shape \[\*B, n_dof, 10\]"):
        ProMP(basis, mean_w[:, :9], cov_w)
    with pytest.raises(ValueError, match=r"cov_w must have shape \[\*B, 20, 20\]"):
        ProMP(basis, mean_w, cov_w[:19, :19])
    with pytest.raises(ValueError, match=r"obs_cov must have shape \[n_dof, n_dof\]"):
        ProMP(basis, mean_w, cov_w, obs_cov=torch.eye(3, dtype=F64))
    with pytest.raises(TypeError, match=r"cov_w has dtype torch.float32"):
        ProMP(basis, mean_w, cov_w.float())


def test_vmp_constructor(vmp):
    with pytest.raises(TypeError, match="shape must be a ProMP"):
        VMP(vmp, vmp.knot_z, vmp.knot_y)
    with pytest.raises(ValueError, match="knot_z must have shape"):
        VMP(vmp.shape, vmp.knot_z[:1], vmp.knot_y[:1])
    with pytest.raises(ValueError, match="knot_y must have shape"):
        VMP(vmp.shape, vmp.knot_z, vmp.knot_y[:, :1])
    for confidence in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="confidence must lie in"):
            VMP(vmp.shape, vmp.knot_z, vmp.knot_y, confidence=confidence)


# -- via points ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("z_via", "y_via", "match"),
    [
        (torch.tensor(0.5), torch.zeros(1, 2), "z_via must have shape"),
        (torch.tensor([0.5]), torch.zeros(1, 3), r"y_via must have shape \[\*B, n_via, 2\]"),
        (torch.tensor([0.5]), torch.zeros(2), r"y_via must have shape \[\*B, n_via, 2\]"),
        (
            torch.tensor([[0.2, 0.5, 0.8]]),
            torch.zeros(1, 4, 2),
            r"z_via \(1, 3\) and y_via \(1, 4, 2\) disagree",
        ),
        (
            torch.tensor([[0.5], [0.6]]),
            torch.zeros(3, 1, 2),
            r"z_via \(2, 1\) and y_via \(3, 1, 2\) disagree",
        ),
        (torch.zeros(2, 0), torch.zeros(2, 0, 2), r"hold no via point \(n_via = 0\)"),
        (torch.zeros(2, 1), torch.zeros(2, 0, 2), r"hold no via point \(n_via = 0\)"),
    ],
)
def test_via_point_shapes(model, z_via, y_via, match):
    with pytest.raises(ValueError, match=match):
        model.condition(z_via.to(F64), y_via.to(F64))


@pytest.mark.parametrize("bad", [-0.1, 1.0 + 1e-9, 2.0, math.nan, math.inf])
def test_via_phases_outside_unit_interval(model, bad):
    z_via = torch.tensor([0.5, bad], dtype=F64)
    with pytest.raises(ValueError, match=r"z_via must lie in \[0, 1\]"):
        model.condition(z_via, torch.zeros(2, 2, dtype=F64))


def test_non_finite_via_positions_and_uncertainty(model):
    z_via = torch.tensor([0.5], dtype=F64)
    with pytest.raises(ValueError, match="y_via contains NaN or inf"):
        model.condition(z_via, torch.tensor([[0.0, math.nan]], dtype=F64))
    with pytest.raises(ValueError, match="cov_via contains NaN or inf"):
        model.condition(z_via, torch.zeros(1, 2, dtype=F64), torch.full((1, 2, 2), math.inf, dtype=F64))
    with pytest.raises(ValueError, match=r"cov_via must have shape \[\*B, n_via, 2, 2\]"):
        model.condition(z_via, torch.zeros(1, 2, dtype=F64), torch.eye(3, dtype=F64))


@pytest.mark.parametrize("name", ["z_via", "y_via", "cov_via"])
def test_via_dtype_mix(model, name):
    args = {"z_via": torch.tensor([0.5], dtype=F64), "y_via": torch.zeros(1, 2, dtype=F64), "cov_via": None}
    args[name] = 0.01 * torch.eye(2) if name == "cov_via" else args[name].float()
    with pytest.raises(
        TypeError, match=f"{name} has dtype torch.float32 but the primitive uses torch.float64"
    ):
        model.condition(**args)


@pytest.mark.parametrize("name", ["z_via", "y_via"])
def test_via_device_mix(model, name):
    args = {"z_via": torch.tensor([0.5], dtype=F64), "y_via": torch.zeros(1, 2, dtype=F64)}
    args[name] = args[name].to(META)
    with pytest.raises(TypeError, match=f"{name} is on meta but the primitive is on cpu"):
        model.condition(**args)


def test_integer_via_tensors(model):
    with pytest.raises(TypeError, match="z_via must be a floating-point tensor"):
        model.condition(torch.tensor([0]), torch.zeros(1, 2, dtype=F64))


def test_python_numbers_are_converted_to_the_primitive(model):
    # non-tensors carry no dtype to disagree with: they become the primitive's dtype and device
    cond = model.condition([0.5], [[0.1, 0.2]])
    assert cond.dtype == F64
    torch.testing.assert_close(cond.mean([0.5]), torch.tensor([[0.1, 0.2]], dtype=F64), atol=1e-8, rtol=0)


# -- decoding -----------------------------------------------------------------------------------------
def test_decoding_phases(model):
    decoders = [model.mean, model.cov] + ([model.elementary] if isinstance(model, VMP) else [])
    for decode in decoders:
        with pytest.raises(ValueError, match=r"z must lie in \[0, 1\]"):
            decode(torch.tensor([0.5, 1.5], dtype=F64))
        with pytest.raises(ValueError, match=r"z must have shape \[\*B, n_z\]"):
            decode(torch.tensor(0.5, dtype=F64))
        with pytest.raises(TypeError, match=r"z has dtype torch.float32"):
            decode(torch.tensor([0.5]))
        with pytest.raises(TypeError, match="z is on meta"):
            decode(torch.tensor([0.5], dtype=F64, device=META))


def test_sample_count(model):
    for n in (0, -1, 2.0):
        with pytest.raises(ValueError, match="n must be a positive integer"):
            model.sample(n, torch.tensor([0.5], dtype=F64))


def test_indexing_without_batch(model):
    with pytest.raises(IndexError, match="no batch dimensions"):
        model[0]


# -- phases -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
@pytest.mark.parametrize("name", ["relu", "sigmoid", "exp"])
def test_non_positive_alpha(name, bad):
    phase = make_phase(name)
    t = torch.tensor([0.2, 0.4], dtype=F64)
    for call in (
        lambda: phase.phase(t, 0.0, bad),
        lambda: phase.offset(t, t, bad),
        lambda: phase.rate(t, 0.0, bad),
        lambda: phase.time_at(t, 0.0, bad),
        lambda: phase.phase(t, 0.0, torch.tensor([1.0, bad], dtype=F64)),  # one bad element suffices
    ):
        with pytest.raises(ValueError, match="alpha must be positive and finite"):
            call()


def test_phase_dtype_and_device_mix():
    relu = make_phase("relu")
    # the message names the argument the others must match, not a primitive the phase knows nothing of
    with pytest.raises(TypeError, match=r"t0 has dtype torch.float64 but t uses torch.float32"):
        relu.phase(torch.tensor([0.5]), torch.tensor(0.0, dtype=F64))
    with pytest.raises(TypeError, match="alpha is on cpu but t is on meta"):
        relu.phase(torch.zeros(2, device=META), 0.0, torch.tensor(1.0))


def test_unknown_phase_lists_the_choices():
    with pytest.raises(
        ValueError, match=r"unknown phase 'cosine'; choose one of \['exp', 'linear', 'relu', 'sigmoid'\]"
    ):
        make_phase("cosine")


# -- similarity ---------------------------------------------------------------------------------------
def test_mahalanobis_arguments():
    y, mean, cov = torch.zeros(3, 2), torch.zeros(2), torch.eye(2)
    with pytest.raises(TypeError, match=r"y must be a torch.Tensor"):
        mahalanobis([0.0, 0.0], mean, cov)
    with pytest.raises(ValueError, match="cov must have at least 2 dimension"):
        mahalanobis(y, mean, torch.ones(2))
    with pytest.raises(ValueError, match="shapes do not match"):
        mahalanobis(y, torch.zeros(3), cov)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("eigenvalues", [(-1.0, -1.0), (1.0, -0.5)])
def test_mahalanobis_rejects_indefinite_covariance(dtype, eigenvalues):
    # docstring: semi-definite covariances get a *small* diagonal jitter; a clearly negative eigenvalue
    # is a wrong input that must not be papered over with a jitter as large as the matrix itself
    cov = torch.diag(torch.tensor(eigenvalues, dtype=dtype))
    with pytest.raises(ValueError, match="cov is not positive semi-definite"):
        mahalanobis(torch.ones(3, 2, dtype=dtype), torch.zeros(2, dtype=dtype), cov)


@pytest.mark.parametrize(
    ("confidence", "dof", "match"), [(1.0, 2, "confidence"), (0.0, 2, "confidence"), (0.9, 0, "dof")]
)
def test_chi2_quantile_arguments(confidence, dof, match):
    with pytest.raises(ValueError, match=match):
        chi2_quantile(confidence, dof)


def test_basis_arguments():
    with pytest.raises(ValueError, match="n_basis must be a positive integer"):
        NormalizedRBF(True)
    with pytest.raises(ValueError, match="width must be positive"):
        NormalizedRBF(5, width=math.inf)


# -- the validation switch ------------------------------------------------------------------------
def test_validation_off_skips_value_checks_only(model):
    z_via, y_via = torch.tensor([1.5], dtype=F64), torch.zeros(1, 2, dtype=F64)
    with validation(False):
        nan_via = torch.tensor([[math.nan, 0.0]], dtype=F64)
        model.condition(torch.tensor([0.5], dtype=F64), nan_via)  # NaN is not scanned
        make_phase("relu").phase(torch.tensor([0.5]), 0.0, 0.0)  # alpha is not scanned either
        # shapes, dtypes and devices are still checked: they cost no device sync
        with pytest.raises(ValueError, match="y_via must have shape"):
            model.condition(z_via, y_via[:, :1])
        with pytest.raises(TypeError, match="z_via has dtype"):
            model.condition(z_via.float(), y_via)
    with pytest.raises(ValueError, match="z_via must lie in"):  # and back on after the block
        model.condition(z_via, y_via)
    assert hvmp.validation is validation


@pytest.mark.parametrize("batch", [1, 100])
def test_validation_off_reads_no_tensor_values(model, batch):
    """In a GPU hot loop, reading a value (bool(), float(), .item()) waits for the device. Meta tensors carry
    no values, so with checks off the conditioning step must run on them end to end."""
    meta = model.to(device=META)
    z_via, y_via = (
        torch.empty(batch, 2, dtype=F64, device=META),
        torch.empty(batch, 2, 2, dtype=F64, device=META),
    )
    z = torch.empty(50, dtype=F64, device=META)
    with validation(False):
        cond = meta.condition(z_via, y_via)
        assert cond.mean(z).shape == (batch, 50, 2)
        phase = make_phase("sigmoid")
        assert phase.phase(z, phase.offset(z, z, z), z).device == META
