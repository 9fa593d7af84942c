"""Discrete solvers (csg, greedy, distorted-greedy, exact) against plain-Python references.

The references below are written from the algorithms' definitions (DESIGN.md, the seed's
Algorithm 1, Harshaw et al. 2019) and evaluate ``f`` only through the numpy evaluators of
``conftest.random_instance``, never through the library's ``gains``. Each library call
solves a whole batch of cost rows for one ``(f, k, lam)``; the references loop per row.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import relax
from relax._kernels import greedy_compiled
from solvers import Problem, make
from solvers.discrete import count_feasible_sets

KINDS = ("coverage", "probabilistic", "facility", "tabular")
# "csg-torch": CSG on the torch loop (compiled=False), the reference path of the compiled
# greedy that the default runs for coverage functions on CPU.
GREEDY_VARIANTS = ("csg", "csg-torch", "greedy", "distorted-greedy")
DISCRETE = ("csg", "greedy", "distorted-greedy", "exact")
HUGE_LAM = 1e6
NO_NUMBA = "numba is not importable here, so the compiled greedy cannot run"
needs_numba = pytest.mark.skipif(not greedy_compiled.available(), reason=NO_NUMBA)


# ----------------------------------------------------------------------------- references
def reference_greedy(value, w: np.ndarray, k: int, lam: float, *, cost_scale: float,
                     distorted: bool = False, stop: bool = True) -> np.ndarray:
    """One cost row: the greedy family of DESIGN.md, as a plain loop over elements.

    At step ``i`` score every ``e`` not in ``S`` by ``alpha_i (f(S+e) - f(S)) - cost_scale
    lam w_e`` with ``alpha_i = (1 - 1/K)^(K-i-1)`` (distorted) or 1, ``K = min(k, n)``;
    keep the first (lowest-index) maximum; add it if its score is ``> 0``, else stop (or,
    distorted, skip the step).
    """
    n = w.shape[-1]
    budget = min(k, n)
    chosen = np.zeros(n, dtype=bool)
    f_chosen = 0.0  # f is normalized
    for step in range(budget):
        alpha = (1 - 1 / budget) ** (budget - step - 1) if distorted else 1.0
        candidates = [e for e in range(n) if not chosen[e]]
        if not candidates:
            break
        trial = np.tile(chosen, (len(candidates), 1))
        trial[np.arange(len(candidates)), candidates] = True
        f_trial = value(trial)
        best_e, best_score = -1, -math.inf
        for e, fe in zip(candidates, f_trial, strict=True):
            score = alpha * (float(fe) - f_chosen) - cost_scale * lam * float(w[e])
            if score > best_score:  # strict: an equal later score keeps the lower index
                best_e, best_score = e, score
        if best_score <= 0:
            if stop:
                break
            continue
        chosen[best_e] = True
        f_chosen = float(value(chosen))
    return chosen


def reference(name: str, value, w: np.ndarray, k: int, lam: float) -> np.ndarray:
    if name in ("csg", "csg-torch"):
        return reference_greedy(value, w, k, lam, cost_scale=2.0)
    if name == "greedy":
        return reference_greedy(value, w, k, lam, cost_scale=1.0)
    if name == "distorted-greedy":
        return reference_greedy(value, w, k, lam, cost_scale=1.0, distorted=True, stop=False)
    raise AssertionError(name)


def enumerate_best(value, W: np.ndarray, k: int, lam: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """itertools enumeration of subsets of size <= k: ``(best values, first argmax masks in
    increasing bitmask order, all candidate masks)`` for each cost row of ``W``."""
    n = W.shape[-1]
    subsets = [c for r in range(min(k, n) + 1) for c in itertools.combinations(range(n), r)]
    subsets.sort(key=lambda c: sum(1 << i for i in c))  # bitmask order
    masks = np.zeros((len(subsets), n), dtype=bool)
    for row, c in enumerate(subsets):
        masks[row, list(c)] = True
    g = value(masks)[None, :] - lam * (W @ masks.T.astype(np.float64))  # (B, subsets)
    first = g.argmax(-1)  # numpy: first maximal index
    return g.max(-1), masks[first], masks


def objective(value, mask: np.ndarray, w: np.ndarray, lam: float) -> np.ndarray:
    """Reference ``g(S) = f(S) - lam w.S`` (numpy)."""
    return value(mask) - lam * (np.asarray(mask, dtype=np.float64) * w).sum(-1)


# --------------------------------------------------------------------------------- suite
@dataclass(frozen=True)
class Case:
    inst: object  # conftest.Instance
    k: int
    lam: float
    W: np.ndarray  # (B, n) float64


def draw_config(rng: np.random.Generator, n: int, integer: bool) -> tuple[int, float]:
    """``(k, lam)`` covering the corners: k = 0, k >= n, lam = 0, lam huge."""
    ks = [0, 1, int(rng.integers(1, n + 1)), n, n + 3]
    k = ks[int(rng.choice(5, p=[0.08, 0.15, 0.5, 0.15, 0.12]))]
    if integer:
        lams = [0.0, 0.5, 1.0, 2.0, HUGE_LAM]
    else:
        lams = [0.0, float(rng.uniform(0.05, 0.5)), 1.0, float(rng.uniform(1.0, 3.0)), HUGE_LAM]
    lam = lams[int(rng.choice(5, p=[0.15, 0.25, 0.3, 0.2, 0.1]))]
    return k, lam


def build_cases(random_instance, random_costs, seed: int, *, per_kind: int, n_range: tuple,
                configs: int, rows: int, nonnegative: bool = False) -> list[Case]:
    rng = np.random.default_rng(seed)
    cases = []
    for kind in KINDS:
        for j in range(per_kind):
            integer = j % 2 == 1
            n = int(rng.integers(n_range[0], n_range[1] + 1))
            m = int(rng.integers(1, 26))
            inst = random_instance(kind, n, m, rng, integer=integer)
            for _ in range(configs):
                k, lam = draw_config(rng, n, integer)
                negative = not nonnegative and rng.random() < 0.25
                W = random_costs(inst, rng, (rows,), negative=negative)
                cases.append(Case(inst, k, lam, W))
    return cases


def solve(name: str, case: Case, dtype=torch.float64) -> np.ndarray:
    opts = {"compiled": False} if name == "csg-torch" else {}
    solver_name = "csg" if name == "csg-torch" else name
    solver = make(solver_name, Problem(case.inst.f, k=case.k, lam=case.lam), **opts)
    x = solver(torch.from_numpy(case.W).to(dtype))
    assert x.dtype == dtype and x.shape == case.W.shape
    return x.to(torch.float64).numpy()


def describe(case: Case, row: int, got: np.ndarray, want: np.ndarray) -> str:
    return (f"{case.inst.kind} integer={case.inst.integer} n={case.inst.n} k={case.k} "
            f"lam={case.lam} w={case.W[row].tolist()}: got {np.flatnonzero(got).tolist()}, "
            f"expected {np.flatnonzero(want).tolist()}")


@pytest.fixture(scope="module")
def suite(random_instance, random_costs) -> list[Case]:
    """4 kinds x 18 functions x 3 (k, lam) configs x 4 cost rows = 864 instances."""
    return build_cases(random_instance, random_costs, seed=20240601, per_kind=18,
                       n_range=(1, 12), configs=3, rows=4)


def test_suite_covers_the_corners(suite):
    rows = sum(c.W.shape[0] for c in suite)
    assert rows >= 500
    assert {c.inst.kind for c in suite} == set(KINDS)
    assert sum(c.W.shape[0] for c in suite if c.lam == 0) >= 50
    assert sum(c.W.shape[0] for c in suite if c.lam == HUGE_LAM) >= 30
    assert sum(c.W.shape[0] for c in suite if c.k == 0) >= 20
    assert sum(c.W.shape[0] for c in suite if c.k >= c.inst.n) >= 50
    assert sum(c.W.shape[0] for c in suite if c.inst.integer) >= 250
    assert sum(c.W.shape[0] for c in suite if (c.W < 0).any()) >= 50
    assert sum(c.W.shape[0] for c in suite if c.inst.n == 1) >= 1


@pytest.mark.parametrize("name", GREEDY_VARIANTS)
def test_greedy_family_matches_reference(name, suite):
    failures, checked = [], 0
    for case in suite:
        got = solve(name, case)
        assert set(np.unique(got)) <= {0.0, 1.0}
        for row in range(case.W.shape[0]):
            want = reference(name, case.inst.value, case.W[row], case.k, case.lam)
            checked += 1
            if not np.array_equal(got[row].astype(bool), want):
                failures.append(describe(case, row, got[row], want))
    assert checked >= 500
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])


@pytest.mark.parametrize("name", GREEDY_VARIANTS)
def test_greedy_family_float32_on_exact_instances(name, suite):
    # Integer/dyadic instances are exact in float32 too: same selections as the reference.
    failures, checked = [], 0
    for case in suite:
        if not case.inst.integer or case.lam == HUGE_LAM:
            # float32 cannot hold 2e6 * w + a dyadic gain exactly: not an exact instance
            continue
        got = solve(name, case, dtype=torch.float32)
        for row in range(case.W.shape[0]):
            want = reference(name, case.inst.value, case.W[row], case.k, case.lam)
            checked += 1
            if not np.array_equal(got[row].astype(bool), want):
                failures.append(describe(case, row, got[row], want))
    assert checked >= 200
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])


def test_huge_lam_with_positive_costs_selects_nothing(random_instance):
    rng = np.random.default_rng(7)
    for kind in KINDS:
        for integer in (False, True):
            inst = random_instance(kind, 9, 12, rng, integer=integer)
            w = torch.from_numpy(rng.uniform(0.01, 1.0, (5, 9)))
            for name in DISCRETE:
                x = make(name, Problem(inst.f, k=4, lam=1e9))(w)
                assert torch.equal(x, torch.zeros_like(w)), (kind, name)


@pytest.mark.parametrize("name", DISCRETE)
def test_k_zero_selects_nothing(name, random_instance):
    rng = np.random.default_rng(8)
    inst = random_instance("coverage", 6, 10, rng)
    w = torch.tensor([[-1.0] * 6, [0.0] * 6, [0.5] * 6], dtype=torch.float64)
    x = make(name, Problem(inst.f, k=0, lam=1.0))(w)
    assert torch.equal(x, torch.zeros_like(w))


# ---------------------------------------------------------------------- hand examples
def test_seed_table_example_by_hand():
    # The seed's Table I: f(s1)=16, f(s2)=17, f(s3)=25, f(s1 s2)=21, f(s1 s3)=37,
    # f(s2 s3)=38, f(all)=41; K = 2, lam = 1, the cost of s3 is 1.
    f = relax.TabularFunction.seed_example()
    problem = Problem(f, k=2, lam=1.0)
    w = torch.tensor([[3.0, 4.2, 1.0], [3.0, 3.8, 1.0]], dtype=torch.float64)
    # exact: g(s1 s3) = 37 - 4 = 33 vs g(s2 s3) = 38 - 5.2 = 32.8 -> {s1, s3};
    #        33 vs 38 - 4.8 = 33.2 -> {s2, s3}.
    assert make("exact", problem)(w).tolist() == [[1, 0, 1], [0, 1, 1]]
    # CSG: step 1 scores 16-6, 17-8.4|7.6, 25-2 -> s3; step 2: 12-6 = 6 vs 13-8.4 | 13-7.6
    # -> s1 in both rows (the 2x cost scaling prefers the cheaper s1).
    assert make("csg", problem)(w).tolist() == [[1, 0, 1], [1, 0, 1]]
    assert make("csg", problem, compiled=False)(w).tolist() == [[1, 0, 1], [1, 0, 1]]
    # Greedy: step 2 scores 12-3 = 9 vs 13-4.2 = 8.8 | 13-3.8 = 9.2.
    assert make("greedy", problem)(w).tolist() == [[1, 0, 1], [0, 1, 1]]
    # Distorted, K = 2: step 0 alpha = 1/2: 8-3, 8.5-4.2|3.8, 12.5-1 -> s3; step 1 alpha = 1
    # as greedy's step 2.
    assert make("distorted-greedy", problem)(w).tolist() == [[1, 0, 1], [0, 1, 1]]


@pytest.mark.parametrize("compiled", [None, False, pytest.param(True, marks=needs_numba)])
def test_ties_go_to_the_lowest_index(compiled):
    # Four identical elements covering the same two targets, and two identical ones
    # covering a third; zero costs: every choice is a tie.
    f = relax.WeightedCoverage([[0, 1], [0, 1], [2], [0, 1], [2], [0, 1]])
    w = torch.zeros(2, 6, dtype=torch.float64)
    w[1, 0] = 0.25  # element 0 costs more: the first tie-winner is element 1
    x = make("csg", Problem(f, k=3, lam=1.0), compiled=compiled)(w)
    assert x.tolist() == [[1, 0, 1, 0, 0, 0], [0, 1, 1, 0, 0, 0]]


def test_distorted_greedy_never_stops_early():
    # Step 0 (alpha = (1 - 1/2)^1 = 1/2) scores 0.5 * 2 - 1.5 < 0 for element 0, so it is
    # skipped, not a stop; step 1 (alpha = 1) scores 2 - 1.5 > 0 and takes it.
    f = relax.WeightedCoverage([[0, 1], [2]], weights=[1.0, 1.0, 0.1])
    w = torch.tensor([1.5, 1.0], dtype=torch.float64)
    problem = Problem(f, k=2, lam=1.0)
    assert make("distorted-greedy", problem)(w).tolist() == [1, 0]
    assert make("greedy", problem)(w).tolist() == [1, 0]
    assert make("csg", problem)(w).tolist() == [0, 0]  # 2 - 3 <= 0: stop at once


def test_negative_costs_are_accepted():
    # With a huge lam the negative-cost elements dominate every score; at most k of them.
    f = relax.WeightedCoverage([[0], [1], [0, 1], [2], [3]])
    w = torch.tensor([[0.5, -1.0, 0.5, -2.0, 0.5], [-1.0, 1.0, 1.0, 1.0, 1.0]],
                     dtype=torch.float64)
    problem = Problem(f, k=2, lam=1e6)
    for name in DISCRETE:
        x = make(name, problem)(w)
        assert x.tolist() == [[0, 1, 0, 1, 0], [1, 0, 0, 0, 0]], name
    # The objective accepts them too.
    assert float(problem.value(torch.tensor([0, 1, 0, 1, 0.0], dtype=torch.float64),
                               w[0])) == pytest.approx(2 + 3e6)


# -------------------------------------------------------------- guarantees and exact
@pytest.fixture(scope="module")
def small_suite(random_instance, random_costs) -> list[Case]:
    """n <= 10, non-negative costs: 4 kinds x 14 functions x 2 configs x 3 rows = 336."""
    return build_cases(random_instance, random_costs, seed=777, per_kind=14,
                       n_range=(1, 10), configs=2, rows=3, nonnegative=True)


def test_exact_matches_itertools_enumeration(small_suite):
    failures, checked = [], 0
    for case in small_suite:
        value = case.inst.value
        got = solve("exact", case)
        best, first, _ = enumerate_best(value, case.W, case.k, case.lam)
        got_val = objective(value, got.astype(bool), case.W, case.lam)
        for row in range(case.W.shape[0]):
            checked += 1
            ok = got[row].sum() <= case.k and math.isclose(
                got_val[row], best[row], rel_tol=1e-9, abs_tol=1e-9)
            # Exact data: equal values are exactly equal, and the documented winner is the
            # first maximum in increasing bitmask order.
            if case.inst.integer and ok:
                ok = np.array_equal(got[row].astype(bool), first[row])
            if not ok:
                failures.append(describe(case, row, got[row], first[row])
                                + f" value {got_val[row]} vs best {best[row]}")
    assert checked >= 300
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])


@pytest.mark.parametrize(("name", "ratio"), [("csg", 0.5), ("distorted-greedy", 1 - 1 / math.e)])
def test_approximation_guarantee_against_exact(name, ratio, small_suite):
    # f(S) - lam c(S) >= ratio f(OPT) - lam c(OPT), OPT = exact's set (lam folded into c).
    failures, checked = [], 0
    for case in small_suite:
        value = case.inst.value
        S = solve(name, case).astype(bool)
        opt = solve("exact", case).astype(bool)
        lhs = objective(value, S, case.W, case.lam)
        rhs = ratio * value(opt) - case.lam * (opt * case.W).sum(-1)
        best = objective(value, opt, case.W, case.lam)
        for row in range(case.W.shape[0]):
            checked += 1
            tol = 1e-9 * (1 + abs(rhs[row]))
            if lhs[row] < rhs[row] - tol or lhs[row] > best[row] + tol:
                failures.append(describe(case, row, S[row], opt[row])
                                + f" g(S) = {lhs[row]}, bound {rhs[row]}, g(OPT) = {best[row]}")
    assert checked >= 300
    assert not failures, f"{len(failures)}/{checked} violations, e.g.\n" + "\n".join(
        failures[:5])


@pytest.mark.parametrize("chunk", [1, 5, 64])
def test_exact_chunking_does_not_change_the_answer(chunk, random_instance, random_costs):
    rng = np.random.default_rng(11)
    for kind in KINDS:
        inst = random_instance(kind, 7, 9, rng, integer=True)
        W = torch.from_numpy(random_costs(inst, rng, (6,)))
        problem = Problem(inst.f, k=3, lam=1.0)
        assert torch.equal(make("exact", problem, chunk=chunk)(W), make("exact", problem)(W))


def test_exact_refuses_more_than_25_elements():
    f = relax.WeightedCoverage([[i % 3] for i in range(26)])
    with pytest.raises(ValueError, match="26"):
        make("exact", Problem(f, k=2, lam=1.0))
    make("exact", Problem(relax.WeightedCoverage([[i % 3] for i in range(25)]), k=2))


# ------------------------------------------------- the torch loop and the compiled greedy
GREEDY_SOLVERS = ("csg", "greedy", "distorted-greedy")
DTYPES = (torch.float32, torch.float64)


def _plans_compiled(f: relax.SetFunction, W: torch.Tensor) -> bool:
    return f.plan(tuple(W.shape), W.dtype, W.device).greedy == "compiled"


@needs_numba
def test_torch_loop_equals_compiled_greedy_on_many_instances(random_instance, random_costs):
    # Coverage functions on CPU in float32/64, where the compiled greedy applies: the torch
    # loop (compiled=False), the default (compiled=None, planned compiled here) and
    # compiled=True select the same sets bit for bit, ties and negative costs included.
    rng = np.random.default_rng(99)
    checked = 0
    for kind in ("coverage", "probabilistic"):
        for j in range(16):
            integer = j % 4 != 0  # mostly exact data: many ties
            n = int(rng.integers(2, 13))
            inst = random_instance(kind, n, int(rng.integers(1, 20)), rng, integer=integer)
            k, lam = draw_config(rng, n, integer)
            W64 = torch.from_numpy(random_costs(inst, rng, (8,), negative=j % 3 == 0))
            problem = Problem(inst.f, k=k, lam=lam)
            for dtype in DTYPES:
                W = W64.to(dtype)
                assert _plans_compiled(inst.f, W), (kind, n, dtype)
                for name in GREEDY_SOLVERS:
                    torch_loop = make(name, problem, compiled=False)(W)
                    for compiled in (None, True):
                        got = make(name, problem, compiled=compiled)(W)
                        assert torch.equal(got, torch_loop), (name, compiled, kind, integer,
                                                              n, k, lam, dtype, W.tolist())
                checked += W.shape[0]
    assert checked >= 500


@needs_numba
def test_torch_loop_equals_compiled_greedy_with_duplicated_elements():
    # Duplicated elements tie with each other at every step (and the compiled greedy's
    # lazy bounds tie with fresh gains all the time).
    rng = np.random.default_rng(5)
    for _ in range(30):
        base = [sorted(rng.choice(8, size=int(rng.integers(1, 4)), replace=False).tolist())
                for _ in range(4)]
        rows = [base[int(i)] for i in rng.integers(0, 4, 10)]
        f = relax.WeightedCoverage(rows, weights=rng.integers(1, 3, 8).astype(float),
                                  num_targets=8)
        W64 = torch.from_numpy(rng.integers(0, 2, (6, 10)).astype(float))
        for k in (1, 3, 10):
            problem = Problem(f, k=k, lam=0.5)
            for dtype in DTYPES:
                W = W64.to(dtype)
                assert _plans_compiled(f, W)
                want = make("csg", problem, compiled=False)(W)
                assert torch.equal(make("csg", problem)(W), want)
                assert torch.equal(make("csg", problem, compiled=True)(W), want)


@pytest.mark.parametrize("name", GREEDY_SOLVERS)
def test_compiled_option_is_checked(name):
    # compiled=True where the compiled greedy cannot run (facility location has none) is
    # refused when called; a value other than True, False or None when built.
    f = relax.FacilityLocation(np.ones((3, 4)))
    problem = Problem(f, k=2, lam=0.5)
    w = torch.zeros(2, 3, dtype=torch.float64)
    solver = make(name, problem, compiled=True)
    with pytest.raises(ValueError, match="compiled"):
        solver(w)
    # None and False run the torch loop there
    assert torch.equal(make(name, problem)(w), make(name, problem, compiled=False)(w))
    for bad in ("yes", 1, 0.0):
        with pytest.raises(TypeError, match="compiled"):
            make(name, problem, compiled=bad)
    # the removed lazy option is an unknown option, named in the error
    with pytest.raises(TypeError, match=r"unknown option\(s\) lazy"):
        make(name, problem, **{"lazy": True})


def test_csg_compiled_true_needs_incremental():
    # incremental=False runs the torch loop: requiring the compiled greedy contradicts it.
    f = relax.WeightedCoverage([[0], [1], [0, 1]])
    with pytest.raises(ValueError, match="compiled"):
        make("csg", Problem(f, k=2, lam=1.0), compiled=True, incremental=False)
    make("csg", Problem(f, k=2, lam=1.0), compiled=False, incremental=False)


# ------------------------------------------------------------- batching, dtype, device
SOLVER_VARIANTS = [("csg", {}), ("csg", {"compiled": False}), ("greedy", {}),
                   ("distorted-greedy", {}), ("exact", {})]


@pytest.mark.parametrize(("name", "opts"), SOLVER_VARIANTS)
def test_batched_equals_per_row(name, opts, random_instance, random_costs):
    rng = np.random.default_rng(3)
    for kind in KINDS:
        inst = random_instance(kind, 8, 10, rng, integer=kind != "probabilistic")
        problem = Problem(inst.f, k=3, lam=0.5)
        solver = make(name, problem, **opts)
        W = torch.from_numpy(random_costs(inst, rng, (2, 3), negative=True))
        batched3 = solver(W)
        batched2 = solver(W.reshape(6, 8))
        assert batched3.shape == (2, 3, 8) and batched2.shape == (6, 8)
        per_row = torch.stack([solver(row) for row in W.reshape(6, 8)])
        strided = W.reshape(6, 8).T.contiguous().T  # same values, non-contiguous
        assert not strided.is_contiguous()
        assert torch.equal(solver(strided), per_row), (name, kind)
        assert torch.equal(batched2, per_row), (name, kind)
        assert torch.equal(batched3.reshape(6, 8), per_row), (name, kind)
        assert all(solver(row).shape == (8,) for row in W.reshape(6, 8))


@pytest.mark.parametrize(("name", "opts"), SOLVER_VARIANTS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_output_is_01_with_the_costs_dtype_and_device(name, opts, dtype, random_instance):
    rng = np.random.default_rng(4)
    inst = random_instance("coverage", 7, 9, rng, integer=True)
    # Small integer costs: exact in half precision, so every dtype gives the same sets.
    W64 = torch.from_numpy(rng.integers(0, 4, (5, 7)).astype(np.float64))
    solver = make(name, Problem(inst.f, k=3, lam=0.5), **opts)
    x = solver(W64.to(dtype))
    assert x.dtype == dtype and x.device == W64.device and x.shape == W64.shape
    assert bool(((x == 0) | (x == 1)).all())
    assert bool((x.sum(-1) <= 3).all())
    assert torch.equal(x.to(torch.float64), solver(W64))
    assert not x.requires_grad


def test_no_gradient_even_when_costs_require_grad():
    f = relax.WeightedCoverage([[0], [1], [0, 1]])
    w = torch.tensor([0.1, 0.2, 0.3], requires_grad=True)
    for name in DISCRETE:
        x = make(name, Problem(f, k=2, lam=1.0))(w)
        assert not x.requires_grad and x.grad_fn is None, name


@pytest.mark.parametrize("name", DISCRETE)
def test_solution_value_is_reported_by_problem(name, random_instance, random_costs):
    # problem.value on the returned masks equals the numpy objective.
    rng = np.random.default_rng(12)
    inst = random_instance("facility", 6, 8, rng)
    W = random_costs(inst, rng, (4,))
    problem = Problem(inst.f, k=2, lam=0.7)
    x = make(name, problem)(torch.from_numpy(W))
    got = problem.value(x, torch.from_numpy(W)).numpy()
    np.testing.assert_allclose(got, objective(inst.value, x.numpy().astype(bool), W, 0.7),
                               rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------- partition matroid (groups)
# References for ``Problem(groups=..., capacity=...)``, written from the definitions: an
# element is a candidate while unselected and while its group holds fewer than its
# capacity; the loop runs for the most elements a feasible set can hold.
def random_partition(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Groups of 1 to 5 elements (ids interleaved by a permutation), capacities 1 or 2."""
    sizes = []
    while sum(sizes) < n:
        sizes.append(int(min(rng.integers(1, 6), n - sum(sizes))))
    ids = np.repeat(np.arange(len(sizes)), sizes)[rng.permutation(n)]
    return ids, rng.integers(1, 3, len(sizes))


def draw_k(rng: np.random.Generator, n: int, caps: np.ndarray) -> int | None:
    """``None`` (the capacities' sum), below the capacities' sum, or above ``n``."""
    total = int(caps.sum())
    choices = [None, int(rng.integers(0, total)) if total > 0 else 0, n + 2]
    return choices[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]


def steps_of(n: int, k: int | None, ids: np.ndarray, caps: np.ndarray) -> int:
    """The most elements a feasible set holds."""
    total = int(caps.sum()) if k is None else k
    per_group = sum(min(int(c), int((ids == r).sum())) for r, c in enumerate(caps))
    return min(total, n, per_group)


def is_feasible_ref(mask: np.ndarray, k: int | None, ids: np.ndarray, caps: np.ndarray
                    ) -> bool:
    mask = np.asarray(mask, dtype=bool)
    limit = int(caps.sum()) if k is None else k
    return mask.sum() <= limit and all(mask[ids == r].sum() <= c for r, c in enumerate(caps))


def reference_grouped(value, w: np.ndarray, k: int | None, lam: float, ids: np.ndarray,
                      caps: np.ndarray, *, cost_scale: float, distorted: bool = False,
                      stop: bool = True) -> np.ndarray:
    """One cost row: the greedy family on a partition matroid, as a plain loop."""
    n = w.shape[-1]
    budget = steps_of(n, k, ids, caps)
    chosen = np.zeros(n, dtype=bool)
    count = [0] * len(caps)
    f_chosen = 0.0
    for step in range(budget):
        alpha = (1 - 1 / budget) ** (budget - step - 1) if distorted else 1.0
        best_e, best_score = -1, -math.inf
        for e in range(n):
            if chosen[e] or count[ids[e]] >= caps[ids[e]]:
                continue
            trial = chosen.copy()
            trial[e] = True
            score = alpha * (float(value(trial)) - f_chosen) - cost_scale * lam * float(w[e])
            if score > best_score:  # strict: ties keep the lowest index
                best_e, best_score = e, score
        if best_score <= 0:  # no candidate at all is -inf: stop (or skip)
            if stop:
                break
            continue
        chosen[best_e] = True
        count[ids[best_e]] += 1
        f_chosen = float(value(chosen))
    return chosen


def reference_grouped_by_name(name: str, value, w, k, lam, ids, caps) -> np.ndarray:
    if name in ("csg", "csg-torch", "csg-plain"):
        return reference_grouped(value, w, k, lam, ids, caps, cost_scale=2.0)
    if name == "greedy":
        return reference_grouped(value, w, k, lam, ids, caps, cost_scale=1.0)
    if name == "distorted-greedy":
        return reference_grouped(value, w, k, lam, ids, caps, cost_scale=1.0,
                                 distorted=True, stop=False)
    raise AssertionError(name)


def brute_force_grouped(value, W: np.ndarray, k, lam, ids, caps
                        ) -> tuple[np.ndarray, np.ndarray, int]:
    """All ``2^n`` subsets in bitmask order, filtered by feasibility: ``(best values, first
    maximal masks, number of feasible sets)`` per cost row."""
    n = W.shape[-1]
    codes = np.arange(1 << n)
    masks = ((codes[:, None] >> np.arange(n)) & 1).astype(bool)
    keep = np.array([is_feasible_ref(m, k, ids, caps) for m in masks])
    masks = masks[keep]
    g = value(masks)[None, :] - lam * (W @ masks.T.astype(np.float64))
    return g.max(-1), masks[g.argmax(-1)], int(keep.sum())


@dataclass(frozen=True)
class GroupedCase:
    inst: object
    k: int | None
    lam: float
    ids: np.ndarray
    caps: np.ndarray
    W: np.ndarray

    def problem(self) -> Problem:
        return Problem(self.inst.f, k=self.k, lam=self.lam, groups=self.ids,
                       capacity=self.caps)

    def describe(self, row: int, got: np.ndarray, want: np.ndarray) -> str:
        return (f"{self.inst.kind} integer={self.inst.integer} n={self.inst.n} k={self.k} "
                f"lam={self.lam} groups={self.ids.tolist()} caps={self.caps.tolist()} "
                f"w={self.W[row].tolist()}: got {np.flatnonzero(got).tolist()}, expected "
                f"{np.flatnonzero(want).tolist()}")


def grouped_cases(random_instance, random_costs, seed: int, *, per_kind: int, n_range,
                  rows: int, lams=None, nonnegative: bool = False) -> list[GroupedCase]:
    rng = np.random.default_rng(seed)
    cases = []
    for kind in KINDS:
        for j in range(per_kind):
            integer = j % 2 == 0  # exact data: ties everywhere
            n = int(rng.integers(n_range[0], n_range[1] + 1))
            inst = random_instance(kind, n, int(rng.integers(1, 16)), rng, integer=integer)
            ids, caps = random_partition(rng, n)
            k = draw_k(rng, n, caps)
            if lams is None:
                lam = float(rng.choice([0.0, 0.5, 1.0, 2.0] if integer else [0.0, 0.3, 1.0]))
            else:
                lam = float(rng.choice(lams))
            negative = not nonnegative and rng.random() < 0.25
            W = random_costs(inst, rng, (rows,), negative=negative)
            cases.append(GroupedCase(inst, k, lam, ids, caps, W))
    return cases


@pytest.fixture(scope="module")
def grouped_suite(random_instance, random_costs) -> list[GroupedCase]:
    """4 kinds x 12 functions x 4 cost rows, n in 1..11, a fresh partition each."""
    return grouped_cases(random_instance, random_costs, seed=1805, per_kind=12,
                         n_range=(1, 11), rows=4)


def solve_grouped(name: str, case: GroupedCase, dtype=torch.float64, **opts) -> np.ndarray:
    solver_name = {"csg-torch": "csg", "csg-plain": "csg"}.get(name, name)
    opts = {"csg-torch": {"compiled": False}, "csg-plain": {"incremental": False}}.get(name, opts)
    x = make(solver_name, case.problem(), **opts)(torch.from_numpy(case.W).to(dtype))
    assert x.dtype == dtype and x.shape == case.W.shape
    return x.to(torch.float64).numpy()


def test_grouped_suite_covers_the_corners(grouped_suite):
    assert sum(c.W.shape[0] for c in grouped_suite) >= 150
    assert any(c.k is None for c in grouped_suite)
    assert any(c.k is not None and c.k < int(c.caps.sum()) for c in grouped_suite)
    assert any(c.k is not None and c.k > c.inst.n for c in grouped_suite)
    assert any((c.caps == 1).any() and (c.caps == 2).any() for c in grouped_suite)
    sizes = {int(s) for c in grouped_suite for s in np.bincount(c.ids)}
    assert sizes == {1, 2, 3, 4, 5}
    # the constraint binds: the unconstrained CSG breaks a capacity on some rows
    broken = 0
    for c in grouped_suite:
        free = make("csg", Problem(c.inst.f, k=c.inst.n, lam=c.lam))(torch.from_numpy(c.W))
        broken += sum(not is_feasible_ref(m, c.k, c.ids, c.caps) for m in free.numpy())
    assert broken >= 30


@pytest.mark.parametrize("name", (*GREEDY_VARIANTS, "csg-plain"))
def test_grouped_greedy_family_matches_reference(name, grouped_suite):
    failures, checked = [], 0
    for case in grouped_suite:
        got = solve_grouped(name, case)
        assert set(np.unique(got)) <= {0.0, 1.0}
        for row in range(case.W.shape[0]):
            want = reference_grouped_by_name(name, case.inst.value, case.W[row], case.k,
                                             case.lam, case.ids, case.caps)
            checked += 1
            assert is_feasible_ref(got[row], case.k, case.ids, case.caps), case.describe(
                row, got[row], want)
            if not np.array_equal(got[row].astype(bool), want):
                failures.append(case.describe(row, got[row], want))
    assert checked >= 150
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])


@pytest.mark.parametrize("chunk", [65536, 7])
def test_grouped_exact_matches_brute_force(chunk, grouped_suite):
    failures, checked = [], 0
    for case in grouped_suite:
        if case.inst.n > 10:
            continue
        value = case.inst.value
        got = solve_grouped("exact", case, chunk=chunk)
        best, first, count = brute_force_grouped(value, case.W, case.k, case.lam, case.ids,
                                                 case.caps)
        assert count_feasible_sets(case.problem()) == count
        got_val = objective(value, got.astype(bool), case.W, case.lam)
        for row in range(case.W.shape[0]):
            checked += 1
            ok = is_feasible_ref(got[row], case.k, case.ids, case.caps) and math.isclose(
                got_val[row], best[row], rel_tol=1e-9, abs_tol=1e-9)
            if case.inst.integer and ok:  # exact ties: the first in bitmask order wins
                ok = np.array_equal(got[row].astype(bool), first[row])
            if not ok:
                failures.append(case.describe(row, got[row], first[row])
                                + f" value {got_val[row]} vs best {best[row]}")
    assert checked >= 100
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])


def test_grouped_exact_ties_go_to_the_lowest_bitmask_across_groups():
    # Modular f, all values and costs equal: every set of the maximal size ties. Groups
    # {0, 3}, {1, 4}, {2, 5}, capacity 1, k = 2: the lowest bitmask of size 2 is {0, 1}
    # (3 = 0b11), although the enumeration visits group 0's options first.
    f = relax.WeightedCoverage([[e] for e in range(6)], weights=np.ones(6))
    problem = Problem(f, k=2, lam=0.0, groups=[0, 1, 2, 0, 1, 2])
    w = torch.zeros(6, dtype=torch.float64)
    for chunk in (1, 2, 3, 1 << 16):
        assert make("exact", problem, chunk=chunk)(w).tolist() == [1, 1, 0, 0, 0, 0]
    # Element 1 made costlier (lam > 0): {0, 2} (0b101) is the lowest maximal set.
    w[1] = 0.5
    problem = Problem(f, k=2, lam=1.0, groups=[0, 1, 2, 0, 1, 2])
    assert make("exact", problem, chunk=2)(w).tolist() == [1, 0, 1, 0, 0, 0]


def test_grouped_exact_counts_feasible_sets_not_subsets():
    # 4 robots x 5 routes, one route each: 6^4 = 1296 sets, whatever 2^20 is.
    rng = np.random.default_rng(21)
    f = relax.WeightedCoverage((rng.random((20, 12)) < 0.3).astype(np.float64))
    robots = np.repeat(np.arange(4), 5)
    problem = Problem(f, lam=1.0, groups=robots)
    assert count_feasible_sets(problem) == 6**4
    W = torch.from_numpy(rng.uniform(0.0, 1.0, (3, 20)))
    x = make("exact", problem)(W)
    assert bool(problem.is_feasible(x).all())
    # its value beats (or ties) every greedy's, and every robot's best single choice
    for name in ("csg", "greedy", "distorted-greedy"):
        assert bool((problem.value(x, W) >= problem.value(make(name, problem)(W), W) - 1e-12
                     ).all())
    # n = 60 > 25 but few feasible sets: accepted; 30 groups of 2 with capacity 2 and no
    # global cap (4^30 sets): refused, naming the count.
    big = relax.WeightedCoverage((rng.random((60, 5)) < 0.3).astype(np.float64))
    few = Problem(big, k=1, groups=np.arange(60) % 30, capacity=2)
    assert count_feasible_sets(few) == 61
    x = make("exact", few)(torch.zeros(60, dtype=torch.float64))
    assert x.sum() == 1
    many = Problem(big, groups=np.arange(60) % 30, capacity=2)
    assert count_feasible_sets(many) == 4**30
    assert count_feasible_sets(many, limit=1000) == 1001
    assert count_feasible_sets(many, limit=4**30) == 4**30
    with pytest.raises(ValueError, match=r"problem: .* more than 2\^25 feasible sets"):
        make("exact", many)
    # 2^25 sets exactly are accepted (25 robots of one route each, no global cap); one
    # more robot is refused, before any enumeration.
    single = relax.WeightedCoverage(np.eye(26)[:, :5])
    assert count_feasible_sets(Problem(single, groups=np.arange(26) % 25)) == 3 * 2**24
    ok = Problem(single, k=25, groups=np.arange(26), capacity=[1] * 25 + [0])
    assert count_feasible_sets(ok, limit=2**25) == 2**25
    make("exact", ok)
    with pytest.raises(ValueError, match="more than 2"):
        make("exact", Problem(single, groups=np.arange(26)))
    # without groups the count is sum_j C(n, j)
    assert count_feasible_sets(Problem(big, k=2)) == 1 + 60 + 1770
    assert count_feasible_sets(Problem(big, k=2), limit=100) == 101


def test_grouped_greedy_is_half_of_the_optimum_for_monotone_f(random_instance, random_costs):
    # lam = 0: f monotone on a matroid (partition truncated to k), greedy's f(S) >= OPT/2
    # (Fisher, Nemhauser, Wolsey 1978); CSG is the same loop at lam = 0.
    cases = grouped_cases(random_instance, random_costs, seed=4242, per_kind=30,
                          n_range=(2, 10), rows=1, lams=[0.0])
    worst, checked = math.inf, 0
    for case in cases:
        value = case.inst.value
        opt = solve_grouped("exact", case).astype(bool)
        best = float(value(opt)[0])
        for name in ("greedy", "csg"):
            S = solve_grouped(name, case).astype(bool)
            got = float(value(S)[0])
            assert got >= 0.5 * best - 1e-9, case.describe(0, S[0], opt[0])
            assert got <= best + 1e-9
            if best > 0:
                worst = min(worst, got / best)
        checked += 1
    assert checked >= 100
    assert worst < 1  # the instances are not all trivial for greedy


def test_grouped_csg_guarantee_against_exact(random_instance, random_costs):
    # The cardinality guarantee f(S) - lam c(S) >= 1/2 f(OPT) - lam c(OPT), with
    # non-negative costs, checked on partition matroids too (it held on every instance).
    cases = grouped_cases(random_instance, random_costs, seed=99, per_kind=15,
                          n_range=(2, 10), rows=3, lams=[0.3, 1.0, 2.0], nonnegative=True)
    failures, checked = [], 0
    for case in cases:
        value = case.inst.value
        S = solve_grouped("csg", case).astype(bool)
        opt = solve_grouped("exact", case).astype(bool)
        lhs = objective(value, S, case.W, case.lam)
        rhs = 0.5 * value(opt) - case.lam * (opt * case.W).sum(-1)
        for row in range(case.W.shape[0]):
            checked += 1
            if lhs[row] < rhs[row] - 1e-9 * (1 + abs(rhs[row])):
                failures.append(case.describe(row, S[row], opt[row]))
    assert checked >= 150
    assert not failures, f"{len(failures)}/{checked} violations, e.g.\n" + "\n".join(
        failures[:5])


def test_grouped_hand_example():
    # Robot 0 flies routes 0, 1; robot 1 flies route 2; one route each. Route 0 and 1 are
    # the best two, but robot 0 can take only one of them: route 0, then route 2.
    f = relax.WeightedCoverage([[0], [1], [2]], weights=[3.0, 2.5, 1.0])
    w = torch.zeros(3, dtype=torch.float64)
    free = Problem(f, k=2, lam=1.0)
    grouped = Problem(f, k=2, lam=1.0, groups=[0, 0, 1])
    for name in DISCRETE:
        assert make(name, free)(w).tolist() == [1, 1, 0], name
        assert make(name, grouped)(w).tolist() == [1, 0, 1], name
    # capacity 0 for robot 1 and k = None: just route 0
    none = Problem(f, lam=1.0, groups=[0, 0, 1], capacity=[1, 0])
    assert none.k == 1 and none.budget == 1
    for name in DISCRETE:
        assert make(name, none)(w).tolist() == [1, 0, 0], name
    # distorted greedy with groups uses K = problem.budget = 2 (not k = 5): step 0 scores
    # (1/2) gains - w = 1.5 - 2, 1.25 - 0, 0.5 - 0 -> route 1; step 1: route 2 (1 > 0).
    wd = torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    dist = Problem(f, k=5, lam=1.0, groups=[0, 0, 1])
    assert make("distorted-greedy", dist)(wd).tolist() == [0, 1, 1]


@pytest.mark.parametrize(("name", "opts"), SOLVER_VARIANTS)
def test_grouped_batched_equals_per_row(name, opts, random_instance, random_costs):
    rng = np.random.default_rng(31)
    for kind in KINDS:
        inst = random_instance(kind, 8, 10, rng, integer=kind != "probabilistic")
        ids, caps = random_partition(rng, 8)
        problem = Problem(inst.f, lam=0.5, groups=ids, capacity=caps)
        solver = make(name, problem, **opts)
        W = torch.from_numpy(random_costs(inst, rng, (2, 3), negative=True))
        batched = solver(W)
        assert batched.shape == (2, 3, 8)
        per_row = torch.stack([solver(row) for row in W.reshape(6, 8)])
        assert torch.equal(batched.reshape(6, 8), per_row), (name, kind)
        assert bool(problem.is_feasible(batched).all())
        # float32 costs: 0/1, feasible, the costs' dtype
        x32 = solver(W.float())
        assert x32.dtype == torch.float32 and bool(problem.is_feasible(x32).all())


def test_grouped_full_rows_have_no_candidates():
    # Row 0 favours the elements of group 0 (capacity 1), row 1 those of group 1: each row
    # takes one element of its favoured group, then the other group's if worth it; a
    # negative cost never makes a full group's element a candidate.
    f = relax.WeightedCoverage([[0], [1], [2], [3]], weights=[1.0, 1.0, 1.0, 1.0])
    problem = Problem(f, lam=1.0, groups=[0, 0, 1, 1])
    W = torch.tensor([[-5.0, -4.0, 1.0, 1.0], [1.0, 1.0, -3.0, -6.0]], dtype=torch.float64)
    for name in ("csg", "greedy", "distorted-greedy", "exact"):
        assert make(name, problem)(W).tolist() == [[1, 0, 0, 0], [0, 0, 0, 1]], name
    assert make("csg", problem, compiled=False)(W).tolist() == [[1, 0, 0, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize("name", DISCRETE)
def test_grouped_bad_costs_give_the_usual_errors(name):
    f = relax.WeightedCoverage([[0], [1], [2], [0, 1]])
    solver = make(name, Problem(f, lam=1.0, groups=[0, 0, 1, 1]))
    with pytest.raises(ValueError, match=r"w: expected shape \(\.\.\., 4\)"):
        solver(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"w: expected shape \(\.\.\., 4\)"):
        solver(torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(TypeError, match="w: expected a floating dtype"):
        solver(torch.zeros(4, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"w: expected a torch\.Tensor"):
        solver([0.0] * 4)
    with pytest.raises(ValueError, match="w"):
        solver(torch.tensor([0.0, math.nan, 0.0, 0.0]))


# ------------------------------------------------------- the compiled greedy of coverage
def _compiled_everywhere(f: relax.SetFunction) -> relax.SetFunction:
    """``f`` planning the compiled greedy at any size (the suites' functions are small)."""
    f.tuning = dataclasses.replace(f.tuning, greedy_compiled_min_elements=0)
    return f


@needs_numba
@pytest.mark.parametrize("name", ("csg", "greedy", "distorted-greedy"))
def test_compiled_greedy_matches_reference(name, suite, grouped_suite):
    failures, checked = [], 0
    for case in [c for c in (*suite, *grouped_suite)
                 if c.inst.kind in ("coverage", "probabilistic")]:
        f = case.inst.f
        before = f.tuning
        try:
            _compiled_everywhere(f)
            assert f.plan((1, f.n), torch.float64, torch.device("cpu")).greedy == "compiled"
            grouped = isinstance(case, GroupedCase)
            got = solve_grouped(name, case) if grouped else solve(name, case)
        finally:
            f.tuning = before
        for row in range(case.W.shape[0]):
            if grouped:
                want = reference_grouped_by_name(name, case.inst.value, case.W[row], case.k,
                                                 case.lam, case.ids, case.caps)
                text = case.describe(row, got[row], want)
            else:
                want = reference(name, case.inst.value, case.W[row], case.k, case.lam)
                text = describe(case, row, got[row], want)
            checked += 1
            if not np.array_equal(got[row].astype(bool), want):
                failures.append(text)
    assert checked >= 300
    assert not failures, f"{len(failures)}/{checked} mismatches, e.g.\n" + "\n".join(
        failures[:5])
