"""Smoothed greedy: CSG with each argmax replaced by a softmax draw, REINFORCE Jacobian.

Start from ``S_0 = {}``. At step ``t = 0..K-1`` (``K = problem.budget``), while not
stopped, score the candidates ``C_t`` (elements not in ``S_t``; with groups, only those
whose group has room, ``|S_t cap r| < c_r``) and a stop option by CSG's scaled gains,

    d_e = f(e|S_t) - 2 lam w_e   (e in C_t),      d_stop = 0,

and draw ``e_t ~ p_t = softmax(d / epsilon)`` over ``C_t`` and stop (other elements get
probability 0; with no candidate left the draw is "stop"). Drawing
"stop" ends the trajectory, exactly as CSG stops at a non-positive best score (and as
D-CSG's dummy). The decision ``y`` is the 0/1 indicator of the final set; the forward pass
returns the mean of ``y`` over ``samples`` trajectories, an estimate of ``E[y]``. As
``epsilon -> 0`` each draw is CSG's argmax.

**The Jacobian.** ``E[y] = sum_traj y(traj) p(traj; w)`` with
``log p(traj) = sum_{t active} log p_t(e_t)``, so (score function / REINFORCE)

    d E[y] / d w = E[ (y - b) (d log p(traj) / d w)^T ],

for any baseline ``b`` independent of the trajectory (we use the leave-one-out mean of the
other samples, unbiased). The gains ``f(e|S_t)`` depend on the trajectory, not on ``w``,
and ``d d_j / d w_j = -2 lam`` for candidates ``j`` (a non-candidate's logit is
``-inf`` whatever ``w``, and its ``p_t(j) = 0``), so the score is analytic:

    d log p(traj) / d w_j = -(2 lam / epsilon) sum_{t active} ([e_t = j] - p_t(j)),

accumulated while sampling; no second pass and no autograd through the set function.
At ``k = 1`` with modular ``f`` the expected output is exactly
``softmax([d, 0] / epsilon)[:n]``. ``epsilon`` is in the units of the gains (like D-CSG's
``tau``); with ``lam = 0`` the costs play no part and the gradient is 0.

Reference: Sakaue, "Differentiable greedy algorithm for monotone submodular maximization:
guarantees, gradient estimators, and applications", AISTATS 2021.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from relax.validation import check_real
from solvers.base import Solver
from solvers.dcsg import gumbel_noise
from solvers.discrete import blocked
from solvers.perturbed import center_samples, monte_carlo_output
from solvers.registry import register

__all__ = ["SmoothedGreedy"]


@register
class SmoothedGreedy(Solver):
    """Smoothed (softmax-sampled) CSG with the score-function Jacobian.

    Forward: mean over ``samples`` sampled trajectories of the 0/1 selection (all batch
    rows and samples advance together, one batched gains evaluation per step), in
    ``[0, 1]^n`` with ``sum <= k`` (and every group's sum within its capacity). Backward:
    ``grad_output @ J`` with the REINFORCE estimator of the module docstring. The output
    is random in ``train()`` and ``eval()``.

    Options:
        samples: trajectories per batch row (>= 1; the baseline needs >= 2).
        epsilon: softmax temperature in gain units (> 0).
        seed: an int seed or a ``torch.Generator`` for the draws.
    """

    name = "smoothed-greedy"
    description = "smoothed CSG, softmax draws, score-function Jacobian (Sakaue 2021)"
    differentiable = True
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        samples: int = 32
        epsilon: float = 0.5
        seed: int | torch.Generator | None = None

        def validate(self) -> None:
            """``samples >= 1``, ``epsilon`` finite and > 0."""
            if self.samples < 1:
                raise ValueError(f"samples: must be an int >= 1, got {self.samples}")
            check_real(self.epsilon, "epsilon", minimum=0.0, strict=True)

    def sample(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y, score)``, each ``(samples, *w.shape)``: selections and ``d log p / d w``."""
        f, n = self.problem.f, self.problem.n
        eps = self.options.epsilon
        shape = (self.options.samples, *w.shape)
        penalty = (2 * self.problem.lam * w).unsqueeze(0).expand(shape).reshape(-1, n)
        mask = torch.zeros_like(penalty)
        score = torch.zeros_like(penalty)  # sum over active steps of onehot - p
        stop = torch.zeros((penalty.shape[0], 1), dtype=w.dtype, device=w.device)
        active = torch.ones(penalty.shape[0], dtype=torch.bool, device=w.device)
        for _ in range(self.problem.budget):
            gains = (f.gains(mask) - penalty).masked_fill(blocked(self.problem, mask),
                                                          -math.inf)
            logits = torch.cat([gains, stop], dim=-1) / eps
            p = torch.softmax(logits, dim=-1)
            # Gumbel-max: argmax(logits + G) is a draw from softmax(logits).
            choice = (logits + gumbel_noise(self.random(logits.shape, logits))).argmax(-1)
            onehot = torch.zeros_like(p).scatter(-1, choice.unsqueeze(-1), 1.0)
            on = active.unsqueeze(-1).to(w.dtype)
            score = score + on * (onehot - p)[:, :n]
            mask = mask + on * onehot[:, :n]
            active = active & (choice < n)
            if not bool(active.any()):
                break
        factor = -2 * self.problem.lam / eps
        return mask.reshape(shape), (factor * score).reshape(shape)

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            ys, scores = self.sample(w.detach())
        return monte_carlo_output(w, ys, center_samples(ys), scores)
