"""Perturbed CSG, blackbox CSG and smoothed greedy: estimators against references.

* Monte Carlo Jacobians against central finite differences of the expected output
  (perturbed: common random numbers, the same seed for ``w + h`` and ``w - h``; smoothed
  greedy: the expectation enumerated exactly over trajectories), within a few standard
  errors estimated from independent batch rows.
* Analytic identities at ``k = 1`` on a modular ``f``: the Gumbel-max trick for perturbed
  CSG (the stop score 0 carries no noise) and the exact softmax for smoothed greedy.
* DBB against its formula written out with ``make("csg")``.
* Reproducibility, shapes, feasibility, finite non-zero gradients, option checks.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from relax import WeightedCoverage
from solvers import Problem, make

F64 = torch.float64
SIGMA = 0.3
ROWS = 24  # independent replicates: standard errors come from their spread
Z_MAX = 4.5  # standard errors allowed (deterministic seeds: pass/fail is reproducible)


def small_coverage(n: int = 4, m: int = 10, k: int = 2, lam: float = 1.0, seed: int = 0
                   ) -> tuple[Problem, torch.Tensor]:
    """A random weighted coverage with costs a fraction of each singleton value."""
    rng = np.random.default_rng(seed)
    A = rng.random((n, m)) < 0.4
    a = rng.uniform(0.5, 1.5, m)
    f = WeightedCoverage(A.astype(np.float64), a)
    single = f.gains(torch.zeros(n, dtype=F64))
    w = (torch.from_numpy(rng.uniform(0.25, 0.45, n)) * single).detach()
    return Problem(f, k=k, lam=lam), w


def modular(values: list[float], k: int = 1, lam: float = 1.0) -> Problem:
    """``f(S) = sum_{e in S} a_e``: element ``e`` alone covers target ``e`` of weight a_e."""
    f = WeightedCoverage([[e] for e in range(len(values))], np.asarray(values))
    return Problem(f, k=k, lam=lam)


def row_jacobians(solver: torch.nn.Module, w: torch.Tensor, rows: int) -> torch.Tensor:
    """``(rows, n, n)``: the estimated Jacobian ``d y_i / d w_j`` of each replicate row."""
    n = w.shape[-1]
    W = w.expand(rows, n).clone().requires_grad_(True)
    y = solver(W)
    # Rows are independent, so d(sum_r y_ri)/dW gives every row's i-th Jacobian row.
    return torch.stack([torch.autograd.grad(y[:, i].sum(), W, retain_graph=True)[0]
                        for i in range(n)], dim=1)


def assert_close_mc(est: torch.Tensor, ref: torch.Tensor, est_se: torch.Tensor,
                    ref_se: torch.Tensor | float = 0.0, slack: float = 0.0) -> None:
    """``|est - ref| <= Z_MAX * combined standard error + slack`` entrywise."""
    se = torch.sqrt(est_se**2 + torch.as_tensor(ref_se, dtype=est.dtype) ** 2)
    bound = Z_MAX * se + slack + 1e-12
    excess = (est - ref).abs() - bound
    assert bool((excess <= 0).all()), (
        f"estimate and reference differ beyond {Z_MAX} standard errors:\n"
        f"est={est}\nref={ref}\nse={se}")


def mean_se(samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return samples.mean(0), samples.std(0) / samples.shape[0] ** 0.5


# ---------------------------------------------------------------- perturbed: Jacobian


@functools.cache
def perturbed_fd(noise: str, h: float = 0.05, samples: int = 3000
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of E[y(w - sigma Z)], common random numbers; (mean, se)."""
    problem, w = small_coverage()
    n = problem.n
    cols = []
    for j in range(n):
        step = torch.zeros(n, dtype=F64)
        step[j] = h
        out = []
        for sign in (1.0, -1.0):
            solver = make("perturbed", problem, samples=samples, sigma=SIGMA, noise=noise,
                          seed=1234)  # one seed for w + h and w - h: common random numbers
            out.append(solver((w + sign * step).expand(ROWS, n).clone()))
        cols.append((out[0] - out[1]) / (2 * h))
    return mean_se(torch.stack(cols, dim=-1))


@pytest.mark.parametrize("noise", ["gaussian", "gumbel"])
@pytest.mark.parametrize("antithetic", [False, True])
def test_perturbed_jacobian_matches_finite_differences(noise: str, antithetic: bool) -> None:
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=2000, sigma=SIGMA, noise=noise,
                  antithetic=antithetic, seed=7)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    fd, fd_se = perturbed_fd(noise)
    assert J.diagonal().max() < -0.05  # a lower cost makes an element likelier
    # slack: the O(h^2) finite-difference bias, measured below 0.005 at h = 0.05
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


@pytest.mark.parametrize("baseline", ["unperturbed", "none"])
def test_perturbed_baselines_are_unbiased(baseline: str) -> None:
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=2000, sigma=SIGMA, baseline=baseline, seed=8)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    fd, fd_se = perturbed_fd("gaussian")
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


def test_perturbed_baseline_reduces_variance() -> None:
    problem, w = small_coverage()
    spread = {}
    for baseline in ("mean", "none"):
        solver = make("perturbed", problem, samples=200, sigma=SIGMA, baseline=baseline,
                      seed=9)
        spread[baseline] = row_jacobians(solver, w, ROWS).std(0).mean()
    assert spread["mean"] < 0.7 * spread["none"]


@pytest.mark.parametrize(("noise", "antithetic"), [("gaussian", False), ("gumbel", True)])
def test_leave_one_out_baseline_is_unbiased_with_few_samples(noise: str, antithetic: bool
                                                              ) -> None:
    # With 4 samples a baseline that included the sample itself would shrink J by 1/4
    # (1/2 for two antithetic pairs); leave-one-(group-)out keeps it unbiased.
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=4, sigma=SIGMA, noise=noise,
                  antithetic=antithetic, seed=10)
    J, J_se = mean_se(row_jacobians(solver, w, 40 * ROWS).reshape(ROWS, 40, 4, 4).mean(1))
    fd, fd_se = perturbed_fd(noise)
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


def test_antithetic_pairs_are_quantile_reflections() -> None:
    problem, w = small_coverage()
    like = w.expand(3, 4)
    for noise, cdf in [("gaussian", lambda z: torch.special.ndtr(z)),
                       ("gumbel", lambda z: torch.exp(-torch.exp(-z)))]:
        solver = make("perturbed", problem, samples=6, noise=noise, antithetic=True, seed=0)
        z, grad_nu = solver.noise(like)
        assert z.shape == (6, 3, 4)
        torch.testing.assert_close(cdf(z[:3]) + cdf(z[3:]), torch.ones_like(z[:3]))
        expected = z if noise == "gaussian" else 1 - torch.exp(-z)
        torch.testing.assert_close(grad_nu, expected)


# ------------------------------------------------------- perturbed: Gumbel-max identity


def gumbel_max_expectation(a: torch.Tensor, w: torch.Tensor, lam: float, sigma: float
                           ) -> torch.Tensor:
    """E[y] for k = 1, modular f, Gumbel costs: softmax(s/b) * P(max_e s_e + b G_e > 0)."""
    beta = 2 * lam * sigma
    s = (a - 2 * lam * w) / beta
    return torch.softmax(s, -1) * (1 - torch.exp(-torch.exp(s).sum(-1, keepdim=True)))


@pytest.mark.parametrize("antithetic", [False, True])
def test_perturbed_gumbel_k1_modular_is_the_gumbel_max_trick(antithetic: bool) -> None:
    a = torch.tensor([1.0, 0.8, 1.5, 0.4], dtype=F64)
    problem = modular(a.tolist(), k=1, lam=1.0)
    w = torch.tensor([0.5, 0.3, 0.6, 0.1], dtype=F64)
    sigma = 0.4
    solver = make("perturbed", problem, samples=4000, sigma=sigma, noise="gumbel",
                  antithetic=antithetic, seed=11)
    W = w.expand(ROWS, 4).clone().requires_grad_(True)
    y_mean, y_se = mean_se(solver(W).detach())
    expected = gumbel_max_expectation(a, w, 1.0, sigma)
    assert_close_mc(y_mean, expected, y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    exact = torch.autograd.functional.jacobian(
        lambda v: gumbel_max_expectation(a, v, 1.0, sigma), w)
    assert_close_mc(J, exact, J_se)


# ------------------------------------------------------------- smoothed greedy


def enumerate_expectation(problem: Problem, w: torch.Tensor, epsilon: float) -> torch.Tensor:
    """E[y] of smoothed greedy by summing over every trajectory (tiny n), differentiable."""
    f, n, lam = problem.f, problem.n, problem.lam
    stop = torch.zeros(1, dtype=w.dtype)

    def visit(chosen: tuple[int, ...], steps: int) -> torch.Tensor:
        mask = torch.zeros(n, dtype=w.dtype)
        mask[list(chosen)] = 1.0
        if steps == 0:
            return mask
        gains = (f.gains(mask) - 2 * lam * w).masked_fill(mask.bool(), -torch.inf)
        p = torch.softmax(torch.cat([gains, stop]) / epsilon, -1)
        total = p[n] * mask
        for e in range(n):
            if e not in chosen:
                total = total + p[e] * visit((*chosen, e), steps - 1)
        return total

    return visit((), problem.budget)


def test_smoothed_greedy_jacobian_matches_exact_finite_differences() -> None:
    problem, w = small_coverage(n=4, k=3)
    epsilon, h = 0.5, 1e-5
    exact = lambda v: enumerate_expectation(problem, v, epsilon)  # noqa: E731
    fd = torch.stack([(exact(w + h * e) - exact(w - h * e)) / (2 * h)
                      for e in torch.eye(4, dtype=F64)], dim=-1)
    autograd = torch.autograd.functional.jacobian(exact, w)
    torch.testing.assert_close(fd, autograd, atol=1e-7, rtol=1e-6)  # the reference itself

    solver = make("smoothed-greedy", problem, samples=2000, epsilon=epsilon, seed=3)
    W = w.expand(ROWS, 4).clone().requires_grad_(True)
    y_mean, y_se = mean_se(solver(W).detach())
    assert_close_mc(y_mean, exact(w), y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    assert J.diagonal().max() < 0
    assert_close_mc(J, fd, J_se)


def test_smoothed_greedy_leave_one_out_baseline_is_unbiased_with_two_samples() -> None:
    problem, w = small_coverage(n=4, k=3)
    exact = torch.autograd.functional.jacobian(
        lambda v: enumerate_expectation(problem, v, 0.5), w)
    solver = make("smoothed-greedy", problem, samples=2, epsilon=0.5, seed=12)
    J, J_se = mean_se(row_jacobians(solver, w, 80 * ROWS).reshape(ROWS, 80, 4, 4).mean(1))
    assert_close_mc(J, exact, J_se)


def test_smoothed_greedy_k1_modular_is_the_softmax_with_a_stop_option() -> None:
    a = torch.tensor([1.0, 0.8, 1.5, 0.4], dtype=F64)
    problem = modular(a.tolist(), k=1, lam=1.0)
    w = torch.tensor([0.5, 0.3, 0.6, 0.1], dtype=F64)
    epsilon = 0.8

    def softmax_stop(v: torch.Tensor) -> torch.Tensor:
        return torch.softmax(torch.cat([a - 2 * v, torch.zeros(1, dtype=F64)]) / epsilon,
                             -1)[:4]

    torch.testing.assert_close(enumerate_expectation(problem, w, epsilon), softmax_stop(w))
    solver = make("smoothed-greedy", problem, samples=4000, epsilon=epsilon, seed=5)
    W = w.expand(ROWS, 4).clone()
    y_mean, y_se = mean_se(solver(W))
    assert_close_mc(y_mean, softmax_stop(w), y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    assert_close_mc(J, torch.autograd.functional.jacobian(softmax_stop, w), J_se)


def test_smoothed_greedy_low_temperature_is_csg() -> None:
    problem, w = small_coverage(n=6, m=20, k=3, seed=4)
    W = w * torch.from_numpy(np.random.default_rng(4).uniform(0.3, 1.7, (16, 6)))
    y = make("smoothed-greedy", problem, samples=4, epsilon=1e-6, seed=0)(W)
    torch.testing.assert_close(y, make("csg", problem)(W))


# ------------------------------------------------------------------------------ dbb


def test_dbb_forward_is_csg_and_backward_is_the_formula_by_hand() -> None:
    # a = (3, 2, 1), lam = 1: scores a - 2w = (1.0, 1.2, 0.8) -> CSG picks element 1.
    problem = modular([3.0, 2.0, 1.0], k=1, lam=1.0)
    w = torch.tensor([1.0, 0.4, 0.1], dtype=F64, requires_grad=True)
    y = make("dbb", problem, kappa=0.5)(w)
    torch.testing.assert_close(y.detach(), torch.tensor([0.0, 1.0, 0.0], dtype=F64))
    # dL/dy = (0, 1, 0): w' = w + 0.5 (0, 1, 0) = (1.0, 0.9, 0.1), scores (1.0, 0.2, 0.8)
    # -> y' = e_0, and grad_w = -(y - y') / kappa = -((0, 1, 0) - (1, 0, 0)) / 0.5.
    (y * torch.tensor([0.0, 1.0, 0.0], dtype=F64)).sum().backward()
    torch.testing.assert_close(w.grad, torch.tensor([2.0, -2.0, 0.0], dtype=F64))


@pytest.mark.parametrize("kappa", [0.05, 0.5, 3.0])
def test_dbb_matches_the_formula_through_csg_on_a_batch(kappa: float) -> None:
    problem, w = small_coverage(n=6, m=20, k=3, seed=2)
    rng = np.random.default_rng(int(kappa * 100))
    W = (w * torch.from_numpy(rng.uniform(0.3, 1.7, (2, 3, 6)))).requires_grad_(True)
    g = torch.from_numpy(rng.normal(size=(2, 3, 6)))
    csg = make("csg", problem)
    y = make("dbb", problem, kappa=kappa)(W)
    torch.testing.assert_close(y.detach(), csg(W.detach()))
    (y * g).sum().backward()
    expected = -(csg(W.detach()) - csg(W.detach() + kappa * g)) / kappa
    torch.testing.assert_close(W.grad, expected)


def test_dbb_gradient_is_zero_when_costs_do_not_matter() -> None:
    problem, w = small_coverage(n=6, m=20, k=3, lam=0.0, seed=2)
    w = w.clone().requires_grad_(True)
    y = make("dbb", problem, kappa=1.0)(w)
    (y * torch.arange(6, dtype=F64)).sum().backward()
    assert bool((w.grad == 0).all())


# ---------------------------------------------------------------- common contract

STOCHASTIC = {
    "perturbed": {"samples": 16, "sigma": 0.3},
    "perturbed-gumbel-antithetic": {"samples": 16, "sigma": 0.3, "noise": "gumbel",
                                    "antithetic": True},
    "smoothed-greedy": {"samples": 16, "epsilon": 0.3},
}


def build(label: str, problem: Problem, **extra: object) -> torch.nn.Module:
    name = "perturbed" if label.startswith("perturbed") else label
    return make(name, problem, **{**STOCHASTIC.get(label, {}), **extra})


@pytest.mark.parametrize("label", [*STOCHASTIC, "dbb"])
def test_batched_shapes_feasible_finite_nonzero_gradients(label: str) -> None:
    rng = np.random.default_rng(6)
    problem, w = small_coverage(n=6, m=24, k=3, seed=6)
    W = (w * torch.from_numpy(rng.uniform(0.5, 1.5, (2, 3, 6)))).requires_grad_(True)
    solver = build(label, problem, **({} if label == "dbb" else {"seed": 0}))
    assert solver.differentiable
    x = solver(W)
    assert x.shape == (2, 3, 6) and x.dtype == F64
    assert bool(problem.is_feasible(x).all())
    w_true = W.detach() * torch.from_numpy(rng.uniform(0.5, 1.5, (2, 3, 6)))
    (-problem.relaxed(x, w_true)).sum().backward()
    assert bool(torch.isfinite(W.grad).all()) and W.grad.abs().sum() > 0


@pytest.mark.parametrize("label", list(STOCHASTIC))
def test_fixed_seed_reproduces_outputs_and_gradients(label: str) -> None:
    problem, w = small_coverage(n=5, m=15, k=2, seed=3)

    def run(seed: object) -> tuple[torch.Tensor, torch.Tensor]:
        W = w.expand(3, 5).clone().requires_grad_(True)
        x = build(label, problem, seed=seed)(W)
        (x * torch.arange(5, dtype=F64)).sum().backward()
        return x.detach(), W.grad

    x1, g1 = run(17)
    x2, g2 = run(17)
    assert torch.equal(x1, x2) and torch.equal(g1, g2)
    x3, _ = run(torch.Generator().manual_seed(17))
    assert torch.equal(x1, x3)  # an int seed and a generator seeded alike agree
    x4, _ = run(18)
    assert not torch.equal(x1, x4)
    solver = build(label, problem, seed=17)
    assert not torch.equal(solver(w), solver(w))  # successive calls advance the generator


@pytest.mark.parametrize("label", list(STOCHASTIC))
def test_costs_ignored_at_zero_lam_give_zero_gradient(label: str) -> None:
    problem, w = small_coverage(n=5, m=15, k=2, lam=0.0, seed=3)
    w = w.clone().requires_grad_(True)
    x = build(label, problem, seed=0)(w)
    (x * torch.arange(5, dtype=F64)).sum().backward()
    assert bool((w.grad == 0).all())
    if label.startswith("perturbed"):  # CSG ignores costs: every sample is CSG(w)
        torch.testing.assert_close(x.detach(), make("csg", problem)(w.detach()))


def test_single_sample_and_float32_work() -> None:
    problem, w = small_coverage(n=5, m=15, k=2, seed=3)
    for label in STOCHASTIC:
        opts = {"samples": 2} if "antithetic" in label else {"samples": 1}
        W = w.float().expand(2, 5).clone().requires_grad_(True)
        x = build(label, problem, seed=0, **opts)(W)
        assert x.dtype == torch.float32
        x.sum().backward()
        assert bool(torch.isfinite(W.grad).all())


@pytest.mark.parametrize(("name", "options", "error"), [
    ("perturbed", {"samples": 0}, ValueError),
    ("perturbed", {"sigma": 0.0}, ValueError),
    ("perturbed", {"sigma": float("inf")}, ValueError),
    ("perturbed", {"samples": 3, "antithetic": True}, ValueError),
    ("perturbed", {"noise": "cauchy"}, TypeError),
    ("perturbed", {"baseline": "median"}, TypeError),
    ("perturbed", {"samples": 2.5}, TypeError),
    ("dbb", {"kappa": -1.0}, ValueError),
    ("dbb", {"kappa": float("nan")}, ValueError),
    ("dbb", {"tau": 1.0}, TypeError),
    ("smoothed-greedy", {"epsilon": 0.0}, ValueError),
    ("smoothed-greedy", {"samples": 0}, ValueError),
    ("smoothed-greedy", {"seed": "seven"}, TypeError),
])
def test_invalid_options_are_rejected(name: str, options: dict, error: type) -> None:
    problem, _ = small_coverage()
    with pytest.raises(error):
        make(name, problem, **options)
