"""D-CSG against the seed's definition, CSG, gradcheck and the seed's comparison; its
hand-differentiated engine against the recorded unroll, and the routing between the
engines (the compiled kernels themselves: test_dcsg_fused.py)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from dcsg_checks import (
    _check_fused_against_unroll,
    _dcsg_problem,
    _grouped_problem,
    _instance,
    _random_groups,
)

import relax
from relax import MonteCarlo, ProbabilisticCoverage, TabularFunction, WeightedCoverage
from solvers import Problem, dcsg_fused, make
from solvers.dcsg import fused_obstacle, fused_planned, gumbel_noise, unroll

# numba is a required dependency; these skips only fire where it fails to import
# (an unsupported platform), where D-CSG runs its torch path and there is nothing to test.
NO_NUMBA = "numba is not importable here, so the compiled kernels cannot run"

F64 = torch.float64


def coverage_instance(rng: np.random.Generator, n: int = 15, m: int = 60, k: int = 5,
                      lam: float = 1.0, density: float = 0.15) -> tuple[Problem, torch.Tensor]:
    """Random weighted coverage with costs a random fraction of each singleton value."""
    A = rng.random((n, m)) < density
    a = rng.uniform(0.5, 1.5, m)
    f = WeightedCoverage(A, a)
    single = f.gains(torch.zeros(n, dtype=F64))
    w = torch.from_numpy(rng.uniform(0.2, 0.8, n)) * single + 0.05
    return Problem(f, k=k, lam=lam), w


def csg_trajectory(problem: Problem, w: np.ndarray) -> tuple[set[int], float]:
    """Plain-loop CSG from f.value; returns the set and the smallest top-two gap seen."""
    n, lam = problem.n, problem.lam
    value = lambda S: float(problem.f.value(torch.tensor(  # noqa: E731
        [1.0 if i in S else 0.0 for i in range(n)], dtype=F64)))
    S: set[int] = set()
    min_gap = np.inf
    for _ in range(min(problem.k, n)):
        base = value(S)
        scores = [(value(S | {e}) - base - 2 * lam * w[e], e) for e in range(n) if e not in S]
        options = sorted([s for s, _ in scores] + [0.0], reverse=True)
        min_gap = min(min_gap, options[0] - options[1])
        best, e = max(scores, key=lambda t: (t[0], -t[1]))
        if best <= 0:
            break
        S.add(e)
    return S, min_gap


def test_low_temperature_reproduces_csg_on_500_instances() -> None:
    rng = np.random.default_rng(1)
    agree_clear = total_clear = agree_all = 0
    trials = 500
    for t in range(trials):
        lam = [0.0, 0.5, 1.0, 3.0][t % 4]
        problem, w = coverage_instance(rng, n=8, m=30, k=int(rng.integers(1, 6)), lam=lam)
        S, gap = csg_trajectory(problem, w.numpy())
        x = make("dcsg", problem, tau=1e-3, noise=False)(w)
        chosen = set(torch.nonzero(x >= 0.5).flatten().tolist())
        agree_all += chosen == S
        if gap > 1e-2:
            total_clear += 1
            agree_clear += chosen == S
            assert chosen == S, (t, chosen, S)
    assert total_clear >= 0.8 * trials
    assert agree_all >= 0.95 * trials


def test_zero_temperature_limit_matches_csg_on_a_batch() -> None:
    rng = np.random.default_rng(2)
    problem, w = coverage_instance(rng)
    W = w * torch.from_numpy(rng.uniform(0.5, 1.5, (64, problem.n)))
    x = make("dcsg", problem, tau=1e-4, noise=False)(W)
    csg = make("csg", problem)(W)
    assert torch.isfinite(x).all()
    close = ((x >= 0.5).to(F64) == csg).all(-1).double().mean()
    assert close >= 0.95


def test_definition_by_hand_on_the_seed_table() -> None:
    # One explicit unrolled step against softmax arithmetic written out.
    f = TabularFunction.seed_example()
    problem = Problem(f, k=2, lam=1.0)
    w = torch.tensor([2.0, 3.0, 1.0], dtype=F64)
    tau = 4.0
    s = torch.zeros(3, dtype=F64)
    for _ in range(2):
        S = [i for i in range(3)]
        gains = []
        for j in S:
            up = s.clone()
            up[j] = 1.0
            gains.append(float(f.multilinear(up) - f.multilinear(s)) - 2 * w[j] * (1 - s[j]))
        logits = torch.tensor([*gains, 0.0], dtype=F64) / tau
        p = torch.exp(logits - logits.max())
        p = p / p.sum()
        s = s + p[:3] * (1 - s)
    x = make("dcsg", problem, tau=tau, noise=False)(w)
    torch.testing.assert_close(x, s, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "tabular"])
def test_gradcheck_float64_tau_one(kind: str) -> None:
    rng = np.random.default_rng(3)
    n = 5
    if kind == "coverage":
        f = WeightedCoverage(rng.random((n, 12)) < 0.4, rng.uniform(0.5, 1.5, 12))
    elif kind == "probabilistic":
        P = rng.random((n, 10)) * (rng.random((n, 10)) < 0.6)
        P[0, 0] = 1.0
        f = ProbabilisticCoverage(P)
    else:
        vals = [np.sqrt(sum(1.0 + i for i in range(n) if b >> i & 1)) for b in range(1 << n)]
        f = TabularFunction(vals)
    problem = Problem(f, k=3, lam=0.7)
    w = torch.from_numpy(rng.uniform(0.1, 1.0, (2, n))).requires_grad_()
    solver = make("dcsg", problem, tau=1.0, noise=False)
    assert torch.autograd.gradcheck(solver, (w,))


def test_noise_reproducible_with_seed_and_generator() -> None:
    rng = np.random.default_rng(4)
    problem, w = coverage_instance(rng)
    W = w.repeat(4, 1)

    def run(**opts: object) -> tuple[torch.Tensor, torch.Tensor]:
        wr = W.clone().requires_grad_()
        x = make("dcsg", problem, tau=0.5, **opts).train()(wr)
        (x * torch.arange(problem.n, dtype=F64)).sum().backward()
        return x.detach(), wr.grad

    x1, g1 = run(seed=7)
    x2, g2 = run(seed=7)
    assert torch.equal(x1, x2) and torch.equal(g1, g2)
    x3, g3 = run(seed=torch.Generator().manual_seed(11))
    x4, g4 = run(seed=torch.Generator().manual_seed(11))
    assert torch.equal(x3, x4) and torch.equal(g3, g4)
    x5, _ = run(seed=8)
    assert not torch.equal(x1, x5)
    # Rows of one batch get independent noise.
    assert not torch.equal(x1[0], x1[1])


def test_noise_follows_train_and_eval_mode() -> None:
    rng = np.random.default_rng(5)
    problem, w = coverage_instance(rng)
    solver = make("dcsg", problem, tau=0.5, seed=0)
    solver.eval()
    a, b = solver(w), solver(w)
    assert torch.equal(a, b)
    solver.train()
    c, d = solver(w), solver(w)
    assert not torch.equal(c, d)
    forced = make("dcsg", problem, tau=0.5, noise=True, seed=0).eval()
    assert not torch.equal(forced(w), forced(w))
    quiet = make("dcsg", problem, tau=0.5, noise=False).train()
    assert torch.equal(quiet(w), a)


def test_gradient_sign_own_cost_lowers_own_output() -> None:
    rng = np.random.default_rng(6)
    diag = []
    for _ in range(100):
        problem, w = coverage_instance(rng, n=10, m=40)
        w = w.clone().requires_grad_()
        x = make("dcsg", problem, tau=0.5, noise=False)(w)
        selected = torch.nonzero(x.detach() >= 0.5).flatten()
        jac = torch.autograd.functional.jacobian(
            lambda v, p=problem: make("dcsg", p, tau=0.5, noise=False)(v), w.detach())
        diag.extend(jac.diagonal()[selected].tolist())
    assert len(diag) > 50
    assert np.mean(diag) < 0
    assert np.mean(np.asarray(diag) <= 1e-12) > 0.9


def test_seed_algorithm_comparison_dcsg_close_to_csg() -> None:
    """The seed's E1: relaxed(D-CSG)/value(CSG) at the default tau in eval mode."""
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(200):
        problem, w = coverage_instance(rng)
        csg = problem.value(make("csg", problem)(w), w)
        if csg <= 0:
            continue
        x = make("dcsg", problem).eval()(w)
        ratios.append(float(problem.relaxed(x, w) / csg))
    assert len(ratios) >= 190
    assert np.mean(ratios) >= 0.97


def test_hard_mode_is_binary_forward_and_soft_backward() -> None:
    rng = np.random.default_rng(8)
    problem, w = coverage_instance(rng)
    w = w.clone().requires_grad_()
    x = make("dcsg", problem, tau=0.5, hard=True, noise=False)(w)
    assert set(x.detach().unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(x.detach(), make("csg", problem)(w.detach()))
    (-problem.relaxed(x, w)).backward()
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0


@pytest.mark.parametrize("tau", [1e-4, 1e-2, 10.0])
def test_finite_outputs_and_gradients_down_to_tiny_tau(tau: float) -> None:
    rng = np.random.default_rng(9)
    problem, w = coverage_instance(rng)
    W = (w * torch.from_numpy(rng.uniform(0.5, 1.5, (16, problem.n)))).requires_grad_()
    for noise in (False, True):
        x = make("dcsg", problem, tau=tau, noise=noise, seed=0)(W)
        assert torch.isfinite(x).all()
        grad, = torch.autograd.grad(-problem.relaxed(x, W).sum(), W)
        assert torch.isfinite(grad).all()
        assert (x >= 0).all() and (x <= 1 + 1e-9).all() and (x.sum(-1) <= problem.k + 1e-9).all()


@pytest.mark.parametrize("fused", [True, False])
def test_an_overflowing_gradient_is_an_error_not_nan(fused: bool) -> None:
    # Flat gains (every element covers 30 of 3000 targets) keep each step's softmax wide,
    # so the straight-through chain over 50 steps grows to about 5e40 in float64: past
    # float32's range, where it used to come back as NaN in every coordinate.
    rng = np.random.default_rng(1)
    n, m, per = 300, 3000, 30
    cols = np.stack([rng.choice(m, per, replace=False) for _ in range(n)])
    incidence = sp.csr_array((np.ones(n * per), (np.repeat(np.arange(n), per),
                                                 cols.ravel())), shape=(n, m))
    problem = Problem(WeightedCoverage(incidence, rng.uniform(0, 1, m)), k=50, lam=1.0)
    w = torch.from_numpy(rng.uniform(0, 0.5, n))
    probe = torch.from_numpy(rng.standard_normal(n))
    solver = make("dcsg", problem, tau=0.1, hard=True, noise=False, fused=fused)
    leaf = w.detach().requires_grad_()
    (solver(leaf) * probe).sum().backward()
    assert torch.isfinite(leaf.grad).all() and leaf.grad.abs().max() > 1e39
    leaf = w.float().requires_grad_()
    with pytest.raises(FloatingPointError, match=r"overflowed torch\.float32.*hard=False"):
        (solver(leaf) * probe.float()).sum().backward()


def test_gumbel_noise_finite_at_exact_zero_and_one() -> None:
    for dtype in (torch.float16, torch.bfloat16, torch.float32, F64):
        g = gumbel_noise(torch.tensor([0.0, 1.0, 0.5], dtype=dtype))
        assert torch.isfinite(g).all(), dtype


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_inputs(dtype: torch.dtype) -> None:
    rng = np.random.default_rng(10)
    problem, w = coverage_instance(rng)
    x = make("dcsg", problem, tau=0.1, noise=False)(w.to(dtype))
    assert x.dtype == dtype and torch.isfinite(x).all()
    # Same (rounded) costs in float64: what is left is float32 compute + output rounding.
    ref = make("dcsg", problem, tau=0.1, noise=False)(w.to(dtype).double())
    torch.testing.assert_close(x.double(), ref, atol=1e-2, rtol=0)


def test_batched_equals_per_row() -> None:
    rng = np.random.default_rng(11)
    problem, w = coverage_instance(rng)
    W = w * torch.from_numpy(rng.uniform(0.5, 1.5, (2, 3, problem.n)))
    solver = make("dcsg", problem, tau=0.3, noise=False)
    out = solver(W)
    for i, j in itertools.product(range(2), range(3)):
        torch.testing.assert_close(out[i, j], solver(W[i, j]), rtol=1e-12, atol=1e-12)


def test_works_through_monte_carlo_gains() -> None:
    rng = np.random.default_rng(12)
    base, w = coverage_instance(rng, n=6, m=20, k=3)
    mc = MonteCarlo(base.f, samples=4000, generator=0)
    problem = Problem(mc, k=3, lam=1.0)
    wr = w.clone().requires_grad_()
    x = make("dcsg", problem, tau=1.0, noise=False)(wr)
    exact = make("dcsg", base, tau=1.0, noise=False)(w)
    assert torch.isfinite(x).all()
    torch.testing.assert_close(x.detach(), exact, atol=0.05, rtol=0)
    (-problem.relaxed(x, wr)).backward()
    assert torch.isfinite(wr.grad).all()


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_tau_is_a_value_error(bad: float) -> None:
    problem, _ = coverage_instance(np.random.default_rng(0))
    with pytest.raises(ValueError, match="tau"):
        make("dcsg", problem, tau=bad)


def test_nan_costs_are_a_value_error() -> None:
    problem, w = coverage_instance(np.random.default_rng(0))
    w = w.clone()
    w[3] = float("nan")
    with pytest.raises(ValueError, match="w"):
        make("dcsg", problem)(w)


def test_trajectory_matches_the_output_and_keeps_invariants() -> None:
    """trajectory: k + 1 iterates from 0 to the solver's output, each in [0, 1] with
    sum <= step index, probabilities summing to 1 over the n + 1 branches."""
    rng = np.random.default_rng(3)
    f = WeightedCoverage(rng.random((12, 30)) < 0.3, weights=rng.random(30))
    problem = Problem(f, k=4, lam=0.5)
    w = torch.as_tensor(rng.random((3, 12)), dtype=torch.float64)
    solver = make("dcsg", problem, seed=0).eval()
    path = solver.trajectory(w)
    assert len(path.iterates) == 5 and len(path.probabilities) == 4
    assert torch.equal(path.iterates[0], torch.zeros_like(w))
    torch.testing.assert_close(path.iterates[-1], solver(w), rtol=1e-10, atol=1e-12)
    for i, (s, p) in enumerate(zip(path.iterates[1:], path.probabilities, strict=True)):
        assert s.min() >= 0 and s.max() <= 1 and (s.sum(-1) <= i + 1 + 1e-9).all()
        assert p.shape == (3, 13)
        torch.testing.assert_close(p.sum(-1), torch.ones(3, dtype=torch.float64))
    train = make("dcsg", problem, seed=5).train()
    noisy = train.trajectory(w)
    assert not torch.allclose(noisy.iterates[-1], solver(w))


# -------------------------------------------------------- the hand-differentiated D-CSG
@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "facility"])
@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_fused_dcsg_equals_the_recorded_unroll(kind, hard, noise):
    rng = np.random.default_rng(30)
    problem, W = _dcsg_problem(rng, kind)
    for tau in (0.05, 0.7):
        _check_fused_against_unroll(problem, W, tau, hard, noise, rng)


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


# ---------------------------------------------------------- routing between the engines
@pytest.mark.skipif(not dcsg_fused.available(), reason=NO_NUMBA)
def test_fused_option_routes_and_rejects():
    rng = np.random.default_rng(58)
    problem, W = _instance(rng, 6, 14, 0.35, 3, batch=(1,))
    w = W.clone().requires_grad_()
    auto, torch_path = make("dcsg", problem, noise=False), make("dcsg", problem, noise=False,
                                                                fused=False)
    assert auto.plan(w) == "fused" and torch_path.plan(w) == "torch"
    # Both engines give the same values and gradients.
    torch.testing.assert_close(auto(w), torch_path(w), rtol=1e-12, atol=1e-12)
    (g_auto,) = torch.autograd.grad(auto(w).sum(), w)
    (g_torch,) = torch.autograd.grad(torch_path(w).sum(), w)
    torch.testing.assert_close(g_auto, g_torch, rtol=1e-9, atol=1e-12)
    facility = Problem(relax.FacilityLocation(rng.random((6, 4))), k=2, lam=0.5)
    with pytest.raises(ValueError, match=r"fused: .*coverage layout"):
        make("dcsg", facility, fused=True)(W)
    assert make("dcsg", facility, noise=False).plan(w) == "torch"
    with pytest.raises(TypeError, match="fused"):
        make("dcsg", problem, fused="yes")
    assert "on meta" in fused_obstacle(problem, torch.empty(6, device="meta"))
    assert "dtype" in fused_obstacle(problem, torch.zeros(6, dtype=torch.float16))


@pytest.mark.skipif(not dcsg_fused.available(), reason=NO_NUMBA)
def test_without_numba_the_torch_path_runs(monkeypatch):
    rng = np.random.default_rng(59)
    problem, W = _instance(rng, 6, 14, 0.35, 3, batch=(1,))
    monkeypatch.setattr(dcsg_fused, "numba", None)
    w = W.clone().requires_grad_()
    solver = make("dcsg", problem, noise=False)
    assert solver.plan(w) == "torch"
    x = solver(w)
    with pytest.raises(ValueError, match="numba is not installed"):
        make("dcsg", problem, fused=True)(W)
    ref = unroll(problem, W, 0.1, False, None)
    torch.testing.assert_close(x, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not dcsg_fused.available(), reason=NO_NUMBA)
def test_auto_routing_sends_large_batches_to_the_torch_path():
    # The cost model's crossover on this function: the last batch it sends to the kernels
    # and the next one, both run on each engine with the same result.
    rng = np.random.default_rng(61)
    problem, W = _instance(rng, 6, 14, 0.35, 3, batch=(1,))
    f, k = problem.f, problem.budget
    limit = next(r for r in range(1, 10**4) if not fused_planned(f, r + 1, k))
    assert all(fused_planned(f, r, k) for r in range(1, limit + 1))
    big = W.expand(limit + 1, 6).clone().requires_grad_()
    small = W.expand(limit, 6).clone().requires_grad_()
    solver = make("dcsg", problem, noise=False)
    assert solver.plan(big) == "torch" and solver.plan(small) == "fused"
    forced = make("dcsg", problem, noise=False, fused=True)
    assert forced.plan(big) == "fused"
    torch.testing.assert_close(solver(big), forced(big), rtol=1e-12, atol=1e-12)


def test_fused_plan_compares_the_modelled_costs():
    """The kernels take a batch exactly where engine_costs finds them no costlier; the
    costs are the model's sums, term by term."""
    import dataclasses

    from relax import WeightedCoverage
    from solvers.dcsg import engine_costs

    f = WeightedCoverage([[0, 1, 2]] * 4)  # n = 4, nnz = 12
    f.tuning = dataclasses.replace(f.tuning, fused_call_ps=7, fused_row_step_ps=2,
                                   fused_element_step_ps=3, fused_incidence_step_ps=5,
                                   torch_step_ps=100, torch_shared_incidence_step_ps=11,
                                   torch_element_step_ps=13, torch_incidence_step_ps=17)
    rows, steps = 3, 2
    fused, torch_path = engine_costs(f, rows, steps)
    assert fused == 7 + rows * steps * (2 + 3 * 4 + 5 * 12)
    assert torch_path == steps * (100 + 11 * 12 + rows * (13 * 4 + 17 * 12))
    for r in (1, 2, 3, 5, 8, 100):
        a, b = engine_costs(f, r, steps)
        assert fused_planned(f, r, steps) == (a <= b)
    # Per row the kernels cost less than the torch path here: every batch goes to them.
    assert all(fused_planned(f, r, steps) for r in (1, 10, 1000))
    f.tuning = dataclasses.replace(f.tuning, fused_element_step_ps=1000)
    assert not fused_planned(f, 1, steps)


# ------------------------------------------------------------------ partition matroids
def grouped_reference(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                      noise: list[torch.Tensor] | None = None) -> torch.Tensor:
    """The grouped D-CSG update written out element by element for one row (float64):
    gains from F by definition, rho_j = clip(c_r - sum_{i in r} s_i, 0, 1), logits
    rho_j d_j and a stop logit 0, s_j += p_j rho_j (1 - s_j)."""
    n, lam = problem.n, problem.lam
    groups, caps = problem.groups.tolist(), problem.capacity.tolist()
    s = [0.0] * n
    for i in range(problem.budget):
        point = torch.tensor(s, dtype=F64)
        base = float(problem.f.multilinear(point))
        room = [c - sum(s[j] for j in range(n) if groups[j] == r) for r, c in enumerate(caps)]
        rho = [min(1.0, max(0.0, room[groups[j]])) for j in range(n)]
        logits = []
        for j in range(n):
            up = point.clone()
            up[j] = 1.0
            gain = float(problem.f.multilinear(up)) - base
            logits.append(rho[j] * (gain - 2 * lam * float(w[j]) * (1 - s[j])))
        logits.append(0.0)
        if noise is not None:
            logits = [z + float(g) for z, g in zip(logits, noise[i], strict=True)]
        top = max(logits)
        expo = [math.exp((z - top) / tau) for z in logits]
        p = [e / sum(expo) for e in expo]
        if hard:
            choice = p.index(max(p))  # the lowest index among ties, as torch's argmax
            p = [1.0 if j == choice else 0.0 for j in range(n + 1)]
        s = [s[j] + p[j] * rho[j] * (1 - s[j]) for j in range(n)]
    return torch.tensor(s, dtype=F64)


def constrained_csg(problem: Problem, w: np.ndarray) -> tuple[set[int], float]:
    """Plain-loop CSG on the partition matroid from f.value: an element is a candidate
    while its group has room; stop when the best scaled gain is <= 0 (ties to the lowest
    index). Returns the set and the smallest gap between the two best options (stop
    included) seen along the way."""
    n, lam = problem.n, problem.lam
    groups, caps = problem.groups.tolist(), problem.capacity.tolist()
    value = lambda S: float(problem.f.value(torch.tensor(  # noqa: E731
        [1.0 if i in S else 0.0 for i in range(n)], dtype=F64)))
    S: set[int] = set()
    min_gap = np.inf
    while len(S) < problem.k:
        used = [sum(groups[i] == r for i in S) for r in range(len(caps))]
        open_ = [e for e in range(n) if e not in S and used[groups[e]] < caps[groups[e]]]
        if not open_:
            break
        base = value(S)
        scores = [(value(S | {e}) - base - 2 * lam * w[e], e) for e in open_]
        options = sorted([sc for sc, _ in scores] + [0.0], reverse=True)
        min_gap = min(min_gap, options[0] - options[1])
        best, e = max(scores, key=lambda t: (t[0], -t[1]))
        if best <= 0:
            break
        S.add(e)
    return S, min_gap


def grouped_coverage(rng: np.random.Generator, n: int = 8, m: int = 30, k: int | None = None,
                     lam: float = 1.0, capacity: int | None = None
                     ) -> tuple[Problem, torch.Tensor]:
    """coverage_instance with groups of 1-5 elements, capacities 1 or 2 (``None``: at
    random per group)."""
    base, w = coverage_instance(rng, n=n, m=m, k=n if k is None else k, lam=lam)
    groups = _random_groups(rng, n)
    count = int(groups.max()) + 1
    caps = rng.integers(1, 3, count) if capacity is None else capacity
    return Problem(base.f, k=base.k, lam=lam, groups=groups, capacity=caps), w


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (False, True), (True, False),
                                             (True, True)])
def test_grouped_update_equals_the_written_out_reference(hard: bool, noise: bool) -> None:
    """Solver (torch engine and, for coverage, the compiled kernels), unroll and
    trajectory against the per-element loop."""
    rng = np.random.default_rng(40)
    for kind in ("coverage", "facility"):
        problem, W = _grouped_problem(rng, kind, n=7, k=4, batch=(2,))
        steps = make("dcsg", problem, tau=0.3, hard=hard, noise=noise, seed=5)._noise(W)
        ref = torch.stack([grouped_reference(problem, W[r], 0.3, hard,
                                             [z[r] for z in steps] if noise else None)
                           for r in range(W.shape[0])])
        for fused in ((False, True) if kind == "coverage" else (False,)):
            solver = make("dcsg", problem, tau=0.3, hard=hard, noise=noise, seed=5,
                          fused=fused)
            assert solver.plan(W) == ("fused" if fused else "torch")
            x = solver(W.clone().requires_grad_())
            torch.testing.assert_close(x.detach(), ref, rtol=1e-10, atol=1e-12)
        recorded = unroll(problem, W, 0.3, hard, steps if noise else None)
        torch.testing.assert_close(recorded, ref, rtol=1e-10, atol=1e-12)
        path = make("dcsg", problem, tau=0.3, hard=hard, noise=noise, seed=5).train()
        torch.testing.assert_close(path.trajectory(W).iterates[-1], ref, rtol=1e-10,
                                   atol=1e-12)
        assert problem.is_feasible(ref).all()
        # the constraint binds: some group is at (or near) its capacity
        assert (problem.room(ref).min(-1).values < 0.05).any()


@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "facility"])
@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_grouped_torch_engine_equals_the_recorded_unroll(kind: str, hard: bool,
                                                         noise: bool) -> None:
    rng = np.random.default_rng(41)
    problem, W = _grouped_problem(rng, kind)
    for tau in (0.05, 0.7):
        _check_fused_against_unroll(problem, W, tau, hard, noise, rng)


@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "facility"])
def test_grouped_gradcheck_float64(kind: str) -> None:
    """The hand-written backward (the solver) and unroll, without and with fixed noise."""
    rng = np.random.default_rng(42)
    problem, W = _grouped_problem(rng, kind, n=6, k=4, batch=(2,))
    w = W.clone().requires_grad_()
    noise = make("dcsg", problem, seed=1)._noise(W)
    for fixed in (None, noise):
        # a fresh solver seeded alike per call: the same noise at every evaluation
        solve = lambda v, z=fixed: make("dcsg", problem, tau=1.0,  # noqa: E731
                                        noise=z is not None, seed=1)(v)
        assert torch.autograd.gradcheck(solve, (w,))
        assert torch.autograd.gradcheck(lambda v, z=fixed: unroll(problem, v, 1.0, False, z),
                                        (w,))
    assert torch.autograd.gradgradcheck(lambda v: make("dcsg", problem, tau=1.0,
                                                       noise=False)(v), (w[:1],), atol=1e-5)


def test_grouped_outputs_are_feasible_in_every_mode() -> None:
    """Random instances (groups of 1-5, capacities 1, 2 or mixed, batches): every output
    in train and eval mode, hard or soft, float32 or float64, respects every group."""
    rng = np.random.default_rng(43)
    checked = 0
    for t in range(60):
        n = int(rng.integers(4, 13))
        problem, w = grouped_coverage(rng, n=n, k=int(rng.integers(1, n + 1)),
                                      capacity=[1, 2, None][t % 3])
        W = w * torch.from_numpy(rng.uniform(0.5, 1.5, ((2, 3), (4,))[t % 2] + (n,)))
        tau = [1e-3, 0.1, 1.0][t % 3]
        for hard, train, dtype in itertools.product((False, True), (False, True),
                                                    (torch.float32, F64)):
            solver = make("dcsg", problem, tau=tau, hard=hard, seed=t).train(train)
            x = solver(W.to(dtype))
            assert x.shape == W.shape and x.dtype == dtype
            assert problem.is_feasible(x).all(), (t, hard, train, dtype)
            if dtype == F64:  # tight: rounding only
                assert (x >= 0).all() and (x <= 1).all()
                sums = problem.group_sums(x)
                assert (sums <= problem.capacity.to(F64) + 1e-12).all()
                assert (x.sum(-1) <= problem.k + 1e-12).all()
            if hard:
                assert set(x.unique().tolist()) <= {0.0, 1.0}
            checked += 1
    assert checked == 480


def test_grouped_low_temperature_reproduces_constrained_csg() -> None:
    """Noiseless tau = 1e-3 against the plain-loop constrained CSG on 300 instances;
    hard mode without noise is that CSG exactly wherever no two options tie."""
    rng = np.random.default_rng(44)
    agree = agree_hard = clear = 0
    trials = 300
    for t in range(trials):
        lam = [0.0, 0.5, 1.0, 3.0][t % 4]
        problem, w = grouped_coverage(rng, n=8, m=30, k=int(rng.integers(1, 7)), lam=lam,
                                      capacity=[1, 2, None][t % 3])
        S, gap = constrained_csg(problem, w.numpy())
        x = make("dcsg", problem, tau=1e-3, noise=False)(w)
        chosen = set(torch.nonzero(x >= 0.5).flatten().tolist())
        agree += chosen == S
        hard = make("dcsg", problem, tau=0.1, hard=True, noise=False)(w)
        agree_hard += set(torch.nonzero(hard).flatten().tolist()) == S
        if gap > 1e-2:
            clear += 1
            assert chosen == S, (t, chosen, S)
    print(f"\ngrouped tau=1e-3 agreement with constrained CSG: {agree}/{trials} = "
          f"{agree / trials:.3f}; hard: {agree_hard}/{trials}; clear gaps: {clear}")
    assert clear >= 0.8 * trials
    assert agree >= 0.95 * trials
    assert agree_hard == trials


def grouped_ratios(trials: int = 200, seed: int = 45) -> np.ndarray:
    """relaxed(D-CSG) / g(constrained CSG) at the default tau in eval mode (instances
    with g > 0), on coverage_instance-sized problems with groups."""
    rng = np.random.default_rng(seed)
    ratios = []
    for t in range(trials):
        problem, w = grouped_coverage(rng, n=15, m=60, k=5, capacity=[1, 2, None][t % 3])
        S, _ = constrained_csg(problem, w.numpy())
        csg = float(problem.value(torch.tensor([float(i in S) for i in range(15)],
                                               dtype=F64), w))
        if csg <= 0:
            continue
        x = make("dcsg", problem).eval()(w)
        ratios.append(float(problem.relaxed(x, w)) / csg)
    return np.asarray(ratios)


def test_grouped_relaxed_objective_against_constrained_csg() -> None:
    ratios = grouped_ratios()
    q = np.quantile(ratios, [0.0, 0.05, 0.5, 1.0])
    print(f"\ngrouped relaxed/CSG over {len(ratios)} instances: min {q[0]:.4f}, "
          f"5% {q[1]:.4f}, median {q[2]:.4f}, max {q[3]:.4f}")
    assert len(ratios) >= 190
    assert np.isfinite(ratios).all()
    assert np.median(ratios) >= 0.9  # measured ~1; a broken constraint or step moves it


def test_a_group_that_never_binds_changes_nothing() -> None:
    """One group with capacity k + 1: its room stays above 1, so rho = 1 at every step
    and D-CSG (values and gradients, every mode) is the one without groups."""
    rng = np.random.default_rng(46)
    base, w = coverage_instance(rng, n=10, m=40, k=4)
    loose = Problem(base.f, k=4, lam=base.lam, groups=np.zeros(10, dtype=int), capacity=5)
    W = (w * torch.from_numpy(rng.uniform(0.5, 1.5, (3, 10))))
    probe = torch.from_numpy(rng.standard_normal(W.shape))
    for hard, noise in itertools.product((False, True), (False, True)):
        out = []
        for problem in (base, loose):
            wr = W.clone().requires_grad_()
            x = make("dcsg", problem, tau=0.2, hard=hard, noise=noise, seed=2,
                     fused=False)(wr)
            (g,) = torch.autograd.grad((x * probe).sum(), wr)
            out.append((x, g))
        torch.testing.assert_close(out[1][0], out[0][0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out[1][1], out[0][1], rtol=1e-10, atol=1e-12)


def test_capacity_zero_groups_stay_empty_and_tight_groups_fill() -> None:
    rng = np.random.default_rng(47)
    base, w = coverage_instance(rng, n=8, m=30, k=8, lam=0.0)  # every gain positive
    groups = np.array([0, 0, 1, 1, 1, 2, 2, 2])
    problem = Problem(base.f, k=8, lam=0.0, groups=groups, capacity=[0, 1, 2])
    assert problem.budget == 3
    for hard in (False, True):
        wr = w.clone().requires_grad_()
        x = make("dcsg", problem, tau=1e-3, hard=hard, noise=False)(wr)
        assert torch.equal(x[:2].detach(), torch.zeros(2, dtype=F64))
        sums = problem.group_sums(x.detach())
        # lam = 0: CSG fills every group to capacity, and so does the low-tau relaxation
        # (at a larger tau, mass split between groups lowers rho and some is left)
        torch.testing.assert_close(sums, torch.tensor([0.0, 1.0, 2.0], dtype=F64),
                                   atol=1e-6, rtol=0)
        (g,) = torch.autograd.grad(x.sum(), wr)
        assert torch.isfinite(g).all()


def test_grouped_batches_dtypes_and_trajectory() -> None:
    rng = np.random.default_rng(48)
    problem, w = grouped_coverage(rng, n=10, m=40, k=5, capacity=1)
    W = w * torch.from_numpy(rng.uniform(0.5, 1.5, (2, 3, 10)))
    solver = make("dcsg", problem, tau=0.3, noise=False)
    out = solver(W)
    for i, j in itertools.product(range(2), range(3)):
        torch.testing.assert_close(out[i, j], solver(W[i, j]), rtol=1e-12, atol=1e-12)
    low = solver(W.float())
    assert low.dtype == torch.float32 and problem.is_feasible(low).all()
    torch.testing.assert_close(low.double(), out, atol=1e-4, rtol=0)
    path = make("dcsg", problem, tau=0.3, seed=4).train().trajectory(W)
    assert len(path.iterates) == problem.budget + 1
    previous = torch.zeros(2, 3, problem.num_groups, dtype=F64)
    for s, p in zip(path.iterates[1:], path.probabilities, strict=True):
        sums = problem.group_sums(s)
        assert (sums >= previous - 1e-15).all() and (sums <= 1 + 1e-12).all()
        torch.testing.assert_close(p.sum(-1), torch.ones(2, 3, dtype=F64))
        previous = sums


def test_grouped_routing_takes_every_engine() -> None:
    """Grouped weighted coverage runs the compiled kernels where the plan says so, with
    the torch path's result; Monte Carlo gains the recorded path, feasible too; never the
    unconstrained problem."""
    rng = np.random.default_rng(49)
    problem, W = _grouped_problem(rng, "coverage")
    assert fused_obstacle(problem, W) is None
    assert make("dcsg", problem).plan(W) == "fused"
    torch.testing.assert_close(make("dcsg", problem, noise=False, fused=True)(W),
                               make("dcsg", problem, noise=False, fused=False)(W),
                               rtol=1e-12, atol=1e-12)
    free = Problem(problem.f, k=problem.k, lam=problem.lam)
    assert not torch.allclose(make("dcsg", problem, noise=False)(W),
                              make("dcsg", free, noise=False)(W))
    mc = Problem(MonteCarlo(problem.f, samples=64, generator=0), k=problem.k,
                 lam=problem.lam, groups=problem.groups, capacity=problem.capacity)
    recorded = make("dcsg", mc, tau=0.5, seed=0).train()
    assert recorded.plan(W) == "recorded"
    x = recorded(W.clone().requires_grad_())
    assert x.grad_fn is not None and mc.is_feasible(x).all()


def test_hard_mode_gradients_at_the_clip_kinks() -> None:
    """Hard mode moves on 0/1 points, so rooms are integers: a capacity-2 group with one
    element taken sits at room = 1 and a full group at room = 0, the clip's kinks (its
    derivative 1 there). The hand-written backward takes the recorded unroll's."""
    rng = np.random.default_rng(50)
    base, w = coverage_instance(rng, n=8, m=30, k=4, lam=0.3)
    problem = Problem(base.f, k=4, lam=0.3, groups=[0, 0, 0, 1, 1, 1, 2, 2],
                      capacity=[2, 1, 2])
    W = (w * torch.from_numpy(rng.uniform(0.5, 1.5, (4, 8))))
    # seed 3: the noise _check_fused_against_unroll draws below
    path = make("dcsg", problem, tau=0.5, hard=True, seed=3).train().trajectory(W)
    rooms = torch.stack([problem.room(s) for s in path.iterates[1:-1]])
    assert (rooms == 1).any() and (rooms == 0).any()
    for compiled in (False, True):
        _check_fused_against_unroll(problem, W, 0.5, True, True, rng, compiled=compiled)
