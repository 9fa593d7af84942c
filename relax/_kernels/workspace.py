"""Scratch buffers reused across calls of the hot kernels, per thread.

Why: on CPU a fresh tensor of more than a few hundred KiB is mapped from the operating
system, and every 4 KiB page of it faults on first touch. In the closed-form coverage
derivatives those faults cost about as much as the arithmetic (bench B2's batches).
Temporaries that never
leave a call are therefore taken from buffers kept per thread and grown as needed.

Only CPU tensors use them: CUDA's caching allocator already reuses its blocks, and a
second cache there would only hold memory. Nothing returned to a caller may be a scratch
buffer; each name is used for one temporary at a time.

Buffers that outlive a call (a tape the backward reads later) are *lent* instead
(:func:`take`, :func:`keep_until`): the owner holds the buffer, and when the owner is
freed the buffer returns to a shared pool (at most :data:`KEPT_PER_NAME` per name and
dtype, the largest kept) for the next call to take, already mapped and large enough.
Buffers under :data:`LENT_MIN_BYTES` are plain arrays: the allocator reuses blocks that
small without page faults, and a pool round trip costs about 5 us per buffer.
:func:`clear` empties the pool too.
"""

from __future__ import annotations

import collections
import math
import threading
import weakref
from typing import Any

import numpy as np
import torch

__all__ = ["KEPT_PER_NAME", "clear", "keep_until", "occurrences", "scratch", "take"]

_local = threading.local()

KEPT_PER_NAME = 4  # lent buffers kept per (name, dtype) once their owners are freed
LENT_MIN_BYTES = 1 << 18  # smaller requests get a plain array, never pooled

# Shared, not per thread: an owner may be freed on another thread than the one that took
# its buffer (a tape dropped by autograd's worker), so the pool takes a lock. A returned
# buffer is queued first (deque.append is atomic) and filed under the lock only where the
# lock is free: the garbage collector can run an owner's finalizer inside take() on the
# thread that holds it, and waiting there would never end.
_pool_lock = threading.Lock()
_pool: dict[tuple[str, str], list[np.ndarray]] = {}
_largest: dict[tuple[str, str], int] = {}  # the largest size given back, per key
_returned: collections.deque[tuple[tuple[str, str], np.ndarray]] = collections.deque()


def scratch(name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """An uninitialized ``shape`` tensor with ``like``'s dtype and device.

    On CPU a view of the buffer ``name`` of this thread (grown when too small), so its
    contents are overwritten by the next call that asks for ``name``; elsewhere a new
    tensor.
    """
    if like.device.type != "cpu":
        return torch.empty(shape, dtype=like.dtype, device=like.device)
    buffers: dict[tuple[Any, ...], torch.Tensor] = _local.__dict__.setdefault(
        "buffers", {})
    key = (name, like.dtype)
    buffer = buffers.get(key)
    if buffer is not None and buffer.shape == shape:
        return buffer  # the common case in a loop: no view to make
    size = math.prod(shape)
    storage = buffers.get((name, like.dtype, "storage"))
    if storage is None or storage.numel() < size:
        storage = buffers[(name, like.dtype, "storage")] = torch.empty(size, dtype=like.dtype)
    view = buffers[key] = storage[:size].view(shape)
    return view


def occurrences(index: torch.Tensor, size: int) -> torch.Tensor:
    """How many times each entry of ``index`` (values in ``[0, size)``) occurs in it.

    ``(len(index),)`` int32, in work proportional to ``len(index)``: on CPU a per-thread
    buffer of ``size`` zeros is incremented at ``index``, read there and zeroed there
    again (also when an error interrupts), so no pass over all ``size`` slots is made;
    elsewhere a fresh zero tensor (a fill costs little on a GPU). A sort-based
    ``torch.unique`` is slower than a full-size count.
    """
    on_cpu = index.device.type == "cpu"
    if on_cpu:
        buffers: dict[tuple[Any, ...], torch.Tensor] = _local.__dict__.setdefault(
            "buffers", {})
        counts = buffers.get(("occurrences", "zeros"))
        if counts is None or counts.numel() < size:
            counts = buffers[("occurrences", "zeros")] = torch.zeros(size, dtype=torch.int32)
    else:
        counts = torch.zeros(size, dtype=torch.int32, device=index.device)
    try:
        counts.index_add_(0, index, torch.ones_like(index, dtype=torch.int32))
        return torch.index_select(counts, 0, index)
    finally:
        if on_cpu:
            counts.index_fill_(0, index, 0)  # the buffer is all zeros between calls


def take(name: str, size: int, dtype: Any) -> np.ndarray:
    """A 1-d numpy buffer of ``dtype`` with at least ``size`` entries (contents
    undefined): the smallest one in the pool that is large enough, else a new one as
    large as the largest given back under ``name`` (a caller that grows its buffer then
    starts at the size it last needed). Under :data:`LENT_MIN_BYTES` a plain new array
    (only where no larger one was given back under ``name``)."""
    kind = np.dtype(dtype)
    key = (name, kind.str)
    if size * kind.itemsize < LENT_MIN_BYTES and key not in _largest:
        return np.empty(size, dtype)
    with _pool_lock:
        _file_returned()
        free = _pool.get(key, [])
        fitting = [i for i, b in enumerate(free) if b.shape[0] >= size]
        if fitting:  # by position: arrays compare by value
            return free.pop(min(fitting, key=lambda i: free[i].shape[0]))
        size = max(size, _largest.get(key, 0))
    return np.empty(size, dtype)


def keep_until(owner: object, name: str, buffer: np.ndarray) -> None:
    """Return ``buffer`` (1-d, as from :func:`take` or grown from it) to the pool under
    ``name`` once ``owner`` is freed; ``owner`` must not hold it past that. Buffers under
    :data:`LENT_MIN_BYTES` are left to the allocator."""
    if buffer.nbytes >= LENT_MIN_BYTES:
        weakref.finalize(owner, _give_back, (name, buffer.dtype.str), buffer)


def _give_back(key: tuple[str, str], buffer: np.ndarray) -> None:
    """An owner's finalizer: queue ``buffer``, and file the queue if the lock is free
    (never wait for it, see ``_returned``)."""
    _returned.append((key, buffer))
    if _pool_lock.acquire(blocking=False):
        try:
            _file_returned()
        finally:
            _pool_lock.release()


def _file_returned() -> None:
    """Move the queued buffers into the pool (the lock held), the largest
    :data:`KEPT_PER_NAME` kept per key."""
    while _returned:
        key, buffer = _returned.popleft()
        free = _pool.setdefault(key, [])
        free.append(buffer)
        _largest[key] = max(_largest.get(key, 0), buffer.shape[0])
        if len(free) > KEPT_PER_NAME:  # drop the smallest
            free.pop(min(range(len(free)), key=lambda i: free[i].shape[0]))


def clear() -> None:
    """Release this thread's scratch buffers and the pool of lent buffers."""
    _local.__dict__.pop("buffers", None)
    with _pool_lock:
        _returned.clear()
        _pool.clear()
        _largest.clear()
