"""Sparse (element, target) incidences grouped by target, for O(nnz) closed forms.

Coverage-like functions need, for each target ``u``, a product or running product over
the elements that touch it. Targets touch different numbers of elements, so the entries
are grouped by target and padded into buckets whose row length is the next power of two
of the target's degree (at most 2x padding, a handful of buckets). Each bucket is a
dense ``(m_b, L_b)`` index table: gathering ``x`` through it costs O(nnz) memory per
batch row, never a dense ``(batch, n, m)`` tensor. Padding points at an extra slot
``n`` whose coefficient is 0, so it multiplies by 1 and scatters into a discarded slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Bucket", "Segments", "exclusive_cumprod", "exclusive_cumsum"]


@dataclass(frozen=True)
class Bucket:
    """Targets of similar degree: ``elements[r, l]`` is the l-th element touching target
    ``targets[r]`` (``n`` for padding) with coefficient ``coeffs[r, l]`` (0 for padding)."""

    targets: torch.Tensor  # (m_b,) long
    elements: torch.Tensor  # (m_b, L) long
    coeffs: torch.Tensor  # (m_b, L) float64
    valid: torch.Tensor  # (m_b, L) bool


class Segments:
    """Incidence entries ``(element, target, coeff)`` grouped by target.

    Args:
        elements, targets, coeffs: 1-D arrays of equal length, one entry per incidence.
        n: number of elements; m: number of targets.
        order: optional per-entry sort key; within each target, entries are ordered by
            decreasing key (facility location needs each column sorted by similarity).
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
        degree = np.bincount(targets, minlength=self.m)
        start = np.concatenate([[0], np.cumsum(degree)[:-1]])
        rank = np.arange(len(targets)) - start[targets]  # position inside its target
        self.max_degree = int(degree.max()) if self.m else 0
        bucket_of = np.zeros(self.m, dtype=np.int64)
        has = degree > 0
        bucket_of[has] = np.ceil(np.log2(degree[has])).astype(np.int64)
        self.buckets: list[Bucket] = []
        for b in np.unique(bucket_of[has]):
            length = 1 << int(b)
            tgt = np.flatnonzero(has & (bucket_of == b))
            row_of = np.full(self.m, -1, dtype=np.int64)
            row_of[tgt] = np.arange(len(tgt))
            sel = row_of[targets] >= 0
            rows, cols = row_of[targets[sel]], rank[sel]
            el = np.full((len(tgt), length), self.n, dtype=np.int64)
            co = np.zeros((len(tgt), length))
            el[rows, cols] = elements[sel]
            co[rows, cols] = coeffs[sel]
            self.buckets.append(Bucket(
                targets=torch.from_numpy(tgt), elements=torch.from_numpy(el),
                coeffs=torch.from_numpy(co), valid=torch.from_numpy(el < self.n)))

    def padded_size(self) -> int:
        """Number of padded entries (memory per batch row is this times the itemsize)."""
        return sum(b.elements.numel() for b in self.buckets)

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
