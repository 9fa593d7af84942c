"""The decision problem every solver reads: maximize f(x) - lam * w.x, at most k picks.

    maximize  g(x, w) = f(x) - lam * w.x    over x in {0, 1}^n,  sum(x) <= k

``f`` is a normalized monotone submodular :class:`~relax.base.SetFunction`, ``w`` the
action costs, ``lam >= 0`` the cost tolerance. The constraint lives here, not in solver
signatures, so a new constraint (a partition matroid is next) changes one class.

Reference: the seed, Eq. (2)-(3); Nikolakaki, Ene, Terzi, KDD 2021.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relax.base import SetFunction
from relax.validation import as_mask, as_point, check_finite, check_real

__all__ = ["Problem"]


class Problem:
    """A cardinality-constrained cost-penalized submodular maximization problem.

    Args:
        f: the task value, a :class:`~relax.base.SetFunction` over ``n`` elements.
        k: at most ``k`` elements may be chosen (an int >= 0; ``k >= n`` means any subset).
        lam: cost tolerance ``lam >= 0`` (finite).

    Costs ``w`` may be negative (perturbed solvers produce them): ``g`` stays submodular,
    and the greedy solvers then simply find those elements more attractive.
    """

    def __init__(self, f: SetFunction, k: int, lam: float = 1.0) -> None:
        if not isinstance(f, SetFunction):
            raise TypeError(f"f: expected a relax.SetFunction, got {type(f).__name__}")
        if isinstance(k, bool) or not isinstance(k, int | np.integer):
            raise TypeError(f"k: expected an int >= 0, got {type(k).__name__}")
        if k < 0:
            raise ValueError(f"k: must be an int >= 0, got {k}")
        self.f = f
        self.k = int(k)
        self.lam = check_real(lam, "lam", minimum=0.0)

    @property
    def n(self) -> int:
        """Ground-set size."""
        return self.f.n

    @property
    def budget(self) -> int:
        """The number of greedy steps, ``min(k, n)``."""
        return min(self.k, self.f.n)

    def check_costs(self, w: Any, name: str = "w") -> torch.Tensor:
        """Validate a cost batch: a finite floating tensor of shape ``(..., n)``."""
        if not isinstance(w, torch.Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor of shape (..., {self.n}), "
                            f"got {type(w).__name__}")
        if w.dim() == 0 or w.shape[-1] != self.n:
            raise ValueError(f"{name}: expected shape (..., {self.n}) with one cost per element, "
                             f"got {tuple(w.shape)}")
        if not w.is_floating_point():
            raise TypeError(f"{name}: expected a floating dtype, got {w.dtype}")
        check_finite(w, name)
        return w

    def _pair(self, x: torch.Tensor, w: Any) -> torch.Tensor:
        w = self.check_costs(w)
        if x.device != w.device:
            raise ValueError(f"w: on {w.device} but the decision is on {x.device}; "
                             f"put both on one device")
        return w

    def value(self, mask: Any, w: Any) -> torch.Tensor:
        """``g(S, w) = f(S) - lam * w.S`` on 0/1 masks, batched and broadcast."""
        m = as_mask(mask, self.n, "mask")
        w = self._pair(m, w)
        m = m.to(w.dtype)
        return self.f.value(m) - self.lam * (w * m).sum(-1)

    def relaxed(self, x: Any, w: Any) -> torch.Tensor:
        """``F(x) - lam * w.x`` on ``[0, 1]^n`` (differentiable in ``x`` and ``w``)."""
        x = as_point(x, self.n, "x")
        w = self._pair(x, w)
        if x.dtype != w.dtype:
            dtype = torch.promote_types(x.dtype, w.dtype)
            x, w = x.to(dtype), w.to(dtype)
        return self.f.multilinear(x) - self.lam * (w * x).sum(-1)

    def is_feasible(self, x: torch.Tensor, atol: float = 1e-6) -> torch.Tensor:
        """Per-row check ``0 <= x <= 1`` and ``sum(x) <= k`` within ``atol``."""
        inside = ((x >= -atol) & (x <= 1 + atol)).all(-1)
        return inside & (x.sum(-1) <= self.k + atol)

    def __repr__(self) -> str:
        return f"Problem(f={self.f!r}, k={self.k}, lam={self.lam:g})"
