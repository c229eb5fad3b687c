"""Small dense linear algebra, vectorized over large batches.

Conditioning on a few via points solves one ``n x n`` system per batch element with ``n = n_via * n_dof`` (4 in
the environment). LAPACK handles a batch of tiny matrices one at a time. Here Cholesky is unrolled over the
``n^2`` entries of a *batch-last* array ``[n, n, B]``, so every operation is one contiguous, SIMD-friendly kernel
over the whole batch: several times faster for thousands of 4 x 4 systems, and autograd differentiates it like any
other torch code. Pivots are clamped to a tiny positive value, so a singular system gives a large but finite
answer, never NaN.
"""

from __future__ import annotations

import torch

from hvmp import _validation as V

#: unrolled code runs for systems up to this size; LAPACK above it
UNROLL_MAX_N = 8
#: on the CPU, batches up to this size go to LAPACK too: there the unrolled code's ~n^3 / 3 tiny kernels cost
#: more in dispatch than LAPACK's loop over the batch (B = 16, n = 4: 0.33 ms -> 0.05 ms per factor and solve)
LAPACK_MAX_BATCH = 64


#: up to this many matrices, a CPU batch without autograd is factored by one LAPACK call where a whole solve is
#: at stake (a Mahalanobis distance of two 2 x 2 points: LAPACK's factor and solve 25 us against 128 us for the
#: unrolled call, 99 against 225 us for 256 pairs; 1 thread)
LAPACK_SOLVE_MAX_BATCH = 1024


def lapack_pays(
    x: torch.Tensor, n_matrices: int, *others: torch.Tensor, limit: int = LAPACK_SOLVE_MAX_BATCH
) -> bool:
    """Whether ``n_matrices`` small systems of ``x``'s device go to LAPACK: a CPU batch of at most ``limit``
    that needs no gradient (LAPACK's backward would symmetrize the gradient with respect to the matrix, the
    unrolled code's reads its lower triangle, and a gradient must not depend on the batch size). Never under
    ``torch.compile``: LAPACK's failure flag would be a data-dependent branch (a graph break), while the
    unrolled code is branch-free elementwise work that the compiler fuses."""
    return (
        not torch.compiler.is_compiling()
        and x.device.type == "cpu"
        and n_matrices <= limit
        and not V.needs_grad(x, *others)
    )


def _small_cpu(x: torch.Tensor, batch_dims: int, *others: torch.Tensor) -> bool:
    """:func:`lapack_pays` for a factorization alone, whose unrolled code is faster from
    :data:`LAPACK_MAX_BATCH` matrices on."""
    return lapack_pays(x, x.shape[x.dim() - batch_dims :].numel(), *others, limit=LAPACK_MAX_BATCH)


def cholesky_bl(s: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor of a batch-last symmetric positive (semi-)definite ``s [n, n, *B]``."""
    n = s.shape[0]
    if _small_cpu(s, s.dim() - 2):
        chol, info = torch.linalg.cholesky_ex(s.movedim((0, 1), (-2, -1)))
        if not info.any():  # else the clamped pivots below: finite where LAPACK gives up
            return chol.movedim((-2, -1), (0, 1))
    tiny = torch.finfo(s.dtype).tiny ** 0.5
    rows: list[list[torch.Tensor]] = [[] for _ in range(n)]
    for j in range(n):
        acc = s[j, j]
        for k in range(j):
            acc = acc - rows[j][k].square()
        diag = acc.clamp_min(tiny).sqrt()
        rows[j].append(diag)
        inv = diag.reciprocal()
        for i in range(j + 1, n):
            acc = s[i, j]
            for k in range(j):
                acc = acc - rows[i][k] * rows[j][k]
            rows[i].append(acc * inv)
    zero = torch.zeros_like(rows[0][0])
    return torch.stack([torch.stack(r + [zero] * (n - len(r))) for r in rows])


def cholesky_solve_bl(b: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Solve ``(L L^T) x = b`` for batch-last ``b [n, *B]`` given the lower factor ``L [n, n, *B]``."""
    n = chol.shape[0]
    if _small_cpu(chol, chol.dim() - 2, b) and b.shape[1:] == chol.shape[2:]:
        x = torch.cholesky_solve(b.movedim(0, -1).unsqueeze(-1), chol.movedim((0, 1), (-2, -1)))
        return x.squeeze(-1).movedim(-1, 0)
    y: list[torch.Tensor] = []
    for i in range(n):  # forward: L y = b
        acc = b[i]
        for k in range(i):
            acc = acc - chol[i, k] * y[k]
        y.append(acc / chol[i, i])
    x: list[torch.Tensor] = [b[0]] * n
    for i in reversed(range(n)):  # backward: L^T x = y
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - chol[k, i] * x[k]
        x[i] = acc / chol[i, i]
    return torch.stack(x)


def squared_norm_after_solve_bl(chol: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|L^-1 b|^2`` for batch-last ``L [n, n, *B]`` and ``b [n, *B]``: a squared Mahalanobis distance."""
    n = chol.shape[0]
    y: list[torch.Tensor] = []
    total = None
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - chol[i, k] * y[k]
        y.append(acc / chol[i, i])
        total = y[-1].square() if total is None else total + y[-1].square()
    return total


def squared_norm_after_solve_small(cov: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|L^-1 b|^2`` for batch-first ``cov [*B, n, n]`` and ``b [*B', n]`` with ``n <= 2`` (broadcast), ``L``
    the factor :func:`cholesky_bl` computes (the lower triangle read, pivots clamped): the same arithmetic in
    closed form, without moving the batch last and without LAPACK's loop over the batch and its failure flag.
    Two 2 x 2 points: as fast as LAPACK's factor and solve; 256 pairs 3.7x and 1024 pairs 6.8x faster (1 thread).
    """
    n = cov.shape[-1]
    tiny = torch.finfo(cov.dtype).tiny ** 0.5
    if n == 1:
        return b[..., 0].square() / cov[..., 0, 0].clamp_min(tiny)
    if n != 2:
        raise ValueError(f"squared_norm_after_solve_small takes n <= 2, got n = {n}")
    s00, _, s10, s11 = cov.reshape(*cov.shape[:-2], 4).unbind(-1)
    b0, b1 = b.unbind(-1)
    # squared pivots, no square roots: l00^2 = s00, l11^2 = s11 - s10^2 / s00 (each clamped, as cholesky_bl
    # clamps them), and |L^-1 b|^2 = b0^2 / l00^2 + (b1 - s10 b0 / s00)^2 / l11^2; fused products keep the
    # dispatched operations at 12 (at a few via points each one costs more than its arithmetic)
    p00 = s00.clamp_min(tiny)
    ratio = s10 / p00
    p11 = torch.addcmul(s11, ratio, s10, value=-1.0).clamp_min(tiny)
    rest = torch.addcmul(b1, ratio, b0, value=-1.0)
    return torch.addcdiv(b0.square() / p00, rest.square(), p11)


def cholesky(s: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor of batch-first ``s [*B, n, n]``."""
    if s.shape[-1] > UNROLL_MAX_N:
        return jittered_cholesky(s)
    return cholesky_bl(s.movedim((-2, -1), (0, 1))).movedim((0, 1), (-2, -1))


def cholesky_solve(b: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Solve ``(L L^T) x = b`` for batch-first ``b [*B, n, m]`` and ``L [*B, n, n]``."""
    if chol.shape[-1] > UNROLL_MAX_N:
        return torch.cholesky_solve(b, chol)
    batch = V.broadcast_shapes(b.shape[:-2], chol.shape[:-2])
    b = b.expand(*batch, *b.shape[-2:]).movedim(-2, 0)  # [n, *B, m]
    chol = chol.movedim((-2, -1), (0, 1)).unsqueeze(-1)  # [n, n, *B, 1]
    return cholesky_solve_bl(b, chol).movedim(0, -2)


def jittered_cholesky(cov: torch.Tensor) -> torch.Tensor:
    """Cholesky factor of a (nearly) positive-definite batch, adding diagonal jitter only where needed.

    The jitter grows to at most 1e-6 (float64) / 1e-3 (float32) of the mean diagonal: enough for round-off in
    a semi-definite matrix, too little to make an indefinite one factor. Reads the LAPACK status, so it
    synchronizes a GPU; hot loops use the unrolled factorization in ``hvmp._linalg`` instead.
    """
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info == 0).all()):
        return chol
    n = cov.shape[-1]
    eye = torch.eye(n, dtype=cov.dtype, device=cov.device)
    scale = cov.diagonal(dim1=-2, dim2=-1).abs().mean(-1, keepdim=True).unsqueeze(-1).clamp_min(1e-30)
    eps, eps_max = (1e-12, 1e-6) if cov.dtype == torch.float64 else (1e-7, 1e-3)
    while eps <= eps_max:
        chol, info = torch.linalg.cholesky_ex(cov + eps * scale * eye)
        if bool((info == 0).all()):
            return chol
        eps *= 10.0
    raise ValueError("cov is not positive semi-definite (Cholesky failed even with jitter)")
