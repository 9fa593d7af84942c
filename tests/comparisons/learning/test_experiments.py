"""E1-E3 return well-formed records on tiny sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from comparisons.learning.data import make_dataset
from comparisons.learning.experiments import (
    E2_BOUNDARY,
    SCALES,
    best_scale,
    e1_algorithms,
    e1_cost_sweep,
    e2_qualitative,
    e3_cell,
    setting,
)
from comparisons.learning.training import validation_value


def test_e1_records() -> None:
    recs = e1_algorithms(instances=4, n=6, k=3, timing_repeats=1)
    assert len(recs) == 4
    for r in recs:
        assert r["experiment"] == "E1"
        assert {"ratio_dcsg", "ratio_ng", "csg_ms", "dcsg_forward_ms",
                "dcsg_forward_backward_ms"} <= set(r)
        assert math.isnan(r["ratio_dcsg"]) or 0 < r["ratio_dcsg"] <= 1.5
        assert r["csg_ms"] > 0
        # Nothing discrete beats the exact optimum.
        for key in ("opt_csg", "opt_greedy", "opt_distorted_greedy"):
            assert math.isnan(r[key]) or r[key] <= 1 + 1e-12


def test_e1_cost_sweep_levels_and_ratios() -> None:
    recs = e1_cost_sweep(levels=(0.05, 1.0), instances=3, n=6, k=3)
    assert len(recs) == 6 and {r["level"] for r in recs} == {0.05, 1.0}
    for r in recs:
        assert r["value_exact"] >= max(r["value_csg"], r["value_greedy"]) - 1e-12
        if r["value_csg"] > 0:
            assert r["csg_greedy"] == pytest.approx(r["value_greedy"] / r["value_csg"])
        else:
            assert math.isnan(r["csg_greedy"])
    # At a tiny cost level both greedy rules see almost the same scores.
    cheap = [r for r in recs if r["level"] == 0.05]
    assert all(r["opt_csg"] > 0.9 for r in cheap)


def test_e2_records_and_boundaries() -> None:
    recs = e2_qualitative(n_train=60, epochs=15, seed=0)
    by = {r["model"]: r for r in recs}
    assert set(by) == {"optimal", "mse", "dol"}
    assert by["optimal"]["boundary_exact"] == E2_BOUNDARY
    assert by["optimal"]["boundary_csg"] == pytest.approx(E2_BOUNDARY + 2 * math.log(0.5))
    # The least-squares line underestimates the convex gap's crossing (as in the seed).
    assert by["mse"]["boundary_exact"] < E2_BOUNDARY
    for r in recs:
        assert r["regret_exact"] >= -1e-12


TINY = {"n_train": 30, "n_val": 30, "n_test": 40, "epochs": 2, "n": 6, "k": 3, "d": 3,
        "model": "nn1"}


@pytest.mark.parametrize("solver", ["mse", "dcsg", "oracle", "constant", "mse-scaled"])
def test_e3_cell_record(solver: str) -> None:
    rec = e3_cell(solver=solver, **TINY)
    assert rec["experiment"] == "E3" and rec["n_samples"] == 40
    assert rec["solver"] == solver and rec["reference"] == "exact" and rec["decide"] == "csg"
    assert -1 < rec["regret"] < 10 and 0 <= rec["seed_regret"] < 10
    assert rec["reference_value"] >= rec["value"] - 1e-9
    if solver in ("oracle", "constant"):
        assert rec["train_seconds"] == 0 and rec["best_val_value"] is None
    else:
        assert rec["train_seconds"] > 0 and rec["best_val_value"] is not None


def test_oracle_with_exact_decisions_has_zero_regret() -> None:
    rec = e3_cell(solver="oracle", decide="exact", **TINY)
    assert rec["regret"] == pytest.approx(0.0, abs=1e-12)


def test_mse_scaled_is_mse_times_the_validation_best_scale() -> None:
    plain = e3_cell(solver="mse", return_predictions=True, **TINY)
    scaled = e3_cell(solver="mse-scaled", return_predictions=True, **TINY)
    c = scaled["scale"]
    assert c in SCALES
    np.testing.assert_allclose(scaled["predictions"]["w_hat"],
                               c * plain["predictions"]["w_hat"], rtol=1e-6)
    # The chosen scale is the best one on validation, so at least as good as 1 there.
    problem, cost_map = setting("coverage", 6, 3, 1.0, 3, 4, 0.5, 0)
    data = make_dataset(cost_map, 30, n_val=30, n_test=40, seed=0)
    fake = data.val.w.mean(0).expand_as(data.val.w)
    best = best_scale(problem, data.val.w, fake)
    assert validation_value(problem, data.val.w, best * fake) >= \
        validation_value(problem, data.val.w, fake)


def test_predictions_reproduce_the_record() -> None:
    import torch

    from comparisons.learning.metrics import evaluate

    rec = e3_cell(solver="dcsg", return_predictions=True, **TINY)
    p = rec["predictions"]
    assert all(v.dtype == np.float64 and v.shape == (40, 6) for v in p.values())
    problem, _ = setting("coverage", 6, 3, 1.0, 3, 4, 0.5, 0)
    again = evaluate(problem, torch.from_numpy(p["w_hat"]), torch.from_numpy(p["mu"]),
                     torch.from_numpy(p["w"]))
    assert again.regret == rec["regret"] and again.seed_regret == rec["seed_regret"]


def test_every_n_train_sees_the_same_test_set() -> None:
    a = e3_cell(solver="oracle", **{**TINY, "n_train": 10})
    b = e3_cell(solver="oracle", **{**TINY, "n_train": 40})
    assert a["regret"] == b["regret"] and a["reference_value"] == b["reference_value"]


def test_e3_multi_robot_trains_and_scores_under_the_partition_matroid() -> None:
    from solvers import get

    missing = [s for s in ("csg", "exact", "dcsg") if not get(s).supports_groups]
    if missing:
        pytest.skip(f"{', '.join(missing)} does not support the partition matroid yet")
    problem, cost_map = setting("multi-robot", 6, 3, 1.0, 3, 4, 0.25, 0, 3, 2, "coverage")
    assert problem.has_groups and problem.groups.tolist() == [0, 0, 1, 1, 2, 2]
    assert problem.k == 3 and cost_map.B.shape == (6, 3)
    kwargs = {"kind": "multi-robot", "n": 6, "k": 3, "d": 3, "robots": 3,
              "routes_per_robot": 2, "n_train": 20, "n_val": 20, "n_test": 30, "epochs": 2,
              "noise": 0.25}
    record = e3_cell(solver="dcsg", return_predictions=True, **kwargs)
    assert record["reference"] == "exact" and record["kind"] == "multi-robot"
    assert (record["robots"], record["routes_per_robot"], record["task_value"]) == (
        3, 2, "coverage")
    assert record["regret"] >= -1e-9  # nothing feasible beats the exact optimum
    again = e3_cell(solver="dcsg", return_predictions=True, **kwargs)
    assert again["regret"] == record["regret"]  # seeded: reproducible
    with pytest.raises(ValueError, match=r"^n: kind 'multi-robot' has n = robots x "):
        e3_cell(solver="mse", **{**kwargs, "n": 7})
    # the task value reaches the function, the same routes and groups
    other, _ = setting("multi-robot", 6, 3, 1.0, 3, 4, 0.25, 0, 3, 2, "probabilistic")
    assert type(other.f).__name__ == "ProbabilisticCoverage"
    assert other.groups.tolist() == problem.groups.tolist()
