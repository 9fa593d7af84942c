"""The set-function contract every solver and experiment relies on.

A set function ``f`` over the ground set ``{0, ..., n-1}`` exposes its exact value on
0/1 masks and its multilinear extension

    F(x) = E_{S ~ x} f(S) = sum_S f(S) prod_{i in S} x_i prod_{i not in S} (1 - x_i),

together with the vector of gains ``F(x with x_j = 1) - F(x)``. On a 0/1 mask ``F``
agrees with ``f``, so ``gains(mask)`` is the vector of discrete marginal gains, the one
primitive that every greedy solver and D-CSG share.

Reference: Calinescu, Chekuri, Pal, Vondrak, "Maximizing a monotone submodular function
subject to a matroid constraint", SIAM J. Comput. 2011 (the multilinear extension).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar

import torch

from relax.tuning import TUNING, KernelPlan, Tuning
from relax.validation import as_mask, as_point, as_trusted_point, check_positive_int

__all__ = ["GreedyState", "NotSupportedError", "SetFunction"]


class NotSupportedError(NotImplementedError, ValueError):
    """A relaxation was requested from a function that does not provide it.

    Also a ``ValueError``: asking for it is a bad argument (the wrong function for the
    solver), and callers that catch bad input by ``ValueError`` see it.
    """


class SetFunction(ABC):
    """A normalized set function with its exact value and continuous relaxations.

    Subclasses implement ``_value`` and ``_multilinear`` (and usually a closed-form
    ``_gains``) on validated inputs; the public methods validate, then dispatch.

    Capability flags (class or instance attributes, never discovered by try/except):

    * ``has_lp_relaxation``: ``lp_relaxation`` gives a piecewise-linear concave relaxation.
    * ``has_concave_relaxation``: ``concave_relaxation`` gives a smooth (conic) one.
    * ``exact_multilinear``: ``multilinear``/``gains`` are exact (``False``: an estimate).
    * ``has_closed_form_vjp``: ``gains_vjp`` differentiates ``gains`` in closed form
      (otherwise by recomputing ``gains`` under autograd).
    * ``has_coverage_layout``: ``coverage_layout()`` gives the CSR arrays of a weighted
      coverage function (:class:`~relax.coverage.CoverageLayout`), for row-by-row
      compiled kernels.
    * ``has_compiled_greedy``: ``compiled_greedy`` runs the greedy solvers' whole loop in
      one compiled call (coverage functions), where :meth:`plan` says ``"compiled"``.

    Data tensors are stored once and copied to the input's device and dtype on first
    use (cached), so one function object serves CPU and GPU callers alike.

    Where a function has several exact kernels, :meth:`plan` picks them from the
    measured cut-offs in ``tuning`` (:mod:`relax.tuning`), in one place.
    """

    has_lp_relaxation: ClassVar[bool] = False
    has_concave_relaxation: ClassVar[bool] = False
    has_closed_form_vjp: ClassVar[bool] = False
    has_coverage_layout: ClassVar[bool] = False
    has_compiled_greedy: ClassVar[bool] = False
    exact_multilinear: bool = True
    tuning: Tuning = TUNING

    def __init__(self, n: int) -> None:
        self._n = check_positive_int(n, "n", minimum=1)
        self._cast_cache: dict[tuple[str, torch.device, torch.dtype], torch.Tensor] = {}
        self._plans: dict[tuple[Any, ...], KernelPlan] = {}

    # ------------------------------------------------------------------ contract
    @property
    def n(self) -> int:
        """Ground-set size."""
        return self._n

    @property
    def entries(self) -> int:
        """The operand entries one evaluation touches per row (``n`` here; sparse
        functions add their incidences): the size that plans threads (:mod:`relax.threads`)."""
        return self._n

    def value(self, mask: Any) -> torch.Tensor:
        """Exact ``f(S)`` for a batch of 0/1 masks: ``(..., n) -> (...)``."""
        return self._value(as_mask(mask, self._n, "mask"))

    def multilinear(self, x: Any, *, check: bool = True) -> torch.Tensor:
        """Multilinear extension ``F(x)``, differentiable: ``(..., n) -> (...)``.

        ``check=False`` skips the value checks (finite, inside ``[0, 1]``), which cost a
        host synchronization each; for solvers that evaluate points they generated
        themselves from validated costs. The type and shape are always checked.
        """
        return self._multilinear(self._point(x, check))

    def gains(self, x: Any, *, check: bool = True) -> torch.Tensor:
        """``F(x with x_j = 1) - F(x)`` for every ``j``, differentiable: ``(..., n) -> (..., n)``.

        On a 0/1 mask this is the discrete marginal gain ``f(S + j) - f(S)`` (0 for ``j in S``).
        ``check``: as in :meth:`multilinear`.
        """
        return self._gains(self._point(x, check))

    def gains_at(self, x: Any, index: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        """``gains(x)`` at the elements ``index`` only: ``(..., n), (..., r) -> (..., r)``.

        Lazy greedy asks for one element per row; functions with a cheaper local formula
        override ``_gains_at``. ``check``: as in :meth:`multilinear`, and indices outside
        ``[0, n)`` raise ``IndexError`` (unchecked, they are the caller's responsibility).
        """
        x = self._point(x, check)
        if not isinstance(index, torch.Tensor) or index.dtype != torch.int64:
            raise TypeError("index: expected an int64 tensor of element indices")
        if check and index.numel() and (bool((index < 0).any()) or
                                        bool((index >= self._n).any())):
            raise IndexError(f"index: element indices must lie in [0, {self._n}), got "
                             f"min {int(index.min())} and max {int(index.max())}")
        return self._gains_at(x, index)

    def gains_vjp(self, x: Any, *, check: bool = True
                  ) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        """``(gains(x), vjp)`` with ``vjp(v) = v^T d gains(x) / dx``, both without a graph.

        The shape of ``torch.func.vjp``, for solvers that unroll many gains evaluations and
        differentiate them by hand (D-CSG): no autograd graph is recorded, and functions
        with a closed-form derivative (``has_closed_form_vjp``) evaluate ``vjp`` from a few
        quantities kept from the forward. The default recomputes ``gains`` under autograd
        inside ``vjp``, so it suits deterministic functions only (``exact_multilinear``).
        ``v`` has the shape of ``x``; so has the result, a fresh tensor the caller may
        update in place. ``check``: as in :meth:`multilinear`.
        """
        x = self._point(x, check).detach()
        return self._gains_vjp(x)

    def plan(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
             ) -> KernelPlan:
        """The kernels this function uses on inputs of ``shape`` (``(..., n)``), ``dtype``
        and ``device`` (:class:`~relax.tuning.KernelPlan`), chosen from ``self.tuning``.

        The default: whole batches, re-evaluated greedy gains, and ``gains_vjp`` by
        autograd (or the function's closed form where ``has_closed_form_vjp``).
        Subclasses with several kernels override ``_plan``; plans are cached per key.
        """
        key = (tuple(shape), dtype, torch.device(device), self.tuning)
        found = self._plans.get(key)
        if found is None:
            if len(self._plans) > 64:  # many batch shapes (a sweep): keep the cache small
                self._plans.clear()
            found = self._plans[key] = self._plan(*key[:3])
        return found

    def _plan(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
              ) -> KernelPlan:
        return KernelPlan(gains_vjp="closed-form" if self.has_closed_form_vjp else "autograd")

    def block_rows(self, like: torch.Tensor) -> int | None:
        """How many batch rows a solver should evaluate at once on ``like``'s device
        (``plan(...).block_rows``).

        A hint for solvers that make many evaluations of one batch (D-CSG): on CPU, very
        large batches run faster per row in blocks (their temporaries stay smaller), while
        small blocks pay kernel launches per row. ``None``: no preference (the whole
        batch).
        """
        return self.plan(tuple(like.shape), like.dtype, like.device).block_rows

    def greedy_state(self, like: torch.Tensor, incremental: bool | None = None
                     ) -> GreedyState:
        """Marginal gains of growing 0/1 sets, starting empty, for the greedy solvers.

        ``like`` is a ``(..., n)`` tensor giving the batch shape, dtype and device (the
        costs). The state's ``gains`` are ``f(e | S)`` (0 for ``e in S``), the same as
        ``gains(mask)``; functions with a cheaper update than re-evaluating all gains
        (coverage: only elements sharing a target with the added one change) return a
        state that updates them in place where :meth:`plan` says so (``incremental=None``),
        always (``True``) or never (``False``: gains re-evaluated after each addition).
        """
        return GreedyState(self, like)

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``(cvxpy expression, constraints)``: a piecewise-linear concave relaxation of f."""
        raise NotSupportedError(
            f"{type(self).__name__} has no lp_relaxation; it provides: "
            f"{', '.join(self.relaxations()) or 'no convex relaxation'}"
        )

    def concave_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``(cvxpy expression, constraints)``: a smooth concave (conic) relaxation of f."""
        raise NotSupportedError(
            f"{type(self).__name__} has no concave_relaxation; it provides: "
            f"{', '.join(self.relaxations()) or 'no convex relaxation'}"
        )

    def relaxations(self) -> list[str]:
        """Names of the convex relaxations this function provides."""
        names = []
        if self.has_lp_relaxation:
            names.append("lp_relaxation")
        if self.has_concave_relaxation:
            names.append("concave_relaxation")
        return names

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self._n})"

    # ------------------------------------------------------------ implementation
    @abstractmethod
    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        """Exact value on a validated floating 0/1 mask."""

    @abstractmethod
    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        """Multilinear extension on a validated point."""

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        # Generic fallback: raise each coordinate to 1 in turn (n extra evaluations,
        # batched). Closed-form subclasses override this.
        n = self._n
        eye = torch.eye(n, dtype=torch.bool, device=x.device)
        raised = torch.where(eye, torch.ones((), dtype=x.dtype, device=x.device),
                             x.unsqueeze(-2))
        return self._multilinear(raised) - self._multilinear(x).unsqueeze(-1)

    def _gains_at(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return self._gains(x).gather(-1, index)

    def _gains_vjp(self, x: torch.Tensor
                   ) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        with torch.no_grad():
            gains = self._gains(x)

        def vjp(v: torch.Tensor) -> torch.Tensor:
            with torch.enable_grad():
                leaf = x.detach().requires_grad_()
                (grad,) = torch.autograd.grad(self._gains(leaf), leaf, v.to(x.dtype))
            return grad

        return gains, vjp

    def _point(self, x: Any, check: bool) -> torch.Tensor:
        if check:
            return as_point(x, self._n, "x")
        return as_trusted_point(x, self._n, "x")

    def _cast(self, key: str, data: torch.Tensor, like: torch.Tensor,
              floating: bool = True) -> torch.Tensor:
        """``data`` on ``like``'s device (and dtype when ``floating``), cached."""
        dtype = like.dtype if floating else data.dtype
        cache_key = (key, like.device, dtype)
        cached = self._cast_cache.get(cache_key)
        if cached is None:
            cached = data.to(device=like.device, dtype=dtype)
            self._cast_cache[cache_key] = cached
        return cached


class GreedyState:
    """The discrete marginal gains ``f(e | S)`` of a batch of sets ``S`` that only grow.

    Every greedy solver reads the gains, picks one element per row and adds it to the
    rows that take it. This default re-evaluates ``f.gains(mask)`` after each addition;
    functions with a local update subclass it (see ``SetFunction.greedy_state``).

    Attributes:
        mask: ``(..., n)`` the current sets as 0/1 (the dtype of ``like``).
        exact: ``True`` when ``gains`` are full evaluations (or updates without rounding);
            ``False`` when they carry rounding from incremental updates, bounded by
            ``tolerance()``, and :meth:`gains_exact_at` gives values computed afresh.
    """

    exact = True

    def __init__(self, f: SetFunction, like: torch.Tensor) -> None:
        self.f = f
        self.mask = torch.zeros(like.shape, dtype=like.dtype, device=like.device)
        self._gains: torch.Tensor | None = None

    @property
    def gains(self) -> torch.Tensor:
        """``(..., n)`` marginal gains ``f(e | S)`` of the current sets (evaluated on use)."""
        if self._gains is None:
            self._gains = self.f.gains(self.mask, check=False)
        return self._gains

    def gains_exact_at(self, index: torch.Tensor) -> torch.Tensor:
        """``f(e | S)`` at the elements ``index`` (``(..., r)``), computed afresh.

        Equal for elements whose marginal contributions are equal term by term, so greedy
        solvers settle near-ties of inexact states with it (lowest index first).
        """
        return self.gains.gather(-1, index)

    def tolerance(self) -> float:
        """A bound on the rounding error of ``gains`` (0 for exact states)."""
        return 0.0

    def add(self, index: torch.Tensor, take: torch.Tensor) -> None:
        """Add element ``index[r]`` to the rows ``r`` where ``take[r]`` (both ``(...)``)."""
        idx = index.unsqueeze(-1)
        # max(old, take): rows that do not take keep their mask whatever index points at.
        self.mask = self.mask.scatter_reduce(-1, idx, take.unsqueeze(-1).to(self.mask.dtype),
                                             reduce="amax")
        self._gains = None
