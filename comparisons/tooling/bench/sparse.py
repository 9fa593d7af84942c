"""What B3 measures around D-CSG's sparse products, through public APIs only.

The incidence comes from ``f.matrix()`` (scipy CSR, ``(n, m)``) and ``f.weights``, as
torch sparse CSR tensors (float32, int32 indices) over the covered targets (the columns
with a non-zero), so "sparse products of dcsg alone" times torch's own sparse kernels; the
per-step statistics read :meth:`solvers.DifferentiableCSG.trajectory`.
"""

from __future__ import annotations

import itertools
import statistics
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from comparisons.tooling.bench.harness import DTYPE, Phases, Setting, clock, interleaved, timed


def _torch_csr(matrix: sp.csr_array) -> torch.Tensor:
    """A scipy CSR matrix as a float32 torch CSR tensor with int32 indices (what MKL's
    kernels take as they are)."""
    matrix = matrix.sorted_indices()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(matrix.indptr.astype(np.int32)),
            torch.from_numpy(matrix.indices.astype(np.int32)),
            torch.from_numpy(matrix.data.astype(np.float32)), matrix.shape, dtype=DTYPE)


@dataclass(frozen=True)
class Incidence:
    """A coverage function's incidence ``A`` (0/1, elements by covered targets) and
    ``A diag(a)``, each with its transpose, as torch CSR; the covered targets' ids; and
    the by-target (CSC) arrays of ``f.matrix()`` over all ``m`` targets."""

    plain: torch.Tensor
    plain_t: torch.Tensor
    weighted: torch.Tensor
    weighted_t: torch.Tensor
    covered: torch.Tensor
    by_target_start: torch.Tensor
    by_target_count: torch.Tensor
    by_target_element: torch.Tensor

    @classmethod
    def of(cls, f: Any) -> Incidence:
        matrix = sp.csr_array(f.matrix())
        matrix.data = np.ones_like(matrix.data)
        csc = matrix.tocsc()
        counts = np.diff(csc.indptr)
        covered = np.flatnonzero(counts)
        plain = sp.csr_array(matrix[:, covered])
        weights = f.weights.numpy()[covered]
        weighted = sp.csr_array(plain.multiply(weights[None, :]))
        return cls(plain=_torch_csr(plain), plain_t=_torch_csr(sp.csr_array(plain.T)),
                   weighted=_torch_csr(weighted),
                   weighted_t=_torch_csr(sp.csr_array(weighted.T)),
                   covered=torch.from_numpy(covered.astype(np.int64)),
                   by_target_start=torch.from_numpy(csc.indptr[:-1].astype(np.int64)),
                   by_target_count=torch.from_numpy(counts.astype(np.int64)),
                   by_target_element=torch.from_numpy(csc.indices.astype(np.int64)))

    def target_share(self, elements: torch.Tensor) -> float:
        """The share of the covered targets that the ``elements`` mask covers."""
        hits = self.plain_t @ elements.to(DTYPE)
        return float((hits > 0).to(DTYPE).mean())


def sparse_products_alone(setting: Setting) -> Callable[[], Phases]:
    """The ``4 k`` sparse products of D-CSG's batch-1 closed form, and nothing else: per
    step ``A^T r`` and ``A diag(a) P`` forward, ``diag(a) A^T v`` and ``A y`` backward:
    the floor of that form with torch's sparse kernels."""
    f, k = setting.f, setting.problem.budget
    a = Incidence.of(f)
    column = torch.from_numpy(np.random.default_rng(9).random(f.n)).to(DTYPE)

    def run() -> Phases:
        start = clock()
        for _ in range(k):
            a.weighted @ (a.plain_t @ column)
        mid = clock()
        for _ in range(k):
            a.plain @ (a.weighted_t @ column)
        return {"forward": mid - start, "backward": clock() - mid}
    return run


def _step_masks(problem: Any, w: torch.Tensor
                ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per step of the timed solver's eval-mode call (``trajectory``, seed 0), the
    coordinates whose factor ``1 - s_i`` moves and those with a non-zero probability."""
    from solvers import make

    path = make("dcsg", problem, seed=0).eval().trajectory(w)
    rests = [torch.rsub(s.reshape(-1), 1) for s in path.iterates]  # 1 - s_0, ..., 1 - s_k
    moved = [before != after for before, after in itertools.pairwise(rests)]
    support = [p.reshape(-1)[:-1] > 0 for p in path.probabilities]
    return moved, support


def dcsg_step_changes(problem: Any, w: torch.Tensor) -> dict[str, float]:
    """How much of the instance each D-CSG step touches, averaged over its ``k`` steps:
    the coordinates whose factor ``1 - s_i`` moves (the forward's change) and those with
    a non-zero softmax probability (the support of the backward's cotangent), each with
    the share of targets they cover. An update restricted to them (CSG's incremental
    trick) could skip only the other targets."""
    moved, support = _step_masks(problem, w)
    a = Incidence.of(problem.f)
    changed = statistics.fmean(a.target_share(m) for m in moved)
    restricted, full = restricted_update_seconds(a, f_n=problem.n, share=changed)
    return {"steps": len(moved),
            "coordinates_changed_mean": statistics.fmean(float(m.sum()) for m in moved),
            "coordinates_changed_max": max(float(m.sum()) for m in moved),
            "targets_changed_mean_fraction": changed,
            "softmax_support_mean": statistics.fmean(float(m.sum()) for m in support),
            "targets_in_support_mean_fraction": statistics.fmean(
                a.target_share(m) for m in support),
            "restricted_gains_update_seconds": restricted,
            "full_gains_product_seconds": full}


def dcsg_entry_passes(problem: Any, w: torch.Tensor) -> dict[str, float]:
    """The incidences an exact kernel with D-CSG's step structure must touch, in passes
    over the incidence (entries / nnz), summed over the ``k`` steps of one eval-mode call.

    Per step ``t``, with ``|T_j|`` element ``j``'s incidences: the forward evaluates the
    gain of every coordinate in the softmax support ``S_t`` (its probability depends on
    it) and updates the targets of every coordinate ``M_t`` whose factor ``1 - s_j``
    moves; the backward spreads ``dz`` over the targets of ``S_t``, reads the
    vector-Jacobian product over the coordinates ``V_t`` whose cotangent is read again
    (those in the support of an earlier step) and restores the targets of ``M_t``:

        forward  = sum_t (|T(S_t)| + |T(M_t)|) / nnz,
        backward = sum_t (|T(S_t)| + |T(V_t)| + |T(M_t)|) / nnz.

    A pass reads each of its entries' target indices at least once, as one SpMV over the
    same incidence does, so these bound what per-step exact kernels can reach. The same
    passes are also split by what they do at their random targets: read (``S_t`` forward,
    ``V_t`` backward), add (``S_t`` backward, ``M_t`` forward) and store (``M_t``
    backward)."""
    moved, support = _step_masks(problem, w)
    lengths = torch.from_numpy(np.diff(sp.csr_array(problem.f.matrix()).indptr)).to(DTYPE)
    nnz = float(lengths.sum())
    seen = torch.zeros_like(support[0])
    reach = []
    for step in support:  # V_t: in the support of a step before t
        reach.append(seen.clone())
        seen |= step

    def entries(masks: list[torch.Tensor]) -> float:
        return sum(float(lengths[m].sum()) for m in masks) / nnz if nnz else 0.0

    def mean(masks: list[torch.Tensor]) -> float:
        return statistics.fmean(float(m.sum()) for m in masks)

    spread, read, move = entries(support), entries(reach), entries(moved)
    forward = spread + move
    backward = spread + read + move
    return {"support_mean": mean(support), "reach_mean": mean(reach),
            "moved_mean": mean(moved), "forward_passes": forward,
            "backward_passes": backward, "passes": forward + backward,
            # by kind: reads at random targets (the forward's gains of S_t, the backward's
            # product over V_t), adds into them (the backward's spread over S_t, the
            # forward's update over M_t), plain stores (the backward's undo over M_t)
            "read_passes": spread + read, "add_passes": spread + move, "store_passes": move}


def _expand_ranges(start: torch.Tensor, count: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Every position of the ranges ``start[r] .. start[r] + count[r] - 1``, and the
    range each came from."""
    total = int(count.sum())
    owner = torch.repeat_interleave(torch.arange(count.shape[0]), count, output_size=total)
    first = torch.cumsum(count, 0) - count  # where each range starts in the output
    positions = torch.arange(total).add_(torch.index_select(start - first, 0, owner))
    return positions, owner


def restricted_update_seconds(a: Incidence, f_n: int, share: float, repeats: int = 20
                              ) -> tuple[float, float]:
    """The gains update an incremental D-CSG step would make, ``gains += A diag(a) dP``
    over only ``share`` of the targets (random ones: their entries expanded, then one
    ``index_add_`` into the elements), against the whole product ``A diag(a) P`` (one
    CSR product). Medians of ``repeats`` interleaved rounds, in seconds."""
    covered = a.covered
    generator = torch.Generator().manual_seed(11)
    count = max(1, round(share * len(covered)))
    targets = covered[torch.randperm(len(covered), generator=generator)[:count].sort().values]
    delta = torch.rand(count, generator=generator, dtype=DTYPE)
    column = torch.rand(len(covered), generator=generator, dtype=DTYPE)

    def restricted() -> None:
        entries, owner = _expand_ranges(a.by_target_start[targets], a.by_target_count[targets])
        torch.zeros(f_n, dtype=DTYPE).index_add_(0, a.by_target_element[entries],
                                                 delta[owner])

    times = interleaved({"restricted": timed(restricted),
                         "whole": timed(lambda: a.weighted @ column)}, repeats)
    return times["restricted"]["solve"], times["whole"]["solve"]
