"""What the environment and the trainers need of a lower layer: :class:`LowerLayer`, a structural protocol.

ProMP and VMP satisfy it, and so does any class with these members; nothing in ``envs`` or ``trainers``
tests for ProMP or VMP by type. Register one by name with :func:`envs.register_lower_layer` to train with it
(``python -m trainers.train mp.name=<name>``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["Basis", "LowerLayer"]


@runtime_checkable
class LowerLayer(Protocol):
    """A (batch of) trajectory distribution(s) over phase that can be conditioned on via points.

    Shapes follow the library's conventions: phases ``z [*B, n_z]`` (or ``[n_z]`` shared by the batch),
    positions ``[*B, n_z, n_dof]``, covariances ``[*B, n_z, n_dof, n_dof]``; via points ``z_via [*B, n_via]``,
    ``y_via [*B, n_via, n_dof]``. The environment conditions its nominal (unbatched) lower layer on two via
    points per episode every macro step and decodes the result on each episode's own phase grid.
    """

    @classmethod
    def from_demos(cls, demos, n_basis: int = 20) -> LowerLayer:
        """Learn the nominal lower layer from demonstrations: the environment passes an
        :class:`hvmp.data.Demonstrations` (its ``positions`` are the tensor ``[n_demos, n_steps, n_dof]``;
        hvmp's own layers also take that tensor directly)."""

    def mean(self, z) -> torch.Tensor:
        """Mean positions at phases ``z``: ``[*B, n_z, n_dof]``."""

    def cov(self, z) -> torch.Tensor:
        """Marginal covariances at phases ``z``: ``[*B, n_z, n_dof, n_dof]``."""

    def condition(self, z_via, y_via) -> LowerLayer:
        """The distribution conditioned on passing through the via points (batch ``*B`` of the via points)."""

    def to(self, device=None, dtype=None) -> LowerLayer:
        """A copy on another device and/or in another floating dtype."""

    @property
    def n_dof(self) -> int: ...

    @property
    def batch_shape(self) -> torch.Size: ...

    @property
    def dtype(self) -> torch.dtype: ...

    @property
    def device(self) -> torch.device: ...


@runtime_checkable
class Basis(Protocol):
    """Basis functions over phase, what :class:`hvmp.ProMP` (and VMP's shape) are linear in.

    :class:`hvmp.NormalizedRBF` is one; any object with these members can replace it
    (``ProMP.from_demos(demos, basis=mine)``). Optionally ``batch_last(z) -> [n_basis, *S]``, the
    activations with the basis index first (the conditioning fast path's layout); without it the primitives
    move the axis themselves.
    """

    n_basis: int

    def __call__(self, z) -> torch.Tensor:
        """Activations at phases ``z [*S]``: ``[*S, n_basis]``, differentiable in ``z``."""

    def derivatives(self, z, order: int = 1) -> torch.Tensor:
        """Phase derivatives ``d^order phi / dz^order`` (order 1 or 2), ``[*S, n_basis]``."""
