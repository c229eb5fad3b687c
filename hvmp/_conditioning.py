"""Gaussian conditioning of a primitive that is linear in its weights, on via points at fixed phases.

The machinery behind ``ProMP.condition`` (eqs. 2.15-2.18), which VMP (its shape term ``f``) and ProDMP (its
forcing weights) reuse through ProMP's conditioning interface (``check_via``, ``via_terms``,
``condition_on``): the terms at the via phases (:class:`Gain`, and :class:`FastGain` for the common shared
low-rank prior, laid out batch-last), the regularized via-point system (:func:`jitter`, :func:`via_noise`,
:func:`regularized`) and the lazily solved covariance downdate (:class:`Pending`), which ``ProMP.sample``
replays by Matheron's rule. Decoding (:func:`decode`) lives here because the terms decode too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from hvmp import _linalg
from hvmp import _validation as V

if TYPE_CHECKING:
    from hvmp.promp import ProMP

needs_grad = V.needs_grad  # the conditioning and decoding modules import it from here


def stale(cached: torch.Tensor, *sources) -> bool:
    """Whether a product cached from ``sources`` must be rebuilt: it was built without autograd (under
    ``torch.no_grad()``: a logged covariance, a sample drawn to act) from sources that need gradients now,
    and reusing it would silently cut their gradient."""
    return not cached.requires_grad and needs_grad(*sources)


__all__ = [
    "FastGain",
    "Gain",
    "Pending",
    "decode",
    "decode_t",
    "decode_t_rows",
    "jitter",
    "needs_grad",
    "regularized",
    "stale",
    "via_noise",
]


def decode_t(phi: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Decode with DoFs before phases: phi [*Bz, n_z, K], weights [*B, D, K] -> [*B', D, n_z].

    The layout a shared phase grid produces with one GEMM ([B * D, K] @ [K, n_z]); callers that add more
    terms (VMP's h) do so in it before the final transpose.
    """
    if phi.dim() == 3 and weights.dim() == 3 and phi.shape[0] == weights.shape[0]:
        # a grid per trajectory: bmm directly; matmul's broadcasting costs four more dispatched views, which
        # at a few trajectories take longer than the product
        return torch.bmm(weights, phi.transpose(1, 2))
    return torch.matmul(weights, phi.transpose(-1, -2))


#: numbers per chunk of :func:`decode_t_rows` (2 MB in float32): a chunk's basis and output stay in the cache
ROW_CHUNK = 524_288


def decode_t_rows(basis, z: torch.Tensor, weights: torch.Tensor, each=None) -> torch.Tensor:
    """:func:`decode_t` of ``basis(z)`` without autograd, a chunk of trajectories at a time: [*B', D, n_z].

    At thousands of trajectories a whole [B, D, n_z] output, and on a grid per trajectory a whole
    [B, n_z, K] basis, are megabytes of fresh pages that every later pass over them streams through memory
    again. By chunks, a grid per trajectory builds its basis one chunk at a time, and ``each(out, rows)``
    (VMP's ``h``) adds to a chunk's output ``out [rows, D, n_z]`` while it is in the cache.

    basis: phases [*S] -> [*S, K]; z [*Bz, n_z] (a shared grid when ``Bz`` is empty); weights [*B, D, K]

    Returns None, having done nothing else, when the basis's output needs a gradient (a basis with trainable
    tensors): the caller then decodes on the differentiable path.
    """
    n_z, (d, k) = z.shape[-1], weights.shape[-2:]
    batch = V.broadcast_shapes(z.shape[:-1], weights.shape[:-2])
    n = batch.numel()
    # one grid, however many leading ones it has ([1, n_z]: the environment's layout at one trajectory), is a
    # shared grid: one basis for the batch, decoded by one GEMM, without expanding the phases
    shared = z.shape[:-1].numel() == 1
    if shared:
        z = V.reshape_to(z, (n_z,))
    rows = max(1, ROW_CHUNK // max(1, n_z * (d if shared else max(d, k))))  # the largest block of a chunk
    z = z if shared else V.expand_to(z, (*batch, n_z)).reshape(n, n_z)
    first = basis(z if shared else z[:rows])  # [n_z, K] or [rows, n_z, K]
    if V.needs_grad(first):
        return None
    weights = V.reshape_to(V.expand_to(weights, (*batch, d, k)), (n, d, k))
    if n <= rows:  # one chunk: the plain decode, without the copies
        out = decode_t(first, weights)  # [n, D, n_z], contiguous
        if each is not None:
            each(out, slice(0, n))
        return V.reshape_to(out, (*batch, d, n_z))
    out = torch.empty(n, d, n_z, dtype=weights.dtype, device=weights.device)
    for start in range(0, n, rows):
        chunk = slice(start, start + rows)
        block = first if shared or start == 0 else basis(z[chunk])
        torch.matmul(weights[chunk], block.transpose(-1, -2), out=out[chunk])
        if each is not None:
            each(out[chunk], chunk)
    return out.reshape(*batch, d, n_z)


def decode(phi: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """phi [*Bz, n_z, K], weights [*B, D, K] -> [*B', n_z, D] (a transposed view of :func:`decode_t`)."""
    if weights.dim() == 2:  # shared weights (a prior at via points): matmul folds the batch into one GEMM
        return torch.matmul(phi, weights.mT)
    return decode_t(phi, weights).transpose(-1, -2)


#: the floor of the mean diagonal of ``S`` that :func:`jitter` scales (an all-zero S still gets a jitter)
JITTER_FLOOR = 1e-12


def jitter_rel(dtype: torch.dtype) -> float:
    """The jitter relative to the mean diagonal of ``S`` in ``dtype``."""
    return 1e-12 if dtype == torch.float64 else 1e-6


def jitter(s: torch.Tensor, diag_mean: torch.Tensor) -> torch.Tensor:
    """Relative diagonal jitter: keeps exact (cov_via = 0) and coincident via points solvable."""
    return jitter_rel(s.dtype) * diag_mean.clamp_min(JITTER_FLOOR)


def via_noise(s: torch.Tensor, cov_via, n_via: int, d: int) -> torch.Tensor:
    """The via points' noise added to ``S``: ``jitter I + blockdiag(cov_via)``, batch-first [*B, V*D, V*D]."""
    eye = torch.eye(n_via * d, dtype=s.dtype, device=s.device)
    noise = jitter(s, s.diagonal(dim1=-2, dim2=-1).mean(-1))[..., None, None] * eye
    if cov_via is not None:
        eye_v = torch.eye(n_via, dtype=s.dtype, device=s.device)
        r = torch.einsum("...vde,vu->...vdue", cov_via.expand(*cov_via.shape[:-3], n_via, d, d), eye_v)
        noise = noise + r.reshape(*r.shape[:-4], n_via * d, n_via * d)
    return noise


def regularized(s: torch.Tensor, cov_via, n_via: int, d: int) -> torch.Tensor:
    """``S + jitter I + blockdiag(cov_via)``, batch-first [*B, V*D, V*D]."""
    if cov_via is None:  # the jitter (:func:`jitter`) added to a copy's diagonal, without an identity matrix
        out = s.clone()
        diag = out.diagonal(dim1=-2, dim2=-1)
        # the mean as a sum, its 1 / n folded into add_'s alpha: a reduction's dtype checks cost more than its
        # few numbers (the sum clamped at n times the floor jitter() clamps the mean at)
        n = diag.shape[-1]
        diag.add_(diag.sum(-1, keepdim=True).clamp_min_(n * JITTER_FLOOR), alpha=jitter_rel(s.dtype) / n)
        return out
    return s + via_noise(s, cov_via, n_via, d)


class FastGain:
    """Conditioning terms for the common case, laid out *batch-last* for speed.

    When the prior is shared (unbatched mean and covariance) and has the structure ``Sigma_w = F F^T + lam I``
    that :meth:`ProMP.from_demos` produces (``F`` has one column per demonstration), every product with
    ``Sigma_w`` goes through rank ``R = n_demos`` and a diagonal. Arrays are kept as ``[..., B]`` with the flattened
    batch last, so the many small per-element operations (the ``V*D x V*D`` Cholesky, the contractions over via
    points and DoFs) each run as one contiguous kernel over the batch instead of thousands of tiny matrix calls.
    """

    def __init__(self, promp: ProMP, z_via: torch.Tensor):
        d, k = promp.n_dof, promp.basis.n_basis
        factor, lam = promp._prior_factor
        r = factor.shape[-1]
        self.promp, self.lam, self.factor = promp, lam, factor
        self.batch = z_via.shape[:-1]
        v = self.n_via = z_via.shape[-1]
        # contiguous, or every op below inherits the transposed strides and runs several times slower
        zt = z_via.reshape(-1, v).transpose(0, 1).contiguous()  # [V, B]
        n = zt.shape[-1]
        batch_last = getattr(promp.basis, "batch_last", None)
        self.phi_t = batch_last(zt) if batch_last is not None else promp.basis(zt).movedim(-1, 0)  # [K, V, B]
        flat = self.phi_t.reshape(k, v * n)
        # H F for every via point: [V*D, R, B]
        hf = promp._factor_by_dof() @ flat  # [D*R, V*B]
        self.hf_t = hf.reshape(d, r, v, n).permute(2, 0, 1, 3).reshape(v * d, r, n)
        # S = H F F^T H^T + lam H H^T, [V*D, V*D, B]
        s = (self.hf_t.unsqueeze(1) * self.hf_t.unsqueeze(0)).sum(2)
        pp = (self.phi_t.unsqueeze(2) * self.phi_t.unsqueeze(1)).sum(0)  # [V, V, B]
        eye = torch.eye(d, dtype=s.dtype, device=s.device)
        s = s + lam * (pp[:, None, :, None] * eye[None, :, None, :, None]).reshape(v * d, v * d, n)
        self.s_t = s
        self.mean_t = (promp.mean_w @ flat).reshape(d, v, n)  # prior mean at the via points [D, V, B]

    def needs_grad(self) -> bool:
        """Whether autograd would record ``U^T`` (what a resolved posterior factor reads of these terms) now."""
        return needs_grad(self.phi_t, self.hf_t, self.factor)

    # batch-first views for callers that inspect the terms (VMP's inside test, the lazy covariance)
    @property
    def phi(self) -> torch.Tensor:
        return self.phi_t.permute(2, 1, 0).reshape(*self.batch, self.n_via, self.phi_t.shape[0])

    @property
    def s(self) -> torch.Tensor:
        m = self.s_t.shape[0]
        return self.s_t.permute(2, 0, 1).reshape(*self.batch, m, m)

    def via_mean(self) -> torch.Tensor:
        """Prior mean at the via points, [*B, V, D]."""
        return self.mean_t.permute(2, 1, 0).reshape(*self.batch, self.n_via, self.mean_t.shape[0])

    def via_cov(self) -> torch.Tensor:
        """Prior covariance (no observation noise) at each via point, [*B, V, D, D]."""
        v, m = self.n_via, self.s_t.shape[0]
        d = m // v
        blocks = self.s_t.reshape(v, d, v, d, -1).diagonal(dim1=0, dim2=2)  # [D, D, B, V]
        return blocks.permute(2, 3, 0, 1).reshape(*self.batch, v, d, d)

    def solve(self, y_via: torch.Tensor, cov_via) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior weight mean [*B, D, K] and the Cholesky factor of S [*B, V*D, V*D]."""
        promp, v = self.promp, self.n_via
        d, k = promp.n_dof, promp.basis.n_basis
        n = self.s_t.shape[-1]
        y_t = y_via.expand(*self.batch, v, d).reshape(n, v, d).permute(1, 2, 0)  # [V, D, B]
        resid = (y_t - self.mean_t.transpose(0, 1)).reshape(v * d, n)
        s = self.s_t
        s = s + jitter(s, s.diagonal(dim1=0, dim2=1).mean(-1)) * torch.eye(
            v * d, dtype=s.dtype, device=s.device
        ).unsqueeze(-1)
        if cov_via is not None:
            cov_t = cov_via.expand(*self.batch, v, d, d).reshape(n, v, d, d).permute(1, 2, 3, 0)
            s = s.reshape(v, d, v, d, n).clone()
            for i in range(v):
                s[i, :, i] = s[i, :, i] + cov_t[i]
            s = s.reshape(v * d, v * d, n)
        chol = _linalg.cholesky_bl(s)
        c = _linalg.cholesky_solve_bl(resid, chol)  # [V*D, B]
        # U c = F (HF)^T c + lam H^T c
        low = self.factor @ (self.hf_t * c.unsqueeze(1)).sum(0)  # [D*K, B]
        c3 = c.reshape(v, d, 1, n)
        ht_c = c3[0] * self.phi_t[:, 0]
        for i in range(1, v):
            ht_c = ht_c + c3[i] * self.phi_t[:, i]  # [D, K, B]
        delta = low.reshape(d, k, n) + self.lam * ht_c
        # one transposing copy back to the batch-first layout that decoding (a single GEMM) wants
        mean_w = (promp.mean_w.unsqueeze(-1) + delta).permute(2, 0, 1).contiguous().reshape(*self.batch, d, k)
        return mean_w, chol.permute(2, 0, 1).reshape(*self.batch, v * d, v * d)

    def ut(self) -> torch.Tensor:
        """``U^T = H Sigma_w``, batch-first [*B, V*D, D*K] (for the lazy covariance only)."""
        hf = self.hf_t.permute(2, 0, 1).reshape(*self.batch, *self.hf_t.shape[:2])
        return Gain(self.phi, self.s, hf=hf, factor=self.factor, lam=self.lam).ut()


class Gain:
    """Conditioning terms at fixed via phases; ``U^T = H Sigma_w`` [*B, V*D, D*K] is built only on demand."""

    __slots__ = ("_ut", "_via_mean", "factor", "hf", "lam", "mean_w", "phi", "s")

    def __init__(self, phi, s, ut=None, hf=None, factor=None, lam=0.0, mean_w=None):
        self.phi, self.s, self._ut, self.hf, self.factor, self.lam = phi, s, ut, hf, factor, lam
        self.mean_w = mean_w
        self._via_mean = None

    def via_mean(self) -> torch.Tensor:
        """Prior mean at the via points, [*B, V, D]; computed once (VMP's inside test and the conditioning
        that follows both need it)."""
        if self._via_mean is None or stale(self._via_mean, self.phi, self.mean_w):
            self._via_mean = decode(self.phi, self.mean_w)
        return self._via_mean

    def needs_grad(self) -> bool:
        """Whether autograd would record ``U^T`` (what a resolved posterior factor reads of these terms) now."""
        if self.hf is None:  # dense: U^T was given
            return needs_grad(self._ut)
        return needs_grad(self.hf, self.factor, self.phi)

    def via_cov(self) -> torch.Tensor:
        """Prior covariance (no observation noise) at each via point, [*B, V, D, D]."""
        v = self.phi.shape[-2]
        d = self.s.shape[-1] // v
        blocks = self.s.reshape(*self.s.shape[:-2], v, d, v, d).diagonal(dim1=-4, dim2=-2)  # [*B, D, D, V]
        return blocks.movedim(-1, -3)

    def h_matrix(self) -> torch.Tensor:
        """The observation matrix ``H`` [*B, V*D, D*K]: ``H[(v, d), (e, k)] = delta_de phi[v, k]``."""
        phi = self.phi
        d = self.hf.shape[-2] // phi.shape[-2]
        eye = torch.eye(d, dtype=phi.dtype, device=phi.device)
        h = phi[..., :, None, None, :] * eye[:, :, None]  # [*B, V, D, D, K]
        return h.reshape(*phi.shape[:-2], phi.shape[-2] * d, d * phi.shape[-1])

    def ut(self) -> torch.Tensor:
        if self._ut is None or (self.hf is not None and stale(self._ut, self.hf, self.factor, self.phi)):
            self._ut = self.hf @ self.factor.transpose(-1, -2) + self.lam * self.h_matrix()
        return self._ut

    def posterior_mean(self, mean_w: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``mean_w + U c`` for ``c [*B, V*D, 1]``, as weights [*B, D, K]."""
        ut = self._ut
        if ut is not None and mean_w.dim() == 2 and ut.dim() == 3 and c.shape[:-2] == ut.shape[:-2]:
            # a shared prior mean and one batch dimension: one baddbmm ([B, 1, V*D] @ [B, V*D, D*K] plus the
            # mean) instead of six dispatched calls; c [B, V*D, 1] is laid out as [B, 1, V*D] already
            # reshape, not view: a transposed or expanded prior mean is valid too (no copy when contiguous)
            out = torch.baddbmm(mean_w.reshape(1, ut.shape[-1]), c.view(c.shape[0], 1, c.shape[-2]), ut)
            return out.view(c.shape[0], *mean_w.shape)
        return mean_w + self.delta_mean(c)

    def delta_mean(self, c: torch.Tensor) -> torch.Tensor:
        """``U c`` for ``c [*B, V*D, 1]``, as weights [*B, D, K]."""
        phi = self.phi
        n_via, k = phi.shape[-2:]
        if self._ut is not None:
            d = self._ut.shape[-1] // k
            if c.shape[:-2] == self._ut.shape[:-2]:  # bmm on the flattened batch, without matmul's views
                delta = torch.bmm(c.reshape(-1, 1, c.shape[-2]), self._ut.reshape(-1, *self._ut.shape[-2:]))
                delta = delta.view(*c.shape[:-2], self._ut.shape[-1])  # [*B, DK]
            else:
                delta = (c.transpose(-1, -2) @ self._ut).squeeze(-2)
            return delta.reshape(*delta.shape[:-1], d, k)
        d = self.hf.shape[-2] // n_via
        low = (self.hf * c).sum(-2) @ self.factor.transpose(-1, -2)  # F (HF)^T c, [*B, DK]
        ht_c = (c.reshape(*c.shape[:-2], n_via, d, 1) * phi.unsqueeze(-2)).sum(-3)  # H^T c, [*B, D, K]
        return low.reshape(*low.shape[:-1], d, k) + self.lam * ht_c


class Pending:
    """A conditioning's covariance downdate ``W = [W_old, U L^-T]``, solved only when first needed.

    Decoding the mean of a conditioned ProMP, the common case in an environment step, then never pays for the
    cross-covariance against all weights nor the triangular solve.
    """

    __slots__ = ("_resolved", "_shape", "chol", "cov_via", "gain", "old")

    def __init__(self, old, gain: Gain, chol, cov_via=None):
        self.old, self.gain, self.chol, self.cov_via = old, gain, chol, cov_via
        self._resolved: torch.Tensor | None = None
        self._shape: torch.Size | None = None

    def correct(self, dev: torch.Tensor, draws: tuple[int, ...], generator, draw_dtype) -> torch.Tensor:
        """Matheron's update of weight deviations ``dev [n, *B, DK, 1]`` drawn from the covariance before this
        conditioning: ``dev - U S^-1 (H dev + v)``, ``v ~ N(0, noise)`` drawn ``[*draws, V*D, 1]``; the result
        has the covariance after it, in the solve's dtype (``gain``'s); ``v`` is drawn in ``draw_dtype``."""
        gain, chol = self.gain, self.chol
        phi = gain.phi  # [*B, V, K]
        n_via, k = phi.shape[-2:]
        d = dev.shape[-2] // k
        noise = via_noise(gain.s, self.cov_via, n_via, d)
        # drawn in the primitive's dtype (its random stream does not depend on the solve's), used in the solve's
        eps = torch.randn(
            *draws, noise.shape[-1], 1, dtype=draw_dtype, device=dev.device, generator=generator
        )
        dev, eps = dev.to(gain.s.dtype), eps.to(gain.s.dtype)
        h_dev = decode(phi, dev.reshape(*dev.shape[:-2], d, k))  # [n, *B, V, D]
        # jittered: a semi-definite cov_via (a via point exact along one direction) plus the small solve jitter
        # need not factor in float32
        innovation = h_dev.reshape(*h_dev.shape[:-2], n_via * d, 1) + _linalg.jittered_cholesky(noise) @ eps
        c = _linalg.cholesky_solve(innovation, chol)  # [n, *B, V*D, 1]
        return dev - (gain.ut() * c).sum(-2).unsqueeze(-1)

    def map(self, take) -> Pending:
        """This record with every batched tensor ``x`` replaced by ``take(x, n)`` (``n``: its trailing,
        non-batch dimensions), the older conditionings' too: indexed, expanded or moved copies of a conditioned
        primitive keep the record that :meth:`correct` replays, so their samples stay pathwise (smooth in the
        via points) instead of falling back to a root of the covariance. The terms become a dense
        :class:`Gain` (``phi``, ``S`` and ``U^T``: all that :meth:`correct` and :meth:`resolve` read)."""
        if isinstance(self.old, Pending):
            old = self.old.map(take)
        else:  # a plain factor [*B, DK, M] (a loaded state's) or none
            old = None if self.old is None else take(self.old, 2)
        gain = self.gain
        dense = Gain(take(gain.phi, 2), take(gain.s, 2), ut=take(gain.ut(), 2))
        cov_via = None if self.cov_via is None else take(self.cov_via, 3)
        return Pending(old, dense, take(self.chol, 2), cov_via)

    @property
    def shape(self) -> torch.Size:
        """The resolved factor's shape, [*B, DK, M]; computed once (every ``batch_shape`` of a conditioned
        primitive asks, and a chain of conditionings would walk the chain each time)."""
        if self._shape is None:
            s = self.gain.s
            m = s.shape[-1] + (0 if self.old is None else self.old.shape[-1])
            n = self.gain.phi.shape[-1] * (s.shape[-1] // self.gain.phi.shape[-2])
            self._shape = torch.Size([*V.broadcast_shapes(s.shape[:-2], self.chol.shape[:-2]), n, m])
        return self._shape

    def needs_grad(self) -> bool:
        """Whether autograd would record the resolved factor now: what :meth:`resolve` reads (the older factor,
        ``chol`` and ``U^T``) needs gradients. Nothing else, or a factor that cannot carry any would be rebuilt
        on every access."""
        old = self.old.needs_grad() if isinstance(self.old, Pending) else needs_grad(self.old)
        return old or needs_grad(self.chol) or self.gain.needs_grad()

    def resolve(self) -> torch.Tensor:
        if self._resolved is None or (not self._resolved.requires_grad and self.needs_grad()):
            old = self.old.resolve() if isinstance(self.old, Pending) else self.old
            w_new = torch.linalg.solve_triangular(self.chol, self.gain.ut(), upper=False).transpose(-1, -2)
            if old is None:
                self._resolved = w_new
            else:
                batch = V.broadcast_shapes(w_new.shape[:-2], old.shape[:-2])
                old = old.expand(*batch, *old.shape[-2:])
                self._resolved = torch.cat([old, w_new.expand(*batch, *w_new.shape[-2:])], dim=-1)
        return self._resolved
