"""Scratch buffers and occurrence counts (relax._kernels.workspace)."""

from __future__ import annotations

import threading

import pytest
import torch

from relax._kernels import workspace


def test_scratch_reuses_and_grows_one_buffer_per_name() -> None:
    like = torch.zeros(1, dtype=torch.float64)
    a = workspace.scratch("test.a", (4, 3), like)
    assert a.shape == (4, 3) and a.dtype == torch.float64 and a.is_contiguous()
    b = workspace.scratch("test.a", (2, 3), like)
    assert b.data_ptr() == a.data_ptr()  # the same memory, a smaller view
    c = workspace.scratch("test.a", (10, 3), like)
    assert c.shape == (10, 3)  # grown
    other = workspace.scratch("test.b", (2, 3), like)
    assert other.data_ptr() != c.data_ptr()
    assert workspace.scratch("test.a", (2,), torch.zeros(1)).dtype == torch.float32
    # Off the CPU a fresh tensor (CUDA's caching allocator already reuses memory).
    meta = workspace.scratch("test.a", (3,), torch.empty(0, device="meta"))
    assert meta.device.type == "meta"


def test_occurrences_counts_each_index_and_leaves_the_buffer_zero() -> None:
    gen = torch.Generator().manual_seed(0)
    for size, count in [(7, 20), (1000, 50), (1000, 0), (5, 1)]:
        index = torch.randint(0, size, (count,), generator=gen)
        expected = torch.bincount(index, minlength=size)[index].to(torch.int32)
        assert torch.equal(workspace.occurrences(index, size), expected)
    # Calls of other sizes see no leftover counts, also after an error mid-call.
    assert torch.equal(workspace.occurrences(torch.tensor([3, 3, 1]), 4),
                       torch.tensor([2, 2, 1], dtype=torch.int32))
    with pytest.raises((IndexError, RuntimeError)):
        workspace.occurrences(torch.tensor([2, 2, 10**9]), 4)  # out of range
    assert torch.equal(workspace.occurrences(torch.tensor([2, 0]), 4),
                       torch.tensor([1, 1], dtype=torch.int32))
    meta = workspace.occurrences(torch.tensor([0, 0], device="meta"), 3)
    assert meta.device.type == "meta" and meta.shape == (2,)


def test_scratch_buffers_are_per_thread() -> None:
    like = torch.zeros(1)
    mine = workspace.scratch("test.thread", (8,), like).data_ptr()
    seen = []
    thread = threading.Thread(
        target=lambda: seen.append(workspace.scratch("test.thread", (8,), like).data_ptr()))
    thread.start()
    thread.join()
    assert seen and seen[0] != mine
    workspace.clear()
    assert workspace.scratch("test.thread", (8,), like).numel() == 8


class _Owner:
    """Something a lent buffer can be kept with (weakref-able)."""


def test_lent_buffers_return_to_the_pool_when_their_owner_is_freed(monkeypatch) -> None:
    import gc

    import numpy as np

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)  # small sizes, pooled all the same
    workspace.clear()
    a = workspace.take("test.lent", 100, np.float32)
    assert a.shape == (100,) and a.dtype == np.float32
    owner = _Owner()
    workspace.keep_until(owner, "test.lent", a)
    # While the owner lives its buffer is not handed out again.
    b = workspace.take("test.lent", 50, np.float32)
    assert not np.shares_memory(a, b)
    del owner
    gc.collect()
    c = workspace.take("test.lent", 80, np.float32)
    assert c is a  # back from the pool: the smallest one that fits
    # Another dtype or name never gets it; a larger request starts at the largest size
    # given back under the name (a caller that grows its buffer starts where it ended).
    assert workspace.take("test.lent", 10, np.float64).dtype == np.float64
    for size in (300, 200):
        keeper = _Owner()
        workspace.keep_until(keeper, "test.lent", np.empty(size, np.float32))
        del keeper
    gc.collect()
    assert workspace.take("test.lent", 250, np.float32).shape == (300,)
    assert workspace.take("test.lent", 1000, np.float32).shape == (1000,)
    assert workspace.take("test.lent", 10, np.float32).shape == (200,)  # the last one kept
    assert workspace.take("test.lent", 10, np.float32).shape == (300,)  # new, the largest size
    workspace.clear()
    assert workspace.take("test.lent", 10, np.float32).shape == (10,)


def test_the_pool_keeps_the_largest_buffers_per_name(monkeypatch) -> None:
    import gc

    import numpy as np

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)
    workspace.clear()
    owners = [_Owner() for _ in range(workspace.KEPT_PER_NAME + 2)]
    for size, owner in enumerate(owners, start=1):
        workspace.keep_until(owner, "test.kept", np.empty(size * 10, np.int64))
    del owners, owner
    gc.collect()
    sizes = sorted(workspace.take("test.kept", 1, np.int64).shape[0]
                   for _ in range(workspace.KEPT_PER_NAME))
    assert sizes == [10 * s for s in range(3, workspace.KEPT_PER_NAME + 3)]
    workspace.clear()


def test_an_owner_freed_on_another_thread_returns_its_buffer(monkeypatch) -> None:
    import gc

    import numpy as np

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)
    workspace.clear()
    box = [_Owner()]
    buffer = workspace.take("test.thread", 64, np.float64)
    workspace.keep_until(box[0], "test.thread", buffer)
    worker = threading.Thread(target=lambda: (box.clear(), gc.collect()))
    worker.start()
    worker.join()
    assert workspace.take("test.thread", 64, np.float64) is buffer  # one pool for all threads
    workspace.clear()


def test_small_buffers_are_plain_arrays_never_pooled() -> None:
    import gc

    import numpy as np

    workspace.clear()
    small = workspace.LENT_MIN_BYTES // 8 - 1  # float64 entries just under the threshold
    owner = _Owner()
    buffer = workspace.take("test.small", small, np.float64)
    workspace.keep_until(owner, "test.small", buffer)
    del owner
    gc.collect()
    assert workspace.take("test.small", small, np.float64) is not buffer
    large = workspace.take("test.small", small + 1, np.float64)  # at the threshold: lent
    owner = _Owner()
    workspace.keep_until(owner, "test.small", large)
    del owner
    gc.collect()
    assert workspace.take("test.small", small + 1, np.float64) is large
    workspace.clear()


def test_a_finalizer_inside_take_never_waits_for_the_pool(monkeypatch) -> None:
    # The garbage collector may free an owner (and run its finalizer) while this thread
    # holds the pool's lock inside take(): the buffer is queued, filed by the next take.
    import numpy as np

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)
    workspace.clear()
    buffer = np.empty(32, np.float32)
    with workspace._pool_lock:  # as inside take()
        done = threading.Event()
        worker = threading.Thread(
            target=lambda: (workspace._give_back(("test.gc", "<f4"), buffer), done.set()))
        worker.start()
        assert done.wait(5)  # returned at once, not blocked
        workspace._give_back(("test.gc", "<f4"), np.empty(16, np.float32))  # same thread
    worker.join()
    assert workspace.take("test.gc", 20, np.float32) is buffer  # filed by this take
    workspace.clear()
