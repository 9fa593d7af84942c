"""One intra-op thread for small problems.

torch splits a CPU op over its intra-op threads (OpenMP) once the op is large enough, and
every split ends at a barrier. On a small problem the barriers cost more than the split
saves, and when another process keeps a core busy, a descheduled thread stalls each
barrier for a time slice (bench B7: beside one busy process the default count runs
D-CSG's torch path 2-5x slower than on an idle machine, one thread about as fast). So the
solvers run their calls with one intra-op thread while the work of one step, rows x
``f.entries``, lies between :data:`TORCH_GRAIN_SIZE` and ``tuning.threads_min_entries``,
and with the caller's setting above it, where the split pays on an idle machine (B7
measures both counts on either side).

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

__all__ = ["TORCH_GRAIN_SIZE", "single_threaded_below", "threads_for"]


# torch's at::internal::GRAIN_SIZE: an op over fewer elements never splits, so a call
# that small needs no change of setting (which costs microseconds per call).
TORCH_GRAIN_SIZE = 32768


def threads_for(entries: int, tuning: Tuning = TUNING) -> int | None:
    """The intra-op thread count a call with ``entries`` entries of work per step runs
    with: 1 from :data:`TORCH_GRAIN_SIZE` to ``tuning.threads_min_entries``, ``None``
    (the caller's) outside (below it torch runs one thread anyway)."""
    return 1 if TORCH_GRAIN_SIZE <= entries < tuning.threads_min_entries else None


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
