"""D-CSG: the Cost-Scaled Greedy unrolled into k differentiable steps.

Start from ``s_0 = 0``. At step ``i`` the gain of raising coordinate ``j`` to 1 in the
relaxed scaled objective ``G(s) = F(s) - 2 lam w.s`` is

    d_j(s) = f.gains(s)_j - 2 lam w_j (1 - s_j);

a dummy gain 0 is appended (the "stop" branch of CSG, lines 4-6 of the seed's
Algorithm 1), and the argmax is relaxed by Gumbel-softmax with temperature ``tau``:

    p = softmax((d ++ [0] + G) / tau),   G_j = -log(-log U_j),  U_j ~ U(0, 1),
    s_{i+1} = s_i + p[:n] * (1 - s_i),

which keeps ``s`` in ``[0, 1]^n`` and ``sum(s) <= k``. Without noise, as ``tau -> 0``
each step is CSG's argmax and ``s_k`` is CSG's 0/1 selection. With ``f.gains`` in closed
form a step costs one gains evaluation, O(nnz), instead of the seed's 2^n enumeration.

Reference: the seed, Section "Differentiable-Cost-Scaled Greedy (D-CSG) Algorithm";
Jang, Gu, Poole, "Categorical reparameterization with Gumbel-softmax", ICLR 2017.
"""

from __future__ import annotations

import dataclasses

import torch

from solvers.base import Solver
from solvers.registry import register

__all__ = ["DifferentiableCSG", "gumbel_noise"]


def gumbel_noise(uniform: torch.Tensor) -> torch.Tensor:
    """``-log(-log U)`` with ``U`` clamped into ``[eps, 1 - eps]``: never ``log(0)``."""
    eps = torch.finfo(uniform.dtype).eps
    u = uniform.clamp(eps, 1 - eps)
    return -torch.log(-torch.log(u))


@register
class DifferentiableCSG(Solver):
    """Differentiable Cost-Scaled Greedy (the seed's D-CSG).

    Options:
        tau: Gumbel-softmax temperature (> 0), in the units of the objective's gains:
            small ``tau`` follows CSG closely, large ``tau`` smooths (and biases) it.
        noise: add Gumbel noise to the gains. ``None`` (default) follows the module's
            mode: noise on in ``train()``, off in ``eval()``.
        hard: straight-through estimator: each step's choice is one-hot (0/1 output)
            in the forward pass, the softmax's gradient in the backward pass.
        seed: an int seed or a ``torch.Generator`` for the noise.
    """

    name = "dcsg"
    description = "D-CSG: CSG unrolled with Gumbel-softmax over the multilinear extension (seed)"
    differentiable = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        tau: float = 0.1
        noise: bool | None = None
        hard: bool = False
        seed: int | torch.Generator | None = None

        def validate(self) -> None:
            """``tau`` must be a finite positive number."""
            if not (self.tau > 0 and self.tau < float("inf")):
                raise ValueError(f"tau: must be a finite number > 0, got {self.tau}")

    def _use_noise(self) -> bool:
        return self.training if self.options.noise is None else self.options.noise

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        f, lam, tau = self.problem.f, self.problem.lam, self.options.tau
        noise = self._use_noise()
        s = torch.zeros_like(w)
        stop = torch.zeros(w.shape[:-1] + (1,), dtype=w.dtype, device=w.device)
        for _ in range(self.problem.budget):
            gains = f.gains(s) - 2 * lam * w * (1 - s)
            logits = torch.cat([gains, stop], dim=-1)
            if noise:
                logits = logits + gumbel_noise(self.random(logits.shape, logits))
            p = torch.softmax(logits / tau, dim=-1)
            if self.options.hard:
                one_hot = torch.zeros_like(p).scatter(-1, p.argmax(-1, keepdim=True), 1.0)
                p = one_hot - p.detach() + p
            s = s + p[..., :-1] * (1 - s)
        return s
