"""Hydra finds launchers only in the ``hydra_plugins`` namespace; the launcher lives in trainers/launcher.py."""

from trainers.launcher import BatchedLauncher as _BatchedLauncher
from trainers.launcher import SequentialLauncher as _SequentialLauncher


class BatchedLauncher(_BatchedLauncher):
    """``hydra/launcher=batched`` (configs/hydra/launcher/batched.yaml): see :mod:`trainers.launcher`."""


class SequentialLauncher(_SequentialLauncher):
    """``hydra/launcher=sequential`` (configs/hydra/launcher/sequential.yaml, the default of sweeps): see
    :mod:`trainers.launcher`."""
