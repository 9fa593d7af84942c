"""A steady heap for timing: glibc's ``malloc`` thresholds fixed while the suite runs.

Why: glibc gives the top of its heap back to the system whenever more than a trim
threshold lies free there, and the ``free()`` that crosses it pays for unmapping all of
it. In bench B5, torch's ``embedding_bag`` (the torch D-CSG path, 32 rows) grows the
heap by about 200 MB of temporaries per call; the next ``free`` of anything, often a
small array inside a 0.3 ms compiled D-CSG call timed right after, then spends 12 ms in
``brk`` (measured with ``strace -k``: the shrink's stack ends in numba's ``NRT_dealloc``),
so one case is charged for another's churn, in some rounds and not others. The dynamic
thresholds (up to 32 MiB for ``mmap``) are what make it sporadic.

Fixing them (``mallopt``: requests below 32 MiB from the heap, trims only past 1 GiB
free) keeps freed memory mapped for the next case instead. It changes no result, only
when pages go back to the system, and only in this process; elsewhere than glibc it
does nothing and says so.

Reference: ``mallopt(3)``, ``M_TRIM_THRESHOLD`` and ``M_MMAP_THRESHOLD``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from typing import Any

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "steady_heap"]

# glibc's <malloc.h> parameter numbers
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest dynamic mmap threshold on 64-bit
TRIM_THRESHOLD = 1 << 30


def steady_heap() -> dict[str, Any]:
    """Fix glibc's mmap and trim thresholds for this process (see the module docstring);
    returns what was set, for the run's provenance."""
    if not sys.platform.startswith("linux"):
        return {"allocator": "system default", "why": f"not glibc ({sys.platform})"}
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return {"allocator": "system default", "why": "no mallopt in the C library"}
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success; setting either also turns the dynamic thresholds off
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
            and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)):
        return {"allocator": "system default", "why": "mallopt refused the thresholds"}
    return {"allocator": "glibc malloc", "mmap_threshold_bytes": MMAP_THRESHOLD,
            "trim_threshold_bytes": TRIM_THRESHOLD}
