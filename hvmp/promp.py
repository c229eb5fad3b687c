"""Probabilistic Movement Primitives (thesis section 2.1.2), batched and differentiable.

A ProMP is a Gaussian over basis weights, ``w ~ N(mu_w, Sigma_w)``, decoded to a trajectory distribution
``y(z) = Phi(z) w + eps``, ``eps ~ N(0, Sigma_y)`` (eqs. 2.5-2.10). Weights are laid out per degree of freedom:
``mean_w`` has shape ``[*B, n_dof, n_basis]`` and the flattened weight vector is dof-major, so ``Sigma_w`` is
``[*B, n_dof * n_basis, n_dof * n_basis]``, the layout of the block-diagonal ``Psi`` of eq. 2.9.

Conditioning (eqs. 2.15-2.18) returns a new ProMP whose batch shape is that of the via points. The posterior
covariance is kept in factored form ``Sigma_w - W W^T`` (``W`` has one column per conditioned scalar), so
conditioning thousands of trajectories only materializes a ``[*B, n_dof * n_basis, n_dof * n_basis]`` matrix
if someone asks for ``cov_w``; ``mean``, ``cov`` and ``sample`` work from the factors directly.

Conditioning always solves in float64 (:data:`SOLVE_DTYPE`), also for float32 primitives, whose results are cast
back: two via points close in phase but apart in space (the sigmoid and exponential phases put macro steps
~1e-3 apart near the goal) make ``S = H Sigma_w H^T`` nearly singular, and in float32 its small eigenvalue drowns
in round-off and the solve's jitter, so the conditioned mean missed the second point by a tenth of the
demonstrations' spread; solved in float64 it hits within ~5e-6. Set ``hvmp.promp.SOLVE_DTYPE = torch.float32``
to solve in float32 again (faster on GPUs with slow float64, with that miss).
"""

from __future__ import annotations

import torch

from hvmp import _linalg
from hvmp import _validation as V
from hvmp._conditioning import (
    FastGain,
    Gain,
    Pending,
    decode,
    decode_t,
    decode_t_rows,
    needs_grad,
    regularized,
)
from hvmp.basis import NormalizedRBF, basis_from_state, basis_state
from hvmp.protocols import Basis
from hvmp.similarity import mahalanobis

__all__ = ["ProMP"]

#: the dtype every conditioning is solved in; float32 primitives keep float32 means, covariances and samples
SOLVE_DTYPE = torch.float64
#: CPU batches up to this many trajectories condition densely, without autograd (:meth:`ProMP._small_cpu_batch`;
#: ``condition(...).mean_w`` at LASA Angle, K = 20, two via points, 1 thread, dense against batch-last: 0.45 against
#: 0.55 ms at B = 64, 0.75 against 0.89 ms at 256, 1.18 against 1.13 ms at 512, 2.12 against 1.88 ms at 1024)
DENSE_MAX_BATCH = 256


def _identity(x: torch.Tensor) -> tuple:
    """A tensor's identity and version: it changes when the tensor is replaced or written in place (inference
    tensors have no version counter; writes to them go unnoticed). None under torch.compile, which cannot
    guard on versions: a primitive built there trusts its prior factor (see ProMP._live_factor)."""
    if torch.compiler.is_compiling():
        return None
    return (id(x), None if x.is_inference() else x._version)


def _solve_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """The dtype a primitive of ``dtype`` on ``device`` conditions in: never narrower than its own, and its own
    on Apple's MPS, which has no float64."""
    if device.type == "mps" or dtype == SOLVE_DTYPE or dtype == torch.float64:
        return dtype
    if dtype == torch.float32 and SOLVE_DTYPE == torch.float64:  # the common case, without a dispatched op
        return SOLVE_DTYPE
    return torch.promote_types(dtype, SOLVE_DTYPE)


def _check_dtype(dtype: torch.dtype) -> None:
    """The phase clip, the conditioning jitter and the pivot floors lie below half precision's resolution:
    results would be silently wrong, so half precision is refused."""
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(
            f"hvmp primitives compute in float32 or float64, got {dtype}; convert the demonstrations or use "
            ".to(dtype=torch.float32)"
        )


def _check_demos(demos) -> torch.Tensor:
    if hasattr(demos, "positions"):  # hvmp.data.Demonstrations
        demos = demos.positions
    if isinstance(demos, (list, tuple)):
        lengths = {len(d) for d in demos}
        if len(lengths) > 1:
            raise ValueError(
                f"demos are ragged (lengths {sorted(lengths)}); resample them to a common phase grid first, "
                "e.g. hvmp.data.Demonstrations.from_ragged(demos, n_steps=...)"
            )
        demos = torch.stack([torch.as_tensor(d) for d in demos])
    demos = V.as_tensor(demos, "demos")
    if demos.dim() != 3:
        raise ValueError(f"demos must have shape [n_demos, n_steps, n_dof], got {tuple(demos.shape)}")
    _check_dtype(demos.dtype)
    n_demos = demos.shape[0]
    if n_demos < 2:
        raise ValueError(
            "demos holds a single demonstration; the weight covariance needs at least two "
            "(add demonstrations, or build the primitive from a ProMP(basis, mean_w, cov_w) with a covariance "
            "of your choice: VMP(shape, knot_z, knot_y), ProDMP(shape, y0, dy0))"
        )
    if not bool(torch.isfinite(demos).all()):
        raise ValueError("demos contains NaN or inf")
    return demos


#: classes whose instances passed the Basis protocol check
_BASIS_CLASSES: set[type] = set()


class ProMP:
    """A (batch of) ProMP(s).

    Parameters
    ----------
    basis : NormalizedRBF
        Basis over phase; K = ``basis.n_basis``.
    mean_w : tensor, shape (*B, n_dof, K)
        Weight mean.
    cov_w : tensor, shape (*Bc, n_dof * K, n_dof * K)
        Weight covariance (prior part). ``Bc`` broadcasts with ``B``.
    obs_cov : tensor, shape (n_dof, n_dof), optional
        Observation noise ``Sigma_y`` of eq. 2.10, added by :meth:`cov` and used by :meth:`mahalanobis`.
        Default: zero.
    downdate : tensor, shape (*B, n_dof * K, M), optional
        Posterior factor ``W``: the weight covariance is ``cov_w - W W^T``. Built by :meth:`condition`.

    Examples
    --------
    >>> import torch
    >>> from hvmp import ProMP
    >>> from hvmp.data import load_lasa
    >>> demos = load_lasa("Angle").standardize().positions            # [7, 1000, 2]
    >>> promp = ProMP.from_demos(demos, n_basis=25)
    >>> z = torch.linspace(0, 1, 200)
    >>> via_z = torch.tensor([[0.0, 0.5]]).expand(4096, 2)              # [4096, 2]
    >>> via_y = promp.mean(via_z) + 0.3 * torch.randn(4096, 2, 2)       # [4096, 2, 2]
    >>> promp.condition(via_z, via_y).mean(z).shape
    torch.Size([4096, 200, 2])
    """

    def __init__(
        self,
        basis: NormalizedRBF,
        mean_w: torch.Tensor,
        cov_w: torch.Tensor,
        obs_cov: torch.Tensor | None = None,
        downdate: torch.Tensor | None = None,
        prior_factor: tuple[torch.Tensor, float] | None = None,
    ):
        # a runtime protocol check costs ~0.1 ms, as much as conditioning a small batch: once per basis class
        known = type(basis) in _BASIS_CLASSES and hasattr(basis, "n_basis")  # methods are the class's
        if not known and not isinstance(basis, Basis):
            raise TypeError(
                f"basis must have the hvmp.Basis protocol (n_basis, __call__, derivatives), got {type(basis).__name__}"
            )
        _BASIS_CLASSES.add(type(basis))
        mean_w = V.as_tensor(mean_w, "mean_w")
        _check_dtype(mean_w.dtype)
        cov_w = V.as_tensor(cov_w, "cov_w", like=mean_w)
        if mean_w.dim() < 2 or mean_w.shape[-1] != basis.n_basis:
            raise ValueError(
                f"mean_w must have shape [*B, n_dof, {basis.n_basis}], got {tuple(mean_w.shape)}"
            )
        n = mean_w.shape[-2] * basis.n_basis
        if cov_w.dim() < 2 or cov_w.shape[-2:] != (n, n):
            raise ValueError(f"cov_w must have shape [*B, {n}, {n}], got {tuple(cov_w.shape)}")
        if obs_cov is None:
            obs_cov = torch.zeros(
                mean_w.shape[-2], mean_w.shape[-2], dtype=mean_w.dtype, device=mean_w.device
            )
        obs_cov = V.as_tensor(obs_cov, "obs_cov", like=mean_w)
        if obs_cov.shape != (mean_w.shape[-2],) * 2:
            raise ValueError(f"obs_cov must have shape [n_dof, n_dof], got {tuple(obs_cov.shape)}")
        if downdate is not None and not isinstance(downdate, Pending):
            # a conditioned primitive's factor is kept as solved, in the solve dtype (state_dict, to, indexing)
            wide = _solve_dtype(mean_w.dtype, mean_w.device)
            if isinstance(downdate, torch.Tensor) and downdate.dtype == wide:
                downdate = V.as_tensor(downdate, "downdate", like=mean_w.to(wide))
            else:
                downdate = V.as_tensor(downdate, "downdate", like=mean_w)
            if downdate.shape[-2] != n:
                raise ValueError(f"downdate must have shape [*B, {n}, M], got {tuple(downdate.shape)}")
        if prior_factor is not None:
            factor, lam = prior_factor
            factor = V.as_tensor(factor, "prior_factor", like=mean_w)
            if factor.dim() != 2 or factor.shape[0] != n or cov_w.dim() != 2:
                raise ValueError(f"prior_factor must be ([{n}, R], lam) for an unbatched cov_w")
            prior_factor = (factor, float(lam))
        self._assign(basis, mean_w, cov_w, obs_cov, downdate, prior_factor)

    @classmethod
    def _unchecked(cls, basis, mean_w, cov_w, obs_cov, downdate, prior_factor) -> ProMP:
        """A ProMP of parts that already passed ``__init__``'s checks as one (a conditioning's result: a new
        weight mean of the prior's dtype and device, batched as the via points broadcast with it, and the
        prior's other parts). Those checks cost as much as the arithmetic of conditioning a few trajectories. A
        subclass with its own ``__init__`` gets it called, as before."""
        if cls.__init__ is not ProMP.__init__:
            return cls(basis, mean_w, cov_w, obs_cov, downdate, prior_factor=prior_factor)
        self = cls.__new__(cls)
        self._assign(basis, mean_w, cov_w, obs_cov, downdate, prior_factor)
        return self

    def _assign(self, basis, mean_w, cov_w, obs_cov, downdate, prior_factor) -> None:
        self.basis = basis
        self.mean_w = mean_w
        self._prior_cov_w = cov_w
        self.obs_cov = obs_cov
        self._downdate = downdate
        self._cov_w: torch.Tensor | None = None if downdate is not None else cov_w
        #: optional exact structure of the prior, ``cov_w = F F^T + lam I``; from_demos sets it (R = n_demos).
        #: It describes prior_cov_w as it was then: _live_factor() drops it once that tensor changed.
        self._prior_factor = prior_factor
        self._factor_of = None if prior_factor is None else _identity(cov_w)
        self._sig_k: tuple | None = None  # caches of _rearranged: (source, version, value)
        self._fac_k: tuple | None = None
        self._fac_d: tuple | None = None
        self._wide_copy: ProMP | None = None
        self._wide_key: tuple | None = None

    # -- construction --------------------------------------------------------------------------------
    @classmethod
    def from_demos(
        cls,
        demos,
        n_basis: int = 20,
        ridge: float = 1e-6,
        cov_reg: float = 1e-4,
        width: float | None = None,
        width_factor: float = 0.7,
        margin: float = 0.0,
        basis: Basis | None = None,
    ) -> ProMP:
        """Learn a ProMP from demonstrations sampled on a uniform phase grid.

        Each demonstration is fitted by ridge regression (eq. 2.6); the weights' sample mean and covariance
        (across DoFs, unbiased) define the distribution. With fewer demonstrations than weights the sample
        covariance is singular, so ``cov_reg * I`` is added: a weight standard deviation of ``sqrt(cov_reg)``
        (0.01 in standardized units by default) in every direction the demonstrations do not span.
        ``obs_cov`` is the per-DoF variance of the fit residuals.

        Parameters
        ----------
        demos : tensor, shape (n_demos, n_steps, n_dof), or Demonstrations
            At least two demonstrations; step ``i`` is taken at phase ``i / (n_steps - 1)``.
        n_basis : int
            Basis functions per DoF.
        ridge : float
            Ridge regularizer lambda of eq. 2.6.
        cov_reg : float
            Diagonal regularizer added to the weight covariance (see above).
        width, width_factor, margin
            Passed to :class:`~hvmp.basis.NormalizedRBF`.
        basis : Basis, optional
            Any basis with the :class:`hvmp.Basis` protocol instead of ``NormalizedRBF(n_basis, ...)`` (the
            four arguments above are then unused).
        """
        demos = _check_demos(demos)
        if not ridge >= 0:
            raise ValueError(f"ridge must be non-negative, got {ridge!r}")
        if not cov_reg >= 0:
            raise ValueError(f"cov_reg must be non-negative, got {cov_reg!r}")
        if basis is None:
            basis = NormalizedRBF(n_basis, width=width, width_factor=width_factor, margin=margin)
        mean_w, cov_w, obs_cov, factor = _fit_weights(demos, basis, ridge, cov_reg)
        return cls(basis, mean_w, cov_w, obs_cov, prior_factor=(factor, cov_reg))

    # -- properties ----------------------------------------------------------------------------------
    @property
    def prior_cov_w(self) -> torch.Tensor:
        """The prior weight covariance, shape (*B, n_dof * K, n_dof * K)."""
        return self._prior_cov_w

    @prior_cov_w.setter
    def prior_cov_w(self, value: torch.Tensor) -> None:
        # another covariance (e.g. made trainable): the low-rank structure of the old one no longer holds
        self._prior_cov_w, self._prior_factor, self._factor_of = value, None, None
        self._cov_w = value if self._downdate is None else None

    def _live_factor(self, grad_ok: bool = False):
        """The prior factor ``(F, lam)`` where it still describes :attr:`prior_cov_w`, else None: not after that
        tensor changed in place (an optimizer step on it), and, unless ``grad_ok``, not while autograd records
        it (gradients must reach ``prior_cov_w`` itself, which the factor's products never read)."""
        if self._prior_factor is None:
            return None
        cov = self._prior_cov_w
        if not grad_ok and cov.requires_grad and torch.is_grad_enabled():
            return None
        if self._factor_of is not None and _identity(cov) not in (self._factor_of, None):
            return None
        return self._prior_factor

    @property
    def n_dof(self) -> int:
        return self.mean_w.shape[-2]

    @property
    def solve_dtype(self) -> torch.dtype:
        """The dtype this primitive conditions in (:data:`SOLVE_DTYPE`, or its own where that is wider or the
        device has no float64): what :meth:`via_terms` computes in."""
        return _solve_dtype(self.mean_w.dtype, self.mean_w.device)

    @property
    def n_weights(self) -> int:
        return self.mean_w.shape[-2] * self.mean_w.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        mean, cov, pending = self.mean_w.shape[:-2], self._prior_cov_w.shape[:-2], self._downdate
        if pending is None:
            return V.broadcast_shapes(mean, cov)
        return V.broadcast_shapes(mean, cov, pending.shape[:-2])

    @property
    def dtype(self) -> torch.dtype:
        return self.mean_w.dtype

    @property
    def device(self) -> torch.device:
        return self.mean_w.device

    @property
    def downdate(self) -> torch.Tensor | None:
        """The posterior factor ``W`` [*B, n_dof * K, M] with ``cov_w = prior_cov_w - W W^T`` (None: prior)."""
        if isinstance(self._downdate, Pending):
            # resolved (and cached) by the pending conditioning itself, which stays the record that sample()
            # replays: overwriting it here would silently make samples non-reparameterized. It is solved in
            # SOLVE_DTYPE; the public factor is in this primitive's dtype.
            return self._downdate.resolve().to(self.dtype)
        return None if self._downdate is None else self._downdate.to(self.dtype)

    def _raw_downdate(self) -> torch.Tensor | None:
        """The posterior factor as solved (in the solve dtype): what copies, slices and saved states keep, so
        that conditioning them again meets the factor the prior was downdated with, not a rounded one."""
        if isinstance(self._downdate, Pending):
            return self._downdate.resolve()
        return self._downdate

    def _wide(self) -> ProMP:
        """This primitive in :data:`SOLVE_DTYPE` for conditioning (itself when already in it; cached).

        It shares the pending conditionings, whose factors stay in the wide dtype, so a chain of conditionings
        never rounds its downdate to float32 in between.
        """
        mean_w, cov_w = self.mean_w, self.prior_cov_w
        wide = _solve_dtype(mean_w.dtype, mean_w.device)
        if wide == mean_w.dtype:
            return self
        live = self._live_factor()  # none while autograd records cov_w: the twin then casts cov_w itself
        factor = None if live is None else live[0]
        # rebuilt when a source changed in place (an optimizer step on nn.Parameters) and, under autograd, on
        # every call, so that gradients reach the primitive's own tensors through a fresh cast; under
        # torch.compile on every call too (tensor versions cannot be guarded on, and the casts fuse)
        fresh = (
            torch.compiler.is_compiling()
            or V.needs_grad(mean_w, cov_w, factor)
            or mean_w.is_inference()  # made under inference_mode: no version counter
            or cov_w.is_inference()
            or (factor is not None and factor.is_inference())
        )
        # the sources' identities in the key, not only their versions: a replaced tensor starts at version 0
        # too (writes through .data or NumPy views bump no version; rebuild the primitive after those). The key
        # compares ids and versions, one tuple of ints (the environment conditions the same prior every step);
        # the sources are held beside it, so that no new tensor can take a freed one's id while it is kept.
        key = (
            None
            if fresh
            else (
                wide,
                id(mean_w),
                mean_w._version,
                id(cov_w),
                cov_w._version,
                id(factor),
                -1 if factor is None else factor._version,
            )
        )
        if fresh or self._wide_key is None or key != self._wide_key[0]:

            def up(x):
                return None if x is None else x.to(wide)

            downdate = self._downdate if isinstance(self._downdate, Pending) else up(self._downdate)
            cov, wide_factor = up(cov_w), None
            if factor is not None:
                # rebuilt from the factor: the rounded float32 matrix differs from F F^T + lam I by ~1e-8, and a
                # chained conditioning that mixes the two (prior S minus the fast path's downdate) turns indefinite
                f, lam = up(factor), live[1]
                cov = f @ f.T + lam * torch.eye(f.shape[0], dtype=wide, device=f.device)
                wide_factor = (f, lam)
            self._wide_copy = type(self)(
                self.basis,
                up(mean_w),
                cov,
                up(self.obs_cov),
                downdate,
                prior_factor=wide_factor,
            )
            self._wide_key = None if fresh else (key, (mean_w, cov_w, factor))
        return self._wide_copy

    @property
    def cov_w(self) -> torch.Tensor:
        """Weight covariance, shape (*B, n_dof * K, n_dof * K) (materialized on first access)."""
        # rebuilt when it was cached under no_grad and autograd would record it now (see _conditioning.stale)
        if self._cov_w is None or (not self._cov_w.requires_grad and self._downdate_needs_grad()):
            w = self.downdate
            cov = self.prior_cov_w - w @ w.transpose(-1, -2)
            self._cov_w = 0.5 * (cov + cov.transpose(-1, -2))
        return self._cov_w

    def _downdate_needs_grad(self) -> bool:
        """Whether autograd would record the posterior covariance now (False for a prior)."""
        pending = self._downdate
        if pending is None:
            return False
        sources = pending.needs_grad() if isinstance(pending, Pending) else needs_grad(pending)
        return sources or needs_grad(self.prior_cov_w)

    def to(self, device=None, dtype=None) -> ProMP:
        """A copy on another device and/or in another floating dtype (``promp.to(torch.float64)`` works too)."""
        device, dtype = V.device_and_dtype(device, dtype)

        def move(x):
            return None if x is None else x.to(device=device, dtype=dtype)

        mean_w = move(self.mean_w)
        cov, factor, live = move(self.prior_cov_w), None, self._live_factor(grad_ok=True)
        if live is not None:
            f, lam = move(live[0]), live[1]
            # the covariance rebuilt from the factor in the new dtype, as the conditioning's own copy does: a
            # rounded float32 matrix next to a float64 factor makes a later conditioning's system indefinite
            cov = f @ f.T + lam * torch.eye(f.shape[0], dtype=f.dtype, device=f.device)
            factor = (f, lam)
        wide = _solve_dtype(mean_w.dtype, mean_w.device)  # kept as solved: never narrower than the new solve
        # a pending conditioning's record of its via points moves along, so samples stay pathwise
        if isinstance(self._downdate, Pending):
            raw = self._downdate.map(lambda x, _: x.to(device=mean_w.device, dtype=wide))
        else:
            raw = None if self._downdate is None else self._downdate.to(device=mean_w.device, dtype=wide)
        return type(self)(self.basis, mean_w, cov, move(self.obs_cov), raw, prior_factor=factor)

    def state_dict(self) -> dict:
        """Everything that defines this ProMP, as plain tensors and numbers (``torch.save`` it; load with
        ``ProMP.from_state_dict(torch.load(path, weights_only=True))``). Conditioned ones keep their
        posterior factor, so a loaded one decodes and conditions exactly like the original."""
        factor = self._live_factor(grad_ok=True)
        return {
            "basis": basis_state(self.basis),  # TypeError for a basis class not registered for saving
            "mean_w": self.mean_w,
            "prior_cov_w": self.prior_cov_w,
            "obs_cov": self.obs_cov,
            "downdate": self._raw_downdate(),  # as solved (float64 for a float32 primitive)
            "prior_factor": None if factor is None else factor[0],
            "prior_lam": None if factor is None else factor[1],
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> ProMP:
        """The ProMP that :meth:`state_dict` described; a missing entry raises ``KeyError`` naming it."""
        missing = [key for key in ("basis", "mean_w", "prior_cov_w", "obs_cov") if key not in state]
        if missing:
            raise KeyError(f"not a ProMP state_dict: missing {missing}")
        basis = basis_from_state(state["basis"])
        factor = state.get("prior_factor")
        return cls(
            basis,
            state["mean_w"],
            state["prior_cov_w"],
            state["obs_cov"],
            state.get("downdate"),
            prior_factor=None if factor is None else (factor, state["prior_lam"]),
        )

    def expand_batch(self, batch) -> ProMP:
        """This ProMP with its batched tensors expanded (views) to the batch shape ``batch``, which must
        broadcast with its own; itself where it has that batch shape already. VMP and ProDMP index their shape
        term through it when their batch comes from their other tensors."""
        if self.batch_shape == batch:
            return self
        shared_cov = self.prior_cov_w.dim() == 2
        return type(self)(
            self.basis,
            self.mean_w.expand(*batch, *self.mean_w.shape[-2:]),
            self.prior_cov_w if shared_cov else self.prior_cov_w.expand(*batch, *self.prior_cov_w.shape[-2:]),
            self.obs_cov,
            self._mapped_downdate(lambda x, tail: x.expand(*batch, *x.shape[x.dim() - tail :])),
            prior_factor=self._live_factor(grad_ok=True) if shared_cov else None,
        )

    def _mapped_downdate(self, take):
        """The downdate as solved with ``take(x, n_trailing)`` applied to its batched tensors: a pending
        conditioning's whole record (:meth:`Pending.map`), so that copies still sample pathwise."""
        if isinstance(self._downdate, Pending):
            return self._downdate.map(take)
        return None if self._downdate is None else take(self._downdate, 2)

    def __getitem__(self, index) -> ProMP:
        """Index the batch dimensions, e.g. ``promp[3]`` or ``promp[mask]``."""
        batch = self.batch_shape
        if not batch:
            raise IndexError("this ProMP has no batch dimensions to index")

        index = V.batch_index(index, len(batch), type(self).__name__)

        def take(x, tail=2):
            return x.expand(*batch, *x.shape[x.dim() - tail :])[index]

        shared_cov = self.prior_cov_w.dim() == 2
        cov = self.prior_cov_w if shared_cov else take(self.prior_cov_w)
        factor = self._live_factor(grad_ok=True) if shared_cov else None
        return type(self)(
            self.basis, take(self.mean_w), cov, self.obs_cov, self._mapped_downdate(take), prior_factor=factor
        )

    # -- decoding ------------------------------------------------------------------------------------
    # -- the conditioning interface: what primitives built on a ProMP (VMP's f, ProDMP's forcing weights) use
    def check_phases(self, z, name: str = "z", owner=None) -> torch.Tensor:
        """``z`` as a tensor of this primitive's dtype and device, shape ``[*B, n_z]``; ``ValueError`` naming
        ``name`` for a scalar, for a grid batch that does not broadcast with the batch shape of ``owner``
        (default: this primitive; VMP and ProDMP pass themselves), and (with :func:`hvmp.validation` on) for
        phases outside [0, 1]."""
        z = V.as_tensor(z, name, like=self.mean_w)
        if z.dim() == 0:
            raise ValueError(f"{name} must have shape [*B, n_z] (or [n_z]), got a scalar; use z.reshape(1)")
        if z.dim() > 1 and z.shape[:-1].numel() != 1:  # leading ones ([1, n_z]) broadcast with any batch
            batch = (self if owner is None else owner).batch_shape
            try:
                V.broadcast_shapes(z.shape[:-1], batch)
            except RuntimeError:
                raise ValueError(
                    f"{name} has shape {tuple(z.shape)}: its batch {tuple(z.shape[:-1])} does not broadcast with "
                    f"the primitive's batch shape {tuple(batch)}; pass [n_z] for one grid shared by the batch"
                ) from None
        V.check_phase_range(z, name)
        return z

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
        z = self.check_phases(z)
        if 1 < z.dim() <= self.mean_w.dim() - 1 and z.shape[:-1].numel() == 1:
            # one grid with leading ones that the batch absorbs ([1, n_z], the environment's layout at one
            # trajectory): the shared grid's single GEMM gives the same values and shape
            return self._decode(self.basis(z.reshape(z.shape[-1])), self.mean_w)
        if z.dim() > 1 and not needs_grad(z, self.mean_w):  # a grid per trajectory: its basis by chunks
            out = decode_t_rows(self.basis, z, self.mean_w)
            if out is not None:
                return out.transpose(-1, -2)
        return self._decode(self.basis(z), self.mean_w)  # basis [*Bz, n_z, K]

    # decoding is shared with the conditioning machinery (hvmp._conditioning)
    _decode_t = staticmethod(decode_t)
    _decode = staticmethod(decode)

    def cov(self, z, observation_noise: bool = True) -> torch.Tensor:
        """Per-phase covariance between DoFs at phases ``z``.

        Parameters
        ----------
        z : tensor, shape (*Bz, n_z)
        observation_noise : bool
            Add ``obs_cov`` (the marginal of eq. 2.10); ``False`` gives the covariance of the mean function.

        Returns
        -------
        cov : tensor, shape (*B, n_z, n_dof, n_dof)
        """
        cov = self._cov_of(self.basis(self.check_phases(z)))
        return cov + self.obs_cov if observation_noise else cov

    def _cov_of(self, phi: torch.Tensor) -> torch.Tensor:
        """Per-phase covariance of ``phi w`` for a basis-like map ``phi [*Bz, n_z, K]``: [*B, n_z, D, D]."""
        d, k = self.n_dof, self.basis.n_basis
        sig = self.prior_cov_w.reshape(*self.prior_cov_w.shape[:-2], d, k, d, k)
        cov = torch.einsum("...zk,...dkel,...zl->...zde", phi, sig, phi)
        downdate = self.downdate
        if downdate is not None:
            w = downdate.reshape(*downdate.shape[:-2], d, k, downdate.shape[-1])  # sizes spelled: B may be 0
            pw = torch.einsum("...zk,...dkm->...zdm", phi, w)
            cov = cov - pw @ pw.transpose(-1, -2)
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        # the batch shape of the primitive, whichever of its tensors carries it (a mean batched by y_via alone
        # left the covariance unbatched without autograd and batched with it), as a view
        return V.expand_to(cov, (*V.broadcast_shapes(cov.shape[:-3], self.batch_shape), *cov.shape[-3:]))

    def _derivative_map(self, z, order: int, rate, rate_derivative) -> torch.Tensor:
        """The basis map of the ``order``-th time derivative, ``[*Bz, n_z, K]``: ``rate phi'`` (velocity) or
        ``rate^2 phi'' + rate_derivative phi'`` (acceleration), for phases ``z`` moving at ``rate = dz/dt``."""
        z = self.check_phases(z)
        rate = V.as_tensor(rate, "rate", like=z)
        rate_derivative = V.as_tensor(rate_derivative, "rate_derivative", like=z)
        for name, value in (("rate", rate), ("rate_derivative", rate_derivative)):
            try:  # one value per phase (or fewer, broadcast): the phase function's dz/dt at z
                V.broadcast_shapes(value.shape, z.shape)
            except RuntimeError:
                raise ValueError(
                    f"{name} has shape {tuple(value.shape)}, which does not broadcast with z {tuple(z.shape)}"
                ) from None
            V.check_finite(value, name)
        first = self.basis.derivatives(z, 1)
        if order == 1:
            return rate.unsqueeze(-1) * first
        if order == 2:
            second = self.basis.derivatives(z, 2)
            return rate.square().unsqueeze(-1) * second + rate_derivative.unsqueeze(-1) * first
        raise ValueError(f"order must be 1 (velocity) or 2 (acceleration), got {order!r}")

    def time_derivative(self, z, order: int = 1, rate=1.0, rate_derivative=0.0):
        """Mean and covariance of the trajectory's velocity (``order=1``) or acceleration (``order=2``) in time.

        The trajectory is linear in the weights (eq. 2.5): ``dy/dt = rate phi'(z) w`` with ``rate = dz/dt`` of
        the phase function, and ``d2y/dt2 = (rate^2 phi''(z) + rate_derivative phi'(z)) w``, so both are
        Gaussian with mean ``A mu_w`` and covariance ``A Sigma_w A^T`` (eq. 2.12; without observation noise).

        Parameters
        ----------
        z : tensor, shape (*Bz, n_z)
        order : {1, 2}
        rate, rate_derivative : float or tensor broadcastable to ``z``
            ``dz/dt`` and ``d2z/dt2`` at each phase (1 and 0: time is phase).

        Returns
        -------
        mean : tensor, shape (*B, n_z, n_dof)
        cov : tensor, shape (*B, n_z, n_dof, n_dof)
        """
        a = self._derivative_map(z, order, rate, rate_derivative)
        return self._decode(a, self.mean_w), self._cov_of(a)

    def sample(self, n: int, z, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``n`` trajectories (noise-free mean functions of sampled weights), by pathwise conditioning.

        A prior sample of the weights is drawn through the prior's factor and then corrected by every
        conditioning this primitive went through (Matheron's rule, ``w <- w + U S^-1 (y - H w - v)`` with
        ``v`` the via points' noise), so a sample is a smooth function of ``z_via``, ``y_via`` and
        ``cov_via`` for fixed random numbers: with a fixed ``generator`` samples are reparameterized, and
        their gradients are exact. The distribution is exactly the conditioned one (eqs. 2.15-2.18).
        A primitive built from an explicit ``downdate`` (a loaded state) has no record of its via points;
        its samples use a root of its covariance instead (distributed alike, but not smooth in anything).

        Returns
        -------
        y : tensor, shape (n, *B, n_z, n_dof)
        """
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        phi = self.basis(self.check_phases(z))
        steps = []  # the conditionings to replay, newest first
        base = self._downdate
        while isinstance(base, Pending):
            steps.append(base)
            base = base.old
        if base is not None:
            base = base.to(self.dtype)  # a plain factor is kept in the solve dtype; the draw is in ours
        prior_cov = self.prior_cov_w if base is None else self.prior_cov_w - base @ base.transpose(-1, -2)
        # every draw has the full batch shape: batch elements never share random numbers
        draws = (n, *self.batch_shape)
        dev = self._prior_deviation(draws, prior_cov, exact_prior=base is None, generator=generator)
        for step in reversed(steps):
            dev = step.correct(dev, draws, generator, self.dtype)  # in SOLVE_DTYPE from here on
        w = self.mean_w.reshape(*self.mean_w.shape[:-2], self.n_weights, 1) + dev.to(self.dtype)
        w = w.reshape(*w.shape[:-2], self.n_dof, self.basis.n_basis)
        return self._decode(phi, w)

    def _prior_deviation(self, draws: tuple[int, ...], cov, *, exact_prior: bool, generator) -> torch.Tensor:
        """Draws of ``N(0, cov)`` over the weights, ``[*draws, DK, 1]`` (``draws = (n, *B)``)."""
        opts = {"dtype": self.dtype, "device": self.device, "generator": generator}
        live = self._live_factor() if exact_prior else None
        if live is not None:
            factor, lam = live  # Sigma_w = F F^T + lam I: exact, no factorization
            eps_f = torch.randn(*draws, factor.shape[-1], 1, **opts)
            eps_n = torch.randn(*draws, factor.shape[0], 1, **opts)
            return factor @ eps_f + lam**0.5 * eps_n
        eps = torch.randn(*draws, self.n_weights, 1, **opts)
        if exact_prior:
            return _linalg.jittered_cholesky(cov) @ eps
        # eigh, not Cholesky: a covariance downdated by exact via points is only semi-definite
        evals, evecs = torch.linalg.eigh(0.5 * (cov + cov.transpose(-1, -2)))
        return (evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)) @ eps

    def mahalanobis(self, z, y, cov_extra=None) -> torch.Tensor:
        """Squared Mahalanobis distance of points ``y`` from the marginal at phases ``z``.

        Parameters
        ----------
        z : tensor, shape (*B, n)
        y : tensor, shape (*B, n, n_dof)
        cov_extra : tensor, shape (*B, n, n_dof, n_dof), optional
            Uncertainty of the points themselves (``Sigma_via`` of eq. 2.30).

        Returns
        -------
        d2 : tensor, shape (*B, n)
        """
        cov = self.cov(z)
        if cov_extra is not None:
            cov = cov + cov_extra
        return mahalanobis(y, self.mean(z), cov, squared=True)

    # -- conditioning ----------------------------------------------------------------------------------
    def check_via(self, z_via, y_via, cov_via=None):
        """Via points as tensors of this primitive's dtype, ``cov_via`` broadcast to ``[*B, n_via, D, D]``;
        ``ValueError`` naming the argument for a bad shape or value (see :meth:`condition`)."""
        z_via = V.as_tensor(z_via, "z_via", like=self.mean_w)
        y_via = V.as_tensor(y_via, "y_via", like=self.mean_w)
        if z_via.dim() < 1:
            raise ValueError("z_via must have shape [*B, n_via], got a scalar; use z_via.reshape(1)")
        if y_via.dim() < 2 or y_via.shape[-1] != self.n_dof:
            raise ValueError(
                f"y_via must have shape [*B, n_via, {self.n_dof}] matching z_via {tuple(z_via.shape)}, "
                f"got {tuple(y_via.shape)}"
            )
        # batch dimensions broadcast as in torch, also across ranks: phases shared by a batch of positions
        # (z_via [V], y_via [B, V, D]) or one set of positions at a batch of phases
        extra = (y_via.dim() - 2) - (z_via.dim() - 1)
        if extra > 0:
            z_via = z_via.reshape(*(1,) * extra, *z_via.shape)
        elif extra < 0:
            y_via = y_via.reshape(*(1,) * -extra, *y_via.shape)
        try:
            V.broadcast_shapes(z_via.shape, y_via.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"z_via {tuple(z_via.shape)} and y_via {tuple(y_via.shape)} disagree on [*B, n_via]"
            ) from None
        if z_via.shape[-1] == 0 or y_via.shape[-2] == 0:
            raise ValueError(
                f"z_via {tuple(z_via.shape)} and y_via {tuple(y_via.shape)} hold no via point (n_via = 0); "
                "condition on at least one, or use the primitive itself"
            )
        V.check_phase_range(z_via, "z_via")
        V.check_finite(y_via, "y_via")
        if cov_via is not None:
            cov_via = V.as_tensor(cov_via, "cov_via", like=self.mean_w)
            if cov_via.dim() == 2:  # one covariance for every via point
                cov_via = cov_via.expand(z_via.shape[-1], *cov_via.shape)
            if cov_via.dim() < 3 or cov_via.shape[-2:] != (self.n_dof, self.n_dof):
                raise ValueError(
                    f"cov_via must have shape [*B, n_via, {self.n_dof}, {self.n_dof}], got {tuple(cov_via.shape)}"
                )
            try:  # its via axis n_via (or 1), its batch broadcasting with the via points'
                V.broadcast_shapes(cov_via.shape[:-2], y_via.shape[:-1])
            except RuntimeError:
                raise ValueError(
                    f"cov_via {tuple(cov_via.shape)} does not match the via points (z_via {tuple(z_via.shape)}, "
                    f"y_via {tuple(y_via.shape)}): expected [*B, n_via, {self.n_dof}, {self.n_dof}] with "
                    f"n_via = {z_via.shape[-1]} (or 1), or one [{self.n_dof}, {self.n_dof}] for all"
                ) from None
            V.check_finite(cov_via, "cov_via")
            V.check_psd(cov_via, "cov_via")
        return z_via, y_via, cov_via

    def condition(self, z_via, y_via, cov_via=None) -> ProMP:
        """Condition on via points (all at once, eqs. 2.15-2.18).

        Parameters
        ----------
        z_via : tensor, shape (*B, n_via)
            Phases of the via points, in [0, 1]. Two via points may share (nearly) the same phase.
        y_via : tensor, shape (*B, n_via, n_dof)
            Positions the trajectory must pass through.
        cov_via : tensor, shape (*B, n_via, n_dof, n_dof), optional
            Uncertainty of each via point (``Sigma_y^*``); ``None`` means an exact via point. A relative jitter
            (1e-12 of the mean prior variance at the via points, in the solve dtype :data:`SOLVE_DTYPE`; 1e-6
            where the solve runs in float32) keeps the solve regular even then.

        Returns
        -------
        ProMP
            Batch shape ``broadcast(self.batch_shape, B)``. Its mean passes through every via point.
        """
        z_via, y_via, cov_via = self.check_via(z_via, y_via, cov_via)
        return self.condition_on(z_via, y_via, cov_via)

    def via_terms(self, z_via, phi: torch.Tensor | None = None) -> Gain:
        """What conditioning at phases ``z_via`` needs: the basis there, ``S = H Sigma_w H^T`` and products
        with the cross-covariance ``U = Sigma_w H^T`` (``H`` is the observation matrix of eq. 2.9).
        In the solve dtype: :data:`SOLVE_DTYPE`, or the primitive's own where that is wider (or on MPS)
        (:attr:`solve_dtype`). ``phi``: the basis at ``z_via`` in that dtype, ``[*B, n_via, K]``, where the
        caller evaluated it already (ProDMP does, beside its initial-state functions); the batch-last path for
        a shared low-rank prior (:class:`~hvmp._conditioning.FastGain`) lays out its own and ignores it."""
        wide = self._wide()
        if wide is not self:
            return wide.via_terms(z_via if z_via.dtype == wide.dtype else z_via.to(wide.dtype), phi)
        d, k = self.n_dof, self.basis.n_basis
        n_via = z_via.shape[-1]
        shared = self._downdate is None and self.mean_w.dim() == 2
        dense = shared and self.prior_cov_w.dim() == 2 and self._small_cpu_batch(z_via)
        live = None if dense else self._live_factor()
        if shared and live is not None:
            return FastGain(self, z_via)
        phi = self.basis(z_via) if phi is None else phi  # [*B, V, K]
        if live is not None and self._downdate is None:
            # Sigma_w = F F^T + lam I with F [DK, R], R = n_demos: every product goes through rank R
            factor, lam = live
            r = factor.shape[-1]
            hf = (phi.reshape(-1, k) @ self._factor_by_basis()).reshape(*phi.shape[:-2], n_via * d, r)
            pp = phi @ phi.transpose(-1, -2)  # [*B, V, V]
            eye_d = torch.eye(d, dtype=phi.dtype, device=phi.device)
            hh = (pp[..., :, None, :, None] * eye_d[:, None, :]).reshape(*pp.shape[:-2], n_via * d, n_via * d)
            s = hf @ hf.transpose(-1, -2) + lam * hh
            return Gain(phi, s, hf=hf, factor=factor, lam=lam, mean_w=self.mean_w)
        sig = self.prior_cov_w
        if sig.dim() == 2:
            # shared prior: one GEMM over the whole batch instead of a batched einsum with copies
            ut = (phi.reshape(-1, k) @ self._sigma_by_basis()).reshape(*phi.shape[:-2], n_via * d, d * k)
        else:
            ut = torch.einsum("...vl,...dli->...vdi", phi, sig.reshape(*sig.shape[:-2], d, k, d * k))
            ut = ut.reshape(*ut.shape[:-3], n_via * d, d * k)
        if self._downdate is not None:
            w = self.downdate  # [*B, DK, M]
            m = w.shape[-1]
            hw = torch.einsum("...vl,...dlm->...vdm", phi, w.reshape(*w.shape[:-2], d, k, m))
            ut = ut - (hw.reshape(*hw.shape[:-3], n_via * d, m) @ w.transpose(-1, -2))
        # S[n, (u, e)] = sum_l U^T[n, (e, l)] phi[u, l]: a batched matmul with the via and DoF axes folded
        batch = ut.shape[:-2]
        if batch == phi.shape[:-2]:  # bmm on the flattened batch: fewer dispatched views than matmul
            flat_phi = phi if phi.dim() == 3 else phi.reshape(-1, n_via, k)
            s = torch.bmm(ut.reshape(-1, n_via * d * d, k), flat_phi.transpose(1, 2))
        else:
            s = ut.reshape(*batch, n_via * d * d, k) @ phi.transpose(-1, -2)
        # [*B, (V, D), E, U] -> [*B, (V, D), (U, E)]; sizes spelled: -1 is ambiguous for an empty batch
        s = s.view(*batch, n_via * d, d, n_via).transpose(-1, -2).reshape(*batch, n_via * d, n_via * d)
        if not dense:  # LAPACK reads the lower triangle only, and the dense path never differentiates
            s = 0.5 * (s + s.transpose(-1, -2))
        return Gain(phi, s, ut=ut, mean_w=self.mean_w)

    def _small_cpu_batch(self, z_via: torch.Tensor) -> bool:
        """Whether conditioning at ``z_via`` takes the dense path: a CPU batch of at most
        :data:`DENSE_MAX_BATCH` trajectories that needs no gradient. There ``U^T = H Sigma_w`` is one small GEMM
        and LAPACK factors each ``S``: a quarter of the operations of the batch-last low-rank path
        (:class:`~hvmp._conditioning.FastGain`), which pays off only from about a thousand trajectories, and
        keeps the gradients of the unrolled factorization (independent of the batch size) where they matter."""
        factor = None if self._prior_factor is None else self._prior_factor[0]
        return _linalg.lapack_pays(
            z_via, z_via.shape[:-1].numel(), self.mean_w, self.prior_cov_w, factor, limit=DENSE_MAX_BATCH
        )

    @staticmethod
    def _rearranged(cache, source: torch.Tensor, build):
        """``build(source)``, kept in ``cache`` (a (source, version, value) tuple or None) while ``source`` is
        the same tensor at the same version; returns (value, cache). Under autograd or torch.compile it is
        rebuilt every call (a cached graph could be backpropagated only once)."""
        # inference tensors have no version counter to key on
        if V.needs_grad(source) or torch.compiler.is_compiling() or source.is_inference():
            return build(source), cache
        if cache is None or cache[0] is not source or cache[1] != source._version:
            cache = (source, source._version, build(source).contiguous())
        return cache[2], cache

    def _sigma_by_basis(self) -> torch.Tensor:
        """The shared prior covariance rearranged to [K, D * DK] so that ``phi @ it`` is ``H Sigma_w``."""
        d, k = self.n_dof, self.basis.n_basis
        value, self._sig_k = self._rearranged(
            self._sig_k,
            self.prior_cov_w,
            lambda s: s.reshape(d, k, d * k).transpose(0, 1).reshape(k, d * d * k),
        )
        return value

    def _factor_by_dof(self) -> torch.Tensor:
        """The prior factor F [DK, R] rearranged to [D * R, K] so that ``it @ phi_t`` is ``(H F)`` batch-last."""
        d, k = self.n_dof, self.basis.n_basis
        value, self._fac_d = self._rearranged(
            self._fac_d, self._prior_factor[0], lambda f: f.reshape(d, k, -1).transpose(1, 2).reshape(-1, k)
        )
        return value

    def _factor_by_basis(self) -> torch.Tensor:
        """The prior factor F [DK, R] rearranged to [K, D * R] so that ``phi @ it`` is ``H F``."""
        d, k = self.n_dof, self.basis.n_basis
        value, self._fac_k = self._rearranged(
            self._fac_k, self._prior_factor[0], lambda f: f.reshape(d, k, -1).transpose(0, 1).reshape(k, -1)
        )
        return value

    def condition_on(self, z_via, y_via, cov_via=None, terms: Gain | FastGain | None = None) -> ProMP:
        """:meth:`condition` on checked inputs (:meth:`check_via`), reusing ``terms`` from :meth:`via_terms`
        at the same ``z_via`` when the caller needed them already (VMP's inside test does)."""
        d = self.n_dof
        n_via = z_via.shape[-1]
        wide = self._wide()  # every product and the solve in SOLVE_DTYPE; only the result is cast back
        gain = self.via_terms(z_via) if terms is None else terms
        # contiguous in the cast the dtype needs anyway: a transposed y_via (a decoded mean) would otherwise
        # make the residual's reshape below copy it once more
        if y_via.dtype != wide.dtype or not y_via.is_contiguous():
            y_via = y_via.to(wide.dtype, memory_format=torch.contiguous_format)
        cov_via = None if cov_via is None else cov_via.to(wide.dtype)
        if isinstance(gain, FastGain):
            batch = V.broadcast_shapes(
                gain.batch, y_via.shape[:-2], () if cov_via is None else cov_via.shape[:-3]
            )
            if (
                batch != gain.batch
            ):  # positions (or their covariances) batched beyond the phases: terms per element
                gain = self.via_terms(z_via.expand(*batch, n_via))
            mean_w, chol = gain.solve(y_via, cov_via)
        else:
            # [*B', V, D]: y_via may broadcast over z_via's batch
            offset = y_via - gain.via_mean()
            residual = offset.reshape(*offset.shape[:-2], n_via * d, 1)
            s = regularized(gain.s, cov_via, n_via, d)
            # LAPACK's backward would symmetrize the gradient in S (from cov_via, or a chained downdate), the
            # unrolled factor's reads its lower triangle: with a gradient, the unrolled one at every batch size
            if gain._ut is not None and _linalg.lapack_pays(s, s.shape[:-2].numel()):
                chol, info = torch.linalg.cholesky_ex(s)  # LAPACK, one call for the batch
                # the clamped pivots of the unrolled factor: finite where LAPACK gives up (one flag is read
                # without the any() kernel)
                if info if info.numel() == 1 else info.any():
                    chol = _linalg.cholesky(s)
                c = torch.cholesky_solve(residual, chol)
            else:
                chol = _linalg.cholesky(s)
                c = _linalg.cholesky_solve(residual, chol)  # [*B, V*D, 1]
            # mean += U S^-1 r; the covariance downdate U S^-1 U^T stays factored until someone needs it
            mean_w = gain.posterior_mean(wide.mean_w, c)
        return self._unchecked(
            self.basis,
            mean_w.to(self.dtype),
            self.prior_cov_w,
            self.obs_cov,
            Pending(wide._downdate, gain, chol, cov_via),
            self._live_factor(grad_ok=True),
        )

    def __repr__(self) -> str:
        return (
            f"ProMP(n_dof={self.n_dof}, basis={self.basis}, batch_shape={tuple(self.batch_shape)}, "
            f"dtype={self.dtype}, device={self.device})"
        )


def _fit_weights(demos: torch.Tensor, basis: NormalizedRBF, ridge: float, cov_reg: float):
    """Ridge-regress every demo on one basis matrix (eq. 2.6); return weight mean, covariance, obs noise."""
    n_demos, n_steps, d = demos.shape
    z = torch.linspace(0.0, 1.0, n_steps, dtype=demos.dtype, device=demos.device)
    phi = basis(z)  # [T, K]
    k = basis.n_basis
    gram = phi.T @ phi + ridge * torch.eye(k, dtype=demos.dtype, device=demos.device)
    w = torch.linalg.solve(gram, phi.T @ demos)  # [N, K, D]
    w = w.transpose(-1, -2)  # [N, D, K]
    resid = demos - ProMP._decode(phi, w)
    obs_cov = torch.diag(resid.square().mean(dim=(0, 1)).clamp_min(1e-10))
    flat = w.reshape(n_demos, d * k)
    mean = flat.mean(0)
    centered = flat - mean
    factor = centered.T / (n_demos - 1) ** 0.5  # [DK, N]: sample covariance = F F^T
    cov = factor @ factor.T + cov_reg * torch.eye(d * k, dtype=demos.dtype, device=demos.device)
    return mean.reshape(d, k), cov, obs_cov, factor
