"""Similarity of trajectories and via points to a learned distribution (thesis section 2.2).

The thesis measures similarity with the Mahalanobis distance (eq. 2.33) and calls a via point *inside* the
demonstrations when its squared distance is below the chi-square quantile of the chosen confidence (0.95).
"""

from __future__ import annotations

import torch

from hvmp import _linalg, _validation

__all__ = ["chi2_quantile", "mahalanobis"]


def mahalanobis(
    y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor, squared: bool = False
) -> torch.Tensor:
    """Mahalanobis distance of points from Gaussians, batched (eq. 2.33).

    Parameters
    ----------
    y : tensor, shape (*B, D)
        Points.
    mean : tensor, shape (*B, D)
        Means (broadcast against ``y``).
    cov : tensor, shape (*B, D, D)
        Symmetric positive-definite covariances (broadcast against ``y``). Semi-definite ones get a small
        diagonal jitter.
    squared : bool
        Return ``d^2`` instead of ``d``; the squared form is the one compared with chi-square quantiles.

    Returns
    -------
    d : tensor, shape (*B,)
    """
    for name, value, rank in (("y", y, 1), ("mean", mean, 1), ("cov", cov, 2)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if value.dim() < rank:
            raise ValueError(f"{name} must have at least {rank} dimension(s), got shape {tuple(value.shape)}")
    if not (y.dtype == mean.dtype == cov.dtype) or not (y.device == mean.device == cov.device):
        # as the primitives do: a silent promotion would hide a float64 point against float32 marginals
        raise TypeError(
            f"y, mean and cov must share a dtype and device, got {y.dtype} / {mean.dtype} / {cov.dtype} on "
            f"{y.device} / {mean.device} / {cov.device}"
        )
    d = y.shape[-1]
    if mean.shape[-1] != d or cov.shape[-2:] != (d, d):
        raise ValueError(
            f"shapes do not match: y {tuple(y.shape)}, mean {tuple(mean.shape)}, cov {tuple(cov.shape)}; "
            f"expected (*B, {d}), (*B, {d}), (*B, {d}, {d})"
        )
    diff = y - mean
    batch = _validation.broadcast_shapes(diff.shape[:-1], cov.shape[:-2])
    # The arithmetic never depends on hvmp.validation (a check must only check): the few-DoF path is always
    # the unrolled factorization (in closed form for one or two DoFs, as the planar tasks have); validation
    # adds a checked LAPACK factorization that raises for an indefinite covariance instead of returning a number.
    if d <= _linalg.UNROLL_MAX_N and _validation.enabled():
        _linalg.jittered_cholesky(cov)  # raises when cov is not positive semi-definite
    if d <= 2:
        d2 = _linalg.squared_norm_after_solve_small(cov, diff)
    elif d > _linalg.UNROLL_MAX_N:
        chol = _linalg.jittered_cholesky(cov)
        sol = torch.linalg.solve_triangular(
            chol.expand(*batch, d, d), diff.unsqueeze(-1).expand(*batch, d, 1), upper=False
        )
        d2 = sol.squeeze(-1).square().sum(-1)
    else:
        if _linalg.lapack_pays(cov, batch.numel(), y, mean):
            chol, info = torch.linalg.cholesky_ex(cov)
            if not info.any():  # else semi-definite: the unrolled factor's clamped pivots below
                sol = torch.linalg.solve_triangular(
                    _validation.expand_to(chol, (*batch, d, d)),
                    _validation.expand_to(diff.unsqueeze(-1), (*batch, d, 1)),
                    upper=False,
                )
                d2 = sol.square().sum((-2, -1))
                return d2 if squared else _root(d2)
        cov_bl = cov.expand(*batch, d, d).movedim((-2, -1), (0, 1))
        chol = _linalg.cholesky_bl(cov_bl)
        d2 = _linalg.squared_norm_after_solve_bl(chol, diff.expand(*batch, d).movedim(-1, 0))
    return d2 if squared else _root(d2)


def _root(d2: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(d2, 0))`` with the zero subgradient at ``d2 = 0`` (as ``torch.linalg.vector_norm`` has): the
    plain root backpropagates sqrt'(0) = inf times 0, a NaN gradient for a point on its mean, and through a
    covariance shared by a batch, for every point."""
    if not (torch.is_grad_enabled() and d2.requires_grad):
        return d2.clamp_min(0).sqrt()
    positive = ~(d2 <= 0)  # NaN included: a NaN distance stays NaN, as without autograd
    return torch.where(positive, torch.where(positive, d2, 1.0).sqrt(), 0.0)


@torch.compiler.assume_constant_result  # a Python float of Python arguments: a constant to torch.compile
def chi2_quantile(confidence: float, dof: int) -> float:
    """The ``confidence`` quantile of the chi-square distribution with ``dof`` degrees of freedom.

    Used as the threshold on squared Mahalanobis distances: with ``dof = 2`` and ``confidence = 0.95`` this is
    5.991, the 95 % confidence ellipse of the thesis's figures. Solved by bisection on the regularized lower
    incomplete gamma function, so hvmp needs no SciPy.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    if not isinstance(dof, int) or dof < 1:
        raise ValueError(f"dof must be a positive integer, got {dof!r}")
    # a dict, not functools.lru_cache: dynamo would trace through lru_cache's wrapper (and warn) instead of
    # calling the marked function
    key = (float(confidence), dof)
    if key not in _CHI2_QUANTILES:
        _CHI2_QUANTILES[key] = _chi2_quantile(*key)
    return _CHI2_QUANTILES[key]


_CHI2_QUANTILES: dict[tuple[float, int], float] = {}


def _chi2_quantile(confidence: float, dof: int) -> float:
    k = torch.tensor(dof / 2.0, dtype=torch.float64)
    lo, hi = 0.0, 1.0
    while float(torch.special.gammainc(k, torch.tensor(hi / 2.0, dtype=torch.float64))) < confidence:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(torch.special.gammainc(k, torch.tensor(mid / 2.0, dtype=torch.float64))) < confidence:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(hi, 1.0):
            break
    return 0.5 * (lo + hi)
