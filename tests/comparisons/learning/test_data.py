"""Scenario and dataset generators: reproducible, calibrated, validated."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from comparisons.learning.data import make_cost_map, make_dataset, selection_sizes
from comparisons.learning.scenarios import KINDS, MULTI_ROBOT, make_scenario
from relax import is_monotone, is_submodular
from solvers import Problem


def _scenario(kind: str, n: int, **kwargs: object):
    """A scenario of ``n`` routes (multi-robot: two routes per robot where ``n`` is even,
    else ``n`` robots with one route each)."""
    if kind != MULTI_ROBOT:
        return make_scenario(kind, n=n, **kwargs)
    robots = n // 2 if n % 2 == 0 else n
    return make_scenario(kind, robots=robots, routes_per_robot=n // robots, **kwargs)


@pytest.mark.parametrize("kind", KINDS)
def test_scenarios_reproducible_and_seed_dependent(kind: str) -> None:
    a, b, c = (_scenario(kind, n=6, grid=6, seed=s) for s in (3, 3, 4))
    mask = torch.ones(6, dtype=torch.float64)
    assert float(a.f.value(mask)) == float(b.f.value(mask))
    assert all(np.array_equal(r, q) for r, q in zip(a.routes, b.routes, strict=True))
    assert not all(np.array_equal(r, q) for r, q in zip(a.routes, c.routes, strict=True))
    assert a.n == 6 and a.cells.shape == (36, 2)
    # Routes are walks on the grid: unit steps, inside the area.
    for r in a.routes:
        assert (np.abs(np.diff(r, axis=0)).sum(-1) == 1).all()
        assert ((r >= 0) & (r < 6)).all()


@pytest.mark.parametrize("kind", KINDS)
def test_scenario_functions_are_monotone_submodular(kind: str) -> None:
    f = _scenario(kind, n=7, grid=6, seed=1).f
    assert is_monotone(f) and is_submodular(f)
    if kind == MULTI_ROBOT:
        g = make_scenario(kind, grid=6, seed=1, robots=3, routes_per_robot=2,
                          task_value="probabilistic").f
        assert is_monotone(g) and is_submodular(g)


def test_scenario_bad_arguments() -> None:
    with pytest.raises(ValueError, match="kind"):
        make_scenario("maze")
    with pytest.raises(ValueError, match="n"):
        make_scenario(n=0)
    with pytest.raises(ValueError, match="p_max"):
        make_scenario("probabilistic", p_max=1.5)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem(make_scenario("coverage", n=10, grid=8, seed=0).f, k=4, lam=1.0)


def test_cost_map_calibration_picks_between_one_and_k(problem: Problem) -> None:
    cm = make_cost_map(problem, d=4, degree=3, noise=0.3, seed=0, calibration_samples=400)
    data = make_dataset(cm, 50, n_val=50, n_test=500, seed=1)
    sizes = selection_sizes(problem, data.test.w.double())
    assert abs(sizes.mean() - 2.5) < 0.6
    assert np.mean((sizes >= 1) & (sizes <= problem.k)) > 0.9
    assert (data.test.w > 0).all()


def test_cost_noise_is_multiplicative_with_the_given_half_width(problem: Problem) -> None:
    cm = make_cost_map(problem, d=4, degree=2, noise=0.25, seed=0, calibration_samples=200)
    z = np.random.default_rng(0).standard_normal((300, 4))
    ratio = cm.sample(z, np.random.default_rng(1)) / cm.mean(z)
    assert ratio.min() >= 0.75 - 1e-12 and ratio.max() <= 1.25 + 1e-12
    assert ratio.max() - ratio.min() > 0.4


def test_datasets_reproducible_and_seed_dependent(problem: Problem) -> None:
    cm = make_cost_map(problem, d=4, seed=0, calibration_samples=200)
    a, b, c = (make_dataset(cm, 20, n_val=10, n_test=30, seed=s) for s in (5, 5, 6))
    assert torch.equal(a.train.w, b.train.w) and torch.equal(a.test.z, b.test.z)
    assert not torch.equal(a.train.w, c.train.w)
    assert len(a.train) == 20 and len(a.val) == 10 and len(a.test) == 30
    assert a.train.z.shape == (20, 4) and a.train.w.shape == (20, problem.n)
    # The three splits are independent draws.
    assert not torch.equal(a.train.z[:10], a.val.z)


def test_training_sets_nest_and_other_splits_ignore_n_train(problem: Problem) -> None:
    cm = make_cost_map(problem, d=4, seed=0, calibration_samples=200)
    small, large = (make_dataset(cm, size, n_val=15, n_test=25, seed=2) for size in (50, 100))
    assert torch.equal(small.train.z, large.train.z[:50])
    assert torch.equal(small.train.w, large.train.w[:50])
    assert torch.equal(small.train.mu, large.train.mu[:50])
    for split in ("val", "test"):
        a, b = getattr(small, split), getattr(large, split)
        assert torch.equal(a.z, b.z) and torch.equal(a.w, b.w) and torch.equal(a.mu, b.mu)
    # mu is the noiseless map: the observed costs scatter around it.
    torch.testing.assert_close(large.test.mu.double(),
                               torch.from_numpy(cm.mean(large.test.z.double().numpy())),
                               rtol=1e-6, atol=0)
    assert not torch.equal(large.test.w, large.test.mu)


def test_calibration_does_not_depend_on_the_noise(problem: Problem) -> None:
    a, b = (make_cost_map(problem, d=4, noise=v, seed=0, calibration_samples=200)
            for v in (0.0, 0.5))
    np.testing.assert_array_equal(a.scale, b.scale)


def test_dataset_and_cost_map_bad_arguments(problem: Problem) -> None:
    with pytest.raises(ValueError, match="noise"):
        make_cost_map(problem, noise=1.0)
    with pytest.raises(ValueError, match="degree"):
        make_cost_map(problem, degree=0)
    cm = make_cost_map(problem, d=3, seed=0, calibration_samples=100)
    with pytest.raises(ValueError, match="n_train"):
        make_dataset(cm, 0)


def test_from_arrays_splits_by_fraction_nested_and_independent_of_the_seed() -> None:
    from comparisons.learning.data import Dataset

    rng = np.random.default_rng(0)
    z, w = rng.standard_normal((100, 3)), rng.random((100, 5))
    a = Dataset.from_arrays(z, w, seed=0)
    b = Dataset.from_arrays(z, w, seed=1, n_train=30)
    assert (len(a.train), len(a.val), len(a.test)) == (60, 20, 20)
    assert a.cost_map is None and a.test.mu is None
    torch.testing.assert_close(a.test.expected, a.test.w)  # scored on observed costs
    torch.testing.assert_close(a.test.z, b.test.z)  # test and validation: seed-independent
    torch.testing.assert_close(a.val.w, b.val.w)
    small = Dataset.from_arrays(z, w, seed=1, n_train=10)
    torch.testing.assert_close(small.train.z, b.train.z[:10])  # nested training sets
    every = torch.cat([a.train.z, a.val.z, a.test.z]).double().numpy()
    want = z.astype(np.float32).astype(np.float64).round(4)
    assert sorted(map(tuple, every.round(4))) == sorted(map(tuple, want))


def test_from_arrays_with_a_split_column_and_expected_costs() -> None:
    from comparisons.learning.data import Dataset

    rng = np.random.default_rng(1)
    z, w = rng.standard_normal((9, 2)), rng.random((9, 4))
    split = ["train", "train", "val", "test", 0, 0, 1, 2, "train"]
    data = Dataset.from_arrays(z, w, w_mean=w * 0.5, split=split, seed=3)
    assert (len(data.train), len(data.val), len(data.test)) == (5, 2, 2)
    torch.testing.assert_close(data.test.mu, data.test.w * 0.5)
    torch.testing.assert_close(data.test.z, torch.as_tensor(z[[3, 7]], dtype=torch.float32))


@pytest.mark.parametrize(("kwargs", "error", "message"), [
    ({"w": np.ones((5, 3))}, ValueError, r"^w: expected 6 rows"),
    ({"w_mean": np.ones((6, 2))}, ValueError, r"^w_mean: expected shape \(6, 3\)"),
    ({"z": np.ones(6)}, ValueError, r"^z: expected a non-empty 2-D array"),
    ({"w": np.full((6, 3), np.nan)}, ValueError, r"^w: holds NaN or infinite values"),
    ({"z": "abc"}, TypeError, r"^z: expected a 2-D array of numbers"),
    ({"split": ["train"] * 5}, ValueError, r"^split: expected 6 labels"),
    ({"split": ["train"] * 5 + ["dev"]}, ValueError, r"^split: expected 'train', 'val'"),
    ({"split": ["train"] * 5 + ["val"]}, ValueError, r"^split: the test split is empty"),
    ({"val_fraction": 0.6, "test_fraction": 0.5}, ValueError, r"^val_fraction \+ test_fr"),
    ({"n_train": 50}, ValueError, r"^n_train: 50 exceeds the 4 training samples"),
])
def test_from_arrays_bad_input_names_the_argument(kwargs: dict, error: type,
                                                  message: str) -> None:
    from comparisons.learning.data import Dataset

    args = {"z": np.ones((6, 2)), "w": np.ones((6, 3)), **kwargs}
    with pytest.raises(error, match=message):
        Dataset.from_arrays(**args)
