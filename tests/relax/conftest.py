"""Shared settings for the relax tests."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_intra_op_thread():
    """The tensors here are small: a second intra-op thread only adds synchronization, and
    with pytest-xdist workers side by side on few cores it oversubscribes them (measured:
    a Monte Carlo Jacobian test went from 0.5 s to 13 s on a loaded 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
