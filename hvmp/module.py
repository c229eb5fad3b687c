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

from hvmp import _linalg
from hvmp.basis import basis_from_state, basis_state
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
        # factored in the solve dtype (float64 where available), where a conditioned covariance is semi-definite
        # to round-off: rounded to float32 first, exact via points leave it indefinite by ~1e-8
        cov = promp._wide().cov_w.detach()
        eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
        jitter = (1e-10 if cov.dtype == torch.float64 else 1e-6) * cov.diagonal().mean()
        factor = _linalg.jittered_cholesky(0.5 * (cov + cov.T) + jitter * eye)
        self.cov_factor = nn.Parameter(factor.to(promp.dtype))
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
        return basis_state(self.basis)  # any registered basis (normalized RBFs, ProDMP's), as ProMP saves it

    def set_extra_state(self, state: dict) -> None:
        self.basis = basis_from_state(state)

    def extra_repr(self) -> str:
        return f"n_dof={self.mean_w.shape[0]}, basis={self.basis}"
