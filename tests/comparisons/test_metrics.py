"""The seed's normalized regret on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from comparisons.metrics import per_sample_regret, regret
from relax import TabularFunction
from solvers import Problem

F64 = torch.float64


@pytest.fixture
def problem() -> Problem:
    # The seed's Table I, k = 2, lam = 1.
    return Problem(TabularFunction.seed_example(), k=2, lam=1.0)


def test_regret_hand_computed(problem: Problem) -> None:
    # True costs (2, 4, 1): CSG picks s3 (25 - 2 = 23), then s1 (12 - 4 = 8 > 13 - 8 = 5):
    # g({s1, s3}) = 37 - 2 - 1 = 34.
    w = torch.tensor([[2.0, 4.0, 1.0]], dtype=F64)
    # Predicted (5, 1, 1): CSG picks s3, then s2 (13 - 2 = 11 > 12 - 10 = 2):
    # scored with true costs g({s2, s3}) = 38 - 4 - 1 = 33; regret 1/34.
    w_hat = torch.tensor([[5.0, 1.0, 1.0]], dtype=F64)
    normalized, absolute = per_sample_regret(problem, w, w_hat)
    assert float(absolute) == pytest.approx(1.0)
    assert float(normalized) == pytest.approx(1 / 34)
    rep = regret(problem, w, w_hat)
    assert rep.regret_mean == pytest.approx(1 / 34) and rep.n_excluded == 0
    assert rep.mse == pytest.approx((9 + 9 + 0) / 3)


def test_zero_denominator_is_excluded_and_counted(problem: Problem) -> None:
    # Costs so high that CSG picks nothing: g = 0, the normalized regret is undefined.
    w = torch.tensor([[100.0, 100.0, 100.0], [2.0, 4.0, 1.0]], dtype=F64)
    w_hat = torch.tensor([[1.0, 1.0, 1.0], [2.0, 4.0, 1.0]], dtype=F64)
    normalized, absolute = per_sample_regret(problem, w, w_hat)
    assert math.isnan(float(normalized[0])) and float(normalized[1]) == 0.0
    # Predicted cheap costs lead CSG to pick s3 then s2, scored 38 - 200 = -162 vs 0.
    assert float(absolute[0]) == pytest.approx(162.0)
    rep = regret(problem, w, w_hat)
    assert rep.n_excluded == 1 and rep.n_samples == 2
    assert rep.regret_mean == 0.0 and rep.abs_regret == pytest.approx(81.0)


def test_perfect_predictions_have_zero_regret(problem: Problem) -> None:
    w = torch.rand(50, 3, dtype=F64) * 5
    rep = regret(problem, w, w.clone())
    assert rep.regret_mean == 0.0 and rep.abs_regret == 0.0 and rep.mse == 0.0


def test_shape_mismatch_is_a_value_error(problem: Problem) -> None:
    with pytest.raises(ValueError, match="w_pred"):
        regret(problem, torch.ones(4, 3), torch.ones(5, 3))
