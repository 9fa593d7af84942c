"""The training losses: two-stage MSE and the decision-oriented loss through a solver::

    mse(w_hat, w)      = mean (w_hat - w)^2
    decision(w_hat, w) = -mean [ F(x_hat) - lam * w.x_hat ] + mse_weight * mse(w_hat, w),
                         x_hat = solver(w_hat)

The decision loss is the second term of the seed's ``g(x*(w), w) - g(x_hat, w)``: the
first does not depend on the predictor. Reference: the seed, Section "Problem
Formulation"; Wilder, Dilkina, Tambe, AAAI 2019.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from solvers import Problem, Solver

__all__ = ["DecisionLoss", "mse_loss"]


def mse_loss(w_hat: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Two-stage loss: the mean squared error of the predicted costs."""
    return ((w_hat - w) ** 2).mean()


@dataclass
class DecisionLoss:
    """``-relaxed(solver(w_hat), w)`` averaged over the batch, plus ``mse_weight * MSE``.

    ``forward_seconds`` accumulates the solver's forward time (the training report's
    per-batch solver time).
    """

    problem: Problem
    solver: Solver
    mse_weight: float = 0.0
    forward_seconds: float = 0.0

    def __call__(self, w_hat: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        start = time.perf_counter()
        x_hat = self.solver(w_hat)
        self.forward_seconds += time.perf_counter() - start
        objective = -self.problem.relaxed(x_hat, w).mean()
        if self.mse_weight:
            objective = objective + self.mse_weight * mse_loss(w_hat, w)
        return objective
