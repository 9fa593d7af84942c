"""Blackbox-differentiated CSG: exact CSG forward, interpolation gradient backward.

Vlastelica et al. differentiate a solver ``y(c) = argmin_{y in Y} c.y`` whose objective is
linear in the cost vector ``c`` through the piecewise-affine interpolation of ``L(y(c))``:

    grad_c = -(y(c) - y(c')) / kappa,     c' = c + kappa dL/dy.

**Our sign convention.** CSG (approximately) solves ``max_y f(y) - lam w.y``, i.e.
``min_y lam w.y - f(y)``: the cost vector is ``c = lam w`` and ``-f(y)`` is a
``c``-independent offset per solution, which the interpolation argument does not see (each
solution's objective is still affine in ``c`` with slope ``y``). So a *larger* cost makes an
element *less* likely, exactly as in the paper's minimization; no sign flips. Chaining
``c = lam w`` with the paper's strength ``kappa_c`` gives ``w' = w + (kappa_c / lam) dL/dy``
and ``grad_w = -lam (y(w) - y(w')) / kappa_c``. We set ``kappa = kappa_c / lam``, i.e. we
interpolate in cost units:

    w' = w + kappa dL/dy,     grad_w = -(y(w) - y(w')) / kappa.

This is the same family of gradients, with ``kappa`` measured against ``w`` itself (so the
rule of thumb "``kappa dL/dy`` should move ``w`` by about its own scale" reads directly),
no division by ``lam``, and a sensible ``lam = 0``: CSG then ignores the costs, ``y(w') =
y(w)``, and the gradient is exactly 0, the true derivative of the (constant) output. CSG's
own factor 2 in its scores ``f(e|S) - 2 lam w_e`` lives inside the black box: we perturb its
input, never its internals. CSG is a greedy heuristic, not an exact argmin, so the
interpolation is applied to the map it actually computes; the backward pass costs one more
batched CSG call. With a partition matroid (``Problem`` groups) both calls are the
constrained CSG, so ``y(w)`` and ``y(w')`` are feasible and the formula is unchanged.

Reference: Vlastelica (Pogancic), Paulus, Musil, Martius, Rolinek, "Differentiation of
blackbox combinatorial solvers", ICLR 2020.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch.autograd.function import once_differentiable

from relax.validation import check_real
from solvers.base import Solver
from solvers.discrete import greedy_select
from solvers.problem import Problem
from solvers.registry import register

__all__ = ["BlackboxCSG"]


class _BlackboxCSG(torch.autograd.Function):
    """``CSG(w)``; backward ``-(CSG(w) - CSG(w + kappa g)) / kappa`` for ``g = dL/dy``."""

    @staticmethod
    def forward(w: torch.Tensor, problem: Problem, kappa: float) -> torch.Tensor:
        return greedy_select(problem, w, cost_scale=2.0)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        w, problem, kappa = inputs
        ctx.save_for_backward(w, output)
        ctx.problem, ctx.kappa = problem, kappa

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_output: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        w, y = ctx.saved_tensors
        kappa = ctx.kappa
        y_prime = greedy_select(ctx.problem, w + kappa * grad_output.to(w.dtype),
                                cost_scale=2.0)
        return -(y - y_prime) / kappa, None, None


@register
class BlackboxCSG(Solver):
    """CSG with the blackbox-differentiation (DBB) gradient.

    Forward: ``CSG(w)``, exactly 0/1. Backward: ``grad_w = -(CSG(w) - CSG(w')) / kappa``
    with ``w' = w + kappa dL/dy`` (module docstring for the derivation and units).

    Options:
        kappa: interpolation strength in cost units (> 0): larger moves ``w'`` further,
            giving a more informative but less local gradient.
    """

    name = "dbb"
    description = "CSG with blackbox interpolation gradients (Vlastelica et al. 2020)"
    differentiable = True
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        kappa: float = 1.0

        def validate(self) -> None:
            """``kappa`` must be a finite number > 0."""
            check_real(self.kappa, "kappa", minimum=0.0, strict=True)

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return _BlackboxCSG.apply(w, self.problem, self.options.kappa)
