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


def _single(mp: ProMP | VMP) -> ProMP | VMP:
    """An unbatched primitive: a batch of one is squeezed, a larger batch is refused."""
    if not isinstance(mp, (ProMP, VMP)):
        raise TypeError(f"mp must be a hvmp.ProMP or hvmp.VMP, got {type(mp).__name__}")
    batch = mp.batch_shape
    if len(batch) == 0:
        return mp
    if batch.numel() != 1:
        raise ValueError(f"mp has batch shape {tuple(batch)}; plot one primitive at a time, e.g. mp[0]")
    return mp[(0,) * len(batch)]


def _grid(mp: ProMP | VMP, n_z: int) -> torch.Tensor:
    return torch.linspace(0.0, 1.0, n_z, dtype=mp.dtype, device=mp.device)


def _moments(mp: ProMP | VMP, z: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[n_z, D]`` and marginal covariance ``[n_z, D, D]`` (with observation noise, as in eq. 2.10)."""
    with torch.no_grad():
        return _numpy(mp.mean(z)), _numpy(mp.cov(z))


def _is_conditioned(mp: ProMP | VMP) -> bool:
    return mp.inside is not None if isinstance(mp, VMP) else mp.downdate is not None


def _via_arrays(mp: ProMP | VMP, z_via, y_via) -> tuple[torch.Tensor, torch.Tensor]:
    """Unbatched via points as tensors in the primitive's dtype: ``z [n_via]``, ``y [n_via, D]``."""
    z = torch.as_tensor(_numpy(z_via), dtype=mp.dtype, device=mp.device).reshape(-1)
    y = torch.as_tensor(_numpy(y_via), dtype=mp.dtype, device=mp.device)
    if y.shape != (z.numel(), mp.n_dof):
        raise ValueError(
            f"y_via must have shape [n_via, {mp.n_dof}] = [{z.numel()}, {mp.n_dof}], got {tuple(y.shape)}"
        )
    return z, y
