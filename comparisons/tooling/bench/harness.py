"""The one timing harness of the benchmark suite, its sizes and its random instances.

Every benchmark is timed by :func:`interleaved` (a warm-up call per case, then rounds that
visit every case in turn, medians over the rounds) of runs made by :func:`timed`,
:func:`timed_forward` or :func:`timed_forward_backward`; nothing else in the suite reads
the clock for a reported solve time.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Hashable, Mapping
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

DTYPE = torch.float32
Echo = Callable[[str], Any]
Phases = dict[str, float]
Run = Callable[[], Phases]


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes and repetition counts of one suite run (full or tiny)."""

    b1_repeats: int = 200
    b2_batch: int = 256
    b2_n: int = 100
    b2_m: int = 1000
    b2_k: int = 10
    b2_density: float = 0.02
    b2_convex_rows: int = 16
    b2_repeats: int = 5
    b2_convex_repeats: int = 2
    b3_sizes: tuple[tuple[int, int, int], ...] = ((1_000, 10_000, 100_000),
                                                 (10_000, 100_000, 1_000_000))
    b3_k: int = 50
    b3_repeats: int = 5
    b4_repeats: int = 5  # every apricot fit as published compiles: about a second each
    # (n, m, targets per element) of the weighted-coverage instances (issue 21): B4's
    # submodlib peer and, at the last size, B3's flat-gain D-CSG cases
    weighted_sizes: tuple[tuple[int, int, int], ...] = ((1_000, 10_000, 50),
                                                        (10_000, 100_000, 100))
    b4_submodlib_k: int = 50
    b4_submodlib_batch: int = 64
    b4_submodlib_repeats: int = 10
    # B7's busy cases share two cores with a spinning process: their medians need more
    # rounds than an idle case's to settle
    b7_repeats: int = 11
    memory_all_cases: bool = True


FULL = Sizes()
TINY = Sizes(b1_repeats=10, b2_batch=8, b2_n=20, b2_m=100, b2_k=4, b2_density=0.1,
             b2_convex_rows=2, b2_repeats=2, b2_convex_repeats=1,
             b3_sizes=((100, 1_000, 5_000), (300, 3_000, 15_000)), b3_k=10, b3_repeats=2,
             b4_repeats=1, weighted_sizes=((100, 1_000, 10), (300, 3_000, 20)),
             b4_submodlib_k=10, b4_submodlib_batch=4, b4_submodlib_repeats=2,
             b7_repeats=2, memory_all_cases=False)


# ---------------------------------------------------------------------------- timing
def clock() -> float:
    return time.perf_counter()


def interleaved(cases: Mapping[Hashable, Run], repeats: int, warmup: int = 1
                ) -> dict[Hashable, dict[str, float]]:
    """Run every case ``warmup`` times, then ``repeats`` interleaved rounds.

    Each case returns its phase times (``{"forward": s, "backward": s}`` or
    ``{"solve": s}``); the result holds, per case and phase, the median over the rounds
    (and ``"total"``, the median of the per-round sums, where there are several phases).
    """
    for _ in range(warmup):
        for fn in cases.values():
            fn()
    samples: dict[Hashable, list[Phases]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            samples[name].append(fn())
    out: dict[Hashable, dict[str, float]] = {}
    for name, runs in samples.items():
        phases = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
        if len(runs[0]) > 1:
            phases["total"] = statistics.median(sum(r.values()) for r in runs)
        phases["rounds"] = len(runs)
        out[name] = phases
    return out


def timed(fn: Callable[[], Any]) -> Run:
    """``fn()`` as one ``solve`` phase."""
    def run() -> Phases:
        start = clock()
        fn()
        return {"solve": clock() - start}
    return run


def timed_forward(solver: Any, w: torch.Tensor) -> Run:
    """``solver(w)`` without gradient tracking, one ``solve`` phase."""
    def run() -> Phases:
        with torch.no_grad():
            start = clock()
            solver(w)
            return {"solve": clock() - start}
    return run


def timed_forward_backward(solver: Any, w: torch.Tensor, probe: torch.Tensor,
                           through_loss: bool = True) -> Run:
    """Forward with gradient tracking, then ``(x * probe).sum().backward()``: one
    vector-Jacobian product of the solver, without any task loss around it.
    ``through_loss=False`` feeds ``probe`` to the solver's backward directly
    (``x.backward(probe)``), so no op outside the solver is timed."""
    def run() -> Phases:
        leaf = w.detach().requires_grad_()
        start = clock()
        x = solver(leaf)
        mid = clock()
        if through_loss:
            (x * probe).sum().backward()
        else:
            x.backward(probe)
        return {"forward": mid - start, "backward": clock() - mid}
    return run


def ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b <= 0:
        return None
    return a / b


# ------------------------------------------------------------------------ SpMV units
SPMV = "spmv (unit)"  # the case name of the unit, wherever a part measures it
SPMV_PRODUCTS = 10  # products per timed call (one product is too short to time alone)


def spmv_unit(matrix: Any) -> Run:
    """The unit of work: one scipy CSR product ``A @ v`` over the ``(n, m)`` incidence
    ``matrix`` in float32 (``v`` random, float32), one ``solve`` phase per call (the mean
    of :data:`SPMV_PRODUCTS` products). Timed in the same rounds as the cases it divides."""
    A = sp.csr_array(matrix, dtype=np.float32)
    A.sort_indices()
    v = np.random.default_rng(0).random(A.shape[1], dtype=np.float32)

    def run() -> Phases:
        start = clock()
        for _ in range(SPMV_PRODUCTS):
            A @ v
        return {"solve": (clock() - start) / SPMV_PRODUCTS}
    return run


def spmv_case(setting: Any) -> Run:
    """:func:`spmv_unit` over ``setting.f.matrix()`` (a B3 :class:`Setting` or anything
    with the function as ``f``)."""
    return spmv_unit(setting.f.matrix())


def in_spmv(seconds: float | None, unit: float | None) -> float | None:
    """``seconds`` in SpMV units (``None`` where either is missing)."""
    return ratio(seconds, unit)


# ------------------------------------------------------------------------- instances
@dataclasses.dataclass(frozen=True)
class Setting:
    """What the solver cases of B1 to B3 take: the problem, costs and the backward's
    fixed random cotangent ``probe``."""

    problem: Any
    w: torch.Tensor
    probe: torch.Tensor

    @property
    def f(self) -> Any:
        return self.problem.f


def solver_case(name: str, backward: bool = False, **options: Any
                ) -> Callable[[Setting], Run]:
    """A case factory: the registered solver ``name`` with ``options``, in eval mode,
    timed forward (``backward=False``) or forward + backward."""
    def make(setting: Setting) -> Run:
        from solvers import make as make_solver

        solver = make_solver(name, setting.problem, **options).eval()
        if backward:
            return timed_forward_backward(solver, setting.w, setting.probe)
        return timed_forward(solver, setting.w)
    return make


def random_incidence(n: int, m: int, nnz: int, seed: int) -> sp.csr_array:
    """``nnz`` distinct (element, target) pairs drawn uniformly: a 0/1 ``(n, m)`` matrix."""
    rng = np.random.default_rng(seed)
    nnz = min(nnz, n * m)
    flat = np.unique(rng.integers(0, n * m, size=int(nnz * 1.02) + 16, dtype=np.int64))
    while flat.size < nnz:  # dense corner cases: top up
        flat = np.unique(np.concatenate([flat, rng.integers(0, n * m, size=nnz)]))
    flat = rng.permutation(flat)[:nnz]
    return sp.csr_array((np.ones(nnz), (flat // m, flat % m)), shape=(n, m))


def random_costs(f: Any, rng: np.random.Generator, shape: tuple[int, ...], low: float,
                 high: float) -> torch.Tensor:
    """Costs a random fraction ``[low, high)`` of each element's singleton value."""
    single = f.gains(torch.zeros(f.n, dtype=torch.float64)).numpy()
    return torch.from_numpy(rng.uniform(low, high, shape + (f.n,)) * single).to(DTYPE)


def regular_incidence(n: int, m: int, per_element: int, seed: int) -> sp.csr_array:
    """Each element covers exactly ``per_element`` distinct targets drawn uniformly: a
    0/1 ``(n, m)`` matrix with ``n * per_element`` entries, sorted indices."""
    rng = np.random.default_rng(seed)
    per_element = min(per_element, m)
    if 4 * per_element > m:  # dense rows: one draw without replacement each
        cols = np.sort([rng.choice(m, per_element, replace=False) for _ in range(n)], axis=1)
    else:  # iid draws per row, rows with a repeat redrawn: a uniform subset per row
        cols = np.sort(rng.integers(0, m, size=(n, per_element)), axis=1)
        while (bad := np.flatnonzero((np.diff(cols, axis=1) == 0).any(axis=1))).size:
            cols[bad] = np.sort(rng.integers(0, m, size=(bad.size, per_element)), axis=1)
    indptr = np.arange(0, n * per_element + 1, per_element, dtype=np.int64)
    return sp.csr_array((np.ones(n * per_element), cols.ravel(), indptr), shape=(n, m))


def weighted_instance(n: int, m: int, per_element: int
                      ) -> tuple[Any, sp.csr_array, np.ndarray, float]:
    """Issue 21's weighted coverage: :func:`regular_incidence` and target weights U(0, 1);
    the function, its incidence and weights, and the build time (the constructor alone)."""
    from relax import WeightedCoverage

    incidence = regular_incidence(n, m, per_element, seed=n + 21)
    weights = np.random.default_rng(n + 22).uniform(0.0, 1.0, m)
    start = clock()
    f = WeightedCoverage(incidence, weights)
    return f, incidence, weights, clock() - start


def b3_instance(n: int, m: int, nnz: int, kind: str = "coverage"
                ) -> tuple[Any, torch.Tensor, float]:
    """The B3/B4 instance: unweighted coverage (``kind="probabilistic"``: the same
    incidences with detection probabilities U(0.2, 0.9)) and batch-1 costs; also its
    build time (the function's constructor alone)."""
    from relax import ProbabilisticCoverage, WeightedCoverage

    incidence = random_incidence(n, m, nnz, seed=n)
    start = clock()
    if kind == "probabilistic":
        incidence.data = np.random.default_rng(n + 2).uniform(0.2, 0.9, incidence.nnz)
        f: Any = ProbabilisticCoverage(incidence)
    else:
        f = WeightedCoverage(incidence)
    build = clock() - start
    w = random_costs(f, np.random.default_rng(n + 1), (), 0.05, 0.4)
    return f, w, build
