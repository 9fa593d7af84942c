"""Decision quality: the seed's normalized regret, absolute regret and MSE.

For true costs ``w`` and predictions ``w_hat``, decide with discrete CSG on each and
score both decisions with the true costs:

    regret = | g(S_csg(w), w) - g(S_csg(w_hat), w) | / g(S_csg(w), w).

Samples whose denominator ``g(S_csg(w), w)`` is ``<= 0`` (CSG finds nothing worth its
cost) have no normalized regret: they are excluded from the normalized figures and
counted in ``n_excluded``; the absolute regret covers every sample.

Reference: the seed, Section "Quantitative Results", Eq. (6).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from solvers import Problem, make

__all__ = ["RegretReport", "regret"]


@dataclass(frozen=True)
class RegretReport:
    """Aggregate decision quality over a set of samples."""

    regret_mean: float
    regret_median: float
    regret_std: float
    abs_regret: float
    mse: float
    n_excluded: int
    n_samples: int

    def as_dict(self) -> dict[str, float | int]:
        """A flat dict (for the results store)."""
        return asdict(self)


@torch.no_grad()
def per_sample_regret(problem: Problem, w_true: torch.Tensor, w_pred: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(normalized, absolute)`` regret per sample; normalized is NaN where excluded."""
    if w_true.shape != w_pred.shape:
        raise ValueError(f"w_pred: shape {tuple(w_pred.shape)} does not match w_true's "
                         f"{tuple(w_true.shape)}")
    w_true = w_true.double()
    w_pred = problem.check_costs(w_pred.double(), "w_pred")
    csg = make("csg", problem)
    best = problem.value(csg(w_true), w_true)
    got = problem.value(csg(w_pred), w_true)
    absolute = (best - got).abs()
    normalized = torch.where(best > 0, absolute / best.clamp_min(1e-300),
                             torch.full_like(best, float("nan")))
    return normalized, absolute


def regret(problem: Problem, w_true: torch.Tensor, w_pred: torch.Tensor) -> RegretReport:
    """Aggregate regret of predictions ``w_pred`` against true costs ``w_true``."""
    normalized, absolute = per_sample_regret(problem, w_true, w_pred)
    kept = normalized[~torch.isnan(normalized)]
    nan = float("nan")
    return RegretReport(
        regret_mean=float(kept.mean()) if kept.numel() else nan,
        regret_median=float(kept.median()) if kept.numel() else nan,
        regret_std=float(kept.std(unbiased=False)) if kept.numel() else nan,
        abs_regret=float(absolute.mean()),
        mse=float(((w_pred.double() - w_true.double()) ** 2).mean()),
        n_excluded=int(torch.isnan(normalized).sum()),
        n_samples=int(normalized.numel()),
    )
