"""E1-E3 return well-formed records on tiny sizes."""

from __future__ import annotations

import math

import pytest

from comparisons.experiments import E2_BOUNDARY, e1_algorithms, e2_qualitative, e3_cell


def test_e1_records() -> None:
    recs = e1_algorithms(instances=4, n=6, k=3, timing_repeats=1)
    assert len(recs) == 4
    for r in recs:
        assert r["experiment"] == "E1"
        assert {"ratio_dcsg", "ratio_ng", "csg_ms", "dcsg_forward_ms",
                "dcsg_forward_backward_ms"} <= set(r)
        assert math.isnan(r["ratio_dcsg"]) or 0 < r["ratio_dcsg"] <= 1.5
        assert r["csg_ms"] > 0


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


@pytest.mark.parametrize("loss,solver", [("mse", None), ("dol", "dcsg")])
def test_e3_cell_record(loss: str, solver: str | None) -> None:
    rec = e3_cell(n_train=30, n_val=30, n_test=40, epochs=2, loss=loss, solver=solver,
                  n=6, k=3, d=3, model="nn1")
    assert rec["experiment"] == "E3" and rec["n_samples"] == 40
    assert rec["solver"] == (solver or "mse")
    assert 0 <= rec["regret_mean"] < 10 and rec["train_seconds"] > 0
