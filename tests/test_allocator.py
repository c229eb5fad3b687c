"""trainers.allocator: freed step buffers stay in the process instead of being faulted in again every step."""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# A gradient step's allocation pattern in miniature: a forward keeps six 3 MiB activations for the backward,
# which frees them newest first. Prints the minor page faults per step after three warm-up steps.
STEPS = r"""
import resource, sys, torch
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from trainers.allocator import keep_freed_memory
    assert keep_freed_memory()
def step():
    h = torch.ones(12, 256, 64)
    saved = []
    for _ in range(6):
        h = torch.relu(h @ torch.ones(64, 64)).repeat(1, 1, 4)[..., :64].contiguous()
        saved.append(h.repeat(1, 1, 4))
    while saved:
        saved.pop()
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""

#: the pages one step writes to its six saved activations (3 MiB each)
PAGES_PER_STEP = 6 * 3 * 2**20 // 4096


def faults_per_step(mode: str) -> float:
    # glibc's own defaults: no MALLOC_* tuning from the caller's environment
    env = {key: value for key, value in os.environ.items() if not key.startswith("MALLOC_")}
    done = subprocess.run(
        [sys.executable, "-c", STEPS, mode],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return float(done.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_kept_memory_is_reused_without_page_faults():
    default = faults_per_step("default")
    # measured here: 1,981-5,326 faults per step by default, 0-154 kept (of 4,608 pages written per step)
    if default < 0.4 * PAGES_PER_STEP:
        pytest.skip(f"this system's allocator reuses the freed pages by itself ({default} faults per step)")
    kept = faults_per_step("keep")
    assert kept < 0.2 * PAGES_PER_STEP and kept < default / 5, (
        f"{kept} page faults per step with freed memory kept, {default} by default"
    )
