"""Velocities and accelerations in time (eqs. 2.5, 2.12): means against finite differences of the mean
trajectory (also through a phase that moves non-uniformly in time), covariances against movement_primitives'
velocity covariance, and VMP's elementary trajectory contributing its one-sided slope."""

import math

import numpy as np
import pytest
import torch
from movement_primitives.promp import ProMP as PeerProMP

from hvmp import NormalizedRBF, ProMP

F64 = torch.float64
Z = torch.linspace(0.02, 0.98, 25, dtype=F64)
EPS = 1e-5


def test_basis_derivatives_match_finite_differences():
    basis = NormalizedRBF(10, width=0.01)
    first = (basis(Z + EPS) - basis(Z - EPS)) / (2 * EPS)
    second = (basis(Z + EPS) - 2 * basis(Z) + basis(Z - EPS)) / EPS**2
    torch.testing.assert_close(basis.derivatives(Z, 1), first, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(
        basis.derivatives(Z, 2), second, atol=1e-3, rtol=1e-4
    )  # O(EPS^2 / EPS^2 noise)
    torch.testing.assert_close(basis.derivatives(Z, 1).sum(-1), torch.zeros_like(Z), atol=1e-9, rtol=0)


def test_promp_velocity_and_acceleration_means_match_finite_differences(promp):
    velocity, _ = promp.time_derivative(Z, 1)
    fd = (promp.mean(Z + EPS) - promp.mean(Z - EPS)) / (2 * EPS)
    torch.testing.assert_close(velocity, fd, atol=1e-6, rtol=1e-6)
    acceleration, _ = promp.time_derivative(Z, 2)
    fd2 = (promp.mean(Z + EPS) - 2 * promp.mean(Z) + promp.mean(Z - EPS)) / EPS**2
    torch.testing.assert_close(acceleration, fd2, atol=1e-2, rtol=1e-4)


def test_a_phase_moving_non_uniformly_in_time_enters_through_the_chain_rule(promp):
    """z(t) = 0.1 + 0.8 t^2: dz/dt = 1.6 t, d2z/dt2 = 1.6; derivatives of y(z(t)) by finite differences in t."""
    t = torch.linspace(0.1, 0.95, 15, dtype=F64)

    def y(time):
        return promp.mean(0.1 + 0.8 * time.square())

    rate, rate_derivative = 1.6 * t, torch.full_like(t, 1.6)
    z = 0.1 + 0.8 * t.square()
    velocity, cov_v = promp.time_derivative(z, 1, rate=rate)
    torch.testing.assert_close(velocity, (y(t + EPS) - y(t - EPS)) / (2 * EPS), atol=1e-6, rtol=1e-6)
    acceleration, _ = promp.time_derivative(z, 2, rate=rate, rate_derivative=rate_derivative)
    fd2 = (y(t + EPS) - 2 * y(t) + y(t - EPS)) / EPS**2
    torch.testing.assert_close(acceleration, fd2, atol=1e-2, rtol=1e-4)
    # the velocity covariance scales with the square of the rate
    _, cov_1 = promp.time_derivative(z, 1)
    torch.testing.assert_close(cov_v, rate.square()[:, None, None] * cov_1, atol=1e-10, rtol=1e-10)


def test_velocity_covariance_matches_movement_primitives(demos):
    k = 8
    width = -1.0 / (8.0 * k**2 * math.log(0.7))
    ours = ProMP.from_demos(demos, n_basis=k, width=width)
    peer = PeerProMP(n_dims=2, n_weights_per_dim=k)
    peer.from_weight_distribution(ours.mean_w.reshape(-1).numpy().copy(), ours.cov_w.numpy().copy())
    t = np.linspace(0.0, 1.0, 40)
    mean, cov = ours.time_derivative(torch.from_numpy(t), 1)
    torch.testing.assert_close(mean, torch.from_numpy(peer.mean_velocities(t.copy())), atol=1e-9, rtol=1e-9)
    theirs = peer.cov_velocities(t.copy()).reshape(2, 40, 2, 40)
    blocks = torch.from_numpy(np.stack([theirs[:, i, :, i] for i in range(40)]))
    torch.testing.assert_close(cov, blocks, atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("offset", [0.05, 3.0], ids=["inside", "outside"])
def test_vmp_velocity_is_the_derivative_of_its_mean_with_the_left_slope_at_knots(vmp, offset):
    z_via = torch.tensor([0.4], dtype=F64)
    cond = vmp.condition(z_via, vmp.mean(z_via) + offset)
    grid = torch.tensor([0.1, 0.25, 0.4, 0.7, 0.9], dtype=F64)  # 0.4 is the via knot
    velocity, cov = cond.time_derivative(grid, 1, rate=2.0)
    left = (cond.mean(grid) - cond.mean(grid - EPS)) / EPS
    torch.testing.assert_close(velocity, 2.0 * left, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(cov, cond.shape.time_derivative(grid, 1, rate=2.0)[1], atol=0, rtol=0)
    acceleration, _ = cond.time_derivative(grid, 2, rate=1.0, rate_derivative=0.5)
    shape_acc, _ = cond.shape.time_derivative(grid, 2, rate=1.0, rate_derivative=0.5)
    h_slope = (cond.elementary(grid) - cond.elementary(grid - EPS)) / EPS
    torch.testing.assert_close(acceleration, shape_acc + 0.5 * h_slope, atol=1e-4, rtol=1e-4)


def test_bad_orders_are_refused(promp):
    with pytest.raises(ValueError, match=r"order must be 1 \(velocity\) or 2 \(acceleration\), got 3"):
        promp.time_derivative(Z, 3)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        promp.basis.derivatives(Z, 0)
