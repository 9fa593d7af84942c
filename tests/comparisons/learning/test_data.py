"""Scenario and dataset generators: reproducible, calibrated, validated."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from comparisons.learning.data import make_cost_map, make_dataset, selection_sizes
from comparisons.learning.scenarios import KINDS, make_scenario
from relax import is_monotone, is_submodular
from solvers import Problem


@pytest.mark.parametrize("kind", KINDS)
def test_scenarios_reproducible_and_seed_dependent(kind: str) -> None:
    a, b, c = (make_scenario(kind, n=6, grid=6, seed=s) for s in (3, 3, 4))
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
    f = make_scenario(kind, n=7, grid=6, seed=1).f
    assert is_monotone(f) and is_submodular(f)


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
