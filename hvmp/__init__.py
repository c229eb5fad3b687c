"""hvmp: batched, differentiable movement primitives for Hierarchical Via-Movement Primitives.

The primitives library of the project: phase functions, ProMP, VMP and similarity measures in torch, every
function batched over leading dimensions, differentiable, and device-agnostic. It depends on torch and numpy
only (plus the LASA data package for :mod:`hvmp.data`); the environments in ``envs`` and the trainers in
``trainers`` build on it, never the other way round.

>>> import torch, hvmp
>>> demos = hvmp.data.load_dataset("angle").standardize()
>>> vmp = hvmp.VMP.from_demos(demos)
>>> z = torch.linspace(0, 1, 200)
>>> cond = vmp.condition(torch.tensor([[0.0, 0.6]]), torch.tensor([[[-1.5, 1.0], [0.5, 0.5]]]))
>>> cond.mean(z).shape, cond.inside.shape
(torch.Size([1, 200, 2]), torch.Size([1]))
"""

from hvmp import data, phase, similarity
from hvmp._validation import validation
from hvmp.basis import NormalizedRBF
from hvmp.module import ProMPModule
from hvmp.phase import ExponentialPhase, LinearPhase, Phase, ReLUPhase, SigmoidPhase, make_phase
from hvmp.prodmp import ProDMP, ProDMPBasis
from hvmp.promp import ProMP
from hvmp.protocols import Basis, LowerLayer
from hvmp.similarity import chi2_quantile, mahalanobis
from hvmp.vmp import VMP

__version__ = "0.1.0"

__all__ = [
    "VMP",
    "Basis",
    "ExponentialPhase",
    "LinearPhase",
    "LowerLayer",
    "NormalizedRBF",
    "Phase",
    "ProDMP",
    "ProDMPBasis",
    "ProMP",
    "ProMPModule",
    "ReLUPhase",
    "SigmoidPhase",
    "chi2_quantile",
    "data",
    "mahalanobis",
    "make_phase",
    "phase",
    "similarity",
    "validation",
]
