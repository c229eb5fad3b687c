"""Phase functions: the map from execution time t to movement phase z (thesis section 3.2).

One convention everywhere in hvmp: the phase z runs from 0 at the start of the demonstrated motion to 1 at its
goal, and time t is measured in demonstration durations, so with the standard speed ``alpha_standard`` the
nominal motion is (99 %) done at t = 1.

Each phase is ``z = psi(alpha * (t - t0))`` with a canonical shape ``psi`` that is 0 at 0 and rises to 1:

=================  ==================================  ======================  =================
class              psi(x)                               alpha_standard          thesis
=================  ==================================  ======================  =================
``LinearPhase``    ``min(x, 1)`` with alpha ignored     1                       z = t
``ReLUPhase``      ``min(x, 1)``                        1                       eq. 3.13
``SigmoidPhase``   ``(1 - e^-x) / (1 + e^-x)``          ln 199  (psi(a) = .99)  eq. 3.15
``ExponentialPhase`` ``1 - e^-x``                       ln 100  (psi(a) = .99)  eq. 3.17
=================  ==================================  ======================  =================

The offset ``t0`` lets an agent change speed mid-motion without a jump in phase: switching to a new ``alpha``
at time ``t`` with ``t0 = offset(z, t, alpha)`` keeps ``phase(t, t0, alpha) == z`` (eqs. 3.14, 3.16, 3.18).

All methods broadcast their tensor arguments, work in any floating dtype and on any device, and are
differentiable by autograd. Times before ``t0`` map to phase 0.

Examples
--------
>>> import torch
>>> from hvmp.phase import make_phase
>>> relu = make_phase("relu")
>>> z = relu.phase(torch.tensor(0.4), t0=0.0, alpha=1.0)        # tensor(0.4000)
>>> t0 = relu.offset(z, t=torch.tensor(0.4), alpha=2.0)           # go twice as fast from here
>>> bool(torch.isclose(relu.phase(torch.tensor(0.4), t0, 2.0), z))
True
"""

from __future__ import annotations

import abc
import math

import torch

from hvmp._validation import check_positive, promote

__all__ = [
    "PHASES",
    "PHASE_LABELS",
    "ExponentialPhase",
    "LinearPhase",
    "Phase",
    "ReLUPhase",
    "SigmoidPhase",
    "make_phase",
    "phase_label",
    "phase_rank",
    "register_phase",
]


def _edge(dtype: torch.dtype) -> float:
    """How close to 1 a phase may get before the asymptotic inverses (atanh, log1p) blow up."""
    return 1e-6 if dtype == torch.float64 else 1e-4


class Phase(abc.ABC):
    """Base class: ``z = psi(alpha * (t - t0))``; subclasses provide ``psi``, its inverse and derivative.

    A new phase function for an ablation is a subclass with those three methods, a ``name`` and an
    ``alpha_standard``; every environment and trainer then accepts it.
    """

    #: short name used by configs and :func:`make_phase`
    name: str = ""
    #: the speed that finishes the nominal motion at t = 1 (thesis section 3.2): phase 1 for the linear and ReLU
    #: phases, 0.99 for the sigmoid and exponential ones, which reach 1 only asymptotically
    alpha_standard: float = 1.0
    #: False for :class:`LinearPhase`, whose speed is fixed; environments skip the speed reward then
    uses_alpha: bool = True

    # -- canonical shape, x = alpha (t - t0) >= 0 -------------------------------------------------------
    @abc.abstractmethod
    def _psi(self, x: torch.Tensor) -> torch.Tensor:
        """The canonical shape psi(x), rising from 0 at x = 0 towards 1."""

    @abc.abstractmethod
    def _psi_inv(self, z: torch.Tensor) -> torch.Tensor:
        """Its inverse, x = psi^-1(z)."""

    @abc.abstractmethod
    def _dpsi(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Its derivative dpsi/dx at x (``z = psi(x)`` is passed along, as some shapes need only it)."""

    # -- public API ----------------------------------------------------------------------------------
    def _args(self, a_name: str, a, b_name: str, b, alpha) -> list[torch.Tensor]:
        """Promote two arguments and alpha to tensors of one dtype/device; check alpha > 0."""
        if alpha is None:
            x, y = promote((a_name, a), (b_name, b))
            return [x, y, torch.full((), self.alpha_standard, dtype=x.dtype, device=x.device)]
        if not self.uses_alpha:  # ignore the value, keep the broadcasting of the other phases
            x, y, alpha = promote((a_name, a), (b_name, b), ("alpha", alpha))
            return [x, y, torch.full_like(alpha, self.alpha_standard)]
        x, y, alpha = promote((a_name, a), (b_name, b), ("alpha", alpha))
        check_positive(alpha, "alpha")
        return [x, y, alpha]

    def phase(self, t, t0=0.0, alpha=None) -> torch.Tensor:
        """Phase at time ``t``.

        Parameters
        ----------
        t : tensor, shape (*B,)
            Time in demonstration durations.
        t0 : tensor or float, broadcastable to (*B,)
            Time offset (0 for a motion started at t = 0 with one speed).
        alpha : tensor or float, broadcastable to (*B,), optional
            Phase speed, positive; ``None`` means ``alpha_standard``. Ignored by :class:`LinearPhase`.

        Returns
        -------
        z : tensor, shape (*B,), values in [0, 1]
        """
        t, t0, a = self._args("t", t, "t0", t0, alpha)
        return self._psi((a * (t - t0)).clamp_min(0.0))

    def offset(self, z, t, alpha=None) -> torch.Tensor:
        """The ``t0`` for which ``phase(t, t0, alpha) == z``: keeps the phase continuous when alpha changes.

        ``z`` is clipped just below 1 for the asymptotic phases (sigmoid, exponential), whose inverse is
        infinite at 1.
        """
        z, t, a = self._args("z", z, "t", t, alpha)
        return t - self._psi_inv(z.clamp(0.0, 1.0)) / a

    def time_at(self, z, t0=0.0, alpha=None) -> torch.Tensor:
        """The time at which the phase reaches ``z`` (inverse of :meth:`phase`)."""
        z, t0, a = self._args("z", z, "t0", t0, alpha)
        return t0 + self._psi_inv(z.clamp(0.0, 1.0)) / a

    def rate(self, t, t0=0.0, alpha=None) -> torch.Tensor:
        """Phase velocity ``dz/dt`` at time ``t`` (0 before ``t0`` and once the phase has saturated; at ``t0``
        the right derivative and at the saturation instant the left one, as autograd through :meth:`phase`)."""
        t, t0, a = self._args("t", t, "t0", t0, alpha)
        x = a * (t - t0)
        xc = x.clamp_min(0.0)
        return torch.where(x >= 0, a * self._dpsi(xc, self._psi(xc)), torch.zeros_like(xc))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(alpha_standard={self.alpha_standard:.4g})"


class ReLUPhase(Phase):
    """``z = min(alpha (t - t0), 1)``: constant phase speed, then a hard stop at the goal (eq. 3.13)."""

    name = "relu"
    alpha_standard = 1.0

    def _psi(self, x):
        return x.clamp_max(1.0)

    def _psi_inv(self, z):
        return z

    def _dpsi(self, x, z):
        # moving on the closed interval [0, 1]: at the stop the rate is the left derivative, as autograd's
        # through clamp (and VMP's slope at a knot, and a segment decoded up to its via point) take it
        return (x <= 1.0).to(x.dtype)


class LinearPhase(ReLUPhase):
    """``z = t`` (clipped to [0, 1]): the phase is the time, speed fixed; the thesis's "linear" MPs."""

    name = "linear"
    uses_alpha = False


class SigmoidPhase(Phase):
    """``z = (1 - e^{-x}) / (1 + e^{-x}) = tanh(x / 2)``, ``x = alpha (t - t0)`` (eq. 3.15)."""

    name = "sigmoid"
    alpha_standard = math.log(199.0)

    def _psi(self, x):
        return torch.tanh(0.5 * x)

    def _psi_inv(self, z):
        return 2.0 * torch.atanh(z.clamp_max(1.0 - _edge(z.dtype)))

    def _dpsi(self, x, z):
        return 0.5 * (1.0 - z * z)


class ExponentialPhase(Phase):
    """``z = 1 - e^{-x}``, ``x = alpha (t - t0)`` (eq. 3.17)."""

    name = "exp"
    alpha_standard = math.log(100.0)

    def _psi(self, x):
        return -torch.expm1(-x)

    def _psi_inv(self, z):
        return -torch.log1p(-z.clamp_max(1.0 - _edge(z.dtype)))

    def _dpsi(self, x, z):
        return 1.0 - z


#: phase classes by config name; ``"exponential"`` is accepted as an alias of ``"exp"``
PHASES: dict[str, type[Phase]] = {
    "linear": LinearPhase,
    "relu": ReLUPhase,
    "sigmoid": SigmoidPhase,
    "exp": ExponentialPhase,
}
_ALIASES = {"exponential": "exp", "sig": "sigmoid"}
#: how tables and figures name each phase (the thesis's table headers)
PHASE_LABELS: dict[str, str] = {"linear": "linear", "relu": "ReLU", "sigmoid": "sig", "exp": "exp"}


def register_phase(name: str, cls: type[Phase], label: str | None = None) -> None:
    """Make a :class:`Phase` subclass available by name everywhere a phase is chosen by name: ``make_phase``,
    the environments (``envs.make_env(phase=name)``), training (``phase.name=name``), test tables, sweep
    summaries and plots (registration order is their column order)."""
    if not isinstance(name, str) or not name or name != name.lower():
        raise ValueError(f"name must be a non-empty lower-case string, got {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Phase)):
        raise TypeError(f"cls must be a subclass of hvmp.phase.Phase, got {cls!r}")
    PHASES[name] = cls
    PHASE_LABELS[name] = label or name


def phase_label(name: str) -> str:
    """The label of a phase in tables and figures (its name when it has none)."""
    return PHASE_LABELS.get(name, name)


def phase_rank(name: str) -> int:
    """Where a phase's column goes in tables: the thesis's order, then registration order."""
    order = list(PHASES)
    return order.index(name) if name in order else len(order)


def make_phase(name: str | Phase) -> Phase:
    """A phase by name: ``"linear"``, ``"relu"``, ``"sigmoid"`` or ``"exp"`` (alias ``"exponential"``)."""
    if isinstance(name, Phase):
        return name
    key = _ALIASES.get(str(name).lower(), str(name).lower())
    if key not in PHASES:
        raise ValueError(f"unknown phase {name!r}; choose one of {sorted(PHASES)}")
    return PHASES[key]()
