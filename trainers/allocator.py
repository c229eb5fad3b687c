"""The C allocator told to keep freed memory in the process (``keep_freed_memory: true`` in configs/train.yaml).

PyTorch's CPU tensors come from ``malloc``. glibc serves blocks above its mmap threshold (128 KiB at start,
raised as large blocks are freed) with ``mmap`` and hands them back with ``munmap`` when freed, and gives the
top of its heap back to the kernel beyond a trim threshold. A gradient step allocates the same buffers every
step, so every step then faults their pages in again, one page fault (and the kernel zeroing the page) per
4 KiB. The K stacked runs of :class:`trainers.multirun.StackedSAC` allocate megabyte-sized activations
(``[2, K, 256, 256]`` at K = 12, Table A.1's sizes): there the faults cost a fifth to a third of the step
(benchmarks/README.md, ``bench_runs_per_process.py``). With both thresholds raised, glibc keeps freed blocks on
its heap and reuses them; the process keeps its peak working set instead of returning it between steps.
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["keep_freed_memory"]

# glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: blocks above this stay mmapped; glibc up to 2.34 refuses more than HEAP_MAX_SIZE / 2 (32 MiB on 64-bit), so
#: this value works with every glibc (a stacked step's largest buffers at K = 12 are ~6 MB)
MMAP_THRESHOLD = 32 * 2**20
#: free memory at the heap's top that glibc keeps before giving it back to the kernel
TRIM_THRESHOLD = 2**30


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; ``True`` if both took effect.

    Both together: setting either one turns off glibc's dynamic mmap threshold, so the trim threshold alone
    makes every block above 128 KiB an ``mmap`` again (measured: 2.4x slower stacked step at K = 12). A no-op
    returning ``False`` off Linux or on a C library without ``mallopt`` (musl); nothing else changes there.
    It cannot be undone within the process: call it only in processes that train or plan.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:  # the C library this process already resolved its malloc from
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
