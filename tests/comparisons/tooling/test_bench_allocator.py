"""The bench's steady heap (comparisons.tooling.bench.allocator): freed memory stays mapped."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from comparisons.tooling.bench.allocator import steady_heap

# Allocates 64 blocks of 1 MiB with malloc, touches them, frees them all and prints the
# resident set before and after the frees (MiB): glibc's default thresholds map each
# block on its own and unmap it on free; fixed ones keep the heap.
_PROBE = textwrap.dedent("""
    import ctypes, os, sys
    from comparisons.tooling.bench.allocator import steady_heap
    if sys.argv[1] == "steady":
        print(steady_heap(), file=sys.stderr)
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    page = os.sysconf("SC_PAGE_SIZE")
    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page / 2**20
    blocks = [libc.malloc(1 << 20) for _ in range(64)]
    for b in blocks:
        ctypes.memset(b, 1, 1 << 20)
    held = rss()
    for b in reversed(blocks):
        libc.free(b)
    print(held, rss())
""")


def _held_and_after(mode: str) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True,
                         text=True, check=True, timeout=60)
    held, after = map(float, out.stdout.split())
    return held, after


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux")
def test_freed_blocks_stay_mapped_with_the_steady_heap():
    held, after = _held_and_after("default")
    assert held - after > 48  # the control: glibc gives the blocks back
    held, after = _held_and_after("steady")
    assert held - after < 8  # kept for the next case


def test_steady_heap_says_what_it_set():
    setting = steady_heap()
    if sys.platform.startswith("linux"):
        assert setting == {"allocator": "glibc malloc", "mmap_threshold_bytes": 32 << 20,
                           "trim_threshold_bytes": 1 << 30}
    else:
        assert setting["allocator"] == "system default" and setting["why"]
