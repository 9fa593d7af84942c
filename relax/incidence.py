"""Reading incidence, probability and similarity matrices in the forms users have them.

An ``(n, m)`` matrix (element ``i`` by target ``u``) may arrive dense (numpy or torch),
as a ``scipy.sparse`` matrix, or as index lists (``lists[i]`` = targets of element ``i``).
All become COO entries ``(element, target, value)`` with explicit zeros dropped.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
import torch

__all__ = ["read_entries", "read_weights"]


def read_entries(matrix: object, name: str, num_targets: int | None = None,
                 index_lists: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Return ``(elements, targets, values, n, m)`` for an ``(n, m)`` matrix-like input.

    With ``index_lists=False`` (probabilities, similarities) nested lists are read as a
    dense matrix instead of as lists of target indices.
    """
    if not index_lists and isinstance(matrix, Sequence) and not isinstance(matrix, str | bytes):
        try:
            matrix = np.asarray(matrix, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a numeric (n, m) matrix") from None
    if sp.issparse(matrix):
        coo = sp.coo_array(matrix, copy=True)
        if coo.ndim != 2:
            raise ValueError(f"{name}: expected a 2-D (n, m) matrix, got shape {coo.shape}")
        # COO (and unsorted CSR) may repeat an (i, u) entry, meaning the sum; the closed
        # forms need one entry per pair (a repeated factor would square (1 - p x)).
        coo.sum_duplicates()
        n, m = coo.shape
        vals = np.asarray(coo.data, dtype=np.float64)
        rows, cols = np.asarray(coo.row, np.int64), np.asarray(coo.col, np.int64)
        if num_targets is not None and num_targets != m:
            raise ValueError(f"num_targets: {num_targets} does not match {name}'s {m} columns")
    elif isinstance(matrix, torch.Tensor | np.ndarray):
        arr = matrix.detach().cpu().numpy() if isinstance(matrix, torch.Tensor) else matrix
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise TypeError(f"{name}: expected a numeric matrix, got dtype {arr.dtype}")
        if arr.ndim != 2:
            raise ValueError(f"{name}: expected a 2-D (n, m) matrix, got shape {arr.shape}")
        n, m = arr.shape
        arr = arr.astype(np.float64)
        rows, cols = np.nonzero(arr)
        vals = arr[rows, cols]
        bad = ~np.isfinite(arr)
        if bad.any():
            raise ValueError(f"{name}: must be finite, found NaN or infinity")
        if num_targets is not None and num_targets != m:
            raise ValueError(f"num_targets: {num_targets} does not match {name}'s {m} columns")
    elif isinstance(matrix, Sequence) and not isinstance(matrix, str | bytes):
        rows_l, cols_l = [], []
        for i, targets in enumerate(matrix):
            if isinstance(targets, str | bytes) or not isinstance(targets, Sequence | np.ndarray):
                raise TypeError(f"{name}: index lists expected, entry {i} is "
                                f"{type(targets).__name__}")
            idx = np.asarray(targets)
            if idx.size and not np.issubdtype(idx.dtype, np.integer):
                raise TypeError(f"{name}: entry {i} must hold integer target indices")
            if idx.size and idx.min() < 0:
                raise ValueError(f"{name}: entry {i} has a negative target index")
            idx = np.unique(idx.astype(np.int64))
            rows_l.append(np.full(idx.size, i, dtype=np.int64))
            cols_l.append(idx)
        n = len(matrix)
        rows = np.concatenate(rows_l) if rows_l else np.zeros(0, np.int64)
        cols = np.concatenate(cols_l) if cols_l else np.zeros(0, np.int64)
        inferred = int(cols.max()) + 1 if cols.size else 0
        m = inferred if num_targets is None else int(num_targets)
        if m < inferred:
            raise ValueError(f"num_targets: {m} is smaller than the largest target index + 1 "
                             f"({inferred}) in {name}")
        vals = np.ones(rows.size)
    else:
        raise TypeError(f"{name}: expected a dense array/tensor, a scipy.sparse matrix or "
                        f"index lists, got {type(matrix).__name__}")
    if n == 0:
        raise ValueError(f"{name}: the ground set is empty (n = 0); need at least one element")
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{name}: must be finite, found NaN or infinity")
    keep = vals != 0
    return rows[keep], cols[keep], vals[keep], int(n), int(m)


def read_weights(weights: object, m: int, name: str = "weights") -> np.ndarray:
    """Non-negative finite target weights of shape ``(m,)``; ``None`` means all ones."""
    if weights is None:
        return np.ones(m)
    if isinstance(weights, torch.Tensor):
        arr = weights.detach().cpu().numpy()
    else:
        try:
            arr = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a 1-D array of numbers") from None
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{name}: expected a 1-D array of numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if arr.shape != (m,):
        raise ValueError(f"{name}: expected shape ({m},), one weight per target, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, found NaN or infinity")
    if (arr < 0).any():
        raise ValueError(f"{name}: must be non-negative, found {arr.min():.6g}")
    return arr
