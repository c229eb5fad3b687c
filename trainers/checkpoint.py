"""Checkpoints that survive SIGKILL: atomic writes, ``weights_only`` loads, and exactly-once CSV logs.

A checkpoint is one ``torch.save`` file of plain containers and tensors (networks, optimizer, entropy
coefficient, RNG states, counters and, when configured, the replay buffer's contents), so it loads with
``torch.load(..., weights_only=True)``: nothing in it can execute code. It is written to a temporary file and
renamed over the previous one; a kill at any moment leaves either the old or the new checkpoint, never a torn
one.

Exactly-once logging follows from the order the trainer keeps: the rows of step ``s`` are written (and
flushed) before the checkpoint of step ``s``. A run killed later has logged rows past its last checkpoint; on
resume :func:`truncate_csv` drops them and the resumed run writes them again.
"""

from __future__ import annotations

import os
import random
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

__all__ = [
    "CHECKPOINT",
    "FORMAT_VERSION",
    "CheckpointError",
    "checkpoint_frames",
    "checkpoint_progress",
    "get_rng_state",
    "load_buffer",
    "load_checkpoint",
    "save_checkpoint",
    "set_rng_state",
    "state_of_buffer",
    "truncate_csv",
]

#: file name of a run's checkpoint inside its directory
CHECKPOINT = "checkpoint.pt"
#: bumped whenever the layout of the saved dict changes
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit the run that loads it; the message names the file."""


def save_checkpoint(state: dict, path: str | Path) -> None:
    """Write ``state`` to ``path`` atomically: temporary file, fsync, then rename over the old one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as file:
        torch.save({"format_version": FORMAT_VERSION, **state}, file)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with ``weights_only=True``; ``CheckpointError`` naming ``path`` if it is unusable."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint there") from None
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError, ... for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err
    version = state.get("format_version") if isinstance(state, dict) else None
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {version!r}, this trainer reads {FORMAT_VERSION}")
    return state


def checkpoint_frames(path: str | Path) -> int:
    """The env step a checkpoint was written at, read without loading its tensors (memory-mapped): what
    resuming and continuing sweeps check before they build anything."""
    return checkpoint_progress(path)[0]


def checkpoint_progress(path: str | Path) -> tuple[int, bool]:
    """``(env step, tested)`` of a checkpoint, read as :func:`checkpoint_frames` reads the step: a run
    checkpointed at its end whose test failed or was killed is not finished yet."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint there") from None
    except Exception as err:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or "frames" not in state:
        raise CheckpointError(f"{path}: not a checkpoint of this trainer (no 'frames')")
    return int(state["frames"]), bool(state.get("tested", False))


# -- RNG ---------------------------------------------------------------------------------------------------
def get_rng_state() -> dict:
    """torch (CPU and CUDA), numpy and python RNG states, as tensors and plain values ``weights_only`` accepts."""
    # numpy's legacy global RNG: nothing here draws from it, but libraries underneath may
    kind, keys, pos, has_gauss, cached_gauss = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached_gauss],
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`get_rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    kind, keys, pos, has_gauss, cached_gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached_gauss))  # noqa: NPY002
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


# -- replay buffer -----------------------------------------------------------------------------------------
def state_of_buffer(buffer: TensorDictReplayBuffer) -> dict:
    """The filled part of ``buffer``'s storage, in storage order, and its writer's cursor."""
    size = len(buffer)
    # plain tensors: a memmap storage hands out MemoryMappedTensors, which weights_only loading refuses
    data = (
        buffer.storage[:size].apply(lambda x: x.cpu().as_subclass(torch.Tensor).clone()).to_dict()
        if size
        else {}
    )
    return {"size": size, "data": data, "writer": buffer.writer.state_dict()}


def load_buffer(buffer: TensorDictReplayBuffer, state: dict, keys: Sequence | None = None) -> None:
    """Refill an empty ``buffer`` with what :func:`state_of_buffer` saved; the same slots, the same cursor.

    ``keys`` keeps only those entries (a checkpoint written when the buffer stored more of each transition)."""
    if state["size"]:
        data = TensorDict(state["data"], batch_size=[state["size"]])
        buffer.extend(data if keys is None else data.select(*keys))
    buffer.writer.load_state_dict(state["writer"])


# -- CSV logs ----------------------------------------------------------------------------------------------
def truncate_csv(log_dir: str | Path, step: int) -> int:
    """Drop the rows logged after ``step`` from every ``step,value`` CSV under ``log_dir``; return how many.

    A torn last line (the process died mid-write) is dropped too. Each file is rewritten atomically.
    """
    dropped = 0
    for path in sorted(Path(log_dir).rglob("*.csv")):
        lines = path.read_text().splitlines(keepends=True)
        kept = []
        for line in lines:
            fields = line.rstrip("\n").split(",")
            if line.endswith("\n") and len(fields) == 2 and int(fields[0]) <= step:
                kept.append(line)
        if len(kept) != len(lines):
            dropped += len(lines) - len(kept)
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text("".join(kept))
            os.replace(tmp, path)
    return dropped
