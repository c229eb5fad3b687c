"""Phase functions (thesis section 3.2, eqs. 3.10-3.18), phase 0 = start, 1 = goal."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import hvmp
from hvmp.phase import PHASES, ExponentialPhase, LinearPhase, ReLUPhase, SigmoidPhase, make_phase

F64 = torch.float64
NAMES = sorted(PHASES)  # exp, linear, relu, sigmoid


def t64(*values):
    return torch.tensor(values, dtype=F64)


def closed_form(name, t, t0, alpha):
    """The thesis's formulas written out independently of hvmp (eqs. 3.13, 3.15, 3.17; linear: z = t)."""
    x = (alpha * (t - t0)).clamp_min(0.0)
    if name == "linear":
        return (t - t0).clamp(0.0, 1.0)
    if name == "relu":
        return torch.minimum(x, torch.ones_like(x))
    if name == "sigmoid":
        return (1 - torch.exp(-x)) / (1 + torch.exp(-x))
    return 1 - torch.exp(-x)


@pytest.mark.parametrize("name", NAMES)
def test_phase_matches_thesis_formula(name):
    t = torch.linspace(-0.5, 3.0, 36, dtype=F64)
    t0, alpha = 0.2, 2.5
    z = make_phase(name).phase(t, t0, alpha)
    # exact formulas in float64: only rounding differs (tanh vs the exp ratio)
    expected = closed_form(name, t, torch.tensor(t0, dtype=F64), alpha)
    torch.testing.assert_close(z, expected, atol=1e-14, rtol=0)
    assert z.min() >= 0 and z.max() <= 1
    assert bool((z.diff() >= 0).all()), "phase must not decrease in time"


@pytest.mark.parametrize(
    ("cls", "alpha_standard"),
    [(LinearPhase, 1.0), (ReLUPhase, 1.0), (SigmoidPhase, math.log(199)), (ExponentialPhase, math.log(100))],
)
def test_standard_speed_finishes_at_t1(cls, alpha_standard):
    phase = cls()
    assert phase.alpha_standard == pytest.approx(alpha_standard, rel=1e-15)
    # section 3.2: alpha_s is chosen so that psi(t=1) = 0.99 (ReLU and linear reach 1 exactly)
    expected = 1.0 if cls in (LinearPhase, ReLUPhase) else 0.99
    z1 = phase.phase(t64(1.0), 0.0, phase.alpha_standard)
    assert float(z1) == pytest.approx(expected, abs=1e-12)
    # alpha=None means the standard speed
    assert float(phase.phase(t64(0.3))) == pytest.approx(float(phase.phase(t64(0.3), 0.0, alpha_standard)))


@pytest.mark.parametrize("name", ["relu", "sigmoid", "exp"])
def test_offset_matches_thesis_formula(name):
    z = torch.linspace(0.0, 0.95, 20, dtype=F64)
    t, alpha = torch.tensor(1.3, dtype=F64), torch.tensor(3.0, dtype=F64)
    expected = {
        "relu": t - z / alpha,  # eq. 3.14
        "sigmoid": t + torch.log(2 / (z + 1) - 1) / alpha,  # eq. 3.16
        "exp": t + torch.log(1 - z) / alpha,  # eq. 3.18
    }[name]
    # closed forms of the same inverse: agreement to a few ulps of t
    torch.testing.assert_close(make_phase(name).offset(z, t, alpha), expected, atol=1e-13, rtol=0)


@settings(max_examples=50, deadline=None)
@given(
    name=st.sampled_from(NAMES),
    t=st.floats(0.0, 3.0),
    t0=st.floats(-1.0, 1.0),
    alpha_old=st.floats(0.05, 30.0),
    alpha_new=st.floats(0.05, 30.0),
)
def test_switching_alpha_with_offset_keeps_phase_continuous(name, t, t0, alpha_old, alpha_new):
    phase = make_phase(name)
    t, t0 = torch.tensor(t, dtype=F64), torch.tensor(t0, dtype=F64)
    z = phase.phase(t, t0, alpha_old)
    new_t0 = phase.offset(z, t, alpha_new)
    z_after = phase.phase(t, new_t0, alpha_new)
    # exact up to rounding, except that offset() clips z at 1 - 1e-6 for the asymptotic phases (documented:
    # their inverse is infinite at 1), so a phase already within 1e-6 of the goal may move back that far
    clip = max(0.0, float(z) - (1.0 - 1e-6))
    assert abs(float(z_after) - float(z)) <= clip + 1e-12


@pytest.mark.parametrize("name", NAMES)
def test_switching_alpha_mid_motion_float32(name):
    phase = make_phase(name)
    t = torch.linspace(0.0, 1.2, 13)
    z = phase.phase(t, 0.0, 2.0)
    z_after = phase.phase(t, phase.offset(z, t, 0.7), 0.7)
    assert z_after.dtype == torch.float32
    # float32 clips at 1 - 1e-4; below that the round trip is exact to ~10 ulps of phase
    clip = (z - (1 - 1e-4)).clamp_min(0)
    assert bool(((z_after - z).abs() <= clip + 2e-6).all())


@pytest.mark.parametrize("name", NAMES)
def test_time_at_inverts_phase(name):
    phase = make_phase(name)
    z = torch.linspace(0.0, 0.98, 30, dtype=F64)
    t = phase.time_at(z, t0=0.4, alpha=1.7)
    # float64 round trip through psi and its inverse
    torch.testing.assert_close(phase.phase(t, 0.4, 1.7), z, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_rate_is_the_time_derivative(name):
    phase = make_phase(name)
    # away from the kinks at t = t0 and, for ReLU/linear, at z = 1 (t = t0 + 1/alpha)
    t = t64(0.15, 0.3, 0.45, 0.6, 0.9, 1.8).requires_grad_()
    t0, alpha = 0.1, 1.5
    (dz_dt,) = torch.autograd.grad(phase.phase(t, t0, alpha).sum(), t)
    torch.testing.assert_close(phase.rate(t.detach(), t0, alpha), dz_dt, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_phase_is_zero_and_still_before_t0(name):
    phase = make_phase(name)
    t = t64(-2.0, 0.0, 0.49)
    assert bool((phase.phase(t, 0.5, 2.0) == 0).all())
    assert bool((phase.rate(t, 0.5, 2.0) == 0).all())


@pytest.mark.parametrize("name", ["relu", "linear"])
def test_relu_saturates_at_goal(name):
    phase = make_phase(name)
    t = t64(1.5, 4.0)
    assert bool((phase.phase(t, 0.0, 1.0) == 1).all())
    assert bool((phase.rate(t, 0.0, 1.0) == 0).all())


def test_linear_phase_is_time_and_ignores_alpha():
    linear = LinearPhase()
    assert not linear.uses_alpha and all(make_phase(n).uses_alpha for n in ("relu", "sigmoid", "exp"))
    t = torch.linspace(0.0, 1.0, 11, dtype=F64)
    assert torch.equal(linear.phase(t), t)
    assert torch.equal(linear.phase(t, 0.0, 7.0), t)
    assert torch.equal(linear.rate(t[:-1], 0.0, 7.0), torch.ones(10, dtype=F64))


@pytest.mark.parametrize("name", ["relu", "sigmoid", "exp"])
def test_gradcheck_phase_wrt_t_t0_alpha(name):
    phase = make_phase(name)
    # alpha (t - t0) in (0.05, 0.9): inside the smooth part of every phase, ReLU's kink at z = 1 excluded
    t = t64(0.2, 0.5, 0.8).requires_grad_()
    t0 = t64(0.1, 0.05, 0.0).requires_grad_()
    alpha = t64(0.9, 1.2, 1.1).requires_grad_()
    assert torch.autograd.gradcheck(phase.phase, (t, t0, alpha))
    z = phase.phase(t, t0, alpha).detach().requires_grad_()
    assert torch.autograd.gradcheck(phase.offset, (z, t, alpha))


def test_gradcheck_linear_phase_wrt_t():
    t = t64(0.2, 0.5, 0.8).requires_grad_()
    t0 = t64(0.1, 0.05, 0.0).requires_grad_()
    assert torch.autograd.gradcheck(lambda t, t0: LinearPhase().phase(t, t0), (t, t0))


@pytest.mark.parametrize("name", NAMES)
def test_arguments_broadcast(name):
    phase = make_phase(name)
    # t fixes the batch shape [5, 3]; t0 [5, 1] and alpha [3] broadcast to it (the docstring's contract)
    t = torch.linspace(0.0, 1.0, 15, dtype=F64).reshape(5, 3)
    t0 = torch.linspace(-0.2, 0.2, 5, dtype=F64)[:, None]
    alpha = t64(1.0, 2.0, 4.0)
    z = phase.phase(t, t0, alpha)
    assert z.shape == (5, 3)
    for i in range(5):
        for j in range(3):
            assert float(z[i, j]) == float(phase.phase(t[i, j], float(t0[i, 0]), float(alpha[j])))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", NAMES)
def test_dtype_is_preserved(name, dtype):
    phase = make_phase(name)
    t = torch.linspace(0.0, 1.0, 4, dtype=dtype)
    for out in (phase.phase(t, 0.0, 2.0), phase.offset(t, t, 2.0), phase.rate(t, 0.0, 2.0), phase.time_at(t)):
        assert out.dtype == dtype


def test_make_phase_names_and_aliases():
    assert isinstance(make_phase("exponential"), ExponentialPhase)
    assert isinstance(make_phase("Sigmoid"), SigmoidPhase)
    relu = ReLUPhase()
    assert make_phase(relu) is relu
    assert {make_phase(n).name for n in NAMES} == set(NAMES)
    assert hvmp.make_phase is make_phase
