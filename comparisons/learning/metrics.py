"""Decision quality: regret against the best decision on expected costs, and the seed's.

For test contexts ``z_i`` with expected costs ``mu_i = E[w | z_i]`` and predictions
``w_hat_i``, the decision ``S_i = decide(w_hat_i)`` (CSG by default, the seed's rule) is
scored against the reference decision ``S*_i`` on the expected costs::

    regret = sum_i [ g(S*_i, mu_i) - g(S_i, mu_i) ] / sum_i |g(S*_i, mu_i)|,

signed and a ratio of sums (PyEPO's normalized regret), so no sample is excluded and no
tiny denominator dominates. ``S*`` is the exact optimum on ``mu`` where subsets can be
enumerated (``n <= 25``), otherwise the best of CSG, naive greedy and distorted greedy
per sample ("best known"). Since ``g`` is linear in ``w``, scoring on observed costs ``w``
where ``mu`` is unknown is unbiased for the same quantity, only noisier.

The seed's metric is kept as ``seed_regret``::

    seed_regret = mean_i | g(S_csg(w_i), w_i) - g(S_csg(w_hat_i), w_i) | / g(S_csg(w_i), w_i)

on the observed (noisy) costs, samples with ``g(S_csg(w_i), w_i) <= 0`` excluded and
counted in ``n_excluded``. It takes CSG on the true costs as the best decision and counts
a decision that beats CSG as regret (the absolute value), so it is not monotone in
decision quality; on noisy costs its floor is the noise, not the model.

Reference: Tang and Khalil, "PyEPO: a PyTorch-based end-to-end predict-then-optimize
library", 2022 (normalized regret); the seed, Section "Quantitative Results" (Eq. 6).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from solvers import Problem, make
from solvers.discrete import MAX_EXACT_N, exact_applies

__all__ = ["DECIDE_RULES", "DecisionReport", "decide", "evaluate", "reference_decisions",
           "reference_name", "seed_regret_per_sample"]

DECIDE_RULES: tuple[str, ...] = ("csg", "greedy", "exact")
_BEST_KNOWN = ("csg", "greedy", "distorted-greedy")


def _exact_applies(problem: Problem | int) -> bool:
    # An int is a ground-set size without groups (the config's checks before any problem).
    if isinstance(problem, Problem):
        return exact_applies(problem)
    return problem <= MAX_EXACT_N


def check_decide(rule: str, problem: Problem | int) -> str:
    """Validate a deciding rule for ``problem`` (or a ground set of that size); returns it."""
    if not isinstance(rule, str) or rule not in DECIDE_RULES:
        raise ValueError(f"decide: expected one of {', '.join(DECIDE_RULES)}, got {rule!r}")
    if rule == "exact" and not _exact_applies(problem):
        n = problem.n if isinstance(problem, Problem) else problem
        raise ValueError(f"decide: 'exact' enumerates the feasible sets and needs n <= "
                         f"{MAX_EXACT_N} (or at most 2^{MAX_EXACT_N} feasible sets with "
                         f"groups), got n = {n}; use 'csg' or 'greedy'")
    return rule


def reference_name(problem: Problem | int) -> str:
    """What ``S*`` is for ``problem`` (or a ground set of that size): ``"exact"`` where the
    feasible sets can be enumerated, else ``"best known"``."""
    return "exact" if _exact_applies(problem) else "best known"


@torch.no_grad()
def decide(problem: Problem, w: torch.Tensor, rule: str = "csg") -> torch.Tensor:
    """0/1 decisions ``(..., n)`` of the discrete rule ``rule`` on costs ``w``."""
    check_decide(rule, problem)
    return make(rule, problem)(problem.check_costs(w.double(), "w"))


@torch.no_grad()
def reference_decisions(problem: Problem, mu: torch.Tensor) -> torch.Tensor:
    """``S*`` on expected costs ``mu``: exact where the feasible sets can be enumerated
    (``n <= 25``, or at most 2^25 feasible sets with groups), else the best-known rule."""
    mu = problem.check_costs(mu.double(), "mu")
    if exact_applies(problem):
        return make("exact", problem)(mu)
    masks = torch.stack([make(name, problem)(mu) for name in _BEST_KNOWN])
    values = problem.value(masks, mu)  # (rules, ...)
    best = values.argmax(0)  # ties to the first rule listed
    index = best.unsqueeze(0).unsqueeze(-1).expand(1, *masks.shape[1:])
    return masks.gather(0, index).squeeze(0)


@torch.no_grad()
def seed_regret_per_sample(problem: Problem, w: torch.Tensor, w_hat: torch.Tensor
                           ) -> torch.Tensor:
    """The seed's normalized regret per sample on observed costs ``w``; NaN where excluded."""
    w, w_hat = w.double(), w_hat.double()
    csg = make("csg", problem)
    best = problem.value(csg(w), w)
    got = problem.value(csg(w_hat), w)
    return torch.where(best > 0, (best - got).abs() / best.clamp_min(1e-300),
                       torch.full_like(best, math.nan))


@dataclass(frozen=True)
class DecisionReport:
    """Decision quality of predictions over a set of samples (see the module docstring)."""

    regret: float  # sum (g(S*, mu) - g(S, mu)) / sum |g(S*, mu)|
    value: float  # mean g(S(w_hat), mu): the realized decision value
    reference_value: float  # mean g(S*, mu)
    abs_regret: float  # mean (g(S*, mu) - g(S, mu)), in objective units
    seed_regret: float  # the seed's metric on observed costs (mean over kept samples)
    n_excluded: int  # samples the seed's metric excludes (g(S_csg(w), w) <= 0)
    mse: float  # mean squared error of w_hat against the observed costs
    n_samples: int
    decide: str
    reference: str  # "exact" or "best known"

    def as_dict(self) -> dict[str, float | int | str]:
        """A flat dict (for the results store)."""
        return asdict(self)


def _check_pair(name: str, t: torch.Tensor, like: torch.Tensor) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.shape != like.shape:
        raise ValueError(f"{name}: shape {tuple(t.shape)} does not match w_hat's "
                         f"{tuple(like.shape)}")


@torch.no_grad()
def evaluate(problem: Problem, w_hat: torch.Tensor, mu: torch.Tensor,
             w: torch.Tensor | None = None, decide_rule: str = "csg",
             reference: torch.Tensor | None = None) -> DecisionReport:
    """Score the decisions on predictions ``w_hat`` against ``S*`` on expected costs ``mu``.

    Args:
        problem: the decision problem.
        w_hat: predicted costs ``(N, n)``.
        mu: expected costs ``(N, n)`` the decisions are scored with (observed costs where
            no expectation is known: unbiased, since ``g`` is linear in ``w``).
        w: observed costs ``(N, n)`` for the seed's metric and the MSE (default ``mu``).
        decide_rule: ``"csg"``, ``"greedy"`` or ``"exact"``.
        reference: precomputed ``S*`` masks for ``mu`` (:func:`reference_decisions`).
    """
    if not isinstance(w_hat, torch.Tensor):
        raise TypeError(f"w_hat: expected a torch.Tensor, got {type(w_hat).__name__}")
    _check_pair("mu", mu, w_hat)
    w = mu if w is None else w
    _check_pair("w", w, w_hat)
    w_hat = problem.check_costs(w_hat.double(), "w_hat")
    mu = problem.check_costs(mu.double(), "mu")
    star = reference_decisions(problem, mu) if reference is None else reference
    _check_pair("reference", star, w_hat)
    best = problem.value(star.double(), mu)
    got = problem.value(decide(problem, w_hat, decide_rule), mu)
    gap = best - got
    denominator = float(best.abs().sum())
    seed = seed_regret_per_sample(problem, w, w_hat)
    kept = seed[~torch.isnan(seed)]
    return DecisionReport(
        regret=float(gap.sum()) / denominator if denominator > 0 else math.nan,
        value=float(got.mean()), reference_value=float(best.mean()),
        abs_regret=float(gap.mean()),
        seed_regret=float(kept.mean()) if kept.numel() else math.nan,
        n_excluded=int(torch.isnan(seed).sum()),
        mse=float(((w_hat - w.double()) ** 2).mean()),
        n_samples=int(gap.numel()), decide=decide_rule, reference=reference_name(problem))
