"""How many of this process's cores other processes leave free right now (Linux).

The kernel's count of runnable tasks (the fourth field of ``/proc/loadavg``, an
instantaneous count, unlike the load averages beside it) includes this process's own
running threads: the caller, and torch's OpenMP workers while they spin after a parallel
region. Those are read from ``/proc/self/task/*/stat`` (state ``R``) and taken off, so a
call that follows the caller's own multi-threaded work does not mistake it for a
neighbour. The remainder, scaled to the share of online CPUs this process may run on
(``os.sched_getaffinity``), is what another process takes from this one's cores.

A reading costs about 60 us (one stat file per thread), so :func:`free_cores` keeps it
for :data:`FRESH_SECONDS`; :func:`forget` drops it (a benchmark that starts or stops a
neighbour calls it). Where ``/proc`` cannot be read (macOS, Windows) both return ``None``
and :mod:`relax.threads` falls back to a fixed cut-off.
"""

from __future__ import annotations

import os
import time

__all__ = ["FRESH_SECONDS", "forget", "free_cores", "running_elsewhere"]

FRESH_SECONDS = 0.05
LOADAVG = "/proc/loadavg"
TASKS = "/proc/self/task"

_last: tuple[float, int | None] | None = None  # (monotonic time, free cores) of the last read


def _read(path: str, size: int) -> bytes:
    fd = os.open(path, os.O_RDONLY)
    try:
        return os.read(fd, size)
    finally:
        os.close(fd)


def _own_running(tasks: str) -> int:
    """This process's threads in state ``R`` (running or runnable)."""
    count = 0
    for tid in os.listdir(tasks):
        try:
            stat = _read(f"{tasks}/{tid}/stat", 512)
        except OSError:  # the thread ended since the listing
            continue
        # "pid (comm) S ...": comm may hold spaces and parentheses, the state follows the
        # last closing one
        close = stat.rfind(b")")
        count += stat[close + 2:close + 3] == b"R"
    return max(count, 1)  # the caller runs while it reads


def running_elsewhere(loadavg: str = LOADAVG, tasks: str = TASKS) -> int | None:
    """Runnable tasks of other processes now, on every CPU; ``None`` without ``/proc``."""
    try:
        running = int(_read(loadavg, 256).split()[3].split(b"/")[0])
        own = _own_running(tasks)
    except (OSError, IndexError, ValueError):
        return None
    return max(running - own, 0)


def _cores() -> tuple[int, int]:
    """(the CPUs this process may run on, the online CPUs)."""
    online = os.cpu_count() or 1
    try:
        mine = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        mine = online
    return mine, max(online, mine)


def free_cores(loadavg: str = LOADAVG, tasks: str = TASKS) -> int | None:
    """Cores of this process's CPU set that other processes leave free, at least 1:
    ``mine - round(others x mine / online)``, the others' runnable tasks assumed spread
    evenly over the online CPUs. Reused for :data:`FRESH_SECONDS`; ``None`` without
    ``/proc``."""
    global _last
    now = time.monotonic()
    if _last is not None and now - _last[0] < FRESH_SECONDS:
        return _last[1]
    others = running_elsewhere(loadavg, tasks)
    if others is None:
        free = None
    else:
        mine, online = _cores()
        free = max(1, mine - round(others * mine / online))
    _last = (now, free)
    return free


def forget() -> None:
    """Drop the kept reading: the next :func:`free_cores` reads ``/proc`` again."""
    global _last
    _last = None
