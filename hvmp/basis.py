"""Basis functions over phase (thesis eqs. 2.13, 2.14)."""

from __future__ import annotations

import math

import torch

from hvmp._validation import as_tensor, enabled

__all__ = ["NormalizedRBF", "basis_from_state", "basis_state", "register_basis"]

#: basis classes a primitive's ``state_dict`` saves by value, by class name (:func:`register_basis`)
_SAVED_BASES: dict[str, type] = {}


def register_basis(cls: type) -> type:
    """Let primitives on bases of class ``cls`` be saved: ``cls`` has ``config() -> dict`` of plain numbers and
    ``cls(**config)`` rebuilds an equal basis. A class decorator; hvmp's own bases are registered."""
    if not callable(getattr(cls, "config", None)):
        raise TypeError(f"register_basis: {cls.__name__} needs a config() method returning its arguments")
    _SAVED_BASES[cls.__name__] = cls
    return cls


def basis_state(basis) -> dict:
    """A registered basis as plain numbers plus its class name (what ``state_dict`` stores)."""
    if type(basis).__name__ not in _SAVED_BASES:
        raise TypeError(
            f"state_dict: {type(basis).__name__} bases are not saved by value (register the class with "
            f"hvmp.basis.register_basis, or save mean_w and cov_w and rebuild the primitive)"
        )
    return {"type": type(basis).__name__, **basis.config()}


def basis_from_state(state: dict):
    """The basis :func:`basis_state` described; a state without ``type`` (saved before it) is a NormalizedRBF."""
    state = dict(state)
    name = state.pop("type", "NormalizedRBF")
    if name not in _SAVED_BASES:
        raise KeyError(f"basis type {name!r} is not registered (known: {sorted(_SAVED_BASES)})")
    return _SAVED_BASES[name](**state)


def _in_unit_range(z: torch.Tensor) -> bool:
    # only checked when value validation is on; the primitives already restrict phases to [0, 1]
    return not enabled() or bool(((z >= 0) & (z <= 1)).all())


@register_basis
class NormalizedRBF:
    """Normalized Gaussian radial basis functions over phase z in [0, 1].

    ``b_i(z) = exp(-(z - c_i)^2 / (2 h))`` and ``phi_i(z) = b_i(z) / sum_j b_j(z)`` (eqs. 2.13, 2.14), with
    ``n_basis`` centers ``c_i`` spread evenly over ``[-margin, 1 + margin]``.

    Parameters
    ----------
    n_basis : int
        Number of basis functions K (per degree of freedom).
    width : float, optional
        The variance ``h`` of each Gaussian. Default: ``(width_factor * spacing)^2`` where ``spacing`` is the
        distance between neighbouring centers, which overlaps neighbours enough for smooth trajectories while
        still fitting the corners of the LASA shapes.
    width_factor : float
        Used when ``width`` is None; see above.
    margin : float
        Extends the centers beyond [0, 1] so the start and goal are not fitted by a single edge basis.

    The basis holds only Python numbers, so one instance serves any dtype and device; the centers are
    materialized next to the phases they are evaluated at.
    """

    def __init__(
        self, n_basis: int, width: float | None = None, width_factor: float = 0.7, margin: float = 0.0
    ):
        if not isinstance(n_basis, int) or isinstance(n_basis, bool) or n_basis < 1:
            raise ValueError(f"n_basis must be a positive integer, got {n_basis!r}")
        if margin < 0 or not math.isfinite(margin):
            raise ValueError(f"margin must be non-negative, got {margin!r}")
        self.n_basis = n_basis
        self.margin = float(margin)
        spacing = (1.0 + 2.0 * margin) / max(n_basis - 1, 1)
        if width is None:
            if width_factor <= 0:
                raise ValueError(f"width_factor must be positive, got {width_factor!r}")
            width = (width_factor * spacing) ** 2
        if not width > 0 or not math.isfinite(width):
            raise ValueError(f"width must be positive, got {width!r}")
        self.width = float(width)
        # The long no-grad and the autograd paths clamp exponents at -80 (below; the short path normalizes by
        # softmin, which needs no clamp). Inside [0, 1] the nearest center is at most half a
        # spacing away; where even its exponent could pass -40 (a width under spacing^2 / 320, ~1000x narrower
        # than the default), the clamp would change the basis, so such a basis normalizes by softmax instead.
        self._narrow = (0.5 * spacing) ** 2 / (2.0 * self.width) > 40.0 and n_basis > 1
        self._scale = (0.5 / self.width) ** 0.5
        self._centers: dict[tuple, torch.Tensor] = {}  # (dtype, device[, "scaled"]) -> centers

    def config(self) -> dict:
        """The arguments that rebuild this basis: ``NormalizedRBF(**basis.config())``."""
        return {"n_basis": self.n_basis, "width": self.width, "margin": self.margin}

    def centers(self, like: torch.Tensor) -> torch.Tensor:
        """The centers ``c_i``, shape (n_basis,), with ``like``'s dtype and device."""
        key = (like.dtype, like.device)
        c = self._centers.get(key)
        if c is None:
            c = torch.linspace(
                -self.margin, 1.0 + self.margin, self.n_basis, dtype=like.dtype, device=like.device
            )
            self._centers[key] = c
        return c

    #: rows of at most ``_FEW`` phases (via points; no gradient), ``_FEW_TOTAL`` phases in all, take the short
    #: path of :meth:`__call__`. Decided by the row length first, so that a via point's numbers do not depend
    #: on the rows beside it wherever the conditioning is dense (up to 256 trajectories x 4 via points; the
    #: environment's runs stepped together rely on it). Softmax's per-row kernel is slower than the long path's
    #: for long rows (a whole grid) and for many short ones (3-7x at 4,096 rows of 8), hence both bounds.
    _FEW = 8
    _FEW_TOTAL = 1024

    def _scaled_centers(self, like: torch.Tensor) -> torch.Tensor:
        """The centers times ``1 / sqrt(2 h)``, shape (n_basis,), with ``like``'s dtype and device."""
        key = (like.dtype, like.device, "scaled")
        c = self._centers.get(key)
        if c is None:
            c = self._centers[key] = self.centers(like) * self._scale
        return c

    def __call__(self, z) -> torch.Tensor:
        """Basis activations.

        Parameters
        ----------
        z : tensor, shape (*S,)
            Phases.

        Returns
        -------
        phi : tensor, shape (*S, n_basis), each row sums to 1
        """
        z = as_tensor(z, "z")
        if self._narrow or not _in_unit_range(z):
            # far outside the centers every Gaussian underflows; softmax normalizes in log space instead
            return torch.softmax((z.unsqueeze(-1) - self.centers(z)).square() * (-0.5 / self.width), dim=-1)
        grad = torch.is_grad_enabled() and z.requires_grad
        if not grad and z.dim() > 0 and z.shape[-1] <= self._FEW and z.numel() <= self._FEW_TOTAL:
            # a few phases (via points): four dispatched calls instead of eight, each of which costs more than
            # its arithmetic here. softmin(((c - z) s)^2) with s^2 = 1 / (2 h) is the same normalized Gaussian;
            # it subtracts the row's minimum first, so the nearest center counts exp(0) = 1 and the
            # normalizer cannot underflow (far centers still may, to zero, as in the long path)
            scaled = self._scaled_centers(z)
            return torch.nn.functional.softmin(
                torch.add(scaled, z.unsqueeze(-1), alpha=-self._scale).square_(), dim=-1
            )
        b = z.unsqueeze(-1) - self.centers(z)
        # Clamping the exponent at -80 (e^-80 ~ 1e-35, negligible next to the nearest center's ~1) keeps
        # exp() out of the subnormal range, where CPUs take a slow microcode path: 7x faster here.
        if grad:
            b = (b.square() * (-0.5 / self.width)).clamp_min(-80.0).exp()
            return b / b.sum(-1, keepdim=True)
        # Inside [0, 1] the nearest center is at most half a spacing away, so the sum cannot underflow;
        # in place and without softmax's per-row kernel.
        b.square_().mul_(-0.5 / self.width).clamp_min_(-80.0).exp_()
        return b.div_(b.sum(-1, keepdim=True))

    def derivatives(self, z, order: int = 1) -> torch.Tensor:
        """Phase derivatives of the activations, ``d^order phi / dz^order``, shape (*S, n_basis).

        With ``g_i = -(z - c_i) / h``: ``phi_i' = phi_i (g_i - sum_j phi_j g_j)`` and
        ``phi_i'' = phi_i' (g_i - sum_j phi_j g_j) - phi_i sum_j phi_j' g_j`` (each row of ``phi'``, ``phi''``
        sums to 0, as the rows of ``phi`` sum to 1).
        """
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order!r}")
        z = as_tensor(z, "z")
        g = (z.unsqueeze(-1) - self.centers(z)) * (-1.0 / self.width)  # [*S, K]
        phi = torch.softmax(0.5 * self.width * g.square() * (-1.0), dim=-1)
        centred = g - (phi * g).sum(-1, keepdim=True)
        first = phi * centred
        if order == 1:
            return first
        return first * centred - phi * (first * g).sum(-1, keepdim=True)

    def batch_last(self, z: torch.Tensor) -> torch.Tensor:
        """Activations with the basis index first and the phases' shape after it: ``z [*S] -> [n_basis, *S]``.

        The layout the conditioning fast path works in: reductions over the basis then add whole contiguous
        rows. No autograd-specific path is needed; nothing here is in place on a tensor autograd saves.
        """
        c = self.centers(z).reshape(-1, *([1] * z.dim()))
        if self._narrow:
            return torch.softmax((z.unsqueeze(0) - c).square().mul(-0.5 / self.width), dim=0)
        b = (z.unsqueeze(0) - c).square().mul(-0.5 / self.width).clamp_min(-80.0).exp()
        return b / b.sum(0, keepdim=True)

    def __eq__(self, other) -> bool:
        return isinstance(other, NormalizedRBF) and (self.n_basis, self.width, self.margin) == (
            other.n_basis,
            other.width,
            other.margin,
        )

    def __hash__(self) -> int:
        return hash((self.n_basis, self.width, self.margin))

    def __repr__(self) -> str:
        return f"NormalizedRBF(n_basis={self.n_basis}, width={self.width:.4g}, margin={self.margin:g})"
