"""Sparse (element, target) incidences grouped by target, for O(nnz) closed forms.

Coverage-like functions need, for each target ``u``, a product or running product over
the elements that touch it. Targets touch different numbers of elements, so the entries
are grouped by target and padded into buckets whose row length is the next power of two
of the target's degree (at most 2x padding, a handful of buckets; neighbouring buckets
are merged when that adds little padding, since every bucket costs a few kernel
launches). Each bucket is a dense ``(m_b, L_b)`` index table: gathering ``x`` through it
costs O(nnz) memory per batch row, never a dense ``(batch, n, m)`` tensor. Padding points
at an extra slot ``n`` whose coefficient is 0, so it multiplies by 1 and scatters into a
discarded slot.

Besides the buckets, the entries are kept as two compressed (CSR-like) tables, one by
target and one by element, for the local formulas (the gains of a few elements, the
incremental greedy updates), and a :class:`SparseOperator` multiplies by the constant
``(n, m)`` incidence without forming it densely.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from relax import tuning

__all__ = [
    "Bucket",
    "Compressed",
    "Segments",
    "SparseOperator",
    "exclusive_cumprod",
    "exclusive_cumsum",
    "expand_ranges",
    "gather_rows",
    "segment_reduce",
]

_EMPTY = object()


@dataclass(frozen=True)
class Bucket:
    """Targets of similar degree: ``elements[r, l]`` is the l-th element touching target
    ``targets[r]`` (``n`` for padding) with coefficient ``coeffs[r, l]`` (0 for padding)."""

    targets: torch.Tensor  # (m_b,) long
    elements: torch.Tensor  # (m_b, L) long
    coeffs: torch.Tensor  # (m_b, L) float64
    valid: torch.Tensor  # (m_b, L) bool


@dataclass(frozen=True)
class Compressed:
    """Entries grouped by a key (target or element): the entries of key ``r`` are
    ``index[start[r]:start[r] + count[r]]`` with coefficients ``coeffs[...]``."""

    start: torch.Tensor  # (keys,) long
    count: torch.Tensor  # (keys,) long
    index: torch.Tensor  # (nnz,) long: the other side of each entry
    coeffs: torch.Tensor  # (nnz,) float64


def _compress(keys: np.ndarray, other: np.ndarray, coeffs: np.ndarray, size: int
              ) -> Compressed:
    # ``keys`` must already be sorted (stable order inside each key is kept).
    count = np.bincount(keys, minlength=size).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    return Compressed(start=torch.from_numpy(start), count=torch.from_numpy(count),
                      index=torch.from_numpy(np.ascontiguousarray(other, dtype=np.int64)),
                      coeffs=torch.from_numpy(np.ascontiguousarray(coeffs, dtype=np.float64)))


class SparseOperator:
    """A constant sparse ``(rows, cols)`` matrix ``M`` applied to dense blocks.

    ``M.matmul(x)`` maps ``(cols, B) -> (rows, B)`` and is differentiable in ``x`` to any
    order (its adjoint is ``M^T``, the operator ``transposed``). CSR kernels are used where
    torch has them (float32/float64 on CPU and CUDA), an ``index_add`` over the entries
    elsewhere (half precision, other devices). On CPU, blocks of at least ``bag_columns``
    (:mod:`relax.tuning`) columns go through ``embedding_bag`` (a sum of rows of ``x`` per
    row of ``M``, reading the CSR arrays as they are): torch's CSR-times-dense kernel
    zero-fills and copies its output there. Casts are cached per device and dtype.
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, values: np.ndarray,
                 shape: tuple[int, int], _transpose: SparseOperator | None = None) -> None:
        self.shape = (int(shape[0]), int(shape[1]))
        order = np.lexsort((cols, rows))
        self._rows = torch.from_numpy(np.ascontiguousarray(rows[order], dtype=np.int64))
        self._cols = torch.from_numpy(np.ascontiguousarray(cols[order], dtype=np.int64))
        self._values = torch.from_numpy(np.ascontiguousarray(values[order], dtype=np.float64))
        self._cache: dict[tuple[Any, ...], Any] = {}
        self._T = _transpose

    @property
    def transposed(self) -> SparseOperator:
        """The transpose, built on first use and shared."""
        if self._T is None:
            self._T = SparseOperator(self._cols.numpy(), self._rows.numpy(),
                                     self._values.numpy(), (self.shape[1], self.shape[0]),
                                     _transpose=self)
        return self._T

    def _csr_ok(self, x: torch.Tensor) -> bool:
        return x.dtype in (torch.float32, torch.float64) and x.device.type in ("cpu", "cuda")

    def _csr(self, x: torch.Tensor) -> torch.Tensor:
        key = ("csr", x.device, x.dtype)
        csr = self._cache.get(key)
        if csr is None:
            counts = torch.bincount(self._rows, minlength=self.shape[0])
            crow = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
            cols = self._cols
            if self._values.numel() < 2**31 - 1:
                # int32 indices: MKL's kernels take them as they are; int64 ones are
                # converted on every product (a copy of the whole index arrays).
                crow, cols = crow.to(torch.int32), cols.to(torch.int32)
            with warnings.catch_warnings():  # "sparse CSR support is in beta"
                warnings.simplefilter("ignore", UserWarning)
                csr = torch.sparse_csr_tensor(crow, cols, self._values, self.shape,
                                              dtype=x.dtype, check_invariants=False
                                              ).to(x.device)
            self._cache[key] = csr
        return csr

    def _coo(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        key = ("coo", x.device, x.dtype)
        coo = self._cache.get(key)
        if coo is None:
            coo = (self._rows.to(x.device), self._cols.to(x.device),
                   self._values.to(device=x.device, dtype=x.dtype))
            self._cache[key] = coo
        return coo

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``M @ x`` without a graph: ``(cols, B) -> (rows, B)``."""
        kernel = self._cache.get((x.device, x.dtype))
        if kernel is None:
            kernel = self._cache[(x.device, x.dtype)] = self._kernel(x)
        if kernel is _EMPTY or x.shape[1] == 0:
            return x.new_zeros((self.shape[0], x.shape[1]))
        x = x.contiguous()
        if isinstance(kernel, tuple):  # index_add over the entries
            rows, cols, values = kernel
            out = x.new_zeros((self.shape[0], x.shape[1]))
            return out.index_add_(0, rows, gather_rows(x, cols) * values.unsqueeze(-1))
        if kernel.layout == torch.sparse_csr:
            if x.shape[1] == 1:  # sparse matrix-vector: no dense copies
                return (kernel @ x[:, 0]).unsqueeze(1)
            if x.shape[1] >= tuning.TUNING.bag_columns and x.device.type == "cpu":
                return self._bag_product(kernel, x)
        return kernel @ x

    def _bag_product(self, csr: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``M @ x`` as ``embedding_bag``: row ``r`` of the result sums the rows of ``x``
        at ``M``'s column indices in row ``r``, weighted by its values (unweighted when
        they are all 1)."""
        key = ("bag weights", x.device, x.dtype)
        if key not in self._cache:
            values = csr.values()
            self._cache[key] = None if bool((values == 1).all()) else values
        return torch.nn.functional.embedding_bag(
            csr.col_indices(), x, csr.crow_indices(), mode="sum",
            per_sample_weights=self._cache[key], include_last_offset=True)

    def _kernel(self, x: torch.Tensor) -> Any:
        if self._values.numel() == 0:
            return _EMPTY
        if self._csr_ok(x):
            return self._csr(x)
        return self._coo(x)

    def matmul(self, x: torch.Tensor) -> torch.Tensor:
        """``M @ x``, differentiable in ``x``: ``(cols, B) -> (rows, B)``."""
        if not (x.requires_grad and torch.is_grad_enabled()):
            return self.apply(x)  # no graph to record: skip the autograd.Function
        return _SparseMatmul.apply(self, x)


class _SparseMatmul(torch.autograd.Function):
    """``M @ x`` for a constant sparse ``M``; the backward is ``M^T @ grad`` (same op)."""

    # forward takes ctx: a setup_context forward costs an inspect.signature per call.
    @staticmethod
    def forward(ctx: Any, op: SparseOperator, x: torch.Tensor) -> torch.Tensor:
        ctx.op = op
        return op.apply(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[None, torch.Tensor]:
        return None, _SparseMatmul.apply(ctx.op.transposed, grad)


class Segments:
    """Incidence entries ``(element, target, coeff)`` grouped by target.

    Args:
        elements, targets, coeffs: 1-D arrays of equal length, one entry per incidence.
        n: number of elements; m: number of targets.
        order: optional per-entry sort key; within each target, entries are ordered by
            decreasing key (facility location needs each column sorted by similarity).

    Attributes:
        buckets: the padded per-target tables (see the module docstring).
        fine_buckets: the same without merging neighbouring classes (see
            :meth:`buckets_for`).
        covered: ``(m',)`` the targets of non-zero degree, increasing.
    """

    def __init__(self, elements: np.ndarray, targets: np.ndarray, coeffs: np.ndarray,
                 n: int, m: int, order: np.ndarray | None = None) -> None:
        self.n, self.m = int(n), int(m)
        self.nnz = len(elements)
        elements = np.asarray(elements, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int64)
        coeffs = np.asarray(coeffs, dtype=np.float64)
        key = np.zeros(len(elements)) if order is None else -np.asarray(order, dtype=np.float64)
        # Sort by target, then by decreasing order key, then by element (deterministic).
        perm = np.lexsort((elements, key, targets))
        elements, targets, coeffs = elements[perm], targets[perm], coeffs[perm]
        self._sorted = (elements, targets, coeffs)
        degree = np.bincount(targets, minlength=self.m)
        start = np.concatenate([[0], np.cumsum(degree)[:-1]])
        rank = np.arange(len(targets)) - start[targets]  # position inside its target
        self.max_degree = int(degree.max()) if self.m else 0
        bucket_of = np.zeros(self.m, dtype=np.int64)
        has = degree > 0
        bucket_of[has] = np.ceil(np.log2(degree[has])).astype(np.int64)
        def build(groups: list[tuple[int, list[int]]]) -> list[Bucket]:
            out = []
            for b, members in groups:
                length = 1 << int(b)
                tgt = np.flatnonzero(has & np.isin(bucket_of, members))
                row_of = np.full(self.m, -1, dtype=np.int64)
                row_of[tgt] = np.arange(len(tgt))
                sel = row_of[targets] >= 0
                rows, cols = row_of[targets[sel]], rank[sel]
                el = np.full((len(tgt), length), self.n, dtype=np.int64)
                co = np.zeros((len(tgt), length))
                el[rows, cols] = elements[sel]
                co[rows, cols] = coeffs[sel]
                out.append(Bucket(
                    targets=torch.from_numpy(tgt), elements=torch.from_numpy(el),
                    coeffs=torch.from_numpy(co), valid=torch.from_numpy(el < self.n)))
            return out

        merged = self._merged_groups(bucket_of, has)
        plain = [(int(b), [int(b)]) for b in np.unique(bucket_of[has])]
        self.buckets: list[Bucket] = build(merged)
        # Without the merges: for batches, where every padded entry is paid once per row.
        self.fine_buckets: list[Bucket] = self.buckets if merged == plain else build(plain)
        self._merge_extra = sum(b.elements.numel() for b in self.buckets) - sum(
            b.elements.numel() for b in self.fine_buckets)
        # The targets some element touches, increasing: per-target results are kept for
        # these m' targets only (the others have no factor and contribute nothing).
        self.covered = torch.from_numpy(np.flatnonzero(has))
        self._lazy: dict[str, Any] = {}

    def buckets_for(self, rows: int) -> tuple[str, list[Bucket]]:
        """The bucket tables to evaluate ``rows`` batch rows with, and a cache tag.

        Merged buckets save kernel launches, which is what a single row pays for; their
        extra padding is paid once per row, so larger batches use the unmerged tables.
        """
        padding = tuning.TUNING.bucket_merge_padding
        if self.fine_buckets is self.buckets or rows * self._merge_extra <= padding:
            return "m", self.buckets
        return "f", self.fine_buckets

    @staticmethod
    def _merged_groups(bucket_of: np.ndarray, has: np.ndarray) -> list[tuple[int, list[int]]]:
        """Power-of-two classes, each narrow class folded into the next wider one while the
        extra padding stays below ``bucket_merge_padding`` (:mod:`relax.tuning`) entries."""
        classes = np.unique(bucket_of[has])
        sizes = {int(b): int(np.count_nonzero(has & (bucket_of == b))) for b in classes}
        groups: list[tuple[int, list[int]]] = []
        pending: list[int] = []
        rows = 0
        for i, b in enumerate(int(c) for c in classes):
            pending.append(b)
            rows += sizes[b]
            if i + 1 < len(classes):
                wider = int(classes[i + 1])
                current = sum(sizes[c] << b for c in pending)  # padded at width 2^b
                if rows * (1 << wider) - current <= tuning.TUNING.bucket_merge_padding:
                    continue  # fold into the wider class
            groups.append((b, pending))
            pending, rows = [], 0
        return groups

    def padded_size(self) -> int:
        """Number of padded entries (memory per batch row is this times the itemsize)."""
        return sum(b.elements.numel() for b in self.buckets)

    # ------------------------------------------------------------ compressed tables
    def by_target(self) -> Compressed:
        """Entries grouped by target (in the bucket tables' within-target order)."""
        if "by_target" not in self._lazy:
            e, t, c = self._sorted
            self._lazy["by_target"] = _compress(t, e, c, self.m)
        return self._lazy["by_target"]

    def by_element(self) -> Compressed:
        """Entries grouped by element, targets increasing."""
        if "by_element" not in self._lazy:
            e, t, c = self._sorted
            perm = np.lexsort((t, e))
            self._lazy["by_element"] = _compress(e[perm], t[perm], c[perm], self.n)
        return self._lazy["by_element"]

    def positions(self, targets: torch.Tensor) -> torch.Tensor:
        """Where ``targets`` (all covered) sit in ``covered``."""
        return torch.searchsorted(self.covered, targets)

    def incidence(self, coeffs: bool = True, weights: np.ndarray | None = None
                  ) -> SparseOperator:
        """``(n, m')`` element-by-covered-target matrix (columns as in ``covered``): the
        coefficients, or ones when ``coeffs`` is False, times ``weights[u]`` (indexed by
        target, ``(m,)``) when given: ``A diag(a)``, one product instead of two."""
        scaled = weights is not None and not np.all(weights == 1)
        key = f"incidence{int(coeffs)}{'w' if scaled else ''}"
        if key not in self._lazy:
            e, t, c = self._sorted
            values = c if coeffs else np.ones_like(c)
            if scaled:
                values = values * weights[t]
            column = np.searchsorted(self.covered.numpy(), t)
            self._lazy[key] = SparseOperator(e, column, values, (self.n, len(self.covered)))
        return self._lazy[key]

    # --------------------------------------------------------------- dense helpers
    @staticmethod
    def gather(x: torch.Tensor, elements: torch.Tensor) -> torch.Tensor:
        """``x[..., elements]`` with the padding slot ``n`` reading 0: ``(..., m_b, L)``."""
        pad = torch.zeros(x.shape[:-1] + (1,), dtype=x.dtype, device=x.device)
        return torch.cat([x, pad], dim=-1)[..., elements]

    def scatter(self, parts: list[torch.Tensor], element_tables: list[torch.Tensor],
                like: torch.Tensor) -> torch.Tensor:
        """Sum per-entry contributions ``(..., m_b, L)`` into their elements: ``(..., n)``."""
        out = torch.zeros(like.shape[:-1] + (self.n + 1,), dtype=like.dtype, device=like.device)
        for part, table in zip(parts, element_tables, strict=True):
            # An explicit size, not -1: an empty batch has no -1 to infer.
            flat = part.reshape(part.shape[:-2] + (part.shape[-2] * part.shape[-1],))
            out = out.index_add(-1, table.reshape(-1), flat)
        return out[..., : self.n]


def gather_rows(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``t[index]`` for a ``(rows, B)`` block: ``(len(index), B)``.

    With one column the gather runs on the flat vector, several times faster on CPU than
    ``index_select`` of one-element rows.
    """
    if t.shape[1] == 1:
        return t[:, 0].index_select(0, index).unsqueeze(1)
    return t.index_select(0, index)


def expand_ranges(start: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Concatenate the ranges ``start[r] .. start[r] + count[r] - 1``.

    Returns ``(positions, owner)``: every position of every range, and the range ``r`` it
    came from, both ``(count.sum(),)``. The vectorized form of a loop over CSR rows.
    """
    total = int(count.sum())
    owner = torch.repeat_interleave(torch.arange(count.shape[0], device=count.device), count,
                                    output_size=total)
    first = torch.cumsum(count, 0) - count  # where each range starts in the output
    # index_select, not t[index]: the advanced-indexing path costs several times more
    # per call on the small tensors of local updates.
    positions = torch.arange(total, device=count.device).add_(
        torch.index_select(start - first, 0, owner))
    return positions, owner


def exclusive_cumprod(t: torch.Tensor, reverse: bool = False) -> torch.Tensor:
    """Products of the entries strictly before (or after) each one along the last dim.

    Division-free, so exact zeros (``x_i = 1`` or ``p = 1``) stay finite and keep their
    gradients.
    """
    ones = torch.ones(t.shape[:-1] + (1,), dtype=t.dtype, device=t.device)
    if reverse:
        flipped = t.flip(-1)
        return torch.cat([ones, flipped[..., :-1]], -1).cumprod(-1).flip(-1)
    return torch.cat([ones, t[..., :-1]], -1).cumprod(-1)


def exclusive_cumsum(t: torch.Tensor, reverse: bool = False) -> torch.Tensor:
    """Sums of the entries strictly before (or after) each one along the last dim."""
    zeros = torch.zeros(t.shape[:-1] + (1,), dtype=t.dtype, device=t.device)
    if reverse:
        flipped = t.flip(-1)
        return torch.cat([zeros, flipped[..., :-1]], -1).cumsum(-1).flip(-1)
    return torch.cat([zeros, t[..., :-1]], -1).cumsum(-1)


def segment_reduce(data: torch.Tensor, reduce: str, lengths: torch.Tensor) -> torch.Tensor:
    """``torch.segment_reduce`` over consecutive groups, also when there is no data at all."""
    if data.numel() == 0:
        fill = 1.0 if reduce == "prod" else 0.0
        # Keep the graph: an empty reduction of ``data`` plus the identity.
        return data.sum() * 0 + torch.full(lengths.shape, fill, dtype=data.dtype,
                                           device=data.device)
    return torch.segment_reduce(data, reduce, lengths=lengths)
