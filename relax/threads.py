"""One intra-op thread for small problems.

torch splits a CPU op over its intra-op threads (OpenMP) once the op is large enough, and
every split ends at a barrier. On a small problem the barriers cost more than the split
saves, and when another process keeps a core busy, a descheduled thread stalls each
barrier for a time slice: bench case B7 measures D-CSG's torch path 30x slower with the
default thread count beside one busy process than with one thread. So the solvers run
their calls with one intra-op thread while the work of one step, rows x
``f.entries``, is under ``tuning.threads_min_entries``, and with the caller's setting
above it, where the split pays (B7 measures both sides on an idle machine).

The thread count is process-wide state (``torch.set_num_threads``): it is restored after
the call, and two calls from different Python threads may see each other's setting for
the length of a call. The compiled (numba) kernels are serial and unaffected. Set
``torch.set_num_threads`` to 1 yourself to keep every op single-threaded.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from relax.tuning import TUNING, Tuning

__all__ = ["single_threaded_below", "threads_for"]


def threads_for(entries: int, tuning: Tuning = TUNING) -> int | None:
    """The intra-op thread count a call with ``entries`` entries of work per step runs
    with: 1 below ``tuning.threads_min_entries``, ``None`` (the caller's) from it on."""
    return 1 if entries < tuning.threads_min_entries else None


@contextlib.contextmanager
def single_threaded_below(entries: int, device: torch.device | str = "cpu",
                          tuning: Tuning = TUNING) -> Iterator[None]:
    """Run the block with one intra-op thread where :func:`threads_for` says so (CPU
    only; the caller's count is restored after it)."""
    before = torch.get_num_threads()
    if (torch.device(device).type != "cpu" or before == 1
            or threads_for(entries, tuning) is None):
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
