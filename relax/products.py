"""Leave-one-out products and their directional derivatives, division-free.

For factors ``F[g, l]`` of a group ``g`` of width ``L`` (a power of two) the
leave-one-out product is ``Q[g, l] = prod_{l' != l} F[g, l']``. It is built as a binary
tree: at each level every block multiplies in the product of its sibling block, so
``log2(L)`` in-place passes give every entry the product of all the others. No division
(an exact zero factor, ``x_i = 1`` or ``p = 1``, needs no special case) and no running
scan along the short axis (strided cumprods are several times slower on CPU).

The directional derivative of ``Q`` along a tangent ``T`` (``dF = T``) is

    D[g, l] = sum_{j != l} T[g, j] prod_{i not in {j, l}} F[g, i],

the "leave-two-out" sums a coverage function's second derivatives need. The same tree
carries (value, tangent) pairs with the product rule ``(a, a') (b, b') = (ab, a'b + ab')``.

Groups of several widths are processed together: stored one after the other, widths
increasing (:class:`GroupLayout`), the groups of width ``>= 2w`` form a suffix whose
blocks of ``2w`` entries are aligned to the groups, so each tree level is a handful of
operations over one suffix, however many widths there are. Tensors are ``(E, B)``, one
row per entry, the batch ``B`` last and contiguous (the layout of :mod:`relax.coverage`).

Reference: the sibling-product scheme is the product form of a pairwise (tree)
exclusive scan; Blelloch, "Prefix sums and their applications", 1990.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from relax.workspace import scratch

__all__ = ["GroupLayout", "leave_one_out", "leave_one_out_tangent"]


@dataclass(frozen=True)
class GroupLayout:
    """Consecutive groups of entries: ``groups[b] = (count, width)`` is ``count`` groups of
    ``width`` entries each, widths powers of two ``>= 2``, increasing.

    ``starts[k]``: the first entry of the groups of width ``>= 2^(k + 1)``; ``entries``: the
    total number of entries.
    """

    groups: tuple[tuple[int, int], ...]

    def __post_init__(self) -> None:
        previous = 1
        for count, width in self.groups:
            if width < 2 or width & (width - 1):
                raise ValueError(f"groups: widths must be powers of two >= 2, got {width}")
            if width <= previous:
                raise ValueError(f"groups: widths must increase, got {width} after "
                                 f"{previous}")
            if count < 0:
                raise ValueError(f"groups: counts must be >= 0, got {count}")
            previous = width

    @classmethod
    def of(cls, groups: Sequence[tuple[int, int]]) -> GroupLayout:
        """The layout of ``groups`` (``(count, width)`` pairs), empty groups dropped."""
        return cls(tuple((int(c), int(w)) for c, w in groups if c > 0))

    @property
    def entries(self) -> int:
        return sum(count * width for count, width in self.groups)

    @property
    def starts(self) -> list[int]:
        """``starts[k]``: where the groups of width ``>= 2^(k + 1)`` begin."""
        out, offset, level = [], 0, 1
        for count, width in self.groups:
            while (1 << level) <= width:
                out.append(offset)
                level += 1
            offset += count * width
        return out


def _check(factors: torch.Tensor, layout: GroupLayout, name: str) -> None:
    if factors.dim() != 2 or factors.shape[0] != layout.entries:
        raise ValueError(f"{name}: expected an ({layout.entries}, batch) tensor, got shape "
                         f"{tuple(factors.shape)}")


_SWAPS: dict[tuple[int, torch.device], torch.Tensor] = {}


def _swap_index(rows: int, device: torch.device) -> torch.Tensor:
    """``[1, 0, 3, 2, ...]`` of length ``rows`` (even): exchanges adjacent rows (cached)."""
    key = (rows, device)
    index = _SWAPS.get(key)
    if index is None:
        index = torch.arange(rows, device=device).view(-1, 2).flip(1).reshape(-1)
        _SWAPS[key] = index
    return index


def _swapped(t: torch.Tensor, name: str) -> torch.Tensor:
    """``t`` with adjacent rows exchanged, into the scratch buffer ``name``."""
    out = scratch(name, tuple(t.shape), t)
    return torch.index_select(t, 0, _swap_index(t.shape[0], t.device), out=out)


def _block_products(t: torch.Tensor, name: str) -> torch.Tensor:
    """Products of adjacent row pairs: ``(2 R, B) -> (R, B)``, into ``name``."""
    pairs = t.view(t.shape[0] // 2, 2, t.shape[1])
    return torch.mul(pairs[:, 0], pairs[:, 1], out=scratch(name, tuple(pairs[:, 0].shape), t))


def leave_one_out(factors: torch.Tensor, layout: GroupLayout,
                  out: torch.Tensor | None = None) -> torch.Tensor:
    """``Q[g, l] = prod_{l' != l} F[g, l']`` within every group, without division.

    ``factors``: ``(layout.entries, B)``. Not recorded by autograd (in-place passes): the
    closed-form derivatives of coverage functions use it. ``out``: an optional
    preallocated result (not aliasing ``factors``).
    """
    _check(factors, layout, "factors")
    if out is None:
        out = torch.empty_like(factors)
    starts = layout.starts
    batch = factors.shape[1]
    if not starts or batch == 0:  # nothing to compute (views of 0 columns are ambiguous)
        return out
    torch.index_select(factors, 0, _swap_index(factors.shape[0], factors.device), out=out)
    # products[r]: the product of block r (of 2^level entries) of the suffix starts[level]
    products = factors
    for level in range(1, len(starts)):
        block = 1 << level
        products = _block_products(products[(starts[level] - starts[level - 1]) >> (level - 1):],
                                   f"loo.p{level}")
        sibling = _swapped(products, f"loo.s{level}")
        out[starts[level]:].view(-1, block, batch).mul_(sibling.unsqueeze(1))
    return out


def leave_one_out_tangent(factors: torch.Tensor, tangent: torch.Tensor,
                          layout: GroupLayout, out: torch.Tensor | None = None
                          ) -> torch.Tensor:
    """``D[g, l] = sum_{j != l} T[g, j] prod_{i not in {j, l}} F[g, i]`` within groups.

    The derivative of :func:`leave_one_out` along ``tangent``, without division. Not
    recorded by autograd. ``out``: an optional preallocated result.
    """
    _check(factors, layout, "factors")
    _check(tangent, layout, "tangent")
    if out is None:
        out = torch.empty_like(factors)
    starts = layout.starts
    batch = factors.shape[1]
    if not starts or batch == 0:
        return out
    swap = _swap_index(factors.shape[0], factors.device)
    torch.index_select(tangent, 0, swap, out=out)  # level 1: D = the sibling's tangent
    if len(starts) == 1:
        return out
    first = starts[1]
    # The leave-one-out products so far, for the groups of width >= 4.
    values = scratch("tangent.values", tuple(factors[first:].shape), factors)
    torch.index_select(factors[first:], 0, swap[: factors.shape[0] - first], out=values)
    prod_v, prod_t = factors, tangent  # block (value, tangent) products of the suffix
    for level in range(1, len(starts)):
        block = 1 << level
        skip = (starts[level] - starts[level - 1]) >> (level - 1)
        a = prod_v[skip:].view(-1, 2, batch)
        b = prod_t[skip:].view(-1, 2, batch)
        # (a0, a0') (a1, a1') = (a0 a1, a0' a1 + a0 a1')
        next_t = torch.mul(b[:, 0], a[:, 1], out=scratch(f"tangent.t{level}",
                                                          tuple(a[:, 0].shape), a))
        next_t.addcmul_(a[:, 0], b[:, 1])
        prod_v = _block_products(prod_v[skip:], f"tangent.v{level}")
        prod_t = next_t
        sib_v = _swapped(prod_v, f"tangent.sv{level}").unsqueeze(1)
        sib_t = _swapped(prod_t, f"tangent.st{level}").unsqueeze(1)
        d = out[starts[level]:].view(-1, block, batch)
        v = values[starts[level] - first:].view(-1, block, batch)
        # (Q, D) (P, P') = (Q P, D P + Q P') for the sibling block's product P.
        d.mul_(sib_v).addcmul_(v, sib_t)
        if level + 1 < len(starts):
            v.mul_(sib_v)
    return out
