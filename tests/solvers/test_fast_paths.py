"""The fast paths agree with the plain ones: incremental and lazy greedy, local gains,
closed-form gains VJPs, the hand-differentiated D-CSG, unchecked internal points."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

import relax
from relax._kernels.coverage_state import CoverageGreedyState
from relax._kernels.row_products import RowProducts
from relax._kernels.segments import SparseOperator
from relax.base import GreedyState
from solvers import Problem, make
from solvers.dcsg import unroll
from solvers.discrete import greedy_select, lazy_cost_scaled_greedy

F64 = torch.float64
GREEDY_MODES = [  # (cost_scale, distorted, stop): CSG, naive greedy, distorted greedy
    (2.0, False, True), (1.0, False, True), (1.0, True, False)]


def _forced_incremental(f: relax.SetFunction) -> relax.SetFunction:
    # The coverage state switches on above size thresholds; tests use small instances.
    f.incremental_threshold = 0
    f.incremental_min_elements = 0
    return f


def _coverage_cases(random_instance, rng: np.random.Generator, count: int):
    for j in range(count):
        kind = ("coverage", "probabilistic")[j % 2]
        integer = j % 3 != 0
        n = int(rng.integers(2, 30))
        inst = random_instance(kind, n, int(rng.integers(1, 40)), rng, integer=integer)
        yield inst


# ------------------------------------------------------------------- incremental greedy
@pytest.mark.parametrize(("scale", "distorted", "stop"), GREEDY_MODES)
def test_incremental_greedy_equals_full_reevaluation(scale, distorted, stop, random_instance,
                                                     random_costs):
    rng = np.random.default_rng(21)
    checked = 0
    for j, inst in enumerate(_coverage_cases(random_instance, rng, 40)):
        f = _forced_incremental(inst.f)
        n = f.n
        k = int(rng.integers(1, n + 2))
        lam = float(rng.choice([0.0, 0.5, 1.0, 2.0]))
        for shape in ((), (7,), (2, 3)):
            W = torch.from_numpy(random_costs(inst, rng, shape, negative=j % 4 == 0))
            problem = Problem(f, k=k, lam=lam)
            assert isinstance(f.greedy_state(W), CoverageGreedyState)
            fast = greedy_select(problem, W, scale, distorted=distorted, stop=stop)
            plain = greedy_select(problem, W, scale, distorted=distorted, stop=stop,
                                  incremental=False)
            assert torch.equal(fast, plain), (inst.kind, inst.integer, n, k, lam, W.tolist())
            checked += max(1, W.numel() // n)
    assert checked >= 300


def test_csg_incremental_option_and_default_agree(random_instance, random_costs):
    rng = np.random.default_rng(22)
    for inst in _coverage_cases(random_instance, rng, 20):
        f = _forced_incremental(inst.f)
        problem = Problem(f, k=4, lam=0.7)
        W = torch.from_numpy(random_costs(inst, rng, (5,)))
        assert torch.equal(make("csg", problem)(W), make("csg", problem, incremental=False)(W))


@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_incremental_state_tracks_the_gains(kind, random_instance):
    rng = np.random.default_rng(23)
    for integer in (True, False):
        inst = random_instance(kind, 12, 30, rng, integer=integer)
        f = _forced_incremental(inst.f)
        like = torch.zeros((3, f.n), dtype=F64)
        state = f.greedy_state(like)
        plain = GreedyState(f, like)
        for _ in range(6):
            free = torch.rand(3, f.n, dtype=F64).masked_fill(state.mask.bool(), -1.0)
            index = free.argmax(-1)
            take = torch.rand(3) < 0.8
            state.add(index, take)
            plain.add(index, take)
            assert torch.equal(state.mask, plain.mask)
            exact = f.gains(state.mask)
            torch.testing.assert_close(state.gains, exact, rtol=1e-12, atol=1e-12)
            # Exactly zero where the full evaluation is exactly zero (selected or covered).
            assert torch.equal(state.gains == 0, exact == 0)


def test_incremental_state_single_row_path(random_instance):
    rng = np.random.default_rng(24)
    inst = random_instance("coverage", 20, 50, rng)
    f = _forced_incremental(inst.f)
    state = f.greedy_state(torch.zeros(f.n, dtype=torch.float32))
    for e, take in ((3, True), (7, True), (5, False)):
        state.add(torch.tensor(e), torch.tensor(take))
    assert state.mask.shape == (f.n,) and state.mask.dtype == torch.float32
    assert state.mask.nonzero().flatten().tolist() == [3, 7]
    torch.testing.assert_close(state.gains, f.gains(state.mask), rtol=1e-5, atol=1e-5)


def test_greedy_at_zero_cost_stops_on_exact_zero_gains():
    # Float weights that do not sum exactly: after covering everything the incremental
    # gains must be exactly 0 (a residue > 0 would let lam = 0 greedy add useless elements).
    rng = np.random.default_rng(25)
    for _ in range(20):
        rows = [sorted(rng.choice(10, size=int(rng.integers(1, 6)), replace=False).tolist())
                for _ in range(14)]
        f = _forced_incremental(relax.WeightedCoverage(rows, weights=rng.uniform(0.1, 1.0, 10),
                                                       num_targets=10))
        problem = Problem(f, k=14, lam=0.0)
        w = torch.zeros(3, 14, dtype=F64)
        assert torch.equal(greedy_select(problem, w, 1.0),
                           greedy_select(problem, w, 1.0, incremental=False))


# ------------------------------------------------------------------------- lazy greedy
@pytest.mark.parametrize("refresh", [1, 3, 8])
def test_lazy_equals_eager_with_batched_refreshes(refresh, random_instance, random_costs):
    rng = np.random.default_rng(26)
    for j in range(30):
        kind = ("coverage", "probabilistic", "facility")[j % 3]
        integer = j % 2 == 0
        n = int(rng.integers(2, 40))
        inst = random_instance(kind, n, int(rng.integers(1, 30)), rng, integer=integer)
        problem = Problem(inst.f, k=int(rng.integers(1, n + 1)), lam=float(rng.choice([0.0, 1.0])))
        W = torch.from_numpy(random_costs(inst, rng, (4,), negative=j % 3 == 0))
        lazy = lazy_cost_scaled_greedy(problem, W, refresh=refresh)
        eager = greedy_select(problem, W, 2.0, incremental=False)
        assert torch.equal(lazy, eager), (kind, integer, n, W.tolist())


# ----------------------------------------------------------------------- local gains
def _points(n: int, rng: np.random.Generator, rows: int) -> torch.Tensor:
    x = rng.random((rows, n))
    x[x < 0.2] = 0.0
    x[x > 0.85] = 1.0
    return torch.from_numpy(x)


@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_gains_at_equals_gains_gathered(kind, random_instance):
    rng = np.random.default_rng(27)
    for _ in range(10):
        inst = random_instance(kind, int(rng.integers(1, 15)), int(rng.integers(1, 20)), rng)
        f = inst.f
        x = _points(f.n, rng, 4).requires_grad_()
        index = torch.from_numpy(rng.integers(0, f.n, (4, 3)))
        local = f.gains_at(x, index)
        full = f.gains(x).gather(-1, index)
        torch.testing.assert_close(local, full, rtol=1e-12, atol=1e-12)
        probe = torch.from_numpy(rng.standard_normal(local.shape))
        (g_local,) = torch.autograd.grad((local * probe).sum(), x)
        (g_full,) = torch.autograd.grad((full * probe).sum(), x)
        torch.testing.assert_close(g_local, g_full, rtol=1e-10, atol=1e-10)


def test_gains_at_with_probability_one_and_shapes():
    P = np.array([[1.0, 0.5, 0.0], [1.0, 0.0, 0.3], [0.0, 1.0, 1.0]])
    f = relax.ProbabilisticCoverage(P, [1.0, 2.0, 3.0])
    x = torch.tensor([[1.0, 0.5, 1.0], [0.0, 1.0, 0.2]], dtype=F64)
    index = torch.tensor([[0, 1, 2, 2], [2, 0, 1, 0]])
    torch.testing.assert_close(f.gains_at(x, index), f.gains(x).gather(-1, index))
    # One row and no batch; a batch of other shape falls back to gathering full gains.
    torch.testing.assert_close(f.gains_at(x[0], torch.tensor([1])), f.gains(x[0])[[1]])
    assert f.gains_at(x, torch.zeros((2, 0), dtype=torch.int64)).shape == (2, 0)
    with pytest.raises(IndexError, match="index"):
        f.gains_at(x, torch.tensor([[3], [0]]))
    with pytest.raises(TypeError, match="index"):
        f.gains_at(x, torch.tensor([[0.0], [1.0]]))


# ---------------------------------------------------------------------- gains VJPs
def _vjp_cases(rng: np.random.Generator) -> list[relax.SetFunction]:
    A = rng.random((9, 14)) < 0.35
    P = rng.uniform(0.1, 1.0, (9, 14)) * (rng.random((9, 14)) < 0.5)
    P[0, :3] = 1.0
    P[1, 1:4] = 1.0  # two certain detections of targets 1 and 2: two zero factors at x = 1
    S = rng.random((9, 6)) * (rng.random((9, 6)) < 0.6)
    table = np.sqrt(np.arange(1 << 5, dtype=np.float64))
    return [relax.WeightedCoverage(A, rng.uniform(0.5, 1.5, 14)),
            relax.ProbabilisticCoverage(P), relax.FacilityLocation(S),
            relax.TabularFunction(table)]


def _check_gains_vjp(f: relax.SetFunction, x0: torch.Tensor, rng: np.random.Generator
                     ) -> None:
    """``gains_vjp`` against ``gains`` and its autograd derivative at ``x0``."""
    gains, vjp = f.gains_vjp(x0)
    x = x0.clone().requires_grad_()
    ref = f.gains(x)
    torch.testing.assert_close(gains, ref.detach(), rtol=1e-12, atol=1e-12)
    v = torch.from_numpy(rng.standard_normal(ref.shape))
    (want,) = torch.autograd.grad(ref, x, v)
    torch.testing.assert_close(vjp(v), want, rtol=1e-9, atol=1e-9)
    assert not gains.requires_grad


def test_gains_vjp_matches_autograd_including_exact_ones():
    rng = np.random.default_rng(28)
    for f in _vjp_cases(rng):
        for x0 in (_points(f.n, rng, 3), torch.ones((2, f.n), dtype=F64),
                   torch.zeros(f.n, dtype=F64)):
            if isinstance(f, relax.WeightedCoverage) and x0.dim() == 2 and x0.shape[0] == 3:
                x0[0, :4] = 1.0  # several exact ones in a target: zero factors
            _check_gains_vjp(f, x0, rng)
    assert relax.WeightedCoverage.has_closed_form_vjp
    assert not relax.FacilityLocation.has_closed_form_vjp


@pytest.mark.parametrize("local", [False, True])  # zeros counted by products / locally
@pytest.mark.parametrize("m", [80, 3000])  # dense and CSR products
@pytest.mark.parametrize("rows", [1, 7, 40])
def test_weighted_coverage_vjp_with_many_exact_ones(rows, m, local, monkeypatch):
    rng = np.random.default_rng(33 + rows)
    f = relax.WeightedCoverage(rng.random((30, m)) < 0.15, rng.uniform(0.5, 2.0, m))
    monkeypatch.setattr(f, "local_zero_entries", 0 if local else 1 << 40)
    x0 = torch.from_numpy(rng.random((rows, 30)))
    x0[rng.random((rows, 30)) < 0.2] = 1.0  # targets with zero, one and several zero factors
    _check_gains_vjp(f, x0, rng)


def _count_row_products(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = RowProducts.gains_vjp
    monkeypatch.setattr(RowProducts, "gains_vjp",
                        lambda self, x: calls.append(1) or real(self, x))
    return calls


@pytest.mark.parametrize("rows", [1, 5])
def test_probabilistic_row_products_match_autograd_and_keep_trees_at_zero_factors(
        rows, monkeypatch):
    rng = np.random.default_rng(36 + rows)
    P = rng.uniform(0.05, 0.95, (12, 40)) * (rng.random((12, 40)) < 0.4)
    P[2, :5] = 1.0  # certain detections: factors 1 - x_2, zero at x_2 = 1
    weights = rng.uniform(0.5, 1.5, 40)
    weights[[3, 7]] = 0.0  # targets worth nothing (their 1 / a is never formed)
    f = relax.ProbabilisticCoverage(P, weights)
    monkeypatch.setattr(f, "row_product_entries", 1)  # batches row by row too
    calls = _count_row_products(monkeypatch)
    x0 = torch.from_numpy(rng.uniform(0.0, 1.0, (rows, 12)))
    x0[:, 0] = 1.0  # an element at 1 without p = 1: no zero factor
    x0[:, 2] = 1 - 1e-9  # p = 1 entries just short of a zero factor
    x0 = x0[0] if rows == 1 else x0
    _check_gains_vjp(f, x0, rng)
    assert len(calls) == rows  # every row through the products
    # The same values as the division-free trees.
    gains, vjp = f.gains_vjp(x0)
    tree_gains, tree_vjp = relax.coverage._TargetProducts._gains_vjp(f, x0)
    v = torch.from_numpy(rng.standard_normal(x0.shape))
    torch.testing.assert_close(gains, tree_gains, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(vjp(v), tree_vjp(v), rtol=1e-9, atol=1e-9)
    # A zero factor (p = 1 at x = 1) in any row: the trees, exact there.
    calls.clear()
    x1 = x0.clone()
    x1[..., 2] = 1.0
    _check_gains_vjp(f, x1, rng)
    assert not calls
    # Batches larger than nnz / row_product_entries keep the trees.
    monkeypatch.setattr(f, "row_product_entries", f.nnz)
    _check_gains_vjp(f, torch.from_numpy(rng.uniform(0.0, 0.9, (3, 12))), rng)
    assert not calls


def test_probabilistic_row_products_edge_cases(monkeypatch):
    calls = _count_row_products(monkeypatch)
    # No entries at all; an element covering nothing and a target nobody covers.
    empty = relax.ProbabilisticCoverage(np.zeros((3, 4)))
    gains, vjp = empty.gains_vjp(torch.rand(3, dtype=F64))
    assert torch.equal(gains, torch.zeros(3, dtype=F64))
    assert torch.equal(vjp(torch.ones(3, dtype=F64)), torch.zeros(3, dtype=F64))
    sparse = relax.ProbabilisticCoverage(np.array([[0.5, 0, 0], [0, 0, 0], [0.3, 0.9, 0]]))
    _check_gains_vjp(sparse, torch.tensor([0.2, 1.0, 1.0], dtype=F64), np.random.default_rng(0))
    assert len(calls) == 2  # both through the products
    # A probability that is 1 in float32 only: at x = 1 its factor is 0 there, so float32
    # keeps the trees while float64 takes the products; both agree with float64's values.
    near = relax.ProbabilisticCoverage(np.array([[1 - 1e-10, 0.4], [0.2, 0.7]]))
    x = torch.tensor([1.0, 0.3], dtype=F64)
    calls.clear()
    want_gains, want_vjp = near.gains_vjp(x)
    assert len(calls) == 1
    gains, vjp = near.gains_vjp(x.float())
    assert len(calls) == 1
    torch.testing.assert_close(gains.double(), want_gains, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(vjp(torch.ones(2)).double(), want_vjp(torch.ones(2, dtype=F64)),
                               rtol=1e-6, atol=1e-6)


def test_probabilistic_row_products_float32_at_scale():
    rng = np.random.default_rng(42)
    probs = sp.random(600, 3000, density=0.01, random_state=42, format="csr")
    probs.data = rng.uniform(0.05, 0.99, probs.nnz)
    f = relax.ProbabilisticCoverage(probs, rng.uniform(0.5, 2.0, 3000))
    x64 = torch.from_numpy(rng.uniform(0.0, 0.95, 600))
    x64[:10] = 1.0
    v64 = torch.from_numpy(rng.standard_normal(600))
    want_gains, want_vjp = relax.coverage._TargetProducts._gains_vjp(f, x64)
    gains, vjp = f.gains_vjp(x64.float())
    torch.testing.assert_close(gains.double(), want_gains, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(vjp(v64.float()).double(), want_vjp(v64), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, True)])
def test_fused_dcsg_on_probabilistic_rows_equals_the_recorded_unroll(hard, noise,
                                                                     monkeypatch):
    # Batch 1 and a batch evaluated row by row (row products), against autograd of the
    # bucket formula; P has certain detections, so saturated steps meet zero factors.
    rng = np.random.default_rng(43)
    P = rng.uniform(0.1, 1.0, (9, 25)) * (rng.random((9, 25)) < 0.4)
    P[1, 0] = 1.0
    f = relax.ProbabilisticCoverage(P)
    monkeypatch.setattr(f, "row_product_entries", 1)
    calls = _count_row_products(monkeypatch)
    problem = Problem(f, k=4, lam=0.8)
    single = f.gains(torch.zeros(9, dtype=F64))
    for W in (torch.from_numpy(rng.uniform(0.1, 0.9, 9)) * single,
              torch.from_numpy(rng.uniform(0.1, 0.9, (3, 9))) * single):
        for tau in (0.05, 0.7):
            _check_fused_against_unroll(problem, W, tau, hard, noise, rng)
    assert calls


def test_gains_vjp_float32_near_one():
    rng = np.random.default_rng(29)
    f = relax.WeightedCoverage(rng.random((8, 20)) < 0.4)
    x0 = torch.full((2, 8), 1 - 2**-20, dtype=torch.float32)
    x0[1, ::2] = 0.3
    _, vjp = f.gains_vjp(x0)
    x = x0.double().requires_grad_()
    v = torch.ones(2, 8, dtype=F64)
    (want,) = torch.autograd.grad(f.gains(x), x, v)
    torch.testing.assert_close(vjp(v.float()).double(), want, rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------- hand-differentiated D-CSG
def _dcsg_problem(rng: np.random.Generator, kind: str) -> tuple[Problem, torch.Tensor]:
    n = 9
    if kind == "coverage":
        f = relax.WeightedCoverage(rng.random((n, 25)) < 0.3, rng.uniform(0.5, 1.5, 25))
    elif kind == "probabilistic":
        P = rng.uniform(0.1, 1.0, (n, 25)) * (rng.random((n, 25)) < 0.4)
        P[1, 0] = 1.0
        f = relax.ProbabilisticCoverage(P)
    else:
        f = relax.FacilityLocation(rng.random((n, 7)))
    single = f.gains(torch.zeros(n, dtype=F64))
    W = torch.from_numpy(rng.uniform(0.1, 0.9, (3, n))) * single
    return Problem(f, k=4, lam=0.8), W


@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "facility"])
@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_fused_dcsg_equals_the_recorded_unroll(kind, hard, noise):
    rng = np.random.default_rng(30)
    problem, W = _dcsg_problem(rng, kind)
    for tau in (0.05, 0.7):
        _check_fused_against_unroll(problem, W, tau, hard, noise, rng)


def _check_fused_against_unroll(problem: Problem, W: torch.Tensor, tau: float, hard: bool,
                                noise: bool, rng: np.random.Generator,
                                compiled: bool = False) -> None:
    """The hand-differentiated D-CSG (``compiled``: the kernels of solvers.dcsg_fused)
    against the recorded :func:`unroll`: values and gradients along a random probe."""
    solver = make("dcsg", problem, tau=tau, hard=hard, noise=noise, seed=3, fused=compiled)
    w = W.clone().requires_grad_()
    assert solver.plan(w) == ("fused" if compiled else "torch")
    x = solver(w)
    assert x.grad_fn is not None
    # A solver seeded alike draws the same noise as the call above.
    solver_ref = make("dcsg", problem, tau=tau, hard=hard, noise=noise, seed=3)
    w_ref = W.clone().requires_grad_()
    x_ref = unroll(problem, w_ref, tau, hard, solver_ref._noise(W) if noise else None)
    torch.testing.assert_close(x, x_ref, rtol=1e-12, atol=1e-12)
    probe = torch.from_numpy(rng.standard_normal(x.shape))
    (g,) = torch.autograd.grad((x * probe).sum(), w)
    (g_ref,) = torch.autograd.grad((x_ref * probe).sum(), w_ref)
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-9)


def test_fused_dcsg_double_backward_and_no_grad_paths():
    rng = np.random.default_rng(31)
    problem, W = _dcsg_problem(rng, "coverage")
    solver = make("dcsg", problem, tau=1.0, noise=False)
    w = W[:1].clone().requires_grad_()
    assert torch.autograd.gradgradcheck(lambda v: solver(v), (w,), eps=1e-6, atol=1e-5)
    with torch.no_grad():
        quiet = solver(W)
    assert quiet.grad_fn is None
    torch.testing.assert_close(quiet, solver(W.clone().requires_grad_()).detach())
    # Monte Carlo gains differ per call: recorded by autograd, never hand-differentiated.
    mc = Problem(relax.MonteCarlo(problem.f, samples=64, generator=0), k=3, lam=0.8)
    recorded = make("dcsg", mc, tau=1.0, noise=False)
    assert recorded.plan(W) == "recorded"
    x = recorded(W.clone().requires_grad_())
    assert x.grad_fn is not None


@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_dcsg_in_blocks_of_rows_equals_one_block(kind, monkeypatch):
    rng = np.random.default_rng(32)
    problem, _ = _dcsg_problem(rng, kind)
    f = problem.f
    single = f.gains(torch.zeros(f.n, dtype=F64))
    W = torch.from_numpy(rng.uniform(0.1, 0.9, (2, 5, f.n))) * single  # 10 rows, 2-D batch
    probe = torch.from_numpy(rng.standard_normal(W.shape))

    def run() -> tuple[torch.Tensor, torch.Tensor]:
        solver = make("dcsg", problem, tau=0.3, noise=True, seed=5)
        w = W.clone().requires_grad_()
        x = solver(w)
        (g,) = torch.autograd.grad((x * probe).sum(), w)
        return x, g

    whole = run()
    assert f.block_rows(W) >= 10
    # Blocks of 3 rows (the last one short): same noise, same values and gradients.
    if kind == "coverage":
        monkeypatch.setattr(type(f), "min_block_rows", 1)
        width = len(f._segments.covered) + f.n
        monkeypatch.setattr(type(f), "block_operand_entries", 3 * width + width // 2)
    else:
        monkeypatch.setattr(type(f), "block_entries", 3 * f._segments.padded_size())
    assert f.block_rows(W) == 3
    blocked = run()
    for a, b in zip(whole, blocked, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    assert f.block_rows(torch.empty(0, device="meta")) is None  # no blocking off the CPU
    assert relax.FacilityLocation(np.ones((2, 2))).block_rows(W) is None


def test_weighted_coverage_blocks_by_operand_size_not_padded_entries():
    # 100 elements, each covering 40 of 2,000 targets: (m' + n) x rows entries per block.
    rng = np.random.default_rng(33)
    f = relax.WeightedCoverage([rng.choice(2000, 40, replace=False) for _ in range(100)],
                               num_targets=2000)
    width = len(f._segments.covered) + f.n
    like = torch.zeros(5, f.n)
    assert f.block_rows(like) == max(32, f.block_operand_entries // width)
    # The trees' rule counts padded entries: far fewer rows than the products need.
    trees_rule = relax.coverage._TargetProducts.block_rows(f, like)
    assert trees_rule < f.block_rows(like)
    # A huge instance still gets the floor of 32 rows, never a block of 1 or 2.
    wide = relax.WeightedCoverage([[i] for i in range(40_000)])  # 2^20 // 80,000 = 13
    assert wide.block_rows(like) == 32
    assert f.block_rows(torch.empty(0, device="meta")) is None


# ----------------------------------------------------------------- unchecked points
def test_check_false_skips_value_checks_only():
    f = relax.WeightedCoverage([[0, 1], [1, 2], [2]])
    bad = torch.tensor([0.5, 2.0, float("nan")], dtype=F64)
    for method in (f.gains, f.multilinear):
        with pytest.raises(ValueError, match="x"):
            method(bad)
        method(bad, check=False)  # the caller vouches for its points
        with pytest.raises(ValueError, match="shape"):
            method(torch.zeros(4, dtype=F64), check=False)
    with pytest.raises(ValueError, match="x"):
        f.gains_at(bad, torch.tensor([0]))
    f.gains_at(bad, torch.tensor([0]), check=False)
    # Lists and integer tensors still go through the full conversion.
    torch.testing.assert_close(f.gains([0, 1, 0], check=False), f.gains(torch.tensor([0., 1, 0])))


# ------------------------------------------------------------------- sparse products
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, F64])
def test_sparse_operator_kernels_agree(dtype):
    rng = np.random.default_rng(32)
    for shape, nnz in (((6, 9), 20), ((300, 400), 900)):  # dense and CSR (or COO) kernels
        rows = rng.integers(0, shape[0], nnz)
        cols = rng.integers(0, shape[1], nnz)
        keep = np.unique(rows * shape[1] + cols, return_index=True)[1]
        rows, cols, vals = rows[keep], cols[keep], rng.random(keep.size)
        op = SparseOperator(rows, cols, vals, shape)
        dense = torch.zeros(shape, dtype=F64)
        dense[rows, cols] = torch.from_numpy(vals)
        x = torch.from_numpy(rng.random((shape[1], 3)))
        got = op.apply(x.to(dtype)).double()
        tol = 1e-2 if dtype == torch.float16 else 1e-5
        torch.testing.assert_close(got, dense @ x, rtol=tol, atol=tol)
        torch.testing.assert_close(op.transposed.apply(x[:, :1].new_ones(shape[0], 2)).double(),
                                   dense.T @ torch.ones(shape[0], 2, dtype=F64), rtol=tol,
                                   atol=tol)
    t = torch.rand(400, 1, dtype=F64, requires_grad=True)
    assert torch.autograd.gradgradcheck(lambda v: op.matmul(v) ** 2, (t,))
    assert op.apply(torch.zeros(400, 0, dtype=F64)).shape == (300, 0)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("weighted", [False, True])
def test_wide_blocks_use_embedding_bag_and_agree_with_the_dense_product(dtype, weighted,
                                                                        monkeypatch):
    rng = np.random.default_rng(35)
    shape = (700, 150)  # 10^5 entries: above the dense size; rows 600.. are empty
    rows, cols = rng.integers(0, 600, 3000), rng.integers(0, shape[1], 3000)
    keep = np.unique(rows * shape[1] + cols, return_index=True)[1]
    rows, cols = rows[keep], cols[keep]
    vals = rng.uniform(0.5, 2.0, keep.size) if weighted else np.ones(keep.size)
    op = SparseOperator(rows, cols, vals, shape)
    dense = torch.zeros(shape, dtype=F64)
    dense[rows, cols] = torch.from_numpy(vals)
    bags = []
    real = torch.nn.functional.embedding_bag
    monkeypatch.setattr(torch.nn.functional, "embedding_bag",
                        lambda *a, **k: bags.append(k["per_sample_weights"]) or real(*a, **k))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for columns in (1, 16, 32, 100):
        x = torch.from_numpy(rng.standard_normal((shape[1], columns)))
        calls = len(bags)
        got = op.apply(x.to(dtype))
        assert got.dtype == dtype and got.shape == (shape[0], columns)
        torch.testing.assert_close(got.double(), dense @ x, rtol=tol, atol=tol)
        assert len(bags) - calls == (columns >= 32)  # only wide blocks take the bags
        back = torch.from_numpy(rng.standard_normal((shape[0], columns)))
        torch.testing.assert_close(op.transposed.apply(back.to(dtype)).double(), dense.T @ back,
                                   rtol=tol, atol=tol)
        assert torch.equal(got[600:], torch.zeros_like(got[600:]))
    # Unit values multiply unweighted (no per-entry weights read).
    assert all((w is None) != weighted for w in bags)


def test_half_precision_gains_use_the_fallback_kernel():
    rng = np.random.default_rng(33)
    f = relax.WeightedCoverage(rng.random((40, 2000)) < 0.05)
    x = torch.rand(2, 40, dtype=F64) * 0.5
    torch.testing.assert_close(f.gains(x.half()).double(), f.gains(x), rtol=2e-2, atol=0.5)
    torch.testing.assert_close(f.gains(x.bfloat16()).double(), f.gains(x), rtol=5e-2, atol=2.0)


# ------------------------------------------------------------ bucket tables and sums
def test_merged_and_fine_buckets_agree():
    # Degrees 1..9: narrow classes are merged for single rows and kept apart for batches.
    rng = np.random.default_rng(34)
    rows = [[u for u in range(60) if rng.random() < 0.08 + 0.1 * (u % 9) / 9]
            for _ in range(12)]
    for f in (relax.WeightedCoverage(rows, rng.uniform(0.5, 1.5, 60), num_targets=60),
              relax.ProbabilisticCoverage(np.where(
                  relax.WeightedCoverage(rows, num_targets=60).matrix().toarray() > 0,
                  rng.uniform(0.1, 0.9, (12, 60)), 0.0))):
        seg = f._segments
        assert seg.fine_buckets is not seg.buckets
        assert seg.buckets_for(1)[0] == "m" and seg.buckets_for(4096)[0] == "f"
        x = torch.from_numpy(rng.random((300, 12)))
        x[:, :2] = 1.0
        batched = f.gains(x), f.multilinear(x)
        single = (torch.stack([f.gains(r) for r in x[:3]]),
                  torch.stack([f.multilinear(r) for r in x[:3]]))
        for a, b in zip(batched, single, strict=True):
            torch.testing.assert_close(a[:3], b, rtol=1e-12, atol=1e-12)
        g_many, vjp_many = f.gains_vjp(x)
        g_one, vjp_one = f.gains_vjp(x[:1])
        torch.testing.assert_close(g_many[:1], g_one, rtol=1e-12, atol=1e-12)
        v = torch.ones_like(x)
        torch.testing.assert_close(vjp_many(v)[:1], vjp_one(v[:1]), rtol=1e-10, atol=1e-10)


def test_weighted_coverage_sparse_path_float32_accuracy_at_scale():
    # The batch-1 path forms P_u = exp(A^T log(1 - x)) through CSR products (not the
    # dense fallback of small matrices): float32 stays within 1e-5 of float64.
    rng = np.random.default_rng(41)
    n, m = 600, 3000
    f = relax.WeightedCoverage(sp.random(n, m, density=0.01, random_state=41) != 0,
                               rng.uniform(0.5, 2.0, m))
    x64 = torch.from_numpy(rng.uniform(0.0, 0.9, (1, n)))
    x64[0, :10] = 1.0
    v64 = torch.from_numpy(rng.standard_normal((1, n)))
    want_gains, want_vjp = f.gains_vjp(x64)
    gains, vjp = f.gains_vjp(x64.float())
    assert not torch.isnan(gains).any()
    torch.testing.assert_close(gains.double(), want_gains, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(vjp(v64.float()).double(), want_vjp(v64), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(want_gains, f.gains(x64), rtol=1e-12, atol=1e-12)
