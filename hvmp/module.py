"""Primitives as ``torch.nn.Module``: fine-tune a learned ProMP by gradient, inside any model.

:class:`ProMPModule` holds a ProMP's weight mean and the Cholesky factor of its weight covariance as
parameters; calling it returns the :class:`~hvmp.ProMP` they define, differentiable in both, so every
operation of the library (decoding, conditioning on via points, Mahalanobis distances) can sit inside a loss::

    module = hvmp.ProMPModule(hvmp.ProMP.from_demos(demos))
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-2)
    loss = (module().condition(z_via, y_via).mean(z) - target).square().mean()
    loss.backward(); optimizer.step()

A VMP fine-tunes the same way through its shape term: ``hvmp.VMP(module(), vmp.knot_z, vmp.knot_y)``.
``module.state_dict()`` holds the basis too, so ``torch.load(path, weights_only=True)`` restores it into a
module built from any ProMP of the same size.
"""

from __future__ import annotations

import torch
from torch import nn

from hvmp.basis import NormalizedRBF
from hvmp.promp import ProMP

__all__ = ["ProMPModule"]


class ProMPModule(nn.Module):
    """A ProMP with trainable weight mean and covariance factor.

    Parameters
    ----------
    promp : ProMP
        An unbatched ProMP (its posterior covariance, if conditioned, is where training starts).

    Attributes
    ----------
    mean_w : Parameter, shape (n_dof, K)
    cov_factor : Parameter, shape (n_dof * K, n_dof * K)
        Only its lower triangle ``L`` is used: ``cov_w = L L^T``, positive semi-definite for any values.
    obs_cov : buffer, shape (n_dof, n_dof)
    """

    def __init__(self, promp: ProMP):
        super().__init__()
        if not isinstance(promp, ProMP):
            raise TypeError(f"promp must be an hvmp.ProMP, got {type(promp).__name__}")
        if promp.batch_shape != torch.Size():
            raise ValueError(f"promp must be unbatched, got batch_shape {tuple(promp.batch_shape)}")
        self.basis = promp.basis
        self.mean_w = nn.Parameter(promp.mean_w.detach().clone())
        cov = promp.cov_w.detach()
        # a tiny relative jitter: a conditioned covariance is only semi-definite
        eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
        jitter = 1e-10 if cov.dtype == torch.float64 else 1e-6
        factor = torch.linalg.cholesky(cov + jitter * cov.diagonal().mean() * eye)
        self.cov_factor = nn.Parameter(factor)
        self.register_buffer("obs_cov", promp.obs_cov.detach().clone())

    @property
    def cov_w(self) -> torch.Tensor:
        """The weight covariance ``L L^T``, shape (n_dof * K, n_dof * K)."""
        factor = self.cov_factor.tril()
        return factor @ factor.transpose(-1, -2)

    def forward(self) -> ProMP:
        """The ProMP of the current parameters (differentiable in them)."""
        return ProMP(self.basis, self.mean_w, self.cov_w, self.obs_cov)

    def get_extra_state(self) -> dict:
        return {"n_basis": self.basis.n_basis, "width": self.basis.width, "margin": self.basis.margin}

    def set_extra_state(self, state: dict) -> None:
        self.basis = NormalizedRBF(state["n_basis"], width=state["width"], margin=state["margin"])

    def extra_repr(self) -> str:
        return f"n_dof={self.mean_w.shape[0]}, basis={self.basis}"
