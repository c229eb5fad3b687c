"""Small dense linear algebra, vectorized over large batches.

Conditioning on a few via points solves one ``n x n`` system per batch element with ``n = n_via * n_dof`` (4 in
the environment). LAPACK handles a batch of tiny matrices one at a time; unrolling Cholesky over the ``n^2``
entries instead makes every operation a single elementwise kernel over the whole batch, which is several
times faster for thousands of 4 x 4 systems, and autograd differentiates it like any other torch code.
Pivots are clamped to a tiny positive value, so a singular system gives a large but finite answer, never NaN.
"""

from __future__ import annotations

import torch

#: unrolled code runs for systems up to this size and batches at least this large; LAPACK otherwise
UNROLL_MAX_N = 6
UNROLL_MIN_BATCH = 64


def _unroll(s: torch.Tensor) -> bool:
    n = s.shape[-1]
    return n <= UNROLL_MAX_N and s[..., 0, 0].numel() >= UNROLL_MIN_BATCH


def cholesky(s: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor of symmetric positive (semi-)definite ``s [*B, n, n]``."""
    if not _unroll(s):
        from hvmp.similarity import _jittered_cholesky

        return _jittered_cholesky(s)
    n = s.shape[-1]
    tiny = torch.finfo(s.dtype).tiny ** 0.5
    rows: list[list[torch.Tensor]] = [[] for _ in range(n)]
    for j in range(n):
        acc = s[..., j, j]
        for k in range(j):
            acc = acc - rows[j][k].square()
        diag = acc.clamp_min(tiny).sqrt()
        rows[j].append(diag)
        inv = diag.reciprocal()
        for i in range(j + 1, n):
            acc = s[..., i, j]
            for k in range(j):
                acc = acc - rows[i][k] * rows[j][k]
            rows[i].append(acc * inv)
    zero = torch.zeros_like(rows[0][0])
    return torch.stack([torch.stack(r + [zero] * (n - len(r)), -1) for r in rows], -2)


def cholesky_solve(b: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Solve ``(L L^T) x = b`` for ``b [*B, n, m]`` given the lower factor ``L [*B, n, n]``."""
    if not _unroll(chol):
        return torch.cholesky_solve(b, chol)
    n = chol.shape[-1]
    y: list[torch.Tensor] = []
    for i in range(n):  # forward: L y = b
        acc = b[..., i, :]
        for k in range(i):
            acc = acc - chol[..., i, k, None] * y[k]
        y.append(acc / chol[..., i, i, None])
    x: list[torch.Tensor] = [None] * n  # type: ignore[list-item]
    for i in reversed(range(n)):  # backward: L^T x = y
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - chol[..., k, i, None] * x[k]
        x[i] = acc / chol[..., i, i, None]
    return torch.stack(x, -2)
