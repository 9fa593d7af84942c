"""comparisons/learning/scenarios.py: the multi-robot kind (partition matroid) and the
unchanged built-in kinds."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from comparisons.learning.scenarios import KINDS, MULTI_ROBOT, make_scenario
from relax import ProbabilisticCoverage, WeightedCoverage


def _fingerprint(scenario) -> str:
    blob = np.concatenate([r.ravel() for r in scenario.routes]).tobytes()
    return hashlib.sha1(blob + scenario.cell_weights.tobytes()).hexdigest()


def test_the_built_in_kinds_are_unchanged() -> None:
    # The stored docs runs depend on these scenarios: the same routes and weights.
    for kind in ("coverage", "probabilistic", "facility"):
        scenario = make_scenario(kind, n=15, seed=3)
        assert _fingerprint(scenario) == "643fa378c8a946a95d9fa07fdb946323ae7a52ab", kind
        assert scenario.groups is None and not scenario.has_groups and scenario.robots == 0
    assert float(make_scenario("coverage", n=15, seed=3).f.value(
        torch.ones(15, dtype=torch.float64))) == pytest.approx(142.9455068050812, abs=1e-9)
    assert make_scenario("coverage").n == 15  # n defaults to the seed's 15
    assert MULTI_ROBOT in KINDS


@pytest.mark.parametrize(("task_value", "cls"), [("coverage", WeightedCoverage),
                                                 ("probabilistic", ProbabilisticCoverage)])
def test_multi_robot_groups_capacity_and_shape(task_value: str, cls: type) -> None:
    scenario = make_scenario(MULTI_ROBOT, grid=8, route_length=4, seed=1, robots=3,
                             routes_per_robot=4, task_value=task_value)
    assert isinstance(scenario.f, cls) and scenario.task_value == task_value
    assert scenario.n == 12 and len(scenario.routes) == 12 and scenario.robots == 3
    assert scenario.groups.tolist() == [0] * 4 + [1] * 4 + [2] * 4
    assert scenario.capacity == 1
    assert scenario.starts.shape == (3, 2) and len({tuple(s) for s in scenario.starts}) == 3
    for route, robot in zip(scenario.routes, scenario.groups, strict=True):
        assert route.shape == (5, 2)
        assert tuple(route[0]) == tuple(scenario.starts[robot])  # from its robot's start
        assert ((route >= 0) & (route < 8)).all()
    problem = scenario.problem(lam=0.5)
    assert problem.has_groups and problem.k == 3 and problem.lam == 0.5
    assert problem.groups.tolist() == scenario.groups.tolist()
    one_each = torch.zeros(12)
    one_each[[0, 5, 11]] = 1
    two_for_robot_0 = torch.zeros(12)
    two_for_robot_0[[0, 1]] = 1
    assert problem.is_feasible(torch.stack([one_each, two_for_robot_0])).tolist() == [
        True, False]


def test_multi_robot_is_reproducible_by_seed() -> None:
    a, b = (make_scenario(MULTI_ROBOT, seed=7) for _ in range(2))
    assert a.n == 20 and a.task_value == "coverage"  # defaults: 4 robots x 5 routes
    assert _fingerprint(a) == _fingerprint(b)
    assert np.array_equal(a.starts, b.starts) and np.array_equal(a.groups, b.groups)
    masks = torch.eye(20, dtype=torch.float64)
    assert torch.equal(a.f.value(masks), b.f.value(masks))
    assert _fingerprint(make_scenario(MULTI_ROBOT, seed=8)) != _fingerprint(a)
    assert make_scenario(MULTI_ROBOT, n=20, seed=7).n == 20  # the product may be given


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"kind": MULTI_ROBOT, "n": 15}, r"^n: kind 'multi-robot' has n = robots x "
                                     r"routes_per_robot = 20, got n = 15"),
    ({"kind": MULTI_ROBOT, "task_value": "facility"}, r"^task_value: expected one of "
                                                      r"coverage, probabilistic"),
    ({"kind": MULTI_ROBOT, "robots": 0}, r"^robots"),
    ({"kind": MULTI_ROBOT, "grid": 2, "robots": 5}, r"^robots: at most one robot per cell"),
    ({"kind": "coverage", "robots": 2}, r"^robots: applies to kind 'multi-robot' only"),
    ({"kind": "probabilistic", "task_value": "coverage"}, r"^task_value: applies to kind"),
])
def test_multi_robot_usage_errors_name_the_argument(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_scenario(**kwargs)


def test_a_kind_without_groups_needs_k_for_its_problem() -> None:
    scenario = make_scenario("coverage", n=6, seed=0)
    assert scenario.problem(k=2).k == 2 and not scenario.problem(k=2).has_groups
    with pytest.raises(ValueError, match=r"^k: kind 'coverage' has no groups"):
        scenario.problem()
