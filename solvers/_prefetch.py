"""Software prefetch for the compiled D-CSG kernels (:mod:`solvers.dcsg_fused`): a hint
that asks the CPU to start fetching a cache line a later iteration will read (LLVM's
``llvm.prefetch``). It changes no value.

Why: the kernels walk rows of a CSR index array in orders the hardware prefetcher cannot
guess (a softmax support, the coordinates by first support step), so each row's first
index lines arrive only when the loop reaches them, and its gathers wait on them.
Requesting the next row's lines while the current one is summed overlaps that wait: over
B3's incidence (10^6 entries), the backward's gather (of (P, dP) pairs at the time) on 7%
of the rows in random order cost 2.0 SpMV per pass without it and 1.3 with it in an ad-hoc
measurement (bench B3 measures the kernels that use it). Where the index array sits in
cache the hint only costs instructions, so the kernels ask for it from
``tuning.prefetch_min_entries`` incidences on (bench B5, cut-off "prefetch").

Reference: the LLVM Language Reference Manual, ``llvm.prefetch``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    import numba
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - numba is a dependency; its kernels need it
    numba = None

__all__ = ["prefetch", "prefetch_row"]

if numba is not None:

    @intrinsic
    def prefetch(typingctx: Any, array: Any, index: Any) -> Any:
        """Prefetch the cache line of ``array[index]`` for reading (keep it in every cache
        level). An index past the array is harmless: a prefetch never faults."""
        if not isinstance(array, types.Array) or not isinstance(index, types.Integer):
            return None

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            array_type = signature.args[0]
            view = context.make_array(array_type)(context, builder, args[0])
            pointer = cgutils.get_item_pointer(context, builder, array_type, view,
                                               [args[1]], wraparound=False)
            byte_pointer = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            hint = builder.module.declare_intrinsic(
                "llvm.prefetch", [byte_pointer],
                ir.FunctionType(ir.VoidType(), [byte_pointer, i32, i32, i32]))
            # read (0), highest locality (3), data cache (1)
            builder.call(hint, [builder.bitcast(pointer, byte_pointer), i32(0), i32(3),
                                i32(1)])
            return context.get_dummy_value()

        return types.void(array, index), codegen

    @numba.njit(cache=True, nogil=True, inline="always")
    def prefetch_row(ptr: Any, index: Any, j: Any) -> None:
        """Prefetch every cache line of ``index[ptr[j]:ptr[j + 1]]`` (a CSR row; ``ptr``
        uint64, as the layouts keep it)."""
        begin = ptr[j]
        end = ptr[j + 1]
        if begin >= end:
            return
        step = np.uint64(64 // index.itemsize)  # entries per 64-byte line
        q = begin
        while q < end:
            prefetch(index, q)
            q += step
        prefetch(index, end - np.uint64(1))  # the last line, where a row ends past a step
