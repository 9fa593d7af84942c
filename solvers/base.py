"""The one interface every solver shares: ``x = solver(w)``.

A solver is a ``torch.nn.Module`` built from a :class:`~solvers.problem.Problem` and typed
options. ``forward`` takes costs ``w`` of shape ``(..., n)`` and returns decisions of the
same shape, dtype and device: 0/1 masks for discrete solvers (``differentiable = False``,
no gradient), points of ``[0, 1]^n`` with ``sum <= k`` for differentiable ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from torch import nn

from relax.base import NotSupportedError
from relax.threads import planned_threads
from solvers.options import NoOptions, make_generator, parse_options
from solvers.problem import Problem

__all__ = ["Solver", "SolverError"]


class SolverError(RuntimeError):
    """An inner optimizer failed (infeasible, inaccurate, iteration limit, exception).

    Attributes:
        status: the optimizer's status string.
        rows: batch rows (flat indices) that failed, or ``None`` if unknown.
    """

    def __init__(self, message: str, status: str = "error", rows: list[int] | None = None
                 ) -> None:
        super().__init__(message)
        self.status = status
        self.rows = rows


class Solver(nn.Module):
    """Base class: validates ``w``, dispatches to ``_solve``, casts back to ``w``'s dtype.

    Subclasses set ``name``, ``description``, ``differentiable`` and ``Options`` (a frozen
    dataclass), and implement ``_solve(w)`` on validated costs. ``supports_groups``
    declares that the solver honours a partition matroid (:class:`~solvers.Problem`'s
    ``groups``); any other solver refuses such a problem at construction, so it never
    returns a decision that ignores the constraint. Half-precision costs are
    solved in float32: greedy comparisons and softmaxes need the mantissa.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    differentiable: ClassVar[bool] = False
    Options: ClassVar[type] = NoOptions
    supports_groups: ClassVar[bool] = False

    def __init__(self, problem: Problem, **options: Any) -> None:
        super().__init__()
        if not isinstance(problem, Problem):
            raise TypeError(f"problem: expected a solvers.Problem, got {type(problem).__name__}")
        if problem.has_groups and not self.supports_groups:
            raise NotSupportedError(
                f"{self.name or type(self).__name__}: does not support the partition-matroid "
                f"constraint (Problem groups); solvers that do: see solvers.available()")
        self.problem = problem
        self.options = parse_options(self.Options, options, self.name or type(self).__name__)
        self._generators: dict[str, torch.Generator] = {}

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """Decide for costs ``w`` of shape ``(..., n)``; returns ``(..., n)``."""
        w = self.problem.check_costs(w)
        work = w.float() if torch.finfo(w.dtype).bits < 32 else w
        if torch.get_num_threads() == 1 or w.device.type != "cpu":  # nothing to plan
            return self._solve(work).to(w.dtype)
        with planned_threads(self.work_per_step(w), w.device, self.problem.f.tuning):
            x = self._solve(work)
        return x.to(w.dtype)

    def work_per_step(self, w: torch.Tensor) -> int:
        """The entries one step of a call on ``w`` touches, rows x ``f.entries``: from
        ``tuning.threads_min_entries`` on the call runs with the cores other processes
        leave free where fewer than the caller's thread count (:mod:`relax.threads`)."""
        return w.numel() // w.shape[-1] * self.problem.f.entries

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def generator(self, device: torch.device) -> torch.Generator:
        """The solver's random generator for ``device``, from the ``seed`` option.

        An int seed (or ``None``) gets one generator per device, created on first use and
        advanced by every call; a ``torch.Generator`` passed as ``seed`` is used as is (its
        samples are moved to the costs' device).
        """
        seed = getattr(self.options, "seed", None)
        if isinstance(seed, torch.Generator):
            return seed
        key = str(device)
        if key not in self._generators:
            self._generators[key] = make_generator(seed, device)
        return self._generators[key]

    def random(self, shape: tuple[int, ...], like: torch.Tensor, kind: str = "uniform"
               ) -> torch.Tensor:
        """Uniform or standard-normal samples from the solver's generator, on ``like``."""
        samplers = {"uniform": torch.rand, "normal": torch.randn}
        if kind not in samplers:
            raise ValueError(f"kind: expected 'uniform' or 'normal', got {kind!r}")
        gen = self.generator(like.device)
        sampler = samplers[kind]
        out = sampler(shape, generator=gen, device=gen.device, dtype=like.dtype)
        return out.to(like.device)

    def extra_repr(self) -> str:
        opts = ", ".join(f"{f.name}={getattr(self.options, f.name)!r}"
                         for f in dataclasses.fields(self.options))
        return f"n={self.problem.n}, k={self.problem.k}, lam={self.problem.lam:g}" + (
            f", {opts}" if opts else "")
