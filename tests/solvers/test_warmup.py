"""solvers.warmup: every compiled kernel compiled in both dtypes, no random numbers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relax._kernels import greedy_compiled
from solvers import dcsg_fused
from solvers.warmup import warm_up

pytestmark = pytest.mark.skipif(not dcsg_fused.available(),
                                reason="numba is not importable: nothing to compile")


def _dtypes(dispatcher) -> set[str]:
    """The array dtypes among a numba dispatcher's compiled signatures."""
    return {str(arg.dtype) for sig in dispatcher.signatures for arg in sig
            if hasattr(arg, "dtype") and str(arg.dtype).startswith("float")}


def test_warm_up_compiles_every_kernel_in_both_dtypes_and_draws_nothing():
    torch_state = torch.get_rng_state()
    numpy_state = np.random.get_state()[1].copy()
    warm_up()
    assert torch.equal(torch.get_rng_state(), torch_state)
    assert np.array_equal(np.random.get_state()[1], numpy_state)
    for kernel in (dcsg_fused._forward_rows_kernel, dcsg_fused._backward_rows_kernel):
        assert {"float32", "float64"} <= _dtypes(kernel), kernel
    compiled = [obj for obj in vars(greedy_compiled).values()
                if hasattr(obj, "signatures") and obj.signatures]
    assert compiled, "the compiled greedy ran no kernel"
    assert any({"float32", "float64"} <= _dtypes(k) for k in compiled)


def test_the_runner_warms_up_once_per_process(monkeypatch):
    from comparisons.tooling import runner

    calls = []
    monkeypatch.setattr("solvers.warmup.warm_up", lambda: calls.append(1))
    runner._warm_up_once.cache_clear()
    runner._warm_up_once()
    runner._warm_up_once()
    runner._warm_up_once.cache_clear()  # the real warm-up for later callers
    assert calls == [1]
