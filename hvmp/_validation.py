"""Argument checks shared by the primitives.

Every public entry point checks its inputs before any work starts and names the offending argument, so a
user sees ``ValueError: y_via has shape ...`` instead of a broadcasting error deep inside an einsum.
"""

from __future__ import annotations

import contextlib

import torch

_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def needs_grad(*tensors) -> bool:
    """Whether autograd would record an operation on these tensors (``None`` entries are skipped)."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def batch_index(index, n_batch: int, owner: str) -> tuple:
    """A primitive's ``__getitem__`` index as a tuple over its ``n_batch`` batch dimensions, ending in ``...``
    so that indexing a tensor ``[*B, ...]`` with it never reaches the trailing (DoF, basis) dimensions; an
    ``Ellipsis`` in it spans batch dimensions only. IndexError naming ``owner`` for too many indices."""
    index = index if isinstance(index, tuple) else (index,)
    # NumPy arrays as tensors: a mask keeps its dimensions, and no == comparison meets an array below
    index = tuple(torch.as_tensor(i) if type(i).__module__ == "numpy" else i for i in index)

    def consumed(i) -> int:
        if i is None or i is Ellipsis or isinstance(i, bool):
            return 0
        if isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8):
            return i.dim()
        return 1

    used = sum(consumed(i) for i in index)
    if used > n_batch:
        raise IndexError(f"too many indices for this {owner}: {used} for {n_batch} batch dimension(s)")
    ellipses = [at for at, i in enumerate(index) if i is Ellipsis]  # identity: == would compare tensors
    if len(ellipses) > 1:
        raise IndexError("an index can only have a single ellipsis ('...')")
    if ellipses:
        at = ellipses[0]
        index = (*index[:at], *(slice(None),) * (n_batch - used), *index[at + 1 :])
    return (*index, Ellipsis)


def add_to_samples(deterministic: torch.Tensor, samples: torch.Tensor) -> torch.Tensor:
    """``deterministic [*B, n_z, D] + samples [n, *B', n_z, D]`` -> ``[n, *broadcast(B, B'), n_z, D]``: the
    sample axis kept apart from batch dimensions that only the deterministic part has (VMP's knots of ``h``,
    ProDMP's initial state), which plain broadcasting would align with it."""
    pad = deterministic.dim() - (samples.dim() - 1)
    if pad > 0:
        samples = samples.reshape(samples.shape[0], *(1,) * pad, *samples.shape[1:])
    return deterministic + samples


#: at most this many values are read into Python by :func:`few_rows`
FEW_VALUES = 64


def few_rows(x: torch.Tensor) -> list[list] | None:
    """The rows of ``x [*B, n]`` (its last axis) as Python lists, where that is the cheapest way to inspect a
    few values: a CPU tensor of at most :data:`FEW_VALUES` entries, outside torch.compile (one ``tolist``
    instead of the several dispatched operations of a test by tensors, each of which costs more than its
    arithmetic at a few via points). None elsewhere: on a GPU the read would be a host sync, under
    torch.compile a graph break."""
    if x.device.type != "cpu" or x.numel() > FEW_VALUES or torch.compiler.is_compiling():
        return None
    if x.dim() == 2:
        return x.tolist()
    return [x.tolist()] if x.dim() == 1 else x.reshape(-1, x.shape[-1]).tolist()


def expand_to(x: torch.Tensor, shape) -> torch.Tensor:
    """``x.expand(shape)``, or ``x`` itself where it has that shape already: a shape comparison in Python is a
    fraction of a dispatched view, and the small-batch paths make several such calls per conditioning."""
    return x if x.shape == shape else x.expand(shape)


def reshape_to(x: torch.Tensor, shape) -> torch.Tensor:
    """``x.reshape(shape)``, or ``x`` itself where it has that shape already (as :func:`expand_to`)."""
    return x if x.shape == shape else x.reshape(shape)


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` for plain shapes, in a tenth of its time: the primitives call it several times
    per conditioning, where torch's version (its reference implementation) was 16 % of a small batch's cost.
    Raises RuntimeError, as torch's does, when the shapes do not broadcast."""
    if torch.compiler.is_compiling():  # dynamo traces torch's own and folds it into guards
        return torch.broadcast_shapes(*shapes)
    for shape in shapes:  # the common case, equal shapes: a few tuple comparisons
        if shape != shapes[0]:
            break
    else:
        return torch.Size(shapes[0] if shapes else ())
    ndim = max(map(len, shapes), default=0)
    out = [1] * ndim
    for shape in shapes:
        offset = ndim - len(shape)
        for i, size in enumerate(shape):
            if size != 1:
                j = offset + i
                if out[j] == 1:
                    out[j] = size
                elif out[j] != size:
                    raise RuntimeError(f"shapes {[tuple(s) for s in shapes]} cannot be broadcast together")
    return torch.Size(out)


def as_tensor(
    value, name: str, *, like: torch.Tensor | None = None, like_name: str = "the primitive"
) -> torch.Tensor:
    """Turn ``value`` into a floating tensor; match ``like``'s dtype/device when ``value`` is not a tensor.

    A tensor argument must already agree with ``like`` in dtype and device: silently moving or casting
    it would hide a mistake (a float64 via point against a float32 primitive, a CPU tensor against a CUDA
    model) and cost a copy in a hot loop.
    """
    if isinstance(value, torch.Tensor):
        if value.dtype not in _FLOATS:
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
        if like is not None:
            if value.dtype != like.dtype:
                raise TypeError(
                    f"{name} has dtype {value.dtype} but {like_name} uses {like.dtype}; "
                    f"cast with .to({like.dtype})"
                    + (
                        " or convert the primitive with .to(dtype=...)"
                        if like_name == "the primitive"
                        else ""
                    )
                )
            if value.device != like.device:
                raise TypeError(
                    f"{name} is on {value.device} but {like_name} is on {like.device}; "
                    f"move one of them with .to(device)"
                )
        return value
    if like is not None:
        return torch.as_tensor(value, dtype=like.dtype, device=like.device)
    out = torch.as_tensor(value)
    return out if out.dtype in _FLOATS else out.to(torch.get_default_dtype())


def device_and_dtype(device, dtype) -> tuple:
    """A primitive's ``to(device, dtype)`` arguments, accepting torch's ``to(dtype)`` idiom: a dtype given
    first is the dtype."""
    if isinstance(device, torch.dtype):
        if dtype is not None:
            raise TypeError(f"to() got two dtypes: {device} and {dtype}")
        return None, device
    return device, dtype


_ENABLED = True


def enabled() -> bool:
    """Whether value checks (NaN, phase range, ...) run; shape, dtype and device checks always run."""
    return _ENABLED


@contextlib.contextmanager
def validation(enabled: bool):
    """Turn value checks on or off inside a block.

    Value checks read tensor contents, which on a GPU waits for the device. Environments validate their
    actions once at the boundary and switch the checks off for the primitives they call in the hot loop, the
    way ``torch.distributions`` offers ``validate_args=False``.
    """
    global _ENABLED
    previous, _ENABLED = _ENABLED, bool(enabled)
    try:
        yield
    finally:
        _ENABLED = previous


def check_finite(value: torch.Tensor, name: str) -> None:
    if _ENABLED and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf")


def check_psd(cov: torch.Tensor, name: str) -> None:
    """``cov [*, n, n]`` symmetric positive semi-definite, to round-off (eigenvalues down to ``-100 eps`` of the
    largest one's magnitude): an indefinite covariance would give NaN means a few operations later."""
    if not _ENABLED or cov.numel() == 0:
        return
    scale = cov.abs().amax(dim=(-2, -1)).clamp_min(torch.finfo(cov.dtype).tiny)
    tol = 100 * torch.finfo(cov.dtype).eps * scale
    if bool(((cov - cov.transpose(-1, -2)).abs().amax(dim=(-2, -1)) > tol).any()):
        raise ValueError(f"{name} must be symmetric")
    low = torch.linalg.eigvalsh(cov.detach()).amin(-1)
    if bool((low < -tol).any()):
        raise ValueError(
            f"{name} must be positive semi-definite, got an eigenvalue of {float(low.min()):.3g} (a covariance "
            "of the via point's position)"
        )


def check_phase_range(z: torch.Tensor, name: str) -> None:
    if not _ENABLED:
        return
    if bool(((z < 0) | (z > 1)).any()) or not bool(torch.isfinite(z).all()):
        lo, hi = float(z.min()), float(z.max())
        raise ValueError(f"{name} must lie in [0, 1] (phase 0 = start, 1 = goal), got values in [{lo}, {hi}]")


def check_positive(value: torch.Tensor, name: str) -> None:
    if _ENABLED and not (bool((value > 0).all()) and bool(torch.isfinite(value).all())):
        raise ValueError(f"{name} must be positive and finite, got min {float(value.min())}")


def promote(*named: tuple[str, object]) -> list[torch.Tensor]:
    """Convert ``(name, value)`` pairs to tensors sharing the dtype and device of the first tensor among them."""
    first = next(((n, v) for n, v in named if isinstance(v, torch.Tensor)), None)
    like_name, like = first if first is not None else ("", torch.as_tensor(0.0))
    return [as_tensor(v, n, like=like, like_name=like_name) for n, v in named]
