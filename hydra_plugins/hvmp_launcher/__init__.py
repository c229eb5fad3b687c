"""Hydra finds launchers only in the ``hydra_plugins`` namespace; the launcher lives in trainers/launcher.py."""

from trainers.launcher import BatchedLauncher as _BatchedLauncher


class BatchedLauncher(_BatchedLauncher):
    """``hydra/launcher=batched`` (configs/hydra/launcher/batched.yaml): see :mod:`trainers.launcher`."""
