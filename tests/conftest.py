"""Shared fixtures: a small generated demonstration set and the float64 primitives learned from it.

The demonstrations come from :func:`hvmp.data.make_lshape` (generated, nothing downloaded), so the suite runs
on any clone. Fixtures are session-scoped because learning is the slow part and the primitives are never
mutated by the tests; session scope also lets hypothesis tests use them.
"""

import pytest
import torch

import hvmp
from hvmp.data import make_lshape

#: basis functions per DoF: enough to fit the l-shape's corner, small enough for fast gradchecks
N_BASIS = 10
#: the smallest reference planner that still exercises every part of it (test tables' gap rows, the CLI)
TINY_PLANNER = {
    "planner.candidates": 16,
    "planner.iterations": 2,
    "planner.replan_iterations": 1,
    "planner.elites": 4,
    "planner.kept_elites": 1,
}


@pytest.fixture
def float64_default():
    """Make float64 the default dtype for one test (tensors built without ``dtype=``, data loaders)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


@pytest.fixture(scope="session")
def demos():
    """8 l-shaped demonstrations on 100 phases, float64, in canonical (standardized) space."""
    return make_lshape(n_demos=8, n_steps=100, seed=0).to(dtype=torch.float64).standardize()


@pytest.fixture(scope="session")
def promp(demos):
    return hvmp.ProMP.from_demos(demos, n_basis=N_BASIS)


@pytest.fixture(scope="session")
def vmp(demos):
    return hvmp.VMP.from_demos(demos, n_basis=N_BASIS)
