"""The compiled lazy greedy (relax._kernels.greedy_compiled) against the torch loop of
solvers.discrete.greedy_select: the same selections bit for bit, in float32 and float64,
for CSG, naive greedy and distorted greedy, with and without groups; its plan and the
torch fallback where numba is missing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import relax
from relax._kernels import greedy_compiled
from relax._kernels.coverage_state import CoverageGreedyState, ReevaluatedCoverageState
from solvers import Problem, make
from solvers.discrete import greedy_select

# numba is a required dependency; these skips only fire where it fails to import
NO_NUMBA = "numba is not importable here, so the compiled greedy cannot run"
needs_numba = pytest.mark.skipif(not greedy_compiled.available(), reason=NO_NUMBA)

CPU = torch.device("cpu")
DTYPES = (torch.float32, torch.float64)
# (cost_scale, distorted, stop): CSG, naive greedy, distorted greedy
VARIANTS = {"csg": (2.0, False, True), "greedy": (1.0, False, True),
            "distorted-greedy": (1.0, True, False)}
_HUGE = 1 << 60


def _tuned(f: relax.SetFunction, **cutoffs: int) -> relax.SetFunction:
    f.tuning = dataclasses.replace(f.tuning, **cutoffs)
    return f


def _instance(rng: np.random.Generator, flavour: str, n: int, m: int,
              density: float | None = None) -> relax.SetFunction:
    """Random coverage of one flavour; about a third of the elements copy another one's
    targets (structurally identical elements: exact ties in every dtype)."""
    A = rng.random((n, m)) < (rng.uniform(0.05, 0.4) if density is None else density)
    for i in range(n):
        if i and rng.random() < 0.3:
            A[i] = A[int(rng.integers(0, i))]
    if flavour == "integer":
        return relax.WeightedCoverage(A, rng.integers(1, 4, m).astype(np.float64))
    if flavour == "continuous":
        return relax.WeightedCoverage(A, rng.uniform(0.1, 2.0, m))
    if flavour == "dyadic":
        P = np.where(A, rng.choice([0.25, 0.5, 1.0], (n, m)), 0.0)
        return relax.ProbabilisticCoverage(P, rng.integers(1, 4, m).astype(np.float64))
    P = np.where(A, rng.uniform(0.05, 1.0, (n, m)), 0.0)
    P[rng.random((n, m)) < 0.05] = 1.0
    for i in range(1, n):  # identical elements again, now with probabilities
        if rng.random() < 0.3:
            P[i] = P[int(rng.integers(0, i))]
    return relax.ProbabilisticCoverage(P, rng.uniform(0.1, 2.0, m))


FLAVOURS = ("integer", "continuous", "dyadic", "probabilistic")


def _costs(rng: np.random.Generator, f: relax.SetFunction, shape: tuple[int, ...],
           integer: bool) -> np.ndarray:
    single = f.gains(torch.zeros(f.n, dtype=torch.float64)).numpy()
    hi = max(float(single.max()), 1.0)
    full = (*shape, f.n)
    if integer:
        w = rng.integers(0, max(2, round(hi)) + 1, full).astype(np.float64)
    else:
        w = rng.uniform(0.0, hi, full)
    negative = rng.random(full) < (0.2 if rng.random() < 0.3 else 0.0)
    return np.where(negative, -w / 2, w)


def _groups(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Groups of 1-5 consecutive-or-shuffled elements, capacities 1 and 2."""
    sizes = []
    while sum(sizes) < n:
        sizes.append(int(min(rng.integers(1, 6), n - sum(sizes))))
    ids = rng.permutation(np.repeat(np.arange(len(sizes)), sizes))
    return ids, rng.choice([1, 2], len(sizes))


def _cases(seed: int, count: int, n_range: tuple[int, int], grouped: bool):
    rng = np.random.default_rng(seed)
    for j in range(count):
        flavour = FLAVOURS[j % len(FLAVOURS)]
        n = int(rng.integers(*n_range))
        f = _instance(rng, flavour, n, int(rng.integers(1, 3 * n_range[1])))
        ids, caps = _groups(rng, n) if grouped else (None, None)
        k = [0, 1, int(rng.integers(1, n + 1)), n + 2][int(rng.choice(4, p=[.1, .1, .6, .2]))]
        if grouped and rng.random() < 0.3:
            k = None  # the sum of the capacities
        lam = float(rng.choice([0.0, 0.5, 1.0, 2.0]))
        shape = [(), (4,), (2, 3)][j % 3]
        integer = flavour in ("integer", "dyadic")
        yield f, Problem(f, k=k, lam=lam, groups=ids, capacity=1 if caps is None else caps), \
            _costs(rng, f, shape, integer)


def test_the_cases_cover_the_corners():
    plain = list(_cases(7, 48, (1, 40), grouped=False))
    grouped = list(_cases(11, 48, (1, 30), grouped=True))
    for cases in (plain, grouped):
        problems = [p for _, p, _ in cases]
        assert any(p.k == 0 for p in problems) and any(p.k > p.n for p in problems)
        assert any(p.lam == 0 for p in problems) and any(p.lam > 0 for p in problems)
        assert sum((w < 0).any() for _, _, w in cases) >= 5
        assert any(w.ndim == 3 for _, _, w in cases)
        assert {type(f).__name__ for f, _, _ in cases} == {"WeightedCoverage",
                                                           "ProbabilisticCoverage"}
    sizes = {int(s) for _, p, _ in grouped for s in np.bincount(p.groups.numpy())}
    assert sizes == {1, 2, 3, 4, 5}
    assert {int(c) for _, p, _ in grouped for c in p.capacity} == {1, 2}


def _check_against_torch(problem: Problem, W: torch.Tensor, variant: str) -> torch.Tensor:
    """The compiled selections, asserted equal to both torch states' (incremental and
    re-evaluated gains)."""
    scale, distorted, stop = VARIANTS[variant]
    f = problem.f
    got = greedy_select(problem, W, scale, distorted, stop, compiled=True)
    before = f.tuning
    _tuned(f, greedy_incremental_entries=0, greedy_incremental_min_elements=0)
    try:
        assert isinstance(f.greedy_state(W), CoverageGreedyState)
        incremental = greedy_select(problem, W, scale, distorted, stop, compiled=False)
    finally:
        f.tuning = before
    plain = greedy_select(problem, W, scale, distorted, stop, incremental=False)
    detail = f"{variant} {problem!r} {W.dtype} w={W.tolist()}"
    assert got.dtype == W.dtype and got.shape == W.shape
    assert torch.equal(got, incremental), detail
    assert torch.equal(got, plain), detail
    return got


@needs_numba
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_compiled_equals_the_torch_loop(variant, dtype):
    selected = 0
    for _, problem, w in _cases(7, 48, (1, 40), grouped=False):
        got = _check_against_torch(problem, torch.from_numpy(w).to(dtype), variant)
        selected += int(got.sum())
    assert selected > 100  # the instances select something


@needs_numba
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_compiled_equals_the_torch_loop_with_groups(variant, dtype):
    full = 0
    for _, problem, w in _cases(11, 48, (1, 30), grouped=True):
        W = torch.from_numpy(w).to(dtype)
        got = _check_against_torch(problem, W, variant)
        assert bool(problem.is_feasible(got).all())
        full += int((problem.room(got) == 0).sum())
    assert full > 50  # capacities bind


@needs_numba
@pytest.mark.parametrize("dtype", DTYPES)
def test_compiled_equals_the_torch_loop_on_larger_functions(dtype):
    # Enough steps for the lazy bounds to go stale many times over; k = 50 as in issue 21.
    rng = np.random.default_rng(3)
    for j, flavour in enumerate(FLAVOURS):
        f = _instance(rng, flavour, 300, 900, density=0.01)
        W = torch.from_numpy(_costs(rng, f, (2,), flavour in ("integer", "dyadic")) / 20)
        for variant in VARIANTS:
            problem = Problem(f, k=50, lam=float(j % 2))
            got = _check_against_torch(problem, W.to(dtype), variant)
            assert problem.lam or int(got.sum()) == 100  # both rows: all 50 steps


@needs_numba
def test_identical_elements_tie_to_the_lowest_index():
    # Elements 1, 3 and 4 cover the same targets: their gains are equal in every dtype.
    rows = [[0, 1], [2, 3, 4], [5], [2, 3, 4], [2, 3, 4], [0]]
    f = relax.ProbabilisticCoverage(_dense(rows, 6, 0.3), np.linspace(0.3, 1.7, 6))
    for dtype in DTYPES:
        w = torch.zeros(6, dtype=dtype)
        got = greedy_select(Problem(f, k=2, lam=0.0), w, 2.0, compiled=True)
        assert got.nonzero().squeeze(1).tolist()[:1] == [1]
        got = greedy_select(Problem(f, k=1, lam=0.0, groups=[0, 1, 0, 2, 2, 0]), w, 2.0,
                            compiled=True)
        assert got.nonzero().squeeze(1).tolist() == [1]


@needs_numba
@pytest.mark.parametrize(("dtype", "small", "large"), [(torch.float32, 0.1, 0.7),
                                                       (torch.float64, 0.1, 1.1)])
def test_equal_terms_in_another_order_are_decided_by_the_canonical_sum(dtype, small, large):
    # Elements 0 and 1 have the same terms in another target order; summed left to right
    # (the torch states' canonical sums) element 1's total is one ulp higher, so both
    # paths take element 1, where an order-free sum would tie and take element 0.
    weights = [small, small, large, large, small, small]
    f = relax.WeightedCoverage([[0, 1, 2], [3, 4, 5]], weights, num_targets=6)
    got = _check_against_torch(Problem(f, k=1, lam=0.0), torch.zeros(2, dtype=dtype), "csg")
    assert got.tolist() == [0.0, 1.0]


def _dense(rows: list[list[int]], m: int, p: float) -> np.ndarray:
    out = np.zeros((len(rows), m))
    for i, targets in enumerate(rows):
        out[i, targets] = p
    return out


@needs_numba
def test_distorted_greedy_skips_then_takes():
    # One element worth 1 at cost 0.7: the distortion (1 - 1/k)^(k-i-1) keeps its score
    # negative until the last steps, where it is taken; CSG stops at once.
    f = relax.WeightedCoverage([[0], [1]], [1.0, 0.0], num_targets=2)
    w = torch.tensor([0.7, 0.0], dtype=torch.float64)
    problem = Problem(f, k=2, lam=1.0)
    assert greedy_select(problem, w, 1.0, True, False, compiled=True).tolist() == [1.0, 0.0]
    assert greedy_select(problem, w, 2.0, compiled=True).tolist() == [0.0, 0.0]
    big = Problem(relax.WeightedCoverage([[0]] + [[1]] * 9, [1.0, 0.0], num_targets=2),
                  k=10, lam=1.0)
    w = torch.tensor([0.9] + [0.0] * 9, dtype=torch.float64)
    _check_against_torch(big, w, "distorted-greedy")
    assert greedy_select(big, w, 1.0, True, False, compiled=True)[0] == 1


def test_segment_reduce_sums_left_to_right():
    # The canonical sums the torch states settle ties with are torch.segment_reduce's; the
    # kernel adds terms left to right, so that must be its order (float32 shows any other).
    rng = np.random.default_rng(5)
    lengths = torch.from_numpy(rng.integers(0, 80, 40))
    data = torch.from_numpy(rng.uniform(0, 1, int(lengths.sum()))
                            * 10.0 ** rng.integers(-7, 7, int(lengths.sum()))).float()
    out = torch.segment_reduce(data, "sum", lengths=lengths).numpy()
    pos = 0
    for i, length in enumerate(lengths.tolist()):
        acc = np.float32(0)
        for value in data.numpy()[pos:pos + length]:
            acc = np.float32(acc + value)
        pos += length
        assert acc == out[i]


def test_plan_picks_the_compiled_greedy_on_cpu_from_its_cutoff():
    rng = np.random.default_rng(2)
    f = _instance(rng, "continuous", 80, 200)
    expected = "compiled" if greedy_compiled.available() else "reevaluate"
    for dtype in DTYPES:
        assert f.plan((3, f.n), dtype, CPU).greedy == expected
    assert f.plan((3, f.n), torch.float16, CPU).greedy == "reevaluate"
    assert f.plan((3, f.n), torch.float32, torch.device("meta")).greedy == "reevaluate"
    # The torch state still follows the incremental cut-offs.
    assert isinstance(f.greedy_state(torch.zeros(3, f.n)), ReevaluatedCoverageState)
    _tuned(f, greedy_incremental_entries=0, greedy_incremental_min_elements=0)
    assert isinstance(f.greedy_state(torch.zeros(3, f.n)), CoverageGreedyState)
    _tuned(f, greedy_compiled_min_elements=f.n + 1)
    assert f.plan((3, f.n), torch.float32, CPU).greedy == "incremental"
    p = relax.ProbabilisticCoverage(rng.uniform(0, 1, (70, 30)))
    assert p.plan((1, p.n), torch.float64, CPU).greedy == expected
    small = relax.ProbabilisticCoverage(rng.uniform(0, 1, (5, 30)))
    assert small.plan((1, 5), torch.float64, CPU).greedy == expected  # from 0 elements
    _tuned(small, greedy_compiled_min_elements=6)
    assert small.plan((1, 5), torch.float64, CPU).greedy == "reevaluate"


@needs_numba
def test_solvers_run_the_compiled_greedy_where_planned():
    rng = np.random.default_rng(4)
    f = _instance(rng, "continuous", 100, 300)
    assert f.plan((5, f.n), torch.float64, CPU).greedy == "compiled"
    W = torch.from_numpy(_costs(rng, f, (5,), False) / 10)
    problem = Problem(f, k=20, lam=1.0)
    for name, (scale, distorted, stop) in VARIANTS.items():
        got = make(name, problem)(W)
        want = greedy_select(problem, W, scale, distorted, stop, compiled=False)
        assert torch.equal(got, want)
        # the solvers' compiled option: True the same compiled greedy, False the torch loop
        assert torch.equal(make(name, problem, compiled=True)(W), want)
        assert torch.equal(make(name, problem, compiled=False)(W), want)


def test_compiled_true_refuses_what_it_cannot_run():
    f = relax.FacilityLocation(np.ones((3, 4)))
    with pytest.raises(ValueError, match="compiled"):
        greedy_select(Problem(f, k=2, lam=0.0), torch.zeros(3), 2.0, compiled=True)
    g = relax.WeightedCoverage([[0], [1]], num_targets=2)
    with pytest.raises(ValueError, match="compiled"):
        greedy_select(Problem(g, k=2, lam=0.0), torch.zeros(2, dtype=torch.float16), 2.0,
                      compiled=True)


@needs_numba
def test_without_numba_the_torch_loop_runs(monkeypatch):
    rng = np.random.default_rng(9)
    f = _instance(rng, "probabilistic", 90, 200)
    W = torch.from_numpy(_costs(rng, f, (3,), False) / 10)
    problem = Problem(f, k=10, lam=1.0)
    with_numba = make("csg", problem)(W)
    monkeypatch.setattr(greedy_compiled, "numba", None)
    fresh = _instance(np.random.default_rng(9), "probabilistic", 90, 200)  # no cached plan
    assert fresh.plan((3, fresh.n), torch.float64, CPU).greedy == "reevaluate"
    assert torch.equal(make("csg", Problem(fresh, k=10, lam=1.0))(W), with_numba)
    with pytest.raises(ValueError, match="numba is not installed"):
        greedy_select(problem, W, 2.0, compiled=True)
