"""Intra-op threads for a solver call: as many as other processes leave free.

torch splits a CPU op over its intra-op threads (OpenMP) once the op is large enough, and
every split ends at a barrier. When another process keeps a core busy, a thread that
loses its core stalls each barrier for a time slice (bench B7: beside one busy process,
one thread per core runs D-CSG's torch path several times slower than on an idle
machine), while on an idle machine the split pays at every size B7 measures. So a call
whose step touches at least ``max(TORCH_GRAIN_SIZE, tuning.threads_min_entries)`` entries
(rows x ``f.entries``) runs with the caller's count, or with the cores other processes
leave free right now when those are fewer (:func:`relax.cpu_load.free_cores`: the
kernel's runnable count less this process's own running threads). Smaller calls split
nothing and are left alone. Where the load cannot be read (no ``/proc``) a call runs with
one thread below ``tuning.threads_unprobed_entries`` and with the caller's count from it
on.

What the plan cannot remove: after the caller's own parallel work, libgomp's workers
spin for milliseconds before they sleep, and a call cut to the free core right after it
shares the core with them meanwhile (``OMP_WAIT_POLICY=PASSIVE`` avoids the spin). B7,
which starts each case from the same one-thread history, times the planned count beside
a busy process within its 10% target of one thread, on the first call and the next.

The thread count is process-wide state (``torch.set_num_threads``): it is restored after
the call, and two calls from different Python threads may see each other's setting for
the length of a call. The compiled (numba) kernels are serial and unaffected. Set
``torch.set_num_threads`` to 1 yourself to keep every op single-threaded.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from relax import cpu_load
from relax.tuning import TUNING, Tuning

__all__ = ["TORCH_GRAIN_SIZE", "planned_threads", "threads_for"]


# torch's at::internal::GRAIN_SIZE: an op over fewer elements never splits, so a call
# that small needs no plan (reading the load and changing the setting cost microseconds).
TORCH_GRAIN_SIZE = 32768


def threads_for(entries: int, tuning: Tuning = TUNING, caller: int | None = None
                ) -> int | None:
    """The intra-op thread count a call with ``entries`` entries of work per step runs
    with, ``None`` for the caller's (``caller``, default ``torch.get_num_threads()``):
    the free cores where fewer than the caller's count, from the planning cut-off on."""
    if entries < max(TORCH_GRAIN_SIZE, tuning.threads_min_entries):
        return None
    free = cpu_load.free_cores()
    if free is None:  # no reading of the load: the fixed cut-off
        return 1 if entries < tuning.threads_unprobed_entries else None
    count = torch.get_num_threads() if caller is None else caller
    return free if free < count else None


@contextlib.contextmanager
def planned_threads(entries: int, device: torch.device | str = "cpu",
                    tuning: Tuning = TUNING) -> Iterator[None]:
    """Run the block with :func:`threads_for`'s count (CPU only; the caller's count is
    restored after it)."""
    if entries < TORCH_GRAIN_SIZE:  # the common small call: nothing to read or set
        yield
        return
    before = torch.get_num_threads()
    count = (None if torch.device(device).type != "cpu" or before == 1
             else threads_for(entries, tuning, before))
    if count is None:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)
