"""Numerical cross-check against the ``movement-primitives`` package (a test-only dependency).

Their ProMP uses K normalized Gaussians with centers ``linspace(0, 1, K)`` and variance
``h = -1 / (8 K^2 ln 0.7)``, and lays weights out dof-major like ours, so with the same basis both must produce
the same regression weights, marginals and conditioned distributions.
"""

import math

import numpy as np
import pytest
import torch
from movement_primitives.promp import ProMP as PeerProMP

from hvmp import NormalizedRBF, ProMP

F64 = torch.float64
K = 8
PEER_WIDTH = -1.0 / (8.0 * K**2 * math.log(0.7))
N_Z = 60
T = np.linspace(0.0, 1.0, N_Z)  # their times; they normalize by T.max() (in place), so pass copies


@pytest.fixture(scope="module")
def pair(demos):
    """Our ProMP learned with the peer's basis, and the peer's ProMP holding the same weight distribution
    (their weight vector is [dof 0 weights, dof 1 weights]: our mean_w [D, K] flattened row-major)."""
    ours = ProMP.from_demos(demos, n_basis=K, width=PEER_WIDTH)
    peer = PeerProMP(n_dims=2, n_weights_per_dim=K)
    peer.from_weight_distribution(ours.mean_w.reshape(-1).numpy().copy(), ours.cov_w.numpy().copy())
    return ours, peer


def per_phase_blocks(cov_traj):
    """Their trajectory covariance [D*T, D*T] (dof-major) -> our per-phase blocks [T, D, D]."""
    c = cov_traj.reshape(2, N_Z, 2, N_Z)
    return torch.from_numpy(np.stack([c[:, i, :, i] for i in range(N_Z)]))


def test_same_basis():
    ours = NormalizedRBF(K, width=PEER_WIDTH)
    peer = PeerProMP(n_dims=2, n_weights_per_dim=K)
    theirs = peer._rbfs_1d_sequence(T.copy()).T  # [T, K]
    # the same closed form evaluated twice in float64
    torch.testing.assert_close(ours(torch.from_numpy(T)), torch.from_numpy(theirs), atol=1e-14, rtol=0)


def test_same_regression_weights(demos, pair):
    ours, peer = pair
    grid = demos.phases.numpy()
    # their per-demo ridge regression (eq. 2.6) with our default lambda
    theirs = np.stack([peer.weights(grid.copy(), y.numpy(), lmbda=1e-6) for y in demos.positions])
    # two solvers (pinv vs solve) of one well-conditioned 8x8 system per DoF
    torch.testing.assert_close(ours.mean_w.reshape(-1), torch.from_numpy(theirs.mean(0)), atol=1e-10, rtol=0)
    cov = torch.from_numpy(np.cov(theirs.T)) + 1e-4 * torch.eye(2 * K, dtype=F64)  # + our cov_reg
    torch.testing.assert_close(ours.cov_w, cov, atol=1e-10, rtol=0)


def test_same_prior_marginals(pair):
    ours, peer = pair
    z = torch.from_numpy(T)
    torch.testing.assert_close(
        ours.mean(z), torch.from_numpy(peer.mean_trajectory(T.copy())), atol=1e-13, rtol=0
    )
    blocks = per_phase_blocks(peer.cov_trajectory(T.copy()))
    torch.testing.assert_close(ours.cov(z, observation_noise=False), blocks, atol=1e-13, rtol=0)


@pytest.mark.parametrize(("z_via", "offset_std"), [(0.0, 1.0), (0.37, 2.0), (0.8, 10.0), (1.0, 0.5)])
def test_single_via_point_conditioning_matches(pair, z_via, offset_std):
    ours, peer = pair
    zv = torch.tensor([z_via], dtype=F64)
    std = ours.cov(zv).diagonal(dim1=-2, dim2=-1).sqrt()
    y_via = ours.mean(zv) + offset_std * std * torch.tensor([1.0, -0.6], dtype=F64)  # [1, 2]
    y_cov = 1e-8 * np.eye(2)  # nearly exact, as an environment's via point

    theirs = peer.condition_position(y_via[0].numpy(), y_cov=y_cov, t=z_via)
    cond = ours.condition(zv, y_via, cov_via=torch.from_numpy(y_cov))
    # same equations (2.16-2.18) in float64; our relative solve jitter (1e-10 of the prior variance, ~1e-12)
    # is negligible next to y_cov = 1e-8, and rounding (1e-16) grows by at most cond(S + y_cov) ~ 1e7
    torch.testing.assert_close(
        cond.mean_w.reshape(-1), torch.from_numpy(theirs.weight_mean), atol=1e-9, rtol=0
    )
    torch.testing.assert_close(cond.cov_w, torch.from_numpy(theirs.weight_cov), atol=1e-9, rtol=0)
    z = torch.from_numpy(T)
    mean_traj = torch.from_numpy(theirs.mean_trajectory(T.copy()))
    torch.testing.assert_close(cond.mean(z), mean_traj, atol=1e-9, rtol=0)
    blocks = per_phase_blocks(theirs.cov_trajectory(T.copy()))
    torch.testing.assert_close(cond.cov(z, observation_noise=False), blocks, atol=1e-9, rtol=0)


def test_two_via_points_match_two_sequential_peer_conditionings(pair):
    # the peer conditions on one position at a time; by Bayes' rule two steps equal our joint conditioning
    ours, peer = pair
    zv = torch.tensor([0.25, 0.7], dtype=F64)
    y_via = ours.mean(zv) + torch.tensor([[0.15, -0.1], [-0.2, 0.1]], dtype=F64)
    y_cov = 1e-6 * np.eye(2)
    theirs = peer.condition_position(y_via[0].numpy(), y_cov=y_cov, t=0.25)
    theirs = theirs.condition_position(y_via[1].numpy(), y_cov=y_cov, t=0.7)
    cond = ours.condition(zv, y_via, cov_via=torch.from_numpy(y_cov))
    z = torch.from_numpy(T)
    # float64, different orders of the same algebra; y_cov = 1e-6 bounds rounding's growth to ~1e5
    torch.testing.assert_close(
        cond.mean(z), torch.from_numpy(theirs.mean_trajectory(T.copy())), atol=1e-10, rtol=0
    )
    blocks = per_phase_blocks(theirs.cov_trajectory(T.copy()))
    torch.testing.assert_close(cond.cov(z, observation_noise=False), blocks, atol=1e-10, rtol=0)
