"""Perturbed CSG: the Cost-Scaled Greedy smoothed by random cost perturbations.

    y_sigma(w) = E_Z[ y(w - sigma Z) ],    J(w) = -E[ (y(w - sigma Z) - b) grad nu(Z)^T ] / sigma,

with ``y`` CSG's 0/1 selection, ``Z`` i.i.d. noise of density ``exp(-nu)`` (Gaussian:
``grad nu(z) = z``; standard Gumbel: ``1 - exp(-z)``) and ``b`` a control variate
independent of ``Z`` (``E[grad nu(Z)] = 0``, so ``J`` stays unbiased): the leave-one-out
mean of the other sample groups (``baseline="mean"``) or ``y(w)`` (``"unperturbed"``).
Costs are lowered by ``sigma Z`` because CSG's score ``f(e|S) - 2 lam w_e`` takes them
negatively (Berthet et al.'s ``argmax <y, theta + eps Z>`` with ``theta = -lam w``).
Antithetic pairs use the noise's quantile function, ``(G(U), G(1 - U))``, since a negated
Gumbel draw is not Gumbel. With Gumbel noise, ``k = 1`` and a modular ``f``,
``E[y_e] = softmax(s / beta)_e (1 - exp(-sum_j exp(s_j / beta)))`` with ``beta = 2 lam
sigma``: the stop option's score is not perturbed (the tests check this identity).
With a partition matroid (``Problem`` groups) ``y`` is the constrained CSG: every sample
is feasible, hence so is their mean (the feasible polytope is convex), and the estimator
is unchanged (it only needs ``y`` as a black box of the perturbed costs).

Reference: Berthet, Blondel, Teboul, Cuturi, Vert, Bach, "Learning with differentiable
perturbed optimizers", NeurIPS 2020.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import torch
from torch.autograd.function import once_differentiable

from relax.validation import check_real
from solvers.base import Solver
from solvers.dcsg import gumbel_noise
from solvers.discrete import greedy_select
from solvers.registry import register

__all__ = ["PerturbedCSG", "center_samples", "monte_carlo_output"]


def center_samples(ys: torch.Tensor, group_size: int = 1,
                   baseline: torch.Tensor | None = None) -> torch.Tensor:
    """Subtract a control variate from Monte Carlo samples ``ys`` of shape ``(M, ..., n)``.

    Args:
        ys: samples along dimension 0; sample ``s`` belongs to group ``s mod (M / group_size)``
            (``group_size`` consecutive blocks of ``M / group_size`` samples, e.g. the draws
            ``Z`` then their antithetic partners).
        group_size: samples per group (1 for independent samples, 2 for antithetic pairs).
        baseline: ``(..., n)`` fixed baseline (e.g. the unperturbed output); if ``None``,
            each sample gets the mean of the samples outside its group (leave-one-out),
            which is independent of its own noise and keeps a score-function estimator
            unbiased. With a single group there is nothing to leave out: no baseline.

    Returns:
        ``ys - b`` with the shape of ``ys``.
    """
    if baseline is not None:
        return ys - baseline.unsqueeze(0)
    total = ys.shape[0]
    per_block = total // group_size
    if per_block < 2:
        return ys
    blocks = ys.reshape((group_size, per_block) + ys.shape[1:])
    group_sum = blocks.sum(0, keepdim=True)  # (1, M / group_size, ..., n)
    others = (ys.sum(0) - group_sum) / (total - group_size)
    return (blocks - others).reshape(ys.shape)


class _MonteCarloJacobian(torch.autograd.Function):
    """Output ``mean_s y_s``; backward ``grad_output @ J`` with ``J = mean_s c_s score_s^T``.

    ``c_s`` are the centred samples (``y_s - b_s``) and ``score_s`` the per-sample score
    vectors ``d log p(sample) / d w`` (already scaled), both computed without a graph.
    """

    @staticmethod
    def forward(w: torch.Tensor, ys: torch.Tensor, centered: torch.Tensor,
                scores: torch.Tensor) -> torch.Tensor:
        return ys.mean(0)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        _, _, centered, scores = inputs
        ctx.save_for_backward(centered, scores)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_output: torch.Tensor
                 ) -> tuple[torch.Tensor, None, None, None]:
        centered, scores = ctx.saved_tensors
        # grad_w_j = sum_i g_i J_ij = mean_s (g . c_s) score_sj: J is never formed.
        weight = (centered * grad_output.unsqueeze(0)).sum(-1, keepdim=True)
        return (weight * scores).mean(0), None, None, None


def monte_carlo_output(w: torch.Tensor, ys: torch.Tensor, centered: torch.Tensor,
                       scores: torch.Tensor) -> torch.Tensor:
    """``mean(ys, 0)`` whose gradient w.r.t. ``w`` is the score-function estimator.

    Args:
        w: ``(..., n)`` costs the gradient flows to.
        ys: ``(M, ..., n)`` samples of the decision.
        centered: ``(M, ..., n)`` samples minus their control variate.
        scores: ``(M, ..., n)`` per-sample ``d log p / d w``.
    """
    return _MonteCarloJacobian.apply(w, ys.detach(), centered.detach(), scores.detach())


@register
class PerturbedCSG(Solver):
    """CSG averaged over cost perturbations, with the perturbed-optimizer Jacobian.

    Forward: ``mean_s CSG(w - sigma Z_s)`` over ``samples`` draws (all batch rows and
    samples in one batched CSG call), in ``[0, 1]^n`` with ``sum <= k`` (and every group's
    sum within its capacity). Backward:
    ``grad_output @ J`` with ``J = -mean_s (y_s - b_s) grad nu(Z_s)^T / sigma`` (module
    docstring for the derivation). The output is random in ``train()`` and ``eval()``.

    Options:
        samples: number of perturbations per batch row (>= 1; even if ``antithetic``).
        sigma: noise scale in cost units (> 0).
        noise: ``"gaussian"`` or ``"gumbel"``.
        antithetic: draw half the samples and pair each with its quantile reflection.
        baseline: control variate: ``"mean"`` (leave-one-out mean of the other samples),
            ``"unperturbed"`` (``CSG(w)``) or ``"none"``.
        seed: an int seed or a ``torch.Generator`` for the noise.
    """

    name = "perturbed"
    description = "perturbed CSG, Monte Carlo Jacobian (Berthet et al. 2020)"
    differentiable = True
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        samples: int = 32
        sigma: float = 0.5
        noise: Literal["gaussian", "gumbel"] = "gaussian"
        antithetic: bool = False
        baseline: Literal["mean", "unperturbed", "none"] = "mean"
        seed: int | torch.Generator | None = None

        def validate(self) -> None:
            """``samples >= 1`` (even when antithetic), ``sigma`` finite and > 0."""
            if self.samples < 1:
                raise ValueError(f"samples: must be an int >= 1, got {self.samples}")
            if self.antithetic and self.samples % 2:
                raise ValueError(f"samples: must be even with antithetic=True (pairs), "
                                 f"got {self.samples}")
            check_real(self.sigma, "sigma", minimum=0.0, strict=True)

    def noise(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Z, grad nu(Z))``, each ``(samples, *like.shape)``, from the solver's generator."""
        opts = self.options
        half = opts.samples // 2 if opts.antithetic else opts.samples
        shape = (half, *like.shape)
        if opts.noise == "gaussian":
            z = self.random(shape, like, kind="normal")
            if opts.antithetic:
                z = torch.cat([z, -z])
            return z, z
        u = self.random(shape, like, kind="uniform")
        if opts.antithetic:
            u = torch.cat([u, 1 - u])
        z = gumbel_noise(u)
        return z, 1 - torch.exp(-z)

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        opts, n = self.options, self.problem.n
        costs = w.detach()
        z, grad_nu = self.noise(costs)
        rows = (costs.unsqueeze(0) - opts.sigma * z).reshape(-1, n)
        unperturbed = opts.baseline == "unperturbed"
        if unperturbed:
            rows = torch.cat([rows, costs.reshape(-1, n)])
        with torch.no_grad():
            picks = greedy_select(self.problem, rows, cost_scale=2.0)
        drawn = z.numel() // n  # samples * batch rows
        ys = picks[:drawn].reshape(z.shape)
        if unperturbed:
            centered = center_samples(ys, baseline=picks[drawn:].reshape(costs.shape))
        elif opts.baseline == "mean":
            centered = center_samples(ys, group_size=2 if opts.antithetic else 1)
        else:
            centered = ys
        return monte_carlo_output(w, ys, centered, grad_nu / -opts.sigma)
