"""Weighted and probabilistic coverage, with closed-form multilinear extensions.

Weighted coverage: element ``i`` covers the targets ``T_i``; ``f(S) = sum_u a_u [u covered]``.
With ``P_u(x) = prod_{i covers u} (1 - x_i)`` (the probability that nobody covers u),

    F(x) = sum_u a_u (1 - P_u(x)),        gains_j(x) = sum_{u in T_j} a_u P_u(x).

Probabilistic coverage: element ``i`` detects target ``u`` with probability ``p_iu``;
``f(S) = sum_u a_u (1 - prod_{i in S} (1 - p_iu))``, and with ``P_u = prod_i (1 - p_iu x_i)``

    F(x) = sum_u a_u (1 - P_u(x)),
    gains_j(x) = (1 - x_j) sum_u a_u p_ju prod_{i != j} (1 - p_iu x_i),

the leave-one-out product taken as exclusive prefix times suffix products, never by
division, so ``x_i = 1`` and ``p = 1`` stay finite. Both cost O(nnz) per evaluation.

Reference: Krause and Golovin, "Submodular Function Maximization", 2014 (coverage);
El-Arini et al., KDD 2009 (probabilistic coverage).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from relax.base import SetFunction
from relax.incidence import read_entries, read_weights
from relax.segments import Segments, exclusive_cumprod

__all__ = ["ProbabilisticCoverage", "WeightedCoverage"]

# log(1 - p) is -inf at p = 1; the exponential-cone relaxation uses this floor instead,
# which changes f at 0/1 points by at most a_u * 1e-12 per target.
_LOG_MISS_FLOOR = math.log(1e-12)


class _TargetProducts(SetFunction):
    """Shared machinery: ``F = sum_u a_u (1 - prod_i (1 - c_iu x_i))`` over sparse entries."""

    def __init__(self, elements: np.ndarray, targets: np.ndarray, coeffs: np.ndarray,
                 n: int, m: int, weights: np.ndarray) -> None:
        super().__init__(n)
        self.m = m
        self._entries = (elements, targets, coeffs)
        self._segments = Segments(elements, targets, coeffs, n, m)
        self._weights = torch.from_numpy(weights)

    @property
    def nnz(self) -> int:
        """Number of non-zero (element, target) incidences."""
        return self._segments.nnz

    @property
    def weights(self) -> torch.Tensor:
        """Target weights ``a`` (float64, CPU)."""
        return self._weights

    def matrix(self) -> sp.csr_array:
        """The ``(n, m)`` incidence/probability matrix as scipy CSR."""
        e, t, c = self._entries
        return sp.csr_array((c, (e, t)), shape=(self.n, self.m))

    def _factors(self, x: torch.Tensor, i: int) -> torch.Tensor:
        bucket = self._segments.buckets[i]
        coeffs = self._cast(f"c{i}", bucket.coeffs, x)
        return 1 - coeffs * Segments.gather(x, bucket.elements)

    def _bucket_weights(self, x: torch.Tensor, i: int) -> torch.Tensor:
        return self._cast("a", self._weights, x)[self._segments.buckets[i].targets]

    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        for i in range(len(self._segments.buckets)):
            miss = self._factors(x, i).prod(-1)
            total = total + ((1 - miss) * self._bucket_weights(x, i)).sum(-1)
        return total

    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        # On 0/1 points every factor product is exact, so F(mask) is f(mask).
        return self._multilinear(mask)


class WeightedCoverage(_TargetProducts):
    """``f(S) = sum_u a_u [some i in S covers u]``.

    Args:
        incidence: ``(n, m)`` 0/1 matrix (dense, ``scipy.sparse``) or index lists
            (``incidence[i]`` = targets covered by element ``i``).
        weights: ``(m,)`` non-negative target weights ``a`` (default all ones).
        num_targets: ``m`` when ``incidence`` is index lists and trailing targets are
            covered by nobody.
    """

    has_lp_relaxation = True

    def __init__(self, incidence: object, weights: object = None,
                 num_targets: int | None = None) -> None:
        e, t, v, n, m = read_entries(incidence, "incidence", num_targets)
        if not np.all(v == 1):
            raise ValueError("incidence: expected 0/1 entries (element i covers target u); "
                             "use ProbabilisticCoverage for detection probabilities")
        super().__init__(e, t, v, n, m, read_weights(weights, m))

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        parts, tables = [], []
        for i, bucket in enumerate(self._segments.buckets):
            miss = self._factors(x, i).prod(-1)  # P_u
            contrib = (miss * self._bucket_weights(x, i)).unsqueeze(-1)
            parts.append(contrib.expand(contrib.shape[:-1] + (bucket.elements.shape[-1],)))
            tables.append(self._cast(f"e{i}", bucket.elements, x, floating=False))
        return self._segments.scatter(parts, tables, x)

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u min(1, sum_i A_iu x_i)``: concave, exact at 0/1 points."""
        import cvxpy as cp

        return self._weights.numpy() @ cp.minimum(1, self.matrix().T @ x), []

    def __repr__(self) -> str:
        return f"WeightedCoverage(n={self.n}, m={self.m}, nnz={self.nnz})"


class ProbabilisticCoverage(_TargetProducts):
    """``f(S) = sum_u a_u (1 - prod_{i in S} (1 - p_iu))``: expected weight detected.

    Args:
        probs: ``(n, m)`` detection probabilities in [0, 1] (dense or ``scipy.sparse``).
        weights: ``(m,)`` non-negative target weights (default all ones).

    ``p = 1`` is exact everywhere in ``value``, ``multilinear`` and ``gains``. In
    ``concave_relaxation`` the miss log-probability ``log(1 - p)`` is floored at
    ``log(1e-12)`` (``-inf`` has no conic form), so there ``f`` at 0/1 points is off by at
    most ``1e-12 * a_u`` per target.
    """

    has_lp_relaxation = True
    has_concave_relaxation = True

    def __init__(self, probs: object, weights: object = None) -> None:
        e, t, v, n, m = read_entries(probs, "probs", index_lists=False)
        if v.size and (v.min() < 0 or v.max() > 1):
            raise ValueError(f"probs: probabilities must lie in [0, 1], got min {v.min():.6g} "
                             f"and max {v.max():.6g}")
        super().__init__(e, t, v, n, m, read_weights(weights, m))

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        parts, tables = [], []
        for i, bucket in enumerate(self._segments.buckets):
            factors = self._factors(x, i)
            others = exclusive_cumprod(factors) * exclusive_cumprod(factors, reverse=True)
            coeffs = self._cast(f"c{i}", bucket.coeffs, x)
            parts.append(others * coeffs * self._bucket_weights(x, i).unsqueeze(-1))
            tables.append(self._cast(f"e{i}", bucket.elements, x, floating=False))
        return (1 - x) * self._segments.scatter(parts, tables, x)

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u min(1, sum_i p_iu x_i)``: the piecewise-linear upper bound of F."""
        import cvxpy as cp

        return self._weights.numpy() @ cp.minimum(1, self.matrix().T @ x), []

    def concave_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u (1 - exp(sum_i x_i log(1 - p_iu)))``: exponential-cone, exact at 0/1."""
        import cvxpy as cp

        e, t, p = self._entries
        with np.errstate(divide="ignore"):  # log1p(-1) = -inf, floored just below
            log_miss = np.maximum(np.log1p(-np.minimum(p, 1.0)), _LOG_MISS_FLOOR)
        L = sp.csr_array((log_miss, (e, t)), shape=(self.n, self.m))
        covered = np.flatnonzero(np.bincount(t, minlength=self.m) > 0)
        a = self._weights.numpy()[covered]
        # Targets nobody can detect contribute 0 and are left out of the cone program.
        return a @ (1 - cp.exp(L[:, covered].T @ x)), []

    def __repr__(self) -> str:
        return f"ProbabilisticCoverage(n={self.n}, m={self.m}, nnz={self.nnz})"
