"""Plain batched torch implementations of the three lower layers' conditioned means: the reference of issue 12's goal.

What a user would write from the equations without hvmp: the observation matrix ``H`` built explicitly
(``[B, V*D, D*K]``), the via-point system ``S = H Sigma_w H^T + jitter I`` solved with ``torch.linalg.solve``
in the working dtype, the conditioned weights decoded on the phase grid; VMP's inside test and elementary
trajectory with ``torch.searchsorted``; ProDMP's basis by linear interpolation of its integrated table. Each
function takes a fitted hvmp primitive only to read its learned parameters, and returns the same mean as
``model.condition(z_via, y_via).mean(z)`` (``check_against_hvmp`` asserts it before anything is timed).
"""

from __future__ import annotations

import torch

import hvmp


def rbf(basis: hvmp.NormalizedRBF, z: torch.Tensor) -> torch.Tensor:
    """Normalized Gaussian basis, [*S] -> [*S, K]."""
    centers = torch.linspace(-basis.margin, 1.0 + basis.margin, basis.n_basis, dtype=z.dtype, device=z.device)
    b = torch.exp(-((z.unsqueeze(-1) - centers) ** 2) / (2.0 * basis.width))
    return b / b.sum(-1, keepdim=True)


def prodmp_basis(basis: hvmp.ProDMPBasis, z: torch.Tensor) -> torch.Tensor:
    """``[Phi_1..Phi_K, G]`` by linear interpolation of the integrated ``a``, ``b`` table, [*S] -> [*S, K + 1]."""
    table = basis._table64.to(dtype=z.dtype, device=z.device)  # [n_grid, 2K]: a then b, scaled
    k = basis.n_forcing
    u = z.clamp(0.0, 1.0) * (basis.n_grid - 1)
    i0 = u.floor().clamp_max(basis.n_grid - 2).long()
    frac = (u - i0).unsqueeze(-1)
    v = table[i0] + frac * (table[i0 + 1] - table[i0])
    phi = z.unsqueeze(-1) * v[..., :k] - v[..., k:]
    goal = 1.0 - (1.0 + basis.k * z) * torch.exp(-basis.k * z)
    return torch.cat([phi, goal.unsqueeze(-1)], -1)


def condition_weights(mean_w, cov_w, phi_via, target):
    """Gaussian conditioning of ``w ~ N(mean_w, cov_w)`` on ``H w = target`` (eqs. 2.15-2.18, mean only).

    mean_w [D, K], cov_w [D*K, D*K], phi_via [B, V, K], target [B, V, D] -> conditioned mean_w [B, D, K]
    """
    d, k = mean_w.shape
    b, v, _ = phi_via.shape
    eye = torch.eye(d, dtype=phi_via.dtype, device=phi_via.device)
    h = torch.einsum("bvk,de->bvdek", phi_via, eye).reshape(b, v * d, d * k)  # [B, V*D, D*K]
    cross = cov_w @ h.transpose(-1, -2)  # [B, D*K, V*D]
    s = h @ cross
    s = s + 1e-6 * s.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] * torch.eye(
        v * d, dtype=s.dtype, device=s.device
    )
    residual = target.reshape(b, v * d) - h @ mean_w.reshape(d * k)
    gain = torch.linalg.solve(s, residual.unsqueeze(-1))  # [B, V*D, 1]
    return mean_w + (cross @ gain).reshape(b, d, k)


def decode(phi, weights):
    """phi [n_z, K] or [B, n_z, K], weights [B, D, K] -> [B, n_z, D]."""
    return torch.einsum("...zk,bdk->bzd", phi, weights) if phi.dim() == 2 else phi @ weights.transpose(-1, -2)


def promp_mean(model: hvmp.ProMP, z_via, y_via, z):
    weights = condition_weights(model.mean_w, model.prior_cov_w, rbf(model.basis, z_via), y_via)
    return decode(rbf(model.basis, z), weights)


def vmp_mean(model: hvmp.VMP, z_via, y_via, z):
    shape, (start, goal) = model.shape, model.knot_y
    d, k = shape.mean_w.shape
    b, v = z_via.shape
    phi_via = rbf(shape.basis, z_via)  # [B, V, K]
    f_via = phi_via @ shape.mean_w.T  # [B, V, D]
    h_via = start + z_via.unsqueeze(-1) * (goal - start)
    # the nominal marginal at each via point: the diagonal D x D blocks of H Sigma_w H^T, plus the noise
    cov_w = shape.prior_cov_w.reshape(d, k, d, k)
    marginal = torch.einsum("bvk,dkel,bvl->bvde", phi_via, cov_w, phi_via) + shape.obs_cov
    diff = y_via - h_via - f_via
    d2 = (diff.unsqueeze(-2) @ torch.linalg.solve(marginal, diff.unsqueeze(-1))).reshape(b, v)
    inside = (d2 <= model.threshold).all(-1)  # [B]
    # inside: condition f on y - h; outside: f keeps its mean and h bends through y - f
    conditioned = condition_weights(shape.mean_w, shape.prior_cov_w, phi_via, y_via - h_via)
    weights = torch.where(inside[:, None, None], conditioned, shape.mean_w)
    knot_z = torch.cat([z_via.new_zeros(b, 1), z_via, z_via.new_ones(b, 1)], -1)  # [B, V + 2]
    knot_y = torch.cat([start.expand(b, 1, d), y_via - f_via, goal.expand(b, 1, d)], -2)
    knot_z, order = knot_z.sort(-1)
    knot_y = knot_y.gather(-2, order.unsqueeze(-1).expand(-1, -1, d))
    grid = z.expand(b, -1).contiguous()  # [B, n_z]
    right = torch.searchsorted(knot_z, grid).clamp(1, v + 1)
    z0, z1 = knot_z.gather(-1, right - 1), knot_z.gather(-1, right)
    y0 = knot_y.gather(-2, (right - 1).unsqueeze(-1).expand(-1, -1, d))
    y1 = knot_y.gather(-2, right.unsqueeze(-1).expand(-1, -1, d))
    bent = y0 + ((grid - z0) / (z1 - z0).clamp_min(1e-12)).unsqueeze(-1) * (y1 - y0)
    line = start + grid.unsqueeze(-1) * (goal - start)
    h = torch.where(inside[:, None, None], line, bent)
    return h + decode(rbf(shape.basis, z), weights)


def prodmp_mean(model: hvmp.ProDMP, z_via, y_via, z):
    basis, shape = model.basis, model.shape

    def offset(phases):  # the initial-state term y0 (y1 + k y2) + dy0 y2, [*S, D]
        decay = torch.exp(-basis.k * phases).unsqueeze(-1)
        return (1.0 + basis.k * phases).unsqueeze(-1) * decay * model.y0 + phases.unsqueeze(
            -1
        ) * decay * model.dy0

    target = y_via - offset(z_via)
    weights = condition_weights(shape.mean_w, shape.prior_cov_w, prodmp_basis(basis, z_via), target)
    return offset(z).expand(z_via.shape[0], -1, -1) + decode(prodmp_basis(basis, z), weights)


MEANS = {"ProMP": promp_mean, "VMP": vmp_mean, "ProDMP": prodmp_mean}


def check_against_hvmp(models: dict, z: torch.Tensor, batch: int = 64, atol: float = 1e-3) -> None:
    """Each plain mean equals hvmp's to ``atol`` on well-posed via points (phases in [0.1, 0.9], every other
    one far outside the demonstrations: both of VMP's branches), else AssertionError. Via points near z = 0
    are left out here (not from the timings): ProDMP's basis vanishes there, the system is ill-conditioned
    and the two solves (hvmp's in float64) part ways far from the via points."""
    g = torch.Generator().manual_seed(1)
    z0 = 0.1 + 0.3 * torch.rand(batch, generator=g)
    z_via = torch.stack([z0, z0 + 0.1 + 0.4 * torch.rand(batch, generator=g)], -1)
    offset = torch.where(torch.arange(batch) % 2 == 0, 1e-3, 0.5)[:, None, None]
    with torch.no_grad(), hvmp.validation(False):
        for name, model in models.items():
            y_via = model.mean(z_via) + offset
            ours = model.condition(z_via, y_via).mean(z)
            plain = MEANS[name](model, z_via, y_via, z)
            err = (ours - plain).abs().max().item()
            assert err < atol, f"plain {name} differs from hvmp's by {err:.2e} (> {atol})"
