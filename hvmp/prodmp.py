"""Probabilistic Dynamic Movement Primitives (Li, Celik, Otto, Neumann, RA-L 2023), batched and differentiable.

A DMP ``tau^2 y'' = alpha (beta (g - y) - tau y') + f(t)``, critically damped (``beta = alpha / 4``), is linear in
its forcing weights ``w`` and its goal ``g``. Variation of parameters solves it in closed form,

``y(z) = sum_i w_i Phi_i(z) + g G(z) + y0 (y1 + k y2)(z) + dy0 y2(z)``,

with the homogeneous solutions ``y1 = exp(-k t)``, ``y2 = t exp(-k t)`` (``k = alpha / (2 tau)``), the goal basis
``G = 1 - y1 - k y2`` and one particular solution ``Phi_i`` per forcing basis function (``Phi_i(0) = Phi_i'(0) =
0``). A ProDMP is a Gaussian over ``[w; g]``: a :class:`~hvmp.ProMP` over :class:`ProDMPBasis` (the ``shape``)
plus the deterministic initial-state term, wrapped the way :class:`~hvmp.VMP` wraps its elementary trajectory.
Being linear in its weights, it conditions on via points exactly like a ProMP.

Phase is normalized time, ``t = z tau`` with ``tau = 1``; velocities (``dy0``) are per unit phase.
"""

from __future__ import annotations

import math

import torch

from hvmp import _validation as V
from hvmp._conditioning import decode, decode_t_rows, needs_grad
from hvmp.basis import register_basis
from hvmp.promp import ProMP, _check_demos
from hvmp.similarity import mahalanobis

__all__ = ["ProDMP", "ProDMPBasis"]


#: the float32 just below float32's eps: ``threshold(u, it, 0)`` zeroes exactly the float32 ``u < eps`` (one call
#: where a mask and a fill take two)
_BELOW_EPS32 = torch.finfo(torch.float32).eps * (1.0 - 2.0**-24)


def _flush_subnormal(x: torch.Tensor) -> torch.Tensor:
    """``x`` with subnormal entries set to zero. Near z = 0 the basis is a difference of nearly equal terms and
    ``exp(-k z)`` underflows near z = 1, which leaves float32 subnormals in it, and a GEMM that meets them runs
    on the CPU's slow path: decoding 4096 trajectories at 200 phases took 15 ms instead of 1.4 ms. They are
    below any tolerance the primitives keep; their gradient is dropped with them."""
    if x.dtype == torch.float64:  # float64 subnormals (< 2e-308) arise nowhere here
        return x
    if not (torch.is_grad_enabled() and x.requires_grad):  # no gradient to keep: three operations, not five
        return x.masked_fill(x.abs() < torch.finfo(x.dtype).tiny, 0.0)
    # exact zeros stay out of the mask: masked_fill blocks their gradient, which need not be zero (z = 0)
    return x.masked_fill((x != 0) & (x.abs() < torch.finfo(x.dtype).tiny), 0.0)


@register_basis
class ProDMPBasis:
    """The position basis of a ProDMP over phase z in [0, 1]: ``[Phi_1, ..., Phi_K, G]``.

    The forcing basis is mp-pytorch's (``ProDMPBasisGenerator``): ``f_i(t) = x psi_i(x) / sum_j psi_j(x)`` with
    the canonical phase ``x = exp(-alpha_phase t)``, Gaussians ``psi_i(x) = exp(-h_i (x - c_i)^2 / 2)`` centred at
    ``c_i = x(i / (K - 1))`` and ``h_i = bandwidth_factor / (c_{i+1} - c_i)^2`` (``c_K`` one spacing beyond
    the last). ``Phi_i = y2 p2_i - y1 p1_i`` with ``p1_i = int_0^t s e^{ks} f_i ds``, ``p2_i = int_0^t e^{ks}
    f_i ds``, integrated once (cumulative trapezoid in float64) on ``n_grid`` phases and interpolated linearly.

    Each ``Phi_i`` is divided by its maximum over [0, 1] (mp-pytorch's ``auto_scale_basis``): unscaled they peak
    near ``1 / k^2 ~ 0.006``, so ``ProMP.from_demos``'s ``ridge`` and ``cov_reg``, meant for a basis of order
    one, would over-regularize the fit and leave almost no prior variance outside the demonstrations' span. The
    goal column is not scaled: its weight is the goal itself.

    Derivatives in phase: autograd differentiates the interpolant, which is exact for what ``__call__``
    returns but has a kink at every grid node (every ``1 / (n_grid - 1)`` in phase: 0.23 and 0.5 are nodes
    at the default 2001). There autograd gives a one-sided derivative and a central finite difference (or
    ``torch.autograd.gradcheck``) straddles the kink; both stay within ``O(1 / n_grid)`` of the true
    derivative (0.1-0.7 % here). :meth:`derivatives` (and ``ProDMP.time_derivative``) use the exact integrands
    instead: smooth, and the better choice for velocities. A *second* derivative by autograd (``create_graph``
    twice through ``__call__`` or ``mean``) is the interpolant's curvature inside a grid cell, not the basis's:
    wrong by O(1) (73 against -6.5 in an audit). Take accelerations from ``derivatives(z, 2)`` or
    ``time_derivative(z, order=2)``; autograd through those is first-order accurate.

    Parameters
    ----------
    n_forcing : int
        Forcing basis functions K (at least 2); ``n_basis = K + 1`` counts the goal.
    alpha : float
        DMP stiffness ``alpha`` (``beta = alpha / 4``).
    alpha_phase : float
        Decay of the canonical phase ``x``.
    bandwidth_factor : float
        Overlap of neighbouring Gaussians (see above).
    n_grid : int
        Phases the particular solutions are integrated on.
    """

    def __init__(
        self,
        n_forcing: int = 20,
        alpha: float = 25.0,
        alpha_phase: float = 3.0,
        bandwidth_factor: float = 3.0,
        n_grid: int = 2001,
    ):
        if not isinstance(n_forcing, int) or isinstance(n_forcing, bool) or n_forcing < 2:
            raise ValueError(f"n_forcing must be an integer >= 2, got {n_forcing!r}")
        for name, value in (
            ("alpha", alpha),
            ("alpha_phase", alpha_phase),
            ("bandwidth_factor", bandwidth_factor),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not isinstance(n_grid, int) or n_grid < 2:
            raise ValueError(f"n_grid must be an integer >= 2, got {n_grid!r}")
        self.n_forcing = n_forcing
        self.n_basis = n_forcing + 1
        self.alpha, self.alpha_phase = float(alpha), float(alpha_phase)
        self.bandwidth_factor, self.n_grid = float(bandwidth_factor), n_grid
        self.k = 0.5 * self.alpha
        c = [math.exp(-self.alpha_phase * i / (n_forcing - 1)) for i in range(n_forcing + 1)]
        self.centers = c[:-1]
        self.bandwidths = [self.bandwidth_factor / (c[i + 1] - c[i]) ** 2 for i in range(n_forcing)]
        self._tables: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self._cells: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self._scales: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self._table64, self._scale64 = self._integrate()

    def _unscaled_forcing(self, z: torch.Tensor) -> torch.Tensor:
        """``f_i(z)`` [*S, K] before the column scaling."""
        centers = torch.tensor(self.centers, dtype=z.dtype, device=z.device)
        bandwidths = torch.tensor(self.bandwidths, dtype=z.dtype, device=z.device)
        x = torch.exp(-self.alpha_phase * z).unsqueeze(-1)  # [*S, 1]
        psi = torch.exp(-0.5 * bandwidths * (x - centers).square())
        return x * psi / psi.sum(-1, keepdim=True)

    def _integrate(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The interpolation table [n_grid, 2K] (``a = e^{-kt} p2``, then ``b = e^{-kt} p1``, both scaled) and
        the column scales [K], in float64 on the CPU.

        The table holds ``e^{-kt} p`` rather than ``p``: bounded (at most ``1 / k`` per unit of forcing) where
        ``p`` grows like ``e^{kt}``, so float32 copies keep their precision; ``Phi = t a - b``.
        """
        t = torch.linspace(0.0, 1.0, self.n_grid, dtype=torch.float64)
        f = self._unscaled_forcing(t)  # [T, K]
        grow = torch.exp(self.k * t)[:, None]
        zero = torch.zeros(1, self.n_forcing, dtype=torch.float64)
        p1 = torch.cat([zero, torch.cumulative_trapezoid(t[:, None] * grow * f, t, dim=0)])
        p2 = torch.cat([zero, torch.cumulative_trapezoid(grow * f, t, dim=0)])
        a, b = p2 / grow, p1 / grow
        scale = 1.0 / (t[:, None] * a - b).amax(0)  # [K]
        return torch.cat([a * scale, b * scale], -1), scale

    def _table(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = (like.dtype, like.device)
        if key not in self._tables:
            self._tables[key] = self._table64.to(dtype=like.dtype, device=like.device)
            self._scales[key] = self._scale64.to(dtype=like.dtype, device=like.device)
        return self._tables[key], self._scales[key]

    def _cell_table(self, like: torch.Tensor) -> torch.Tensor:
        """``Phi = t a - b`` per grid cell as a quadratic in the cell's fraction ``u``: ``[n_grid - 1, 3K]``
        holding ``c0, c1, c2`` with ``Phi = c0 + u (c1 + u c2)`` (built in float64, then cast).

        With ``t = t_i + u h``, ``a = a_i + u da``, ``b = b_i + u db``: ``c0 = t_i a_i - b_i``,
        ``c1 = h a_i + t_i da - db``, ``c2 = h da``; the same function as interpolating ``a`` and ``b``, but
        one gather of 3K numbers per phase instead of two of 2K and five passes, which is what decoding on a
        phase grid per trajectory costs.
        """
        key = (like.dtype, like.device)
        if key not in self._cells:
            k, h = self.n_forcing, 1.0 / (self.n_grid - 1)
            a, b = self._table64[:, :k], self._table64[:, k:]
            t = torch.linspace(0.0, 1.0, self.n_grid, dtype=torch.float64)[:-1, None]
            da, db = a[1:] - a[:-1], b[1:] - b[:-1]
            cells = torch.cat([t * a[:-1] - b[:-1], h * a[:-1] + t * da - db, h * da], -1)
            cells = cells.to(dtype=like.dtype)
            if like.dtype == torch.float32:  # (float16's tiny / eps, 0.06, would erase the table)
                # Entries below tiny / eps (1e-31 in float32, against columns of order one) set to zero: then
                # neither they nor their products with a cell fraction u >= eps are subnormals, which a
                # GEMM meets on the CPU's slow path (see _flush_subnormal). The chunked basis needs no flush.
                info = torch.finfo(like.dtype)
                cells = cells.masked_fill(cells.abs() < info.tiny / info.eps, 0.0)
            self._cells[key] = cells.to(device=like.device)
        return self._cells[key]

    def scale(self, like: torch.Tensor) -> torch.Tensor:
        """The column scales ``s_i = 1 / max Phi_i`` [K] (unscaled ``Phi_i`` times ``s_i`` is column ``i``)."""
        return self._table(like)[1]

    def forcing(self, z) -> torch.Tensor:
        """What a unit weight on column ``i`` adds to the DMP's right-hand side, ``s_i f_i(z)``: [*S, K]."""
        z = V.as_tensor(z, "z")
        return self._unscaled_forcing(z) * self.scale(z)

    def _interp(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``a(z)``, ``b(z)`` [*S, K], linear in ``z`` between grid phases (so differentiable in it)."""
        table, _ = self._table(z)
        u = z.clamp(0.0, 1.0) * (self.n_grid - 1)
        i0 = u.detach().floor().clamp_max(self.n_grid - 2).long()
        frac = (u - i0).unsqueeze(-1)
        lo = table[i0]
        v = lo + frac * (table[i0 + 1] - lo)  # [*S, 2K]
        return v[..., : self.n_forcing], v[..., self.n_forcing :]

    def __call__(self, z) -> torch.Tensor:
        """Basis activations.

        Parameters
        ----------
        z : tensor, shape (*S,)
            Phases in [0, 1].

        Returns
        -------
        phi : tensor, shape (*S, K + 1)
            ``[Phi_1, ..., Phi_K, G]``; all zero at ``z = 0``.
        """
        z = V.as_tensor(z, "z")
        if not needs_grad(z):
            return self._call_no_grad(z)
        return self._call(z)

    def with_initial(self, z) -> torch.Tensor:
        """The basis and the initial-state functions side by side, ``[Phi_1, ..., Phi_K, G, y1 + k y2, y2]``,
        shape (*S, K + 3): a ProDMP's mean is one GEMM of these with ``[w; g; y0; dy0]``."""
        z = V.as_tensor(z, "z")
        if not needs_grad(z):
            return self._call_no_grad(z, initial=True)
        return torch.cat([self._call(z), self.initial(z)], -1)

    def _call(self, z: torch.Tensor) -> torch.Tensor:
        k = self.n_forcing
        u = z.clamp(0.0, 1.0) * (self.n_grid - 1)
        cell = u.detach().floor().clamp_max(self.n_grid - 2).long()
        u = (u - cell).unsqueeze(-1)
        # index_select on the flat phases: several times faster than advanced indexing for many phases
        c = self._cell_table(z).index_select(0, cell.reshape(-1)).reshape(*cell.shape, 3 * k)  # [*S, 3K]
        forcing = torch.addcmul(c[..., :k], u, torch.addcmul(c[..., k : 2 * k], u, c[..., 2 * k :]))
        return _flush_subnormal(torch.cat([forcing, self._goal(z).unsqueeze(-1)], -1))

    #: phases per chunk of :meth:`_call_no_grad`: its [chunk, 3K] gather buffer (~4 MB at K = 20) stays in
    #: the allocator's reuse range and near the cache
    _CHUNK = 16384

    def _call_no_grad(self, z: torch.Tensor, initial: bool = False) -> torch.Tensor:
        """``__call__`` when no gradient flows to ``z``: the same arithmetic, in chunks of phases written into
        one output buffer.

        On a phase grid per trajectory (thousands of trajectories x hundreds of phases) the one-shot version
        allocates a [*S, 3K] gather and four [*S, K]-sized temporaries, hundreds of megabytes of fresh pages
        the kernel faults in one by one; chunked, the temporaries are reused and the basis costs about a sixth
        (the basis alone on 4096 x 200 phases, 1 thread, a training job on the other core: 1.27 s -> 0.19 s).
        """
        k, flat = self.n_forcing, z if z.dim() == 1 else z.reshape(-1)
        cells = self._cell_table(z)
        if flat.numel() <= self._SMALL:
            out = self._call_small(flat, cells, initial)
            return out if z.dim() == 1 else out.reshape(*z.shape, k + 1 + 2 * initial)
        out = torch.empty(flat.numel(), k + 1 + 2 * initial, dtype=z.dtype, device=z.device)
        buffer = torch.empty(min(self._CHUNK, flat.numel()), 3 * k, dtype=z.dtype, device=z.device)
        for start in range(0, flat.numel(), self._CHUNK):
            u = flat[start : start + self._CHUNK].clamp(0.0, 1.0).mul_(self.n_grid - 1)
            cell = u.floor().clamp_max_(self.n_grid - 2)
            # u is 0 or at least eps beyond the first cell (the ulp of z (n_grid - 1) >= 1); below eps in the
            # first one (z < 1e-10 in float32, Phi ~ z^2 there) it is zero too, so that u times a table entry
            # (0 or >= tiny / eps) is never subnormal
            u = u.sub_(cell)
            if z.dtype == torch.float32:
                torch.nn.functional.threshold_(u, _BELOW_EPS32, 0.0)  # u < eps -> 0, in one call
            u = u.unsqueeze_(-1)
            c = buffer[: u.shape[0]]
            torch.index_select(cells, 0, cell.long(), out=c)
            c0, c1, c2 = c[:, :k], c[:, k : 2 * k], c[:, 2 * k :]
            torch.addcmul(c1, u, c2, out=c2)
            torch.addcmul(c0, u, c2, out=c0)
            out[start : start + u.shape[0], :k] = c0
        out[:, k] = _flush_subnormal(self._goal(flat))
        if initial:
            out[:, k + 1 :] = self.initial(flat)
        return out.reshape(*z.shape, out.shape[-1])

    #: at most this many phases go through :meth:`_call_small` (via points, one trajectory's grid)
    _SMALL = 1024

    def _call_small(self, flat: torch.Tensor, cells: torch.Tensor, initial: bool) -> torch.Tensor:
        """:meth:`_call_no_grad` for a few phases ``flat [n]``: the same numbers in about half the operations
        (no output buffer to fill column by column; the goal and initial-state columns share one exponential
        and one subnormal flush), which is what conditioning on a few via points costs."""
        k = self.n_forcing
        u = flat.clamp(0.0, 1.0).mul_(self.n_grid - 1)
        # truncation is the floor of u >= 0; the cell index stays an integer tensor (no float floor and cast)
        cell = u.long().clamp_max_(self.n_grid - 2)
        u = u.sub_(cell)
        if flat.dtype == torch.float32:  # as in _call_no_grad: no subnormal products with the table
            torch.nn.functional.threshold_(u, _BELOW_EPS32, 0.0)
        c0, c1, c2 = cells.index_select(0, cell).view(-1, 3, k).unbind(1)  # [n, K] each
        u = u.unsqueeze_(-1)
        forcing = torch.addcmul(c0, u, torch.addcmul(c1, u, c2))
        decay = torch.exp(-self.k * flat)
        ramp = (1.0 + self.k * flat) * decay  # y1 + k y2: the goal column is 1 - it
        tail = torch.stack([1.0 - ramp, ramp, flat * decay], -1) if initial else (1.0 - ramp).unsqueeze(-1)
        return torch.cat([forcing, _flush_subnormal(tail)], -1)

    def _goal(self, z: torch.Tensor) -> torch.Tensor:
        """The goal column ``G = 1 - (1 + k z) exp(-k z)`` [*S]."""
        return 1.0 - (1.0 + self.k * z) * torch.exp(-self.k * z)

    def derivatives(self, z, order: int = 1) -> torch.Tensor:
        """Phase derivatives ``d^order phi / dz^order`` (order 1 or 2), shape (*S, K + 1).

        From ``Phi = y2 p2 - y1 p1`` and ``p1' = t p2'``: ``Phi' = y2' p2 - y1' p1`` and ``Phi'' = y2'' p2 - y1''
        p1 + f``, with ``p1``, ``p2`` interpolated as in ``__call__`` and everything else exact; ``G' = k^2 y2``.
        """
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order!r}")
        z = V.as_tensor(z, "z")
        k = self.k
        a, b = self._interp(z)
        y1 = torch.exp(-k * z)
        zk = k * z
        if order == 1:
            phi = (1.0 - zk).unsqueeze(-1) * a + k * b
            goal = k * zk * y1
        else:
            phi = (k * (zk - 2.0)).unsqueeze(-1) * a - k * k * b + self.forcing(z)
            goal = k * k * (1.0 - zk) * y1
        return _flush_subnormal(torch.cat([phi, goal.unsqueeze(-1)], -1))

    def initial(self, z, order: int = 0) -> torch.Tensor:
        """The initial-state functions ``[y1 + k y2, y2]`` (multiplying ``y0`` and ``dy0``) or their
        ``order``-th phase derivative (0, 1 or 2), shape (*S, 2)."""
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
        z = V.as_tensor(z, "z")
        k, zk = self.k, self.k * z
        y1 = torch.exp(-zk)
        if order == 0:
            pair = ((1.0 + zk) * y1, z * y1)
        elif order == 1:
            pair = (-k * zk * y1, (1.0 - zk) * y1)
        else:
            pair = (-k * k * (1.0 - zk) * y1, k * (zk - 2.0) * y1)
        return _flush_subnormal(torch.stack(pair, -1))

    def offset(self, z, y0, dy0, order: int = 0) -> torch.Tensor:
        """The initial-state term ``y0 (y1 + k y2)(z) + dy0 y2(z)`` or its ``order``-th phase derivative.

        Parameters
        ----------
        z : tensor, shape (*Bz, n_z)
        y0, dy0 : tensor, shape (*B, n_dof)
            Initial position and velocity (per unit phase); ``B`` broadcasts with ``Bz``.
        order : {0, 1, 2}

        Returns
        -------
        offset : tensor, shape (*B', n_z, n_dof)
        """
        c = self.initial(z, order).unsqueeze(-1)  # [*Bz, n_z, 2, 1]
        return c[..., 0, :] * y0.unsqueeze(-2) + c[..., 1, :] * dy0.unsqueeze(-2)

    def _key(self) -> tuple:
        return (self.n_forcing, self.alpha, self.alpha_phase, self.bandwidth_factor, self.n_grid)

    def config(self) -> dict:
        """The arguments that rebuild this basis: ``ProDMPBasis(**basis.config())`` (saved primitives)."""
        return dict(zip(("n_forcing", "alpha", "alpha_phase", "bandwidth_factor", "n_grid"), self._key()))

    def __eq__(self, other) -> bool:
        return isinstance(other, ProDMPBasis) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return (
            f"ProDMPBasis(n_forcing={self.n_forcing}, alpha={self.alpha:g}, alpha_phase={self.alpha_phase:g}, "
            f"bandwidth_factor={self.bandwidth_factor:g})"
        )


class ProDMP:
    """A (batch of) ProDMP(s): ``y(z) = Phi(z) [w; g] + y0 (y1 + k y2)(z) + dy0 y2(z)``.

    Parameters
    ----------
    shape : ProMP
        The Gaussian over the weights and goal, on a :class:`ProDMPBasis`: ``mean_w [*B, n_dof, K + 1]`` (the
        goal last).
    y0 : tensor, shape (*B, n_dof)
        Initial position (at z = 0).
    dy0 : tensor, shape (*B, n_dof)
        Initial velocity, per unit phase.

    Examples
    --------
    >>> import torch
    >>> from hvmp import ProDMP
    >>> from hvmp.data import load_lasa
    >>> prodmp = ProDMP.from_demos(load_lasa("Angle").standardize(), n_basis=20)
    >>> cond = prodmp.condition(torch.tensor([[0.5]]), torch.zeros(1, 1, 2))
    >>> cond.mean(torch.linspace(0, 1, 200)).shape
    torch.Size([1, 200, 2])
    """

    def __init__(self, shape: ProMP, y0, dy0):
        if not isinstance(shape, ProMP):
            raise TypeError(f"shape must be a ProMP, got {type(shape).__name__}")
        if not isinstance(shape.basis, ProDMPBasis):
            raise TypeError(
                f"shape must be a ProMP on a ProDMPBasis, got one on {type(shape.basis).__name__}"
            )
        d = shape.n_dof
        y0 = V.as_tensor(y0, "y0", like=shape.mean_w)
        dy0 = V.as_tensor(dy0, "dy0", like=shape.mean_w)
        for name, value in (("y0", y0), ("dy0", dy0)):
            if value.dim() < 1 or value.shape[-1] != d:
                raise ValueError(f"{name} must have shape [*B, {d}] (n_dof = {d}), got {tuple(value.shape)}")
            V.check_finite(value, name)
        try:
            V.broadcast_shapes(shape.batch_shape, y0.shape[:-1], dy0.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"y0 {tuple(y0.shape)}, dy0 {tuple(dy0.shape)} and the shape's batch shape "
                f"{tuple(shape.batch_shape)} do not broadcast"
            ) from None
        self._assign(shape, y0, dy0)

    @classmethod
    def _unchecked(cls, shape, y0, dy0) -> ProDMP:
        """A ProDMP of parts that already passed ``__init__``'s checks (a conditioning's result); a subclass
        with its own ``__init__`` gets it called."""
        if cls.__init__ is not ProDMP.__init__:
            return cls(shape, y0, dy0)
        self = cls.__new__(cls)
        self._assign(shape, y0, dy0)
        return self

    def _assign(self, shape, y0, dy0) -> None:
        self.shape = shape
        self.y0 = y0
        self.dy0 = dy0

    # -- construction --------------------------------------------------------------------------------
    @classmethod
    def from_demos(
        cls,
        demos,
        n_basis: int = 20,
        ridge: float = 1e-6,
        cov_reg: float = 1e-4,
        alpha: float = 25.0,
        alpha_phase: float = 3.0,
        bandwidth_factor: float = 3.0,
    ) -> ProDMP:
        """Learn a ProDMP from demonstrations sampled on a uniform phase grid.

        Each demonstration keeps its own initial state (``y0 = demo[0]``, ``dy0`` the first forward difference
        per unit phase); its weights and goal are ridge-regressed on ``demo - offset`` by
        :meth:`ProMP.from_demos <hvmp.ProMP.from_demos>` (``ridge``, ``cov_reg`` as there). The nominal
        initial state is the demonstrations' mean; the initial state is deterministic, so the spread of the
        demonstrations' starts is not part of :meth:`cov` (it is zero at z = 0 but for ``obs_cov``).

        Parameters
        ----------
        demos : tensor, shape (n_demos, n_steps, n_dof), or Demonstrations
        n_basis : int
            Forcing basis functions per DoF (the goal comes on top).
        alpha, alpha_phase, bandwidth_factor
            Passed to :class:`ProDMPBasis`.
        """
        demos = _check_demos(demos)
        n_steps = demos.shape[1]
        if n_steps < 2:
            raise ValueError(f"demos need at least 2 steps for the initial velocity, got {n_steps}")
        basis = ProDMPBasis(n_basis, alpha=alpha, alpha_phase=alpha_phase, bandwidth_factor=bandwidth_factor)
        z = torch.linspace(0.0, 1.0, n_steps, dtype=demos.dtype, device=demos.device)
        y0 = demos[:, 0]  # [N, D]
        dy0 = (demos[:, 1] - demos[:, 0]) * (n_steps - 1)
        residual = demos - basis.offset(z, y0, dy0)  # [N, T, D]
        shape = ProMP.from_demos(residual, ridge=ridge, cov_reg=cov_reg, basis=basis)
        return cls(shape, y0.mean(0), dy0.mean(0))

    # -- properties ----------------------------------------------------------------------------------
    @property
    def basis(self) -> ProDMPBasis:
        return self.shape.basis

    @property
    def n_dof(self) -> int:
        return self.shape.n_dof

    @property
    def batch_shape(self) -> torch.Size:
        return V.broadcast_shapes(self.shape.batch_shape, self.y0.shape[:-1], self.dy0.shape[:-1])

    @property
    def dtype(self) -> torch.dtype:
        return self.shape.dtype

    @property
    def device(self) -> torch.device:
        return self.shape.device

    def to(self, device=None, dtype=None) -> ProDMP:
        """A copy on another device and/or in another floating dtype."""
        device, dtype = V.device_and_dtype(device, dtype)
        return type(self)(
            self.shape.to(device, dtype),
            self.y0.to(device=device, dtype=dtype),
            self.dy0.to(device=device, dtype=dtype),
        )

    def state_dict(self) -> dict:
        """Everything that defines this ProDMP (its weights' :meth:`ProMP.state_dict <hvmp.ProMP.state_dict>`,
        the basis included, and the initial state); load with :meth:`from_state_dict`."""
        return {"shape": self.shape.state_dict(), "y0": self.y0, "dy0": self.dy0}

    @classmethod
    def from_state_dict(cls, state: dict) -> ProDMP:
        """The ProDMP that :meth:`state_dict` described; a missing entry raises ``KeyError`` naming it."""
        missing = [key for key in ("shape", "y0", "dy0") if key not in state]
        if missing:
            raise KeyError(f"not a ProDMP state_dict: missing {missing}")
        return cls(ProMP.from_state_dict(state["shape"]), state["y0"], state["dy0"])

    def __getitem__(self, index) -> ProDMP:
        """Index the batch dimensions, e.g. ``prodmp[3]`` or ``prodmp[mask]``."""
        batch = self.batch_shape
        if not batch:
            raise IndexError("this ProDMP has no batch dimensions to index")
        index = V.batch_index(index, len(batch), "ProDMP")
        shape = self.shape.expand_batch(batch)  # a batch from the initial state alone: the weights' too
        d = self.n_dof
        return type(self)(shape[index], self.y0.expand(*batch, d)[index], self.dy0.expand(*batch, d)[index])

    # -- decoding ------------------------------------------------------------------------------------
    def offset(self, z) -> torch.Tensor:
        """The initial-state term at phases ``z [*Bz, n_z]``: [*B, n_z, n_dof]."""
        return self.basis.offset(self.shape.check_phases(z, owner=self), self.y0, self.dy0)

    def mean(self, z) -> torch.Tensor:
        """Mean trajectory at phases ``z``.

        Parameters
        ----------
        z : tensor, shape (*Bz, n_z)
            Phases in [0, 1]; ``Bz`` broadcasts with the batch shape.

        Returns
        -------
        mean : tensor, shape (*B, n_z, n_dof)
        """
        z = self.shape.check_phases(z, owner=self)
        # one GEMM for the weights and the initial state: [w; g; y0; dy0] against the basis beside c(z)
        mean_w, y0, dy0 = self.shape.mean_w, self.y0, self.dy0
        batch = V.broadcast_shapes(mean_w.shape[:-2], y0.shape[:-1], dy0.shape[:-1])
        d = self.n_dof
        initial = torch.stack([V.expand_to(y0, (*batch, d)), V.expand_to(dy0, (*batch, d))], -1)
        weights = torch.cat(
            [V.expand_to(mean_w, (*batch, *mean_w.shape[-2:])), initial], -1
        )  # [*B, D, K + 3]
        if 1 < z.dim() <= weights.dim() - 1 and z.shape[:-1].numel() == 1:
            # one grid with leading ones that the batch absorbs ([1, n_z], the environment's layout at one
            # trajectory): the shared grid's single GEMM gives the same values and shape
            z = z.reshape(z.shape[-1])
        if z.dim() > 1 and not needs_grad(z, weights):  # a grid per trajectory: its basis by chunks
            out = decode_t_rows(self.basis.with_initial, z, weights)
            if out is not None:
                return out.transpose(-1, -2)
        return decode(self.basis.with_initial(z), weights)

    def cov(self, z, observation_noise: bool = True) -> torch.Tensor:
        """Covariance at phases ``z`` (all of it from the weights; the initial state is deterministic),
        shape (*B, n_z, n_dof, n_dof)."""
        return self._batched(self.shape.cov(z, observation_noise=observation_noise))

    def _batched(self, cov: torch.Tensor) -> torch.Tensor:
        """``cov [*B', n_z, D, D]`` expanded (a view) to this ProDMP's batch shape, which a batched initial
        state can give it beyond the shape's."""
        return cov.expand(*V.broadcast_shapes(cov.shape[:-3], self.batch_shape), *cov.shape[-3:])

    def time_derivative(self, z, order: int = 1, rate=1.0, rate_derivative=0.0):
        """Mean and covariance of the velocity (``order=1``) or acceleration (``order=2``) in time, for phases
        moving at ``rate = dz/dt`` (see :meth:`ProMP.time_derivative <hvmp.ProMP.time_derivative>`); the
        initial-state term adds ``rate c'`` or ``rate^2 c'' + rate_derivative c'`` to the mean."""
        mean, cov = self.shape.time_derivative(z, order, rate, rate_derivative)
        cov = self._batched(cov)
        z = self.shape.check_phases(z, owner=self)
        first = self.basis.offset(z, self.y0, self.dy0, order=1)
        if order == 1:
            return mean + V.as_tensor(rate, "rate", like=z).unsqueeze(-1) * first, cov
        second = self.basis.offset(z, self.y0, self.dy0, order=2)
        rate = V.as_tensor(rate, "rate", like=z).unsqueeze(-1)
        rate_derivative = V.as_tensor(rate_derivative, "rate_derivative", like=z).unsqueeze(-1)
        return mean + rate.square() * second + rate_derivative * first, cov

    def sample(self, n: int, z, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``n`` trajectories (see :meth:`ProMP.sample <hvmp.ProMP.sample>`), shape (n, *B, n_z, n_dof)."""
        return V.add_to_samples(self.offset(z), self.shape.sample(n, z, generator=generator))

    def mahalanobis(self, z, y, cov_extra=None) -> torch.Tensor:
        """Squared Mahalanobis distance of ``y [*B, n, n_dof]`` from the marginal at ``z [*B, n]``."""
        cov = self.cov(z)
        if cov_extra is not None:
            cov = cov + cov_extra
        return mahalanobis(y, self.mean(z), cov, squared=True)

    # -- conditioning ----------------------------------------------------------------------------------
    def condition(self, z_via, y_via, cov_via=None) -> ProDMP:
        """Condition the weights and goal on via points (Gaussian conditioning; the model is linear in them).

        Every basis function vanishes at z = 0, where the trajectory is ``y0`` whatever the weights: a via point
        there sets the initial position instead (as :meth:`condition_initial` does; several at z = 0 are
        averaged), so a segment that starts where the particle is starts there. The other via points are then
        conditioned on from that initial state.

        Parameters
        ----------
        z_via : tensor, shape (*B, n_via)
        y_via : tensor, shape (*B, n_via, n_dof)
        cov_via : tensor, shape (*B, n_via, n_dof, n_dof), optional

        Returns
        -------
        ProDMP
            Batch shape ``broadcast(self.batch_shape, B)``; the initial velocity unchanged.
        """
        z_via, y_via, cov_via = self.shape.check_via(z_via, y_via, cov_via)
        # On a GPU (and under torch.compile) a where over the batch, not a host sync on whether any via point
        # is at z = 0; on the CPU that check is cheaper than the where's six operations it usually skips (a few
        # via points are read in Python)
        known = z_via.device.type == "cpu" and not torch.compiler.is_compiling()
        rows = V.few_rows(z_via) if known else None
        if not known or (any(0.0 in row for row in rows) if rows is not None else bool((z_via == 0).any())):
            at_start = (z_via == 0).to(y_via.dtype).unsqueeze(-1)  # [*B, n_via, 1]
            count = at_start.sum(-2)  # [*B, 1]
            y0 = torch.where(count > 0, (y_via * at_start).sum(-2) / count.clamp_min(1), self.y0)
            # y0 is a parameter, not part of the weight distribution: earlier via points were solved for the
            # current one, and a new start would move the trajectory under them (chained != joint)
            if (
                self.shape._downdate is not None
                and (known or (V.enabled() and not torch.compiler.is_compiling()))
                and bool((y0 != self.y0).any())
            ):
                raise ValueError(
                    "z_via has a via point at z = 0, which sets the initial position y0, but this ProDMP is "
                    "conditioned already: its earlier via points were solved for the current y0 and would "
                    "move. Condition on all via points in one call, or put the one at z = 0 in the first call"
                )
        else:  # the shape the where gives: the via points' batch and the initial state's
            batch = V.broadcast_shapes(z_via.shape[:-1], y_via.shape[:-2], self.y0.shape[:-1])
            y0 = V.expand_to(self.y0, (*batch, self.n_dof))
        # a few via points: the basis and the initial-state functions in one evaluation, in the solve dtype
        # (they share an exponential; some twenty dispatched calls fewer than evaluating them apart, each of
        # which costs more than its arithmetic there); the initial-state term is one matmul either way
        wide = self.shape.solve_dtype
        wide_z = z_via.to(wide)
        if wide_z.numel() <= self.basis._SMALL:  # [*B, V, K + 1], [*B, V, 2]
            phi, fns = self.basis.with_initial(wide_z).split([self.basis.n_basis, 2], -1)
        else:  # thousands: the basis alone, as via_terms wants it (its batch-last path evaluates its own)
            phi, fns = None, self.basis.initial(wide_z)
        pair = (y0, self.dy0)
        if y0.shape != self.dy0.shape:
            shape = V.broadcast_shapes(y0.shape, self.dy0.shape)
            pair = (V.expand_to(y0, shape), V.expand_to(self.dy0, shape))
        initial = torch.stack(pair, -2).to(wide)  # [*B, 2, D]
        y_via = y_via.to(wide, memory_format=torch.contiguous_format)
        three = y_via.dim() == fns.dim() == initial.dim() == 3  # a batch of initial states may add dimensions
        if three and y_via.shape[0] == fns.shape[0] == initial.shape[0]:  # one bmm, the residual in it
            target = torch.baddbmm(y_via, fns, initial, alpha=-1.0)
        else:
            target = y_via - fns @ initial  # [*B', V, D], in the solve dtype
        terms = self.shape.via_terms(wide_z, phi=phi)
        return self._unchecked(self.shape.condition_on(z_via, target, cov_via, terms=terms), y0, self.dy0)

    def condition_initial(self, y0, dy0=None) -> ProDMP:
        """The same weight distribution from another initial state.

        Parameters
        ----------
        y0 : tensor, shape (*B, n_dof)
        dy0 : tensor, shape (*B, n_dof), optional
            Default: keep the current initial velocity.
        """
        return type(self)(self.shape, y0, self.dy0 if dy0 is None else dy0)

    def __repr__(self) -> str:
        return (
            f"ProDMP(n_dof={self.n_dof}, basis={self.basis}, batch_shape={tuple(self.batch_shape)}, "
            f"dtype={self.dtype}, device={self.device})"
        )
