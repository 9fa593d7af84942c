"""relax.threads: from the planning cut-off, as many threads as other processes leave free."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import pytest
import torch

from relax import WeightedCoverage, cpu_load
from relax.threads import TORCH_GRAIN_SIZE, planned_threads, threads_for
from relax.tuning import TUNING
from solvers import Problem, Solver


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def free(monkeypatch):
    """Set the free cores relax.threads reads (None: no /proc)."""
    state = {"free": 2}
    monkeypatch.setattr(cpu_load, "free_cores", lambda: state["free"])

    def set_free(value: int | None) -> None:
        state["free"] = value
    return set_free


def test_threads_for_plans_from_the_cutoff_by_the_free_cores(free):
    tuning = dataclasses.replace(TUNING, threads_min_entries=TORCH_GRAIN_SIZE + 100)
    free(1)
    assert threads_for(TORCH_GRAIN_SIZE + 99, tuning, caller=2) is None  # not planned
    assert threads_for(TORCH_GRAIN_SIZE + 100, tuning, caller=2) == 1
    assert threads_for(10**9, tuning, caller=8) == 1
    free(2)
    assert threads_for(10**9, tuning, caller=2) is None  # the caller's count fits
    assert threads_for(10**9, tuning, caller=8) == 2
    free(16)
    assert threads_for(10**9, tuning, caller=8) is None  # never more than the caller's
    # torch's grain size bounds the cut-off from below: smaller ops never split
    tuning = dataclasses.replace(TUNING, threads_min_entries=0)
    free(1)
    assert threads_for(TORCH_GRAIN_SIZE - 1, tuning, caller=2) is None
    assert threads_for(TORCH_GRAIN_SIZE, tuning, caller=2) == 1


def test_without_a_load_reading_the_fixed_cutoff_applies(free):
    free(None)
    tuning = dataclasses.replace(TUNING, threads_unprobed_entries=TORCH_GRAIN_SIZE * 4)
    assert threads_for(TORCH_GRAIN_SIZE, tuning, caller=2) == 1
    assert threads_for(TORCH_GRAIN_SIZE * 4 - 1, tuning, caller=2) == 1
    assert threads_for(TORCH_GRAIN_SIZE * 4, tuning, caller=2) is None


def test_planned_threads_sets_and_restores(two_threads, free):
    big = TORCH_GRAIN_SIZE * 10
    free(1)
    with planned_threads(big, "cpu"):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with planned_threads(TORCH_GRAIN_SIZE - 1, "cpu"):
        assert torch.get_num_threads() == 2
    with planned_threads(big, "meta"):  # another device: the CPU's setting is left alone
        assert torch.get_num_threads() == 2
    free(2)
    with planned_threads(big, "cpu"):
        assert torch.get_num_threads() == 2


def test_planned_threads_restores_after_an_error(two_threads, free):
    free(1)
    with pytest.raises(RuntimeError, match="boom"), planned_threads(TORCH_GRAIN_SIZE):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == 2


class _Recorder(Solver):
    """Records the intra-op thread count its _solve runs with."""

    name = "thread-recorder"
    seen: ClassVar[list[int]] = []

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        self.seen.append(torch.get_num_threads())
        return torch.zeros_like(w)


def test_solver_calls_plan_threads_by_rows_times_entries(two_threads, free):
    f = WeightedCoverage([[0, 1], [1, 2], [2]])  # n = 3, nnz = 5: entries 8
    assert f.entries == 3 + 5
    rows = TORCH_GRAIN_SIZE // 8  # rows x 8 = the grain size
    solver = _Recorder(Problem(f, k=2, lam=1.0))
    _Recorder.seen = []
    free(1)
    solver(torch.zeros(rows - 1, 3))  # under the grain size: torch splits nothing
    solver(torch.zeros(rows, 3))  # a busy neighbour: the one free core
    free(2)
    solver(torch.zeros(rows, 3))  # an idle machine: the caller's count
    assert _Recorder.seen == [2, 1, 2]
    assert torch.get_num_threads() == 2
