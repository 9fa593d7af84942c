"""A set function given by the table of its 2^n values.

Masks index the table in binary: subset ``S`` sits at ``sum_{i in S} 2^i``. The
multilinear extension is the seed's 2^n-term definition, evaluated exactly by building
the product weights ``prod_{i in S} x_i prod_{i not in S} (1 - x_i)`` one coordinate
at a time (a Kronecker product, O(2^n) memory per batch row).

Reference: the seed, Section "Multilinear Extension of Submodular Function" and its
Table I (``TabularFunction.seed_example()``).
"""

from __future__ import annotations

import numpy as np
import torch

from relax.base import SetFunction

__all__ = ["MAX_TABULAR_N", "TabularFunction"]

MAX_TABULAR_N = 20


class TabularFunction(SetFunction):
    """Any normalized set function, from its ``2^n`` values.

    Args:
        values: length ``2^n`` sequence; ``values[b]`` is ``f`` of the subset whose
            members are the set bits of ``b``. ``values[0]`` (the empty set) must be 0.
    """

    def __init__(self, values: object) -> None:
        if isinstance(values, torch.Tensor):
            arr = values.detach().cpu().numpy()
        else:
            try:
                arr = np.asarray(values, dtype=np.float64)
            except (TypeError, ValueError):
                raise TypeError("values: expected a 1-D sequence of 2^n numbers") from None
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise TypeError(f"values: expected numbers, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if arr.ndim != 1:
            raise ValueError(f"values: expected a 1-D table, got shape {arr.shape}")
        size = arr.shape[0]
        n = size.bit_length() - 1
        if size < 2 or (1 << n) != size:
            raise ValueError(f"values: length must be 2^n with n >= 1, got {size}")
        if n > MAX_TABULAR_N:
            raise ValueError(f"values: n = {n} exceeds {MAX_TABULAR_N}; the table would have "
                             f"2^{n} entries, use a closed-form or MonteCarlo function")
        if not np.all(np.isfinite(arr)):
            raise ValueError("values: must be finite, found NaN or infinity")
        if arr[0] != 0:
            raise ValueError(f"values: f(empty set) = values[0] must be 0, got {arr[0]:.6g}")
        super().__init__(n)
        self._table = torch.from_numpy(arr)
        self._bits = torch.from_numpy(1 << np.arange(n, dtype=np.int64))

    @classmethod
    def seed_example(cls) -> TabularFunction:
        """The seed's Table I: three routes, f(s1)=16, f(s2)=17, f(s3)=25, ..., f(all)=41."""
        # bit 0 = s1, bit 1 = s2, bit 2 = s3
        return cls([0, 16, 17, 21, 25, 37, 38, 41])

    @property
    def table(self) -> torch.Tensor:
        """The ``2^n`` values (float64, CPU)."""
        return self._table

    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        bits = self._cast("bits", self._bits, mask, floating=False)
        index = (mask.to(torch.int64) * bits).sum(-1)
        return self._cast("table", self._table, mask)[index]

    def _weights(self, x: torch.Tensor) -> torch.Tensor:
        # w[..., b] = prod_i (x_i if bit i of b else 1 - x_i); bit 0 varies fastest.
        w = torch.ones(x.shape[:-1] + (1,), dtype=x.dtype, device=x.device)
        for i in range(self.n):
            xi = x[..., i : i + 1]
            w = torch.cat([w * (1 - xi), w * xi], dim=-1)
        return w

    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        return self._weights(x) @ self._cast("table", self._table, x)

    def __repr__(self) -> str:
        return f"TabularFunction(n={self.n})"
