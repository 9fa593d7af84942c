"""The decision problem every solver reads: maximize f(x) - lam * w.x under its constraint.

    maximize  g(x, w) = f(x) - lam * w.x    over x in {0, 1}^n,
              sum(x) <= k,   sum_{j in group r} x_j <= c_r  for every group r

``f`` is a normalized monotone submodular :class:`~relax.base.SetFunction`, ``w`` the
action costs, ``lam >= 0`` the cost tolerance. Without ``groups`` the constraint is the
cardinality ``k``; with ``groups`` (each element's group, e.g. the robot flying that
route) it is also a partition matroid with capacities ``c_r``. The constraint lives here,
not in solver signatures: solvers read it from :meth:`Problem.room` and
:meth:`Problem.is_feasible`, and a solver that cannot honour groups refuses them at
construction (:attr:`~solvers.base.Solver.supports_groups`).

Reference: the seed, Eq. (2)-(3); Nikolakaki, Ene, Terzi, KDD 2021; Fisher, Nemhauser,
Wolsey, "An analysis of approximations for maximizing submodular set functions II", 1978
(greedy on a matroid).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relax.base import SetFunction
from relax.validation import as_mask, as_point, check_finite, check_real

__all__ = ["Problem"]


def _as_int_array(value: Any, name: str, expected: str) -> np.ndarray:
    """``value`` as a 1-D int64 array; booleans and non-integers are a ``TypeError``."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected {expected}, got {type(value).__name__}") from err
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or array.size == 0):
        raise TypeError(f"{name}: expected {expected} (integers), got dtype {array.dtype}")
    if array.ndim != 1:
        raise ValueError(f"{name}: expected {expected}, got shape {array.shape}")
    return array.astype(np.int64)


class Problem:
    """A constrained cost-penalized submodular maximization problem.

    Args:
        f: the task value, a :class:`~relax.base.SetFunction` over ``n`` elements.
        k: at most ``k`` elements may be chosen in all (an int >= 0; ``k >= n`` means no
            global cap). ``None`` is allowed with ``groups``: the sum of the capacities.
        lam: cost tolerance ``lam >= 0`` (finite).
        groups: optional partition matroid: an int array ``(n,)`` naming each element's
            group ``0..G-1`` (every id used at least once), e.g. the robot of each route.
        capacity: with ``groups``, at most ``capacity`` elements per group: an int >= 0
            for every group or an int array ``(G,)``.

    Costs ``w`` may be negative (perturbed solvers produce them): ``g`` stays submodular,
    and the greedy solvers then simply find those elements more attractive.
    """

    def __init__(self, f: SetFunction, k: int | None = None, lam: float = 1.0,
                 groups: Any = None, capacity: Any = 1) -> None:
        if not isinstance(f, SetFunction):
            raise TypeError(f"f: expected a relax.SetFunction, got {type(f).__name__}")
        self.f = f
        self.groups: torch.Tensor | None = None
        self.capacity: torch.Tensor | None = None
        if groups is not None:
            self.groups, self.capacity = self._partition(groups, capacity, f.n)
        if k is None and self.groups is None:
            raise TypeError("k: expected an int >= 0 (None only with groups: the sum of "
                            "the capacities)")
        if k is None:
            k = int(self.capacity.sum())
        if isinstance(k, bool) or not isinstance(k, int | np.integer):
            raise TypeError(f"k: expected an int >= 0, got {type(k).__name__}")
        if k < 0:
            raise ValueError(f"k: must be an int >= 0, got {k}")
        self.k = int(k)
        self.lam = check_real(lam, "lam", minimum=0.0)
        self._on_device: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    @staticmethod
    def _partition(groups: Any, capacity: Any, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = _as_int_array(groups, "groups", f"an int array of shape ({n},), one group id "
                                              "per element")
        if ids.shape[0] != n:
            raise ValueError(f"groups: expected one group id per element, shape ({n},), got "
                             f"({ids.shape[0]},)")
        if n == 0:
            raise ValueError("groups: a function over 0 elements has no groups")
        if ids.min() < 0:
            raise ValueError(f"groups: expected ids 0..G-1, got {int(ids.min())}")
        count = int(ids.max()) + 1
        empty = np.setdiff1d(np.arange(count), ids)
        if empty.size:
            raise ValueError(f"groups: ids must be 0..G-1 with every id used; no element in "
                             f"group(s) {empty[:5].tolist()}")
        if isinstance(capacity, bool):
            raise TypeError("capacity: expected an int >= 0 or an int array of shape "
                            f"({count},), got bool")
        if isinstance(capacity, int | np.integer):
            caps = np.full(count, int(capacity), dtype=np.int64)
        else:
            caps = _as_int_array(capacity, "capacity", f"an int >= 0 or an int array of "
                                                       f"shape ({count},)")
            if caps.shape[0] != count:
                raise ValueError(f"capacity: expected one capacity per group, shape "
                                 f"({count},), got ({caps.shape[0]},)")
        if caps.min() < 0:
            raise ValueError(f"capacity: must be >= 0, got {int(caps.min())}")
        return torch.from_numpy(ids), torch.from_numpy(caps)

    @property
    def has_groups(self) -> bool:
        """Whether the problem has a partition-matroid constraint."""
        return self.groups is not None

    @property
    def num_groups(self) -> int:
        """The number of groups ``G`` (0 without groups)."""
        return 0 if self.capacity is None else int(self.capacity.shape[0])

    def partition_on(self, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(groups, capacity)`` as int64 tensors on ``device`` (cached per device)."""
        if self.groups is None or self.capacity is None:
            raise ValueError("problem: has no groups")
        key = str(torch.device(device))
        if key not in self._on_device:
            self._on_device[key] = (self.groups.to(device), self.capacity.to(device))
        return self._on_device[key]

    def group_sums(self, x: torch.Tensor) -> torch.Tensor:
        """``sum_{j in r} x_j`` for every group: shape ``(..., G)``, ``x``'s dtype."""
        groups, _ = self.partition_on(x.device)
        out = x.new_zeros((*x.shape[:-1], self.num_groups))
        return out.index_add(-1, groups, x)

    def room(self, x: torch.Tensor) -> torch.Tensor:
        """What each group may still take, ``c_r - sum_{j in r} x_j``, spread back to its
        elements: shape ``(..., n)`` (``+inf`` for every element without groups)."""
        if self.groups is None:
            return torch.full_like(x, float("inf"))
        groups, capacity = self.partition_on(x.device)
        left = capacity.to(x.dtype) - self.group_sums(x)
        return left.index_select(-1, groups)

    @property
    def n(self) -> int:
        """Ground-set size."""
        return self.f.n

    @property
    def budget(self) -> int:
        """The most elements a feasible set holds (the greedy steps): ``min(k, n)``, and
        with groups at most ``sum_r min(c_r, |group r|)``."""
        budget = min(self.k, self.f.n)
        if self.groups is not None and self.capacity is not None:
            sizes = torch.bincount(self.groups, minlength=self.num_groups)
            budget = min(budget, int(torch.minimum(sizes, self.capacity).sum()))
        return budget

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
        """Per-row check ``0 <= x <= 1``, ``sum(x) <= k`` and every group's sum within its
        capacity, within ``atol``."""
        inside = ((x >= -atol) & (x <= 1 + atol)).all(-1)
        feasible = inside & (x.sum(-1) <= self.k + atol)
        if self.groups is not None:
            _, capacity = self.partition_on(x.device)
            sums = self.group_sums(x.to(torch.promote_types(x.dtype, torch.float32)))
            feasible = feasible & (sums <= capacity.to(sums.dtype) + atol).all(-1)
        return feasible

    def round(self, x: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
        """A feasible 0/1 decision from points ``x`` of ``[0, 1]^n`` (batched).

        The coordinates ``>= threshold`` are taken in decreasing order of ``x`` (ties to
        the lowest index), each only while the total stays within ``k`` and its group
        within its capacity. A feasible 0/1 ``x`` is returned as it is.
        """
        order = torch.sort(-x, dim=-1, stable=True).indices
        mask = torch.zeros_like(x)
        count = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        for step in range(self.n):
            j = order[..., step:step + 1]
            ok = (x.gather(-1, j).squeeze(-1) >= threshold) & (count < self.k)
            if self.groups is not None:
                ok = ok & (self.room(mask).gather(-1, j).squeeze(-1) >= 1)
            mask = mask.scatter(-1, j, ok.unsqueeze(-1).to(x.dtype))
            count = count + ok.to(x.dtype)
        return mask

    def __repr__(self) -> str:
        text = f"Problem(f={self.f!r}, k={self.k}, lam={self.lam:g}"
        if self.capacity is not None:
            caps = self.capacity.unique()
            shown = str(int(caps[0])) if caps.numel() == 1 else str(self.capacity.tolist())
            text += f", groups={self.num_groups}, capacity={shown}"
        return text + ")"
