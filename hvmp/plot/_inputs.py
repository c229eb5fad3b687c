"""What the drawing functions accept, made uniform: conversions and checks, no matplotlib.

Tensors and array-likes become float64 numpy arrays, demonstrations their positions
``[n_demos, n_steps, n_dof]``, a primitive an unbatched one with its moments on a phase grid, and via
points tensors in the primitive's dtype. The checks that refuse what cannot be drawn (a batch of
primitives, a task-space plot of other than 2 DoF) live here too, so artists and figures word them alike.
"""

from __future__ import annotations

import numpy as np
import torch

from hvmp.data import Demonstrations
from hvmp.promp import ProMP
from hvmp.protocols import LowerLayer
from hvmp.vmp import VMP


def _numpy(x) -> np.ndarray:
    """Any tensor or array-like as a float64 numpy array (detached, on the CPU)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _positions(demos) -> np.ndarray:
    """Demonstrations (object, tensor or array) as a numpy array ``[n_demos, n_steps, n_dof]``."""
    pos = _numpy(demos.positions if isinstance(demos, Demonstrations) else demos)
    if pos.ndim != 3:
        raise ValueError(f"demos must have shape [n_demos, n_steps, n_dof], got {pos.shape}")
    return pos


def _require_2d(n_dof: int, what: str) -> None:
    if n_dof != 2:
        raise ValueError(
            f"{what} has {n_dof} DoF; task-space plots need 2 (use plot_dofs for per-DoF panels)"
        )


def _thin(n: int, at_most: int) -> np.ndarray:
    """Indices of at most ``at_most`` evenly spread steps out of ``n``, first and last included."""
    return np.unique(np.linspace(0, n - 1, min(n, at_most)).round().astype(int))


def _single(mp: LowerLayer) -> LowerLayer:
    """An unbatched lower layer (ProMP, VMP, ProDMP or any with the :class:`hvmp.LowerLayer` protocol): a
    batch of one is squeezed (by indexing, where the class can be indexed), a larger batch is refused."""
    if not isinstance(mp, LowerLayer):
        raise TypeError(
            f"mp must be a lower layer (hvmp.ProMP, VMP, ProDMP or one with the hvmp.LowerLayer protocol), "
            f"got {type(mp).__name__}"
        )
    batch = mp.batch_shape
    if len(batch) == 0:
        return mp
    if batch.numel() != 1:
        raise ValueError(f"mp has batch shape {tuple(batch)}; plot one primitive at a time, e.g. mp[0]")
    if not hasattr(mp, "__getitem__"):
        return _Squeezed(mp)
    return mp[(0,) * len(batch)]


class _Squeezed:
    """A batch of one of a lower layer that cannot be indexed, seen as unbatched (what the drawing reads)."""

    def __init__(self, mp):
        self._mp, self._dims = mp, len(mp.batch_shape)
        self.n_dof, self.dtype, self.device = mp.n_dof, mp.dtype, mp.device
        self.batch_shape = torch.Size([])

    def mean(self, z):
        mean = self._mp.mean(z)
        return mean.reshape(*mean.shape[self._dims :])

    def cov(self, z):
        cov = self._mp.cov(z)
        return cov.reshape(*cov.shape[self._dims :])


def _grid(mp: ProMP | VMP, n_z: int) -> torch.Tensor:
    return torch.linspace(0.0, 1.0, n_z, dtype=mp.dtype, device=mp.device)


def _moments(mp: ProMP | VMP, z: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[n_z, D]`` and marginal covariance ``[n_z, D, D]`` (with observation noise, as in eq. 2.10)."""
    with torch.no_grad():
        return _numpy(mp.mean(z)), _numpy(mp.cov(z))


def _is_conditioned(mp) -> bool:
    """Whether to draw ``mp`` as conditioned: a VMP that ran its inside test, a ProMP (or a ProDMP's weights)
    with a posterior factor; a lower layer of another kind is drawn as it is, nominal."""
    if isinstance(mp, VMP):
        return mp.inside is not None
    weights = mp if isinstance(mp, ProMP) else getattr(mp, "shape", None)
    return isinstance(weights, ProMP) and weights.downdate is not None


def _via_arrays(mp: ProMP | VMP, z_via, y_via) -> tuple[torch.Tensor, torch.Tensor]:
    """Unbatched via points as tensors in the primitive's dtype: ``z [n_via]``, ``y [n_via, D]``."""
    z = torch.as_tensor(_numpy(z_via), dtype=mp.dtype, device=mp.device).reshape(-1)
    y = torch.as_tensor(_numpy(y_via), dtype=mp.dtype, device=mp.device)
    if y.shape != (z.numel(), mp.n_dof):
        raise ValueError(
            f"y_via must have shape [n_via, {mp.n_dof}] = [{z.numel()}, {mp.n_dof}], got {tuple(y.shape)}"
        )
    return z, y
