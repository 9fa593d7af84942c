"""WeightedCoverage (relax.coverage, with the target-products machinery it shares with
ProbabilisticCoverage): closed forms and O(nnz) memory at a million incidences, the
incremental greedy state against full re-evaluation, local gains, the closed-form gains
VJP, blocks of rows, the half-precision and float32 kernels."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from dcsg_checks import _dcsg_problem
from relax_checks import _check_gains_vjp, _points_with_exact_ends
from relax_reference import _random_incidence

import relax
from relax import WeightedCoverage
from relax._kernels.coverage_state import CoverageGreedyState
from relax.base import GreedyState
from solvers import Problem, make
from solvers.discrete import greedy_select

F64 = torch.float64


# -------------------------------------------------------------------------------- scale
def test_weighted_coverage_at_a_million_incidences():
    n, m, nnz = 10_000, 100_000, 1_000_000
    incidence = _random_incidence(n, m, nnz, seed=0)
    weights = np.random.default_rng(1).random(m)
    f = WeightedCoverage(incidence, weights)
    assert f.nnz == nnz
    # The largest per-row intermediate is a padded copy of the entries: O(nnz), never n * m.
    assert f._segments.padded_size() <= 2 * nnz
    x = torch.rand(1, n, dtype=F64, generator=torch.Generator().manual_seed(2))
    x = (0.05 * x).requires_grad_()
    value = f.multilinear(x)
    gains = f.gains(x)
    (value.sum() + (gains * torch.linspace(0, 1, n, dtype=F64)).sum()).backward()
    assert value.shape == (1,) and gains.shape == (1, n)
    assert torch.isfinite(x.grad).all()
    # Spot-check against the closed form F = sum_u a_u (1 - prod (1 - x_i)) in numpy.
    xs = x.detach().numpy()[0]
    log_miss = sp.csr_array(incidence).T @ np.log1p(-xs)
    np.testing.assert_allclose(float(value.detach()), weights @ (1 - np.exp(log_miss)),
                               rtol=1e-10)
    # gains_j = sum_{u in T_j} a_u P_u (the closed form of the design notes).
    P = np.exp(log_miss)
    np.testing.assert_allclose(gains.detach().numpy()[0], incidence @ (weights * P), rtol=1e-9)


_MEMORY_PROBE = """
import json, resource, sys
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
from relax_reference import _random_incidence
from relax import WeightedCoverage
kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
incidence = _random_incidence(10_000, 100_000, 1_000_000, seed=0)
f = WeightedCoverage(incidence, np.random.default_rng(1).random(100_000))
x = (0.05 * torch.rand(1, 10_000, dtype=torch.float64)).requires_grad_()
(f.multilinear(x).sum() + f.gains(x).sum()).backward()
grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - kib) * 1024
print(json.dumps({"grew": grew}))
"""


def test_weighted_coverage_memory_at_a_million_incidences_in_a_fresh_process():
    # A fresh interpreter: the peak RSS of a shared test worker says nothing about this
    # function (its high-water mark may come from any earlier test).
    here = str(Path(__file__).resolve().parent)
    out = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, here], capture_output=True,
                         text=True, timeout=300, check=False,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr
    grew = json.loads(out.stdout.strip().splitlines()[-1])["grew"]
    assert grew < 2 * 2**30, f"peak memory grew by {grew / 2**30:.2f} GiB"


# ------------------------------------------------------------------- incremental greedy
GREEDY_MODES = [  # (cost_scale, distorted, stop): CSG, naive greedy, distorted greedy
    (2.0, False, True), (1.0, False, True), (1.0, True, False)]


def _tuned(f: relax.SetFunction, **cutoffs: int) -> relax.SetFunction:
    """``f`` with some cut-offs of its kernel plan replaced (on this instance only)."""
    f.tuning = dataclasses.replace(f.tuning, **cutoffs)
    return f


def _forced_incremental(f: relax.SetFunction) -> relax.SetFunction:
    # The coverage state switches on above size cut-offs; tests use small instances. The
    # torch loop over it, not the compiled greedy (tests/relax/_kernels compares those).
    f = _tuned(f, greedy_incremental_entries=0, greedy_incremental_min_elements=0,
               greedy_compiled_min_elements=1 << 40)
    assert f.plan((1, f.n), torch.float64, torch.device("cpu")).greedy == "incremental"
    return f


def _coverage_cases(random_instance, rng: np.random.Generator, count: int):
    for j in range(count):
        kind = ("coverage", "probabilistic")[j % 2]
        integer = j % 3 != 0
        n = int(rng.integers(2, 30))
        inst = random_instance(kind, n, int(rng.integers(1, 40)), rng, integer=integer)
        yield inst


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


@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_reevaluated_state_settles_from_canonical_sums(kind, random_instance):
    """The re-evaluated state: full-evaluation gains, an honest rounding bound, and
    canonical sums that agree with them (exact for plain integer coverage)."""
    from relax._kernels.coverage_state import ReevaluatedCoverageState

    rng = np.random.default_rng(25)
    for integer in (True, False):
        inst = random_instance(kind, 12, 30, rng, integer=integer)
        like = torch.zeros((3, inst.f.n), dtype=F64)
        state = inst.f.greedy_state(like, incremental=False)
        assert isinstance(state, ReevaluatedCoverageState)
        assert state.exact == (integer and kind == "coverage")
        assert (state.tolerance() == 0) == state.exact
        for _ in range(5):
            free = torch.rand(3, inst.f.n, dtype=F64).masked_fill(state.mask.bool(), -1.0)
            state.add(free.argmax(-1), torch.rand(3) < 0.8)
            torch.testing.assert_close(state.gains, inst.f.gains(state.mask), rtol=0, atol=0)
            if not state.exact:
                every = torch.arange(inst.f.n).expand(3, inst.f.n)
                gap = (state.gains_exact_at(every) - state.gains).abs().max()
                assert gap <= state.tolerance()


def test_exact_ties_at_other_positions_go_to_the_lowest_index():
    """Elements 1 and 2 have equal remaining terms at other entry positions, which a full
    evaluation (vectorized CSR sums) can round apart: both greedy states pick element 1."""
    rounded_apart = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        # Element 0 (heavy targets 0..19) is picked first; then 1 and 2 both add exactly
        # the weights of 20..39, but 2's entries sit among ten that 0 already covers.
        weights = np.concatenate([rng.uniform(5.0, 6.0, 20), rng.uniform(0.1, 1.0, 20)])
        targets = [list(range(20)), list(range(20, 40)),
                   sorted(set(range(20, 40)) | set(range(0, 20, 2)))]
        f = WeightedCoverage(targets, weights=weights)
        gains = f.gains(torch.tensor([1.0, 0.0, 0.0], dtype=F64))
        rounded_apart += int(gains[1] != gains[2])
        problem = Problem(f, k=2, lam=0.0)
        for incremental in (True, False):
            x = make("csg", problem, incremental=incremental)(torch.zeros(3, dtype=F64))
            assert x.tolist() == [1.0, 1.0, 0.0], (seed, incremental)
    assert rounded_apart >= 1  # the instances do exercise a rounded-apart tie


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


# -------------------------------------------------------------------------- local gains
@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_gains_at_equals_gains_gathered(kind, random_instance):
    rng = np.random.default_rng(27)
    for _ in range(10):
        inst = random_instance(kind, int(rng.integers(1, 15)), int(rng.integers(1, 20)), rng)
        f = inst.f
        x = _points_with_exact_ends(f.n, rng, 4).requires_grad_()
        index = torch.from_numpy(rng.integers(0, f.n, (4, 3)))
        local = f.gains_at(x, index)
        full = f.gains(x).gather(-1, index)
        torch.testing.assert_close(local, full, rtol=1e-12, atol=1e-12)
        probe = torch.from_numpy(rng.standard_normal(local.shape))
        (g_local,) = torch.autograd.grad((local * probe).sum(), x)
        (g_full,) = torch.autograd.grad((full * probe).sum(), x)
        torch.testing.assert_close(g_local, g_full, rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- gains VJPs
@pytest.mark.parametrize("local", [False, True])  # zeros counted by products / locally
@pytest.mark.parametrize("m", [80, 3000])  # dense and CSR products
@pytest.mark.parametrize("rows", [1, 7, 40])
def test_weighted_coverage_vjp_with_many_exact_ones(rows, m, local):
    rng = np.random.default_rng(33 + rows)
    f = relax.WeightedCoverage(rng.random((30, m)) < 0.15, rng.uniform(0.5, 2.0, m))
    f = _tuned(f, local_zero_entries=0 if local else 1 << 40)
    plan = f.plan((rows, 30), torch.float64, torch.device("cpu"))
    assert plan.zero_counts == ("local" if local else "products")
    x0 = torch.from_numpy(rng.random((rows, 30)))
    x0[rng.random((rows, 30)) < 0.2] = 1.0  # targets with zero, one and several zero factors
    _check_gains_vjp(f, x0, rng)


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


def test_half_precision_gains_use_the_fallback_kernel():
    rng = np.random.default_rng(33)
    f = relax.WeightedCoverage(rng.random((40, 2000)) < 0.05)
    x = torch.rand(2, 40, dtype=F64) * 0.5
    torch.testing.assert_close(f.gains(x.half()).double(), f.gains(x), rtol=2e-2, atol=0.5)
    torch.testing.assert_close(f.gains(x.bfloat16()).double(), f.gains(x), rtol=5e-2, atol=2.0)


# ----------------------------------------------------------------------- blocks of rows
@pytest.mark.parametrize("kind", ["coverage", "probabilistic"])
def test_dcsg_in_blocks_of_rows_equals_one_block(kind):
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
        width = len(f._segments.covered) + f.n
        _tuned(f, sparse_min_block_rows=1, sparse_block_entries=3 * width + width // 2)
    else:
        _tuned(f, tree_block_entries=3 * f._segments.padded_size())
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
    assert f.block_rows(like) == max(32, f.tuning.sparse_block_entries // width)
    # The trees' rule counts padded entries: far fewer rows than the products need.
    trees_rule = relax._target_products._TargetProducts._plan(f, (5, f.n), like.dtype,
                                                      like.device).block_rows
    assert trees_rule < f.block_rows(like)
    # A huge instance still gets the floor of 32 rows, never a block of 1 or 2.
    wide = relax.WeightedCoverage([[i] for i in range(40_000)])  # 2^20 // 80,000 = 13
    assert wide.block_rows(like) == 32
    assert f.block_rows(torch.empty(0, device="meta")) is None
