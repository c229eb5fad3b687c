"""Trainers of HVMP: SAC from TorchRL parts on the via-point environment, with hydra configs.

``python -m trainers.train`` trains one cell (dataset x MP x phase) or, with ``-m``, a sweep of them;
``python -m trainers.evaluate`` runs the thesis's test protocol and writes its tables. :mod:`trainers.factory`
builds the TorchRL parts that both share; docs/training.md documents the configs and every logged metric.
Builds on :mod:`hvmp` and :mod:`envs`; nothing there imports this package.
"""
