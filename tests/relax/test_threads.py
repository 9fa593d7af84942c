"""relax.threads: one intra-op thread below the cut-off, the caller's count above it."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import pytest
import torch

from relax import WeightedCoverage
from relax.threads import TORCH_GRAIN_SIZE, single_threaded_below, threads_for
from relax.tuning import TUNING
from solvers import Problem, Solver


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_threads_for_reads_the_cutoff():
    tuning = dataclasses.replace(TUNING, threads_min_entries=TORCH_GRAIN_SIZE + 100)
    assert threads_for(TORCH_GRAIN_SIZE - 1, tuning) is None  # torch would not split
    assert threads_for(TORCH_GRAIN_SIZE, tuning) == 1
    assert threads_for(TORCH_GRAIN_SIZE + 99, tuning) == 1
    assert threads_for(TORCH_GRAIN_SIZE + 100, tuning) is None
    assert threads_for(10**9, tuning) is None


def test_single_threaded_below_sets_and_restores(two_threads):
    small = TORCH_GRAIN_SIZE + 10
    tuning = dataclasses.replace(TUNING, threads_min_entries=small + 1)
    with single_threaded_below(small, "cpu", tuning):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with single_threaded_below(small + 1, "cpu", tuning):
        assert torch.get_num_threads() == 2
    # another device: the CPU's setting is left alone
    with single_threaded_below(small, "meta", tuning):
        assert torch.get_num_threads() == 2


def test_single_threaded_below_restores_after_an_error(two_threads):
    with pytest.raises(RuntimeError, match="boom"), single_threaded_below(TORCH_GRAIN_SIZE):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == 2


class _Recorder(Solver):
    """Records the intra-op thread count its _solve runs with."""

    name = "thread-recorder"
    seen: ClassVar[list[int]] = []

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        self.seen.append(torch.get_num_threads())
        return torch.zeros_like(w)


def test_solver_calls_plan_threads_by_rows_times_entries(two_threads):
    f = WeightedCoverage([[0, 1], [1, 2], [2]])  # n = 3, nnz = 5: entries 8
    assert f.entries == 3 + 5
    rows = TORCH_GRAIN_SIZE // 8  # rows x 8 = the grain size
    f.tuning = dataclasses.replace(f.tuning, threads_min_entries=8 * (rows + 1))
    solver = _Recorder(Problem(f, k=2, lam=1.0))
    _Recorder.seen = []
    solver(torch.zeros(rows - 1, 3))  # under the grain size: torch splits nothing
    solver(torch.zeros(rows, 3))  # from the grain size up to the cut-off: one thread
    solver(torch.zeros(rows + 1, 3))  # the cut-off: the caller's count
    assert _Recorder.seen == [2, 1, 2]
    assert torch.get_num_threads() == 2
