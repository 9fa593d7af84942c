"""Exhaustive checks of submodularity and monotonicity for small ground sets.

The seed (Section "Preliminaries") calls ``f`` submodular when
``f(A) + f(B) >= f(A | B) + f(A & B)`` for all ``A, B``; equivalently (diminishing
returns, checked here on neighbouring sets only, which suffices)

    f(S + i) - f(S) >= f(S + i + j) - f(S + j)     for all S and i != j not in S,

and monotone when ``f(S + i) >= f(S)`` for all ``S`` and ``i``. Both checks evaluate
``f.value`` once, on all ``2^n`` masks in one batch, then compare marginal gains with
array operations: O(2^n n) memory and O(2^n n^2) time, so ``n`` is capped at 16.

Reference: the seed's definition; Nemhauser, Wolsey, Fisher, Math. Programming 1978
(the diminishing-returns characterization).
"""

from __future__ import annotations

import numpy as np
import torch

from relax.base import SetFunction
from relax.validation import check_real

__all__ = ["MAX_CHECK_N", "is_monotone", "is_submodular"]

MAX_CHECK_N = 16


def _gain_table(f: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``(gain, member, index, n)``: ``gain[b, i] = f(b | {i}) - f(b)`` (0 when ``i in b``)."""
    if not isinstance(f, SetFunction):
        raise TypeError(f"f: expected a SetFunction, got {type(f).__name__}")
    n = f.n
    if n > MAX_CHECK_N:
        raise ValueError(f"n: the exhaustive check enumerates 2^n subsets and is limited to "
                         f"n <= {MAX_CHECK_N}, got n = {n}")
    index = np.arange(1 << n, dtype=np.int64)
    bits = np.left_shift(1, np.arange(n, dtype=np.int64))
    member = (index[:, None] & bits) != 0  # (2^n, n): bit i of b
    with torch.no_grad():
        values = f.value(torch.from_numpy(member.astype(np.float64)))
    values = values.detach().cpu().to(torch.float64).numpy()
    gain = values[index[:, None] | bits] - values[:, None]
    return gain, member, bits, n


def is_monotone(f: SetFunction, tol: float = 1e-9) -> bool:
    """Whether ``f(S + i) >= f(S) - tol`` for every subset ``S`` and element ``i``.

    Args:
        f: a set function with ``n <= 16``.
        tol: absolute slack for floating-point round-off.
    """
    tol = check_real(tol, "tol", minimum=0.0)
    gain, _, _, _ = _gain_table(f)
    return bool((gain >= -tol).all())


def is_submodular(f: SetFunction, tol: float = 1e-9) -> bool:
    """Whether ``f(S + i) - f(S) >= f(S + i + j) - f(S + j) - tol`` for all ``S``, ``i != j``.

    Args:
        f: a set function with ``n <= 16``.
        tol: absolute slack for floating-point round-off.
    """
    tol = check_real(tol, "tol", minimum=0.0)
    gain, member, bits, n = _gain_table(f)
    # gain[b | {j}, i] for every (b, j, i) at once would take 2^n n^2 floats; one j at a
    # time keeps the memory at O(2^n n).
    for j in range(n):
        without = ~member[:, j]  # subsets S with j not in S
        before = gain[without]  # f(S + i) - f(S)
        after = gain[np.flatnonzero(without) | bits[j]]  # f(S + j + i) - f(S + j)
        relevant = ~member[without]  # i not in S ...
        relevant[:, j] = False  # ... and i != j
        if bool((relevant & (before < after - tol)).any()):
            return False
    return True
