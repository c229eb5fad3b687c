"""Via-point Movement Primitives (thesis section 2.1.3), batched and differentiable.

A VMP splits a trajectory into a deterministic *elementary trajectory* ``h`` and a probabilistic *shape term*
``f`` (a :class:`~hvmp.ProMP` learned on ``y - h``): ``y(z) = h(z) + f(z)``. The nominal ``h`` is the straight
line from the demonstrations' mean start (z = 0) to their mean goal (z = 1); the thesis's eq. 2.25 writes the
same line with the reversed phase, ``h(z) = (y0 - g) z + g``.

Conditioning picks one of two modulations per batch element (section 2.1.3):

* every via point inside the nominal distribution (squared Mahalanobis distance at most the chi-square quantile
  of ``confidence``): condition ``f`` on ``y_via - h(z_via)`` (eqs. 2.22-2.24), ``h`` stays;
* any via point outside: bend ``h`` piecewise-linearly in phase through ``h_via = y_via - f(z_via)`` at every
  via point plus the start and goal (eq. 2.29 for any number of via points), and condition ``f`` on its own
  mean at the via phases, so ``f`` keeps its shape and only its variance shrinks (Figure 2.4).

Both branches run batched in one pass (masks and ``torch.where``); ``VMP.inside`` tells which one each element
took. Either way the conditioned mean passes through every via point.
"""

from __future__ import annotations

import itertools

import torch

from hvmp import _validation as V
from hvmp._conditioning import decode_t, decode_t_rows, needs_grad
from hvmp.promp import ProMP, _check_demos
from hvmp.similarity import chi2_quantile, mahalanobis

__all__ = ["VMP"]


class VMP:
    """A (batch of) VMP(s): ``y(z) = h(z) + f(z)``.

    Parameters
    ----------
    shape : ProMP
        The shape term ``f``.
    knot_z : tensor, shape (*B, M)
        Phases of the knots of ``h``, ascending, the first 0 and the last 1.
    knot_y : tensor, shape (*B, M, n_dof)
        Values of ``h`` at its knots; ``h`` is linear in phase between them.
    confidence : float
        Confidence of the inside/outside test in :meth:`condition` (0.95: the thesis's 95 % ellipse).
    inside : tensor of bool, shape (*B,), optional
        Set by :meth:`condition`: True where ``f`` was conditioned, False where ``h`` was bent.
    via_d2 : tensor, shape (*B, n_via), optional
        Set by :meth:`condition`: squared Mahalanobis distance of each via point from the distribution it
        was tested against.

    The knot tensors may be replaced or changed in place (under ``torch.no_grad()``) after a first use; what is
    derived from them is rebuilt by their version counters. Writes through ``.data`` or a NumPy view bypass
    those counters: rebuild the VMP after such a write.

    Examples
    --------
    >>> import torch
    >>> from hvmp import VMP
    >>> from hvmp.data import load_lasa
    >>> vmp = VMP.from_demos(load_lasa("Angle").standardize(), n_basis=25)
    >>> far = vmp.condition(torch.tensor([0.5]), vmp.mean(torch.tensor([0.5])) + 2.0)   # 2 std. off
    >>> bool(far.inside)          # h was bent, f kept its shape
    False
    """

    def __init__(
        self,
        shape: ProMP,
        knot_z: torch.Tensor,
        knot_y: torch.Tensor,
        confidence: float = 0.95,
        inside: torch.Tensor | None = None,
        via_d2: torch.Tensor | None = None,
    ):
        if not isinstance(shape, ProMP):
            raise TypeError(f"shape must be a ProMP, got {type(shape).__name__}")
        knot_z = V.as_tensor(knot_z, "knot_z", like=shape.mean_w)
        knot_y = V.as_tensor(knot_y, "knot_y", like=shape.mean_w)
        if knot_z.dim() < 1 or knot_z.shape[-1] < 2:
            raise ValueError(f"knot_z must have shape [*B, M] with M >= 2, got {tuple(knot_z.shape)}")
        if knot_y.shape[-2:] != (knot_z.shape[-1], shape.n_dof):
            raise ValueError(
                f"knot_y must have shape [*B, {knot_z.shape[-1]}, {shape.n_dof}], got {tuple(knot_y.shape)}"
            )
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
        self._assign(shape, knot_z, knot_y, float(confidence), inside, via_d2)

    @classmethod
    def _unchecked(cls, shape, knot_z, knot_y, confidence, inside, via_d2) -> VMP:
        """A VMP of parts that already passed ``__init__``'s checks (a conditioning's result); a subclass with
        its own ``__init__`` gets it called."""
        if cls.__init__ is not VMP.__init__:
            return cls(shape, knot_z, knot_y, confidence, inside=inside, via_d2=via_d2)
        self = cls.__new__(cls)
        self._assign(shape, knot_z, knot_y, confidence, inside, via_d2)
        return self

    def _assign(self, shape, knot_z, knot_y, confidence, inside, via_d2) -> None:
        self.shape = shape
        self.knot_z = knot_z
        self.knot_y = knot_y
        self.confidence = confidence
        self.inside = inside
        self.via_d2 = via_d2
        self._segments_cache = None

    # -- construction --------------------------------------------------------------------------------
    @classmethod
    def from_demos(
        cls,
        demos,
        n_basis: int = 20,
        ridge: float = 1e-6,
        cov_reg: float = 1e-4,
        width: float | None = None,
        width_factor: float = 0.7,
        margin: float = 0.0,
        confidence: float = 0.95,
        basis=None,
    ) -> VMP:
        """Learn a VMP: ``h`` from the mean start and goal, ``f`` as a ProMP on ``demos - h``.

        Takes the same arguments as :meth:`ProMP.from_demos <hvmp.ProMP.from_demos>` (``basis`` included), plus
        ``confidence``.
        """
        demos = _check_demos(demos)
        start, goal = demos[:, 0].mean(0), demos[:, -1].mean(0)
        knot_z = torch.tensor([0.0, 1.0], dtype=demos.dtype, device=demos.device)
        knot_y = torch.stack([start, goal])
        z = torch.linspace(0.0, 1.0, demos.shape[1], dtype=demos.dtype, device=demos.device)
        h = start + z[:, None] * (goal - start)
        shape = ProMP.from_demos(
            demos - h,
            n_basis=n_basis,
            ridge=ridge,
            cov_reg=cov_reg,
            width=width,
            width_factor=width_factor,
            margin=margin,
            basis=basis,
        )
        return cls(shape, knot_z, knot_y, confidence=confidence)

    # -- properties ----------------------------------------------------------------------------------
    @property
    def n_dof(self) -> int:
        return self.shape.n_dof

    @property
    def batch_shape(self) -> torch.Size:
        return V.broadcast_shapes(self.shape.batch_shape, self.knot_z.shape[:-1], self.knot_y.shape[:-2])

    @property
    def dtype(self) -> torch.dtype:
        return self.shape.dtype

    @property
    def device(self) -> torch.device:
        return self.shape.device

    @property
    def threshold(self) -> float:
        """Squared-Mahalanobis threshold of the inside test: the chi-square quantile of ``confidence``."""
        return chi2_quantile(self.confidence, self.n_dof)

    def to(self, device=None, dtype=None) -> VMP:
        device, dtype = V.device_and_dtype(device, dtype)

        def move(x):
            return None if x is None else x.to(device=device, dtype=dtype if x.is_floating_point() else None)

        return type(self)(
            self.shape.to(device, dtype),
            move(self.knot_z),
            move(self.knot_y),
            self.confidence,
            move(self.inside),
            move(self.via_d2),
        )

    def state_dict(self) -> dict:
        """Everything that defines this VMP (its shape term's :meth:`ProMP.state_dict`, the knots of ``h``, the
        confidence and, when conditioned, ``inside`` and ``via_d2``); load with :meth:`from_state_dict`."""
        return {
            "shape": self.shape.state_dict(),
            "knot_z": self.knot_z,
            "knot_y": self.knot_y,
            "confidence": self.confidence,
            "inside": self.inside,
            "via_d2": self.via_d2,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> VMP:
        """The VMP that :meth:`state_dict` described; a missing entry raises ``KeyError`` naming it."""
        missing = [key for key in ("shape", "knot_z", "knot_y", "confidence") if key not in state]
        if missing:
            raise KeyError(f"not a VMP state_dict: missing {missing}")
        return cls(
            ProMP.from_state_dict(state["shape"]),
            state["knot_z"],
            state["knot_y"],
            state["confidence"],
            inside=state.get("inside"),
            via_d2=state.get("via_d2"),
        )

    def __getitem__(self, index) -> VMP:
        batch = self.batch_shape
        if not batch:
            raise IndexError("this VMP has no batch dimensions to index")
        index = V.batch_index(index, len(batch), "VMP")
        shape = self.shape.expand_batch(batch)  # a batch from the knots of h alone: the shape term's too

        def take(x, tail):
            return None if x is None else x.expand(*batch, *x.shape[x.dim() - tail :])[index]

        return type(self)(
            shape[index],
            take(self.knot_z, 1),
            take(self.knot_y, 2),
            self.confidence,
            take(self.inside, 0),
            take(self.via_d2, 1),
        )

    # -- decoding ------------------------------------------------------------------------------------
    def elementary(self, z) -> torch.Tensor:
        """The elementary trajectory ``h`` at phases ``z``.

        Parameters
        ----------
        z : tensor, shape (*Bz, n_z)

        Returns
        -------
        h : tensor, shape (*B, n_z, n_dof)
        """
        z = self.shape.check_phases(z, owner=self)
        return _interp(self.knot_z, self.knot_y, z)

    def _segments(self):
        """:func:`_segments` of this VMP's knots, computed once: the environment conditions one prior VMP
        every step, and its 13 slicing ops took longer than evaluating ``h`` at the via points. Recomputed
        when a knot tensor was replaced or changed in place (its version counter), or needs a gradient (a
        cached graph could be backpropagated only once); not cached under ``torch.compile``, which fuses the
        slicing anyway and cannot trace version counters."""
        knot_z, knot_y = self.knot_z, self.knot_y
        if (
            needs_grad(knot_z, knot_y)
            or torch.compiler.is_compiling()
            or knot_z.is_inference()
            or knot_y.is_inference()
        ):
            return _segments(knot_z, knot_y)
        cache = self._segments_cache
        if not (
            cache is not None
            and cache[0] is knot_z
            and cache[1] is knot_y
            and cache[2] == (knot_z._version, knot_y._version)
        ):
            # cloned: z0 and start are views of the knots, and a write the version counter misses (through
            # .data or a NumPy view) must not leave the cached segments half old, half new
            segments = tuple(x.clone() for x in _segments(knot_z, knot_y))
            cache = self._segments_cache = (knot_z, knot_y, (knot_z._version, knot_y._version), segments)
        return cache[3]

    def mean(self, z) -> torch.Tensor:
        """Mean trajectory ``h(z) + E[f(z)]``, shape (*B, n_z, n_dof)."""
        z = self.shape.check_phases(z, owner=self)
        mean_w, knot_z, knot_y = self.shape.mean_w, self.knot_z, self.knot_y
        if not needs_grad(z, mean_w, knot_z, knot_y):
            # without autograd: f decoded and h added a chunk of trajectories at a time, in the cache
            batch = V.broadcast_shapes(self.batch_shape, z.shape[:-1])
            (m, d), n_z, n = knot_y.shape[-2:], z.shape[-1], batch.numel()
            flat_knot_z = V.reshape_to(V.expand_to(knot_z, (*batch, m)), (n, m))
            flat_knot_y = V.reshape_to(V.expand_to(knot_y, (*batch, m, d)), (n, m, d))
            if z.shape[:-1].numel() == 1:
                flat_z = V.reshape_to(z, (n_z,))
            else:
                flat_z = V.reshape_to(V.expand_to(z, (*batch, n_z)), (n, n_z))

            segments = _segments(flat_knot_z, flat_knot_y)

            def add_h(out, rows):
                if rows != slice(0, n):  # one chunk of several: its rows of the segments
                    _add_h_([x[rows] for x in segments], flat_z if flat_z.dim() == 1 else flat_z[rows], out)
                else:
                    _add_h_(segments, flat_z, out)

            weights = V.expand_to(mean_w, (*batch, *mean_w.shape[-2:]))
            # the flattened shared grid: decode_t_rows would reshape a [1, n_z] grid once more
            out = decode_t_rows(self.shape.basis, flat_z if flat_z.dim() == 1 else z, weights, each=add_h)
            if out is not None:  # None: the basis needs gradients
                return out.transpose(-1, -2)
        f = decode_t(self.shape.basis(z), mean_w)  # [*B, D, n_z]
        return _interp_t(knot_z, knot_y, z, base=f).transpose(-1, -2)

    def cov(self, z, observation_noise: bool = True) -> torch.Tensor:
        """Covariance at phases ``z`` (all of it from ``f``; ``h`` is deterministic), (*B, n_z, n_dof, n_dof)."""
        return self._batched(self.shape.cov(z, observation_noise=observation_noise))

    def _batched(self, cov: torch.Tensor) -> torch.Tensor:
        """``cov [*B', n_z, D, D]`` expanded (a view) to this VMP's batch shape, which batched knots of ``h`` can
        give it beyond the shape term's."""
        return V.expand_to(cov, (*V.broadcast_shapes(cov.shape[:-3], self.batch_shape), *cov.shape[-3:]))

    def time_derivative(self, z, order: int = 1, rate=1.0, rate_derivative=0.0):
        """Mean and covariance of the velocity (``order=1``) or acceleration (``order=2``) in time.

        ``h`` is piecewise linear in phase, so it adds ``rate h'(z)`` to the mean velocity and
        ``rate_derivative h'(z)`` to the mean acceleration (its second derivative is zero between knots; at a
        knot ``h'`` is the slope of the segment that ends there, as autograd's derivative is). The covariance
        is all ``f``'s (:meth:`ProMP.time_derivative`).
        """
        mean, cov = self.shape.time_derivative(z, order, rate, rate_derivative)
        z = self.shape.check_phases(z, owner=self)
        slope = _slope(self.knot_z, self.knot_y, z)  # [*B', n_z, D]
        factor = V.as_tensor(rate if order == 1 else rate_derivative, "rate", like=z)
        return mean + factor.unsqueeze(-1) * slope, self._batched(cov)

    def sample(self, n: int, z, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``n`` trajectories, shape (n, *B, n_z, n_dof)."""
        return V.add_to_samples(self.elementary(z), self.shape.sample(n, z, generator=generator))

    def mahalanobis(self, z, y, cov_extra=None) -> torch.Tensor:
        """Squared Mahalanobis distance of ``y [*B, n, n_dof]`` from the marginal at ``z [*B, n]``."""
        cov = self.cov(z)
        if cov_extra is not None:
            cov = cov + cov_extra
        return mahalanobis(y, self.mean(z), cov, squared=True)

    # -- conditioning ----------------------------------------------------------------------------------
    def condition(self, z_via, y_via, cov_via=None) -> VMP:
        """Condition on via points, choosing the modulation per batch element (see the module docstring).

        Parameters
        ----------
        z_via : tensor, shape (*B, n_via)
            Phases in [0, 1]; a via point at 0 or 1 replaces the start or goal knot of ``h``.
        y_via : tensor, shape (*B, n_via, n_dof)
        cov_via : tensor, shape (*B, n_via, n_dof, n_dof), optional
            Via-point uncertainty; widens the inside test (eq. 2.30) and softens the ``f`` conditioning.

        Returns
        -------
        VMP
            With ``inside`` (*B,) and ``via_d2`` (*B, n_via) set.
        """
        z_via, y_via, cov_via = self.shape.check_via(z_via, y_via, cov_via)
        # via points that share a phase: the newest (the last) wins, in both branches
        n_via = z_via.shape[-1]
        # a few via points' phases in Python: ties and the knots' order found by comparisons
        rows = V.few_rows(z_via)
        if n_via > 1 and _may_tie(z_via, rows):
            same = z_via[..., :, None] == z_via[..., None, :]  # [*B, V, V]
            newest = torch.where(same, torch.arange(n_via, device=z_via.device), -1).amax(-1)  # [*Bz, V]
            # gathered over the batch all three broadcast to: y_via and cov_via may carry more of it than z_via
            batch = V.broadcast_shapes(
                z_via.shape[:-1], y_via.shape[:-2], () if cov_via is None else cov_via.shape[:-3]
            )
            newest = newest.expand(*batch, n_via)
            y_via = torch.gather(
                y_via.expand(*batch, *y_via.shape[-2:]),
                -2,
                newest[..., None].expand(*newest.shape, self.n_dof),
            )
            if cov_via is not None:
                index = newest[..., None, None].expand(*newest.shape, *cov_via.shape[-2:])
                # a via axis of 1 (one covariance for every via point) broadcasts: expanded to n_via first
                cov_via = torch.gather(cov_via.expand(*batch, n_via, *cov_via.shape[-2:]), -3, index)
        terms = self.shape.via_terms(z_via)  # in hvmp.promp.SOLVE_DTYPE; the inside test in ours
        f_mean = terms.via_mean().to(self.dtype)  # [*B, V, D]
        h_via = _interp_t(self.knot_z, self.knot_y, z_via, segments=self._segments()).transpose(-1, -2)
        cov = terms.via_cov().to(self.dtype) + self.shape.obs_cov  # the nominal marginal at each via point
        if cov_via is not None:
            cov = cov + cov_via
        d2 = mahalanobis(y_via, h_via + f_mean, cov, squared=True)  # [*B, V]
        inside = (d2 <= self.threshold).all(-1)  # [*B]
        mask = inside.view(*inside.shape, 1, 1)  # one view, where [..., None, None] dispatches two
        # inside: f absorbs the via point; outside: h does, and f is pinned to its own mean there
        f_target = torch.where(mask, y_via - h_via, f_mean)
        knot_vals = torch.where(mask, h_via, y_via - f_mean)
        shape = self.shape.condition_on(z_via, f_target, cov_via, terms=terms)
        knot_z, knot_y = _merge_knots(self.knot_z, self.knot_y, z_via, knot_vals, rows)
        return self._unchecked(shape, knot_z, knot_y, self.confidence, inside, d2)

    def __repr__(self) -> str:
        return (
            f"VMP(n_dof={self.n_dof}, basis={self.shape.basis}, batch_shape={tuple(self.batch_shape)}, "
            f"n_knots={self.knot_z.shape[-1]}, confidence={self.confidence})"
        )


def _interp_t(
    knot_z: torch.Tensor, knot_y: torch.Tensor, z: torch.Tensor, base=None, segments=None
) -> torch.Tensor:
    """Piecewise-linear interpolation as a sum of clamped ramps, DoFs before phases: [*B', D, n_z].

    ``h(z) = y_0 + sum_j (y_{j+1} - y_j) * clamp((z - z_j) / (z_{j+1} - z_j), 0, 1)``. Bounded ramps, not
    slopes: two knots 1e-6 apart in float32 stay exact at both phases, and a zero-length segment is simply a
    step, so duplicated knots need no special case. No gather; batched; differentiable. ``base``
    ([*B', D, n_z], e.g. the decoded f) is added in the same batched matmul.

    knot_z [*B, M], knot_y [*B, M, D], z [*Bz, n_z]; ``segments``: :func:`_segments` of the knots, if known
    """
    z0, inv, steps, start = _segments(knot_z, knot_y) if segments is None else segments
    if needs_grad(knot_z, knot_y, z, base):
        ramp = z.unsqueeze(-2) - z0  # [*B', M-1, n_z]
        x = ramp * inv
        # One-sided derivatives at the knots: clamp passes gradient on [0, 1], so at a knot both the segment
        # that ends there (x = 1) and the one that starts there (x = 0) would count. A ramp passes gradient
        # on (0, 1] only, so a knot takes the slope of the segment that ends there (the left derivative: the
        # environment decodes a segment up to its via point), and z = 0 that of the first segment.
        # "the first segment" is the first of positive length: a via point at 0 duplicates the start knot
        starts_here = (x == 0) & _first_segment(knot_z).unsqueeze(-1)
        x = torch.where((x > 0) | starts_here, x, x.detach())
        base = start if base is None else base + start
        return base + steps @ x.clamp(0.0, 1.0)
    ramp = (z.unsqueeze(-2) - z0).mul_(inv).clamp_(0.0, 1.0)
    base = start if base is None else base + start
    if steps.shape[-1] == 1:  # one segment (an unconditioned h): an outer product, without matmul's views
        return torch.addcmul(base, steps, ramp)
    return base + steps @ ramp


def _add_h_(segments, z: torch.Tensor, out: torch.Tensor) -> None:
    """``out += h(z)`` in place, DoFs before phases (:func:`_interp_t`'s sum of ramps, without autograd).

    segments: :func:`_segments` of knots [R, M] and [R, M, D]; z [n_z] or [R, n_z]; out [R, D, n_z]
    """
    z0, inv, steps, start = segments
    ramp = (z.unsqueeze(-2) - z0).mul_(inv).clamp_(0.0, 1.0)  # [R, M-1, n_z]
    out.add_(start).baddbmm_(steps, ramp)


def _segments(knot_z: torch.Tensor, knot_y: torch.Tensor):
    """The segments of ``h``: their start phases ``z0 [*B, M-1, 1]``, inverse lengths ``inv [*B, M-1, 1]``,
    value steps ``steps [*B, D, M-1]`` and the value at phase 0, ``start [*B, D, 1]``."""
    # narrow and select rather than indexing with an ellipsis: the same views at a third of the cost each
    m = knot_z.shape[-1]
    knots = knot_z.unsqueeze(-1)  # [*B, M, 1]
    z0 = knots.narrow(-2, 0, m - 1)
    inv = (knots.narrow(-2, 1, m - 1) - z0).clamp_min_(torch.finfo(knot_z.dtype).tiny ** 0.5).reciprocal_()
    steps = (knot_y.narrow(-2, 1, m - 1) - knot_y.narrow(-2, 0, m - 1)).transpose(-1, -2)
    return z0, inv, steps, knot_y.select(-2, 0).unsqueeze(-1)


def _slope(knot_z: torch.Tensor, knot_y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``h'(z)``: the slope of the segment each phase lies in, ``(z_j, z_j+1]`` (the first segment at 0), [*B', n_z, D]."""
    z0, z1 = knot_z[..., :-1, None], knot_z[..., 1:, None]  # [*B, M-1, 1]
    inside = (z.unsqueeze(-2) > z0) & (z.unsqueeze(-2) <= z1)  # [*B', M-1, n_z]
    inside = inside | (_first_segment(knot_z).unsqueeze(-1) & (z.unsqueeze(-2) <= z0))
    steps = knot_y[..., 1:, :] - knot_y[..., :-1, :]  # [*B, M-1, D]
    slopes = steps / (z1 - z0).clamp_min(torch.finfo(knot_z.dtype).tiny ** 0.5)
    return inside.transpose(-1, -2).to(slopes.dtype) @ slopes


def _first_segment(knot_z: torch.Tensor) -> torch.Tensor:
    """Which segment is the first of positive length, [*B, M-1] (one True per row; the first segment when all
    knots coincide): the one whose slope ``h`` has at phase 0. Knots are sorted, so it is the segment that
    starts at the first knot and ends beyond it; zero-length segments before it come from a via point at 0."""
    z0, z1 = knot_z[..., :-1], knot_z[..., 1:]
    first = (z0 == knot_z[..., :1]) & (z1 > z0)
    # all knots at one phase: no segment of positive length; the first one, as before
    none = ~first.any(-1, keepdim=True)
    first[..., :1] |= none
    return first


def _interp(knot_z: torch.Tensor, knot_y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``h`` at phases ``z``: [*B', n_z, D] (see :func:`_interp_t`)."""
    return _interp_t(knot_z, knot_y, z).transpose(-1, -2)


def _may_tie(z: torch.Tensor, rows: list[list] | None = None, is_sorted: bool = False) -> bool:
    """Whether two phases in a row of ``z [*B, n]`` may be equal: False only where it is known that none are.

    All phases distinct is the common case and needs no newest-wins gather. On the CPU the check is cheaper
    than the gather: a few phases are compared in Python (``rows``, :func:`hvmp._validation.few_rows`), more
    by tensor operations. On a GPU (and under torch.compile) the check would be a host sync (a graph break),
    so there the gather always runs. ``is_sorted``: each row is ascending, so equal phases are neighbours.
    """
    if z.device.type != "cpu" or torch.compiler.is_compiling():
        return True
    rows = V.few_rows(z) if rows is None else rows
    if rows is not None:
        if is_sorted:
            return any(a == b for row in rows for a, b in itertools.pairwise(row))
        return any(len(set(row)) < len(row) for row in rows)
    if is_sorted:
        return bool((z[..., 1:] == z[..., :-1]).any())
    same = z[..., :, None] == z[..., None, :]
    return int(same.sum()) > same.shape[:-1].numel()


#: permutations of ``[knots, vias]`` into phase order, by (n_knots, n_via, segment, device) (:func:`_known_order`)
_ORDERS: dict[tuple, torch.Tensor] = {}


def _known_order(knot_z: torch.Tensor, rows: list[list] | None) -> torch.Tensor | None:
    """The permutation that sorts ``[knots, vias]`` where it is known without sorting, else None: unbatched
    knots and every row of via phases (``rows``) ascending, distinct and strictly inside one and the same
    segment of ``h`` (the environment's case: two via points ahead on the prior's one segment). Then the
    order is ``[knots up to the segment, vias, the rest]``, one index_select instead of a sort and a gather."""
    if not rows or knot_z.dim() != 1:  # None, or an empty batch
        return None
    knots = knot_z.tolist()
    first = rows[0][0]
    j = next((i for i in range(len(knots) - 1) if knots[i] < first < knots[i + 1]), None)
    if j is None:
        return None
    low, high = knots[j], knots[j + 1]
    for row in rows:
        if not (low < row[0] and row[-1] < high and all(a < b for a, b in itertools.pairwise(row))):
            return None
    m, v = len(knots), len(rows[0])
    key = (m, v, j, knot_z.device)
    order = _ORDERS.get(key)
    if order is None:
        order = [*range(j + 1), *range(m, m + v), *range(j + 1, m)]
        with torch.inference_mode(False):  # a cached inference tensor could not be saved for backward later
            order = _ORDERS[key] = torch.tensor(order, device=knot_z.device)
    return order


def _merge_knots(knot_z, knot_y, z_via, y_via, rows=None):
    """Insert via knots into ``h``'s knots; at equal phases the newest knot wins.

    Knots that share a phase (a via point at 0 or 1 and the start or goal, two via points at one phase, chained
    conditioning) all take the value of the newest among them, so ``h`` passes through the newest via point
    at that phase and has no step there.
    """
    batch = V.broadcast_shapes(knot_z.shape[:-1], knot_y.shape[:-2], z_via.shape[:-1], y_via.shape[:-2])
    d = knot_y.shape[-1]

    def ex(x, tail):
        return V.expand_to(x, (*batch, *x.shape[x.dim() - tail :]))

    # order [existing knots, new vias in their order]: a stable sort keeps that age order among equal phases,
    # so the newest knot of every group of equal phases comes last in it
    all_z = torch.cat([ex(knot_z, 1), ex(z_via, 1)], dim=-1)
    all_y = torch.cat([ex(knot_y, 2), ex(y_via, 2)], dim=-2)
    order = _known_order(knot_z, rows)
    if order is not None:  # sorted without a sort, and without ties
        return all_z.index_select(-1, order), all_y.index_select(-2, order)
    all_z, order = torch.sort(all_z, dim=-1, stable=True)
    all_y = torch.take_along_dim(all_y, order.unsqueeze(-1), -2)
    if not _may_tie(all_z, is_sorted=True):  # no group of equal phases: every knot is its own newest
        return all_z, all_y
    # the last index of each knot's group of equal phases: in the sorted phases, the last one not above it
    last = torch.searchsorted(all_z, all_z, right=True) - 1
    # the group's phase is the newest knot's as well: the same value, but the segment that ends at the group
    # (at its first knot) must carry the newest knot's phase gradient, or d h / d z_via of a via point that
    # lands on an older knot (the goal at 1) goes into a zero-length segment
    if needs_grad(z_via, knot_z):
        all_z = torch.gather(all_z, -1, last)
    return all_z, torch.gather(all_y, -2, last.unsqueeze(-1).expand(*last.shape, d))
