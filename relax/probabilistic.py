"""Probabilistic coverage: ``f(S) = sum_u a_u (1 - prod_{i in S} (1 - p_iu))``.

With ``P_u = prod_i (1 - p_iu x_i)``: ``F(x) = sum_u a_u (1 - P_u(x))`` and
``gains_j(x) = (1 - x_j) sum_u a_u p_ju prod_{i != j} (1 - p_iu x_i)``, the leave-one-out
product taken as exclusive prefix times suffix products, never by division, so ``x_i = 1``
and ``p = 1`` stay finite (the machinery is :class:`relax._target_products._TargetProducts`'s).

Reference: El-Arini, Veda, Shahaf, Guestrin, "Turning down the noise in the
blogosphere", KDD 2009.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from relax._kernels.row_products import RowProducts
from relax._target_products import _LOG_MISS_FLOOR, _leave_one_out, _TargetProducts
from relax.incidence import read_entries, read_weights
from relax.tuning import KernelPlan

__all__ = ["ProbabilisticCoverage"]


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

    has_concave_relaxation = True

    def __init__(self, probs: object, weights: object = None) -> None:
        e, t, v, n, m = read_entries(probs, "probs", index_lists=False)
        if v.size and (v.min() < 0 or v.max() > 1):
            raise ValueError(f"probs: probabilities must lie in [0, 1], got min {v.min():.6g} "
                             f"and max {v.max():.6g}")
        super().__init__(e, t, v, n, m, read_weights(weights, m))

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        xt = self._transposed(x)
        out = xt.new_zeros(xt.shape)
        for key, bucket in self._buckets(xt):
            others = _leave_one_out(self._bucket_factors(xt, key, bucket))  # prod_{i != j}
            part = others * self._bucket_scale(xt, key, bucket).unsqueeze(-1)
            table = self._cast("e" + key, bucket.elements, x, floating=False)
            out = out.index_add(0, table.reshape(-1), part.reshape(table.numel(), xt.shape[1]))
        return self._untransposed(torch.rsub(xt[:-1], 1) * out[:-1], x.shape)

    def _plan(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
              ) -> KernelPlan:
        """The trees' plan, with ``gains_vjp`` row by row through sparse products for one
        row, while rows x ``tuning.row_product_entries`` <= nnz, or from
        ``tuning.row_product_min_nnz`` incidences on (float32/64 on CPU or CUDA): each
        row's products then cost less than the trees' padded batch, whose working set
        outgrows the caches on large functions."""
        plan = super()._plan(shape, dtype, device)
        rows = math.prod(shape[:-1])
        tuning = self.tuning
        if ((rows == 1 or 0 < rows * tuning.row_product_entries <= self.nnz
             or self.nnz >= tuning.row_product_min_nnz)
                and dtype in (torch.float32, torch.float64)
                and device.type in ("cpu", "cuda")):
            plan = dataclasses.replace(plan, gains_vjp="row-products")
        return plan

    def _gains_vjp(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Rows one by one through sparse products (:mod:`relax._kernels.row_products`)
        where :meth:`plan` says so and no factor is exactly 0; otherwise the
        division-free trees (:meth:`_TargetProducts._gains_vjp`)."""
        rows, n, shape = math.prod(x.shape[:-1]), self._n, x.shape
        if self.plan(tuple(shape), x.dtype, x.device).gains_vjp == "row-products":
            products = self._row_products(x)
            flat = x.reshape(rows, n)
            if not products.has_zero_factor(flat):
                parts = [products.gains_vjp(row) for row in flat]

                def vjp(v: torch.Tensor) -> torch.Tensor:
                    cotangents = v.reshape(rows, n)
                    return torch.stack([row_vjp(cotangents[r]) for r, (_, row_vjp)
                                        in enumerate(parts)]).reshape(shape)

                return torch.stack([gains for gains, _ in parts]).reshape(shape), vjp
        return super()._gains_vjp(x)

    def _row_products(self, like: torch.Tensor) -> RowProducts:
        key = ("row products", like.device, like.dtype)
        products = self._cast_cache.get(key)
        if products is None:
            e, t, p = self._entries
            products = RowProducts(e, t, p, self._weights.numpy(), self._n, self.m,
                                   like.device, like.dtype)
            self._cast_cache[key] = products
        return products

    def _bucket_scale(self, xt: torch.Tensor, key: str, bucket: Any) -> torch.Tensor:
        """``a_u p_ju`` per entry of one bucket: ``(m_b, L)`` (cached)."""
        cache_key = ("scale" + key, xt.device, xt.dtype)
        scale = self._cast_cache.get(cache_key)
        if scale is None:
            weights = self._weights[bucket.targets].unsqueeze(-1)
            scale = (bucket.coeffs * weights).to(device=xt.device, dtype=xt.dtype)
            self._cast_cache[cache_key] = scale
        return scale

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
