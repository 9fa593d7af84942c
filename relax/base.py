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
from typing import Any, ClassVar

import torch

from relax.validation import as_mask, as_point, check_positive_int

__all__ = ["NotSupportedError", "SetFunction"]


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

    Data tensors are stored once and copied to the input's device and dtype on first
    use (cached), so one function object serves CPU and GPU callers alike.
    """

    has_lp_relaxation: ClassVar[bool] = False
    has_concave_relaxation: ClassVar[bool] = False
    exact_multilinear: bool = True

    def __init__(self, n: int) -> None:
        self._n = check_positive_int(n, "n", minimum=1)
        self._cast_cache: dict[tuple[str, torch.device, torch.dtype], torch.Tensor] = {}

    # ------------------------------------------------------------------ contract
    @property
    def n(self) -> int:
        """Ground-set size."""
        return self._n

    def value(self, mask: Any) -> torch.Tensor:
        """Exact ``f(S)`` for a batch of 0/1 masks: ``(..., n) -> (...)``."""
        return self._value(as_mask(mask, self._n, "mask"))

    def multilinear(self, x: Any) -> torch.Tensor:
        """Multilinear extension ``F(x)``, differentiable: ``(..., n) -> (...)``."""
        return self._multilinear(as_point(x, self._n, "x"))

    def gains(self, x: Any) -> torch.Tensor:
        """``F(x with x_j = 1) - F(x)`` for every ``j``, differentiable: ``(..., n) -> (..., n)``.

        On a 0/1 mask this is the discrete marginal gain ``f(S + j) - f(S)`` (0 for ``j in S``).
        """
        return self._gains(as_point(x, self._n, "x"))

    def gains_at(self, x: Any, index: torch.Tensor) -> torch.Tensor:
        """``gains(x)`` at the elements ``index`` only: ``(..., n), (..., r) -> (..., r)``.

        Lazy greedy asks for one element per row; functions with a cheaper local formula
        override ``_gains_at``.
        """
        x = as_point(x, self._n, "x")
        if not isinstance(index, torch.Tensor) or index.dtype != torch.int64:
            raise TypeError("index: expected an int64 tensor of element indices")
        return self._gains_at(x, index)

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
