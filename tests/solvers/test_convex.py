"""The convex-relaxation layers ``lp`` and ``concave`` against direct cvxpy solves.

The reference for the forward pass is the same program written out and solved by cvxpy
directly (a QP with SCS, not the layer's cone program through diffcp), row by row; the
reference for the backward pass is central finite differences of the forward, computed in
one batched call. Failures are forced through the iteration limit or by patching diffcp.
"""

from __future__ import annotations

import copy
import pickle
import warnings

import cvxpy as cp
import diffcp
import numpy as np
import pytest
import torch

import relax
import solvers.convex as convex
from solvers import Problem, SolverError, available, get, make

F64 = torch.float64
# Tight enough that the layer agrees with the direct solve to ~1e-7 (SCS ends on an exactly
# complementary point; CLARABEL, the default, stops ~1e-5 away on degenerate programs).
TIGHT = {"solver": "SCS", "eps": 1e-9, "max_iters": 100_000}
CASES = [("lp", "coverage"), ("lp", "probabilistic"), ("lp", "facility"),
         ("concave", "probabilistic"), ("concave", "probabilistic-p1")]


# ----------------------------------------------------------------------------- helpers
def instance(kind: str, rng: np.random.Generator, random_instance, n: int = 6, m: int = 12
             ) -> relax.SetFunction:
    """A continuous random instance; ``probabilistic-p1`` has some detection probabilities 1."""
    if kind == "probabilistic-p1":
        P = rng.uniform(0.05, 0.9, (n, m)) * (rng.random((n, m)) < 0.5)
        P[rng.random((n, m)) < 0.15] = 1.0
        return relax.ProbabilisticCoverage(P, weights=rng.uniform(0.2, 1.0, m))
    return random_instance(kind, n, m, rng).f


def costs(f: relax.SetFunction, rng: np.random.Generator, shape: tuple[int, ...]
          ) -> torch.Tensor:
    """Costs a random fraction of each singleton value: fractional optima are common."""
    single = f.gains(torch.zeros(f.n, dtype=F64))
    return torch.from_numpy(rng.uniform(0.2, 1.0, (*shape, f.n))) * (single + 0.05)


def direct(f: relax.SetFunction, relaxation: str, w: np.ndarray, k: int, lam: float,
           gamma: float) -> np.ndarray:
    """The layer's program for one cost row, solved by cvxpy on its own."""
    x = cp.Variable(f.n)
    value, constraints = getattr(f, relaxation)(x)
    program = cp.Problem(cp.Maximize(value - lam * w @ x - gamma * cp.sum_squares(x)),
                         [x >= 0, x <= 1, cp.sum(x) <= k, *constraints])
    program.solve(solver=cp.SCS, eps_abs=1e-10, eps_rel=1e-10, max_iters=200_000)
    assert program.status == cp.OPTIMAL
    return x.value


def assert_feasible(x: torch.Tensor, k: int) -> None:
    assert bool(torch.isfinite(x).all())
    assert bool(((x >= 0) & (x <= 1)).all())
    assert bool((x.sum(-1) <= k + 1e-9).all())


# ----------------------------------------------------------------------------- registry
def test_registered_and_differentiable() -> None:
    names = available()
    assert "lp" in names and "concave" in names
    assert get("lp").differentiable and get("concave").differentiable
    assert get("lp").relaxation == "lp_relaxation"
    assert get("concave").relaxation == "concave_relaxation"


# ----------------------------------------------------------------------------- forward
@pytest.mark.parametrize(("name", "kind"), CASES)
def test_forward_matches_direct_cvxpy(name: str, kind: str, rng, random_instance) -> None:
    f = instance(kind, rng, random_instance)
    k, lam, gamma = 2, 1.0, 0.3
    W = costs(f, rng, (3,))
    solver = make(name, Problem(f, k=k, lam=lam), gamma=gamma, **TIGHT)
    x = solver(W)
    assert x.shape == W.shape and x.dtype == F64
    for row in range(W.shape[0]):
        ref = direct(f, solver.relaxation, W[row].numpy(), k, lam, gamma)
        np.testing.assert_allclose(x[row].numpy(), ref, atol=1e-5)
    assert_feasible(x, k)


@pytest.mark.parametrize("name", ["lp", "concave"])
def test_default_solver_close_to_direct_cvxpy(name: str, rng, random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    W = costs(f, rng, (2,))
    solver = make(name, Problem(f, k=3, lam=1.0))
    assert solver.options.solver == "CLARABEL"
    x = solver(W)
    for row in range(2):
        ref = direct(f, solver.relaxation, W[row].numpy(), 3, 1.0, solver.options.gamma)
        np.testing.assert_allclose(x[row].numpy(), ref, atol=1e-3)


def test_batched_equals_per_row_and_no_grad_path(rng, random_instance) -> None:
    f = instance("coverage", rng, random_instance)
    solver = make("lp", Problem(f, k=2, lam=1.0))
    W = costs(f, rng, (2, 3)).requires_grad_()
    x = solver(W)
    assert x.shape == (2, 3, f.n)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(solver(W[i, j].detach()).numpy(),
                                       x[i, j].detach().numpy(), atol=1e-9)
    with torch.no_grad():  # solve-only path (no derivative set-up)
        np.testing.assert_allclose(solver(W).numpy(), x.detach().numpy(), atol=1e-9)
    x.sum().backward()
    assert W.grad is not None and W.grad.shape == W.shape


def test_float32_in_float32_out(rng, random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    solver = make("concave", Problem(f, k=2, lam=1.0))
    w = costs(f, rng, (4,)).float().requires_grad_()
    x = solver(w)
    assert x.dtype == torch.float32 and x.device == w.device
    assert_feasible(x, 2)
    x.sum().backward()
    assert w.grad.dtype == torch.float32 and bool(torch.isfinite(w.grad).all())
    half = solver(w.detach().half())
    assert half.dtype == torch.float16


@pytest.mark.parametrize("kind", ["coverage", "probabilistic", "facility"])
def test_output_feasible_on_random_instances(kind: str, rng, random_instance,
                                             random_costs) -> None:
    inst = random_instance(kind, 7, 10, rng, integer=kind == "facility")
    for k, lam in [(1, 1.0), (3, 0.5), (9, 2.0)]:  # k >= n is allowed
        W = torch.from_numpy(random_costs(inst, rng, (4,), negative=True))
        x = make("lp", Problem(inst.f, k=k, lam=lam))(W)
        assert_feasible(x, k)


def test_edge_cases(rng, random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    W = costs(f, rng, (3,))
    assert torch.equal(make("lp", Problem(f, k=0))(W), torch.zeros_like(W))
    none = torch.zeros(0, f.n, dtype=F64, requires_grad=True)
    empty = make("concave", Problem(f, k=2))(none)
    assert empty.shape == (0, f.n)
    empty.sum().backward()
    assert none.grad.shape == (0, f.n)
    # lam = 0: the costs do not enter the program, so the output ignores them.
    w = W.clone().requires_grad_()
    x = make("lp", Problem(f, k=2, lam=0.0))(w)
    x.sum().backward()
    assert torch.allclose(x, x[:1].expand_as(x), atol=1e-6)
    assert float(w.grad.abs().max()) == 0.0
    # A k >= n cardinality constraint is slack.
    x_all = make("lp", Problem(f, k=f.n, lam=1.0), **TIGHT)(W)
    x_big = make("lp", Problem(f, k=100, lam=1.0), **TIGHT)(W)
    torch.testing.assert_close(x_all, x_big, atol=1e-6, rtol=0)


def test_copies_and_pickles_rebuild_the_layer(rng, random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    layer = make("concave", Problem(f, k=2, lam=1.0))
    W = costs(f, rng, (2,))
    x = layer(W)  # builds the layer
    for copied in (copy.deepcopy(layer), pickle.loads(pickle.dumps(layer))):
        torch.testing.assert_close(copied(W), x, atol=1e-12, rtol=0)


def test_threads_match_serial(rng, random_instance) -> None:
    f = instance("facility", rng, random_instance)
    problem = Problem(f, k=2, lam=1.0)
    W = costs(f, rng, (5,))
    torch.testing.assert_close(make("lp", problem, n_jobs=2)(W), make("lp", problem)(W),
                               atol=1e-10, rtol=0)


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize(("name", "kind"), [("lp", "coverage"), ("lp", "facility"),
                                            ("concave", "probabilistic-p1")])
def test_gradient_matches_central_differences(name: str, kind: str, rng,
                                              random_instance) -> None:
    f = instance(kind, rng, random_instance)
    solver = make(name, Problem(f, k=2, lam=1.0), gamma=0.5, **TIGHT)
    candidates = costs(f, rng, (8,))
    with torch.no_grad():
        fractional = ((solver(candidates) - 0.5).abs() < 0.49).any(-1)
    assert bool(fractional.any())  # a row whose optimum is not a vertex: dx/dw != 0
    w0 = candidates[int(fractional.nonzero()[0])]
    c = torch.from_numpy(rng.standard_normal(f.n))
    w = w0.clone().requires_grad_()
    (solver(w) @ c).backward()
    h = 1e-4
    step = h * torch.eye(f.n, dtype=F64)
    with torch.no_grad():  # all 2n perturbed programs in one batched call
        x = solver(torch.cat([w0 + step, w0 - step]))
    fd = (x[: f.n] @ c - x[f.n:] @ c) / (2 * h)
    assert float(fd.abs().max()) > 1e-2  # the check is not vacuous
    torch.testing.assert_close(w.grad, fd, atol=1e-3 * float(fd.abs().max()), rtol=0)


@pytest.mark.parametrize(("name", "kind"), [("lp", "coverage"), ("lp", "probabilistic"),
                                            ("lp", "facility"), ("concave", "probabilistic")])
def test_nonzero_finite_gradients_on_random_instances(name: str, kind: str, rng,
                                                      random_instance) -> None:
    for _ in range(2):
        f = instance(kind, rng, random_instance, n=8, m=16)
        w = costs(f, rng, (4,)).requires_grad_()
        x = make(name, Problem(f, k=3, lam=1.0))(w)
        (x * torch.from_numpy(rng.standard_normal(x.shape))).sum().backward()
        assert bool(torch.isfinite(w.grad).all())
        assert float(w.grad.abs().max()) > 1e-3


# ----------------------------------------------------------------------------- groups
GROUP_CASES = [("lp", "coverage"), ("lp", "facility"), ("concave", "probabilistic")]


def random_partition(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Shuffled group ids, 1-5 elements per group, and capacities 1 or 2 (below the size
    of every group of two or more, so those can bind)."""
    sizes: list[int] = []
    while sum(sizes) < n:
        sizes.append(min(int(rng.integers(1, 6)), n - sum(sizes)))
    groups = rng.permutation(np.repeat(np.arange(len(sizes)), sizes))
    capacity = np.minimum(rng.integers(1, 3, len(sizes)), np.maximum(1, np.array(sizes) - 1))
    return groups, capacity


def direct_grouped(f: relax.SetFunction, relaxation: str, w: np.ndarray, k: int,
                   lam: float, gamma: float, groups: np.ndarray, capacity: np.ndarray
                   ) -> np.ndarray:
    """The grouped program for one cost row, one cvxpy constraint per group."""
    x = cp.Variable(f.n)
    value, constraints = getattr(f, relaxation)(x)
    per_group = [cp.sum(x[np.flatnonzero(groups == r)]) <= int(c)
                 for r, c in enumerate(capacity)]
    program = cp.Problem(cp.Maximize(value - lam * w @ x - gamma * cp.sum_squares(x)),
                         [x >= 0, x <= 1, cp.sum(x) <= k, *per_group, *constraints])
    program.solve(solver=cp.SCS, eps_abs=1e-10, eps_rel=1e-10, max_iters=200_000)
    assert program.status == cp.OPTIMAL
    return x.value


def assert_group_feasible(x: torch.Tensor, problem: Problem) -> None:
    assert_feasible(x, problem.k)
    assert bool(problem.is_feasible(x, atol=1e-9).all())
    sums = problem.group_sums(x)
    assert bool((sums <= problem.capacity.to(x.dtype) + 1e-9).all())


def test_lp_and_concave_declare_group_support() -> None:
    assert get("lp").supports_groups and get("concave").supports_groups


@pytest.mark.parametrize(("name", "kind"), GROUP_CASES)
def test_grouped_forward_matches_direct_cvxpy(name: str, kind: str, rng,
                                              random_instance) -> None:
    f = instance(kind, rng, random_instance, n=8, m=14)
    k, lam, gamma = 5, 1.0, 0.3
    W = 0.3 * costs(f, rng, (2, 2))  # cheap costs: many elements wanted
    free = make(name, Problem(f, k=k, lam=lam), gamma=gamma, **TIGHT)(W)
    for _ in range(100):  # a random partition that the ungrouped answer breaks: not vacuous
        groups, capacity = random_partition(f.n, rng)
        problem = Problem(f, k=k, lam=lam, groups=groups, capacity=capacity)
        if not bool(problem.is_feasible(free, atol=1e-4).all()):
            break
    else:
        pytest.fail("no random partition binds")
    solver = make(name, problem, gamma=gamma, **TIGHT)
    x = solver(W)
    assert x.shape == W.shape
    for i in range(2):
        for j in range(2):
            ref = direct_grouped(f, solver.relaxation, W[i, j].numpy(), k, lam, gamma,
                                 groups, capacity)
            np.testing.assert_allclose(x[i, j].numpy(), ref, atol=1e-5)
    assert_group_feasible(x, problem)


@pytest.mark.parametrize("name", ["lp", "concave"])
def test_grouped_program_is_dpp_with_constant_group_rows(name: str, rng,
                                                         random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    groups, capacity = random_partition(f.n, rng)
    solver = make(name, Problem(f, k=3, groups=groups, capacity=capacity))
    program = solver.program
    assert program.is_dpp() and program.is_dcp(dpp=True)
    assert [p.name() for p in program.parameters()] == ["cost"]
    A = solver.group_matrix().toarray()
    assert A.shape == (len(capacity), f.n)
    np.testing.assert_array_equal(A, (groups[None, :] == np.arange(len(capacity))[:, None]))
    ungrouped = make(name, Problem(f, k=3)).program
    assert len(program.constraints) == len(ungrouped.constraints) + 1


@pytest.mark.parametrize(("name", "kind"), [("lp", "coverage"), ("concave", "probabilistic")])
def test_grouped_gradient_matches_central_differences(name: str, kind: str, rng,
                                                      random_instance) -> None:
    f = instance(kind, rng, random_instance)
    groups, capacity = random_partition(f.n, rng)
    problem = Problem(f, k=3, lam=1.0, groups=groups, capacity=capacity)
    solver = make(name, problem, gamma=0.5, **TIGHT)
    c = torch.from_numpy(rng.standard_normal(f.n))
    candidates = (0.5 * costs(f, rng, (8,))).requires_grad_()
    (solver(candidates) @ c).sum().backward()  # rows are independent programs
    best = int(candidates.grad.abs().amax(-1).argmax())  # a row off the vertices
    w0 = candidates[best].detach()
    w = w0.clone().requires_grad_()
    (solver(w) @ c).backward()
    torch.testing.assert_close(w.grad, candidates.grad[best], atol=1e-9, rtol=0)
    h = 1e-4
    step = h * torch.eye(f.n, dtype=F64)
    with torch.no_grad():
        x = solver(torch.cat([w0 + step, w0 - step]))
    fd = (x[: f.n] @ c - x[f.n:] @ c) / (2 * h)
    assert float(fd.abs().max()) > 1e-2
    torch.testing.assert_close(w.grad, fd, atol=1e-3 * float(fd.abs().max()), rtol=0)


def test_grouped_output_feasible_with_default_solver(rng, random_instance,
                                                     random_costs) -> None:
    inst = random_instance("coverage", 9, 12, rng)
    for k in (2, 9):
        groups, capacity = random_partition(inst.n, rng)
        problem = Problem(inst.f, k=k, lam=0.5, groups=groups, capacity=capacity)
        W = torch.from_numpy(random_costs(inst, rng, (4,), negative=True))
        assert_group_feasible(make("lp", problem)(W), problem)


def test_group_round_off_is_projected_and_real_violations_raise(rng,
                                                                 random_instance) -> None:
    f = instance("coverage", rng, random_instance)
    groups = np.array([0, 0, 0, 1, 1, 2])
    problem = Problem(f, k=f.n, groups=groups, capacity=[1, 2, 1])
    layer = make("lp", problem)
    tol = layer.options.feasibility_tolerance
    # Within feas_tol: group 0 sums to 1 + tol/2, group 2 to 1 + tol/4.
    x = torch.tensor([[0.5, 0.5, tol / 2, 0.9, 0.9, 1 + tol / 4]], dtype=F64,
                     requires_grad=True)
    y = layer._checked(x)
    assert_group_feasible(y, problem)
    torch.testing.assert_close(problem.group_sums(y.detach()),
                               torch.tensor([[1.0, 1.8, 1.0]], dtype=F64), atol=1e-15, rtol=0)
    y.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))  # identity gradient
    # Beyond feas_tol on a group only (bounds and sum(x) <= k hold): SolverError.
    bad = torch.tensor([[0.5, 0.5, 0.0, 0.9, 0.9, 1.0], [0.5, 0.5, 0.1, 0.0, 0.0, 0.0]],
                       dtype=F64)
    with pytest.raises(SolverError, match=r"1 of 2 rows failed.*violation 0\.1") as err:
        layer._checked(bad)
    assert err.value.status == "infeasible solution" and err.value.rows == [1]


def test_group_violating_answer_from_the_solver_raises(rng, random_instance,
                                                       monkeypatch) -> None:
    f = instance("coverage", rng, random_instance)
    problem = Problem(f, k=f.n, groups=np.arange(f.n) // 3, capacity=1)
    layer = make("lp", problem)
    original = convex._DiffcpRows._solve_row

    def corrupt(self, *args, **kwargs):
        row = original(self, *args, **kwargs)
        row.x = np.full_like(row.x, 0.5)  # inside the box, but 1.5 in a group of three
        return row

    monkeypatch.setattr(convex._DiffcpRows, "_solve_row", corrupt)
    with pytest.raises(SolverError) as err:
        layer(costs(f, rng, (2,)))
    assert err.value.status == "infeasible solution" and err.value.rows == [0, 1]


# ----------------------------------------------------------------------------- failures
@pytest.mark.parametrize(("solver", "status"), [("CLARABEL", "MaxIterations"),
                                                ("SCS", "solved (inaccurate - reached max_iters)")])
def test_iteration_limit_raises_solver_error(solver: str, status: str, rng,
                                             random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    layer = make("concave", Problem(f, k=2, lam=1.0), solver=solver, max_iters=1)
    with pytest.raises(SolverError, match="3 of 3 rows failed") as err:
        layer(costs(f, rng, (3,)))
    assert err.value.status == status
    assert err.value.rows == [0, 1, 2]


def test_failing_row_is_named_with_its_status(rng, random_instance, monkeypatch) -> None:
    f = instance("coverage", rng, random_instance)
    layer = make("lp", Problem(f, k=2, lam=1.0), solver="SCS")
    original = diffcp.cone_program.solve_and_derivative_internal
    calls = []

    def flaky(*args, **kwargs):
        calls.append(None)
        if len(calls) == 3:  # serial solves: the third call is flat row 2
            raise diffcp.SolverError("Solver scs returned status infeasible")
        return original(*args, **kwargs)

    monkeypatch.setattr(diffcp.cone_program, "solve_and_derivative_internal", flaky)
    with pytest.raises(SolverError, match="rows 2") as err:
        layer(costs(f, rng, (2, 2)).requires_grad_())
    assert err.value.status == "infeasible" and err.value.rows == [2]


@pytest.mark.parametrize("fallback", ["SCS", None])
def test_clarabel_failure_falls_back_to_scs(fallback, rng, random_instance,
                                            monkeypatch) -> None:
    """A row CLARABEL leaves unsolved is re-solved by SCS (and counted), or raises."""
    f = instance("probabilistic", rng, random_instance)
    problem = Problem(f, k=2, lam=1.0)
    w = costs(f, rng, (3,))
    original = diffcp.cone_program.solve_internal
    clarabel_calls = []

    def flaky(*args, solve_method, **kwargs):
        if solve_method == "CLARABEL":
            clarabel_calls.append(None)
            if len(clarabel_calls) == 2:  # serial solves: row 1
                result = original(*args, solve_method=solve_method, **kwargs)
                result["info"]["status"] = "Optimal Inaccurate"
                return result
        return original(*args, solve_method=solve_method, **kwargs)

    monkeypatch.setattr(diffcp.cone_program, "solve_internal", flaky)
    layer = make("concave", problem, fallback=fallback)
    if fallback is None:
        with pytest.raises(SolverError, match="rows 1") as err:
            layer(w)
        assert err.value.status == "Optimal Inaccurate" and layer.fallback_rows == 0
        return
    x = layer(w)
    assert layer.fallback_rows == 1
    clarabel = make("concave", problem, fallback=None)
    scs = make("concave", problem, solver="SCS")
    monkeypatch.setattr(diffcp.cone_program, "solve_internal", original)
    torch.testing.assert_close(x[1], scs(w)[1], rtol=0, atol=1e-6)
    torch.testing.assert_close(x[[0, 2]], clarabel(w)[[0, 2]], rtol=0, atol=0)


@pytest.mark.parametrize(("value", "status"), [(float("nan"), "non-finite solution"),
                                               (1.5, "infeasible solution")])
def test_bad_answers_raise_instead_of_returning(value: float, status: str, rng,
                                                random_instance, monkeypatch) -> None:
    f = instance("probabilistic", rng, random_instance)
    layer = make("lp", Problem(f, k=2, lam=1.0))
    original = convex._DiffcpRows._solve_row
    calls = []

    def corrupt(self, *args, **kwargs):
        row = original(self, *args, **kwargs)
        calls.append(None)
        if len(calls) == 2:
            row.x = np.full_like(row.x, value)
        return row

    monkeypatch.setattr(convex._DiffcpRows, "_solve_row", corrupt)
    with pytest.raises(SolverError) as err:
        layer(costs(f, rng, (3,)))
    assert err.value.status == status and err.value.rows == [1]


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_backward_failure_raises_solver_error(mode: str, rng, random_instance,
                                              monkeypatch) -> None:
    f = instance("coverage", rng, random_instance)
    w = costs(f, rng, (2,)).requires_grad_()
    x = make("lp", Problem(f, k=2, lam=1.0))(w)

    def broken(adjoint, dx, dy, ds):
        if mode == "raise":
            raise RuntimeError("lsqr broke down")
        dA, db, dc = adjoint(dx, dy, ds)
        return dA, db, np.full_like(dc, np.nan)

    monkeypatch.setattr(convex, "_adjoint", broken)
    with pytest.raises(SolverError, match="backward") as err:
        x.sum().backward()
    assert err.value.status == "backward failed" and err.value.rows == [0, 1]


# ----------------------------------------------------------------------------- options
def test_gamma_zero_warns_and_still_solves(rng, random_instance) -> None:
    f = instance("coverage", rng, random_instance)
    with pytest.warns(UserWarning, match="gamma=0"):
        layer = make("lp", Problem(f, k=2, lam=1.0), gamma=0.0)
    assert_feasible(layer(costs(f, rng, (2,))), 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make("lp", Problem(f, k=2, lam=1.0))  # the default gamma > 0 does not warn


def test_missing_relaxation_is_a_clear_construction_error(rng, random_instance) -> None:
    coverage = instance("coverage", rng, random_instance)
    with pytest.raises(relax.NotSupportedError, match="no concave_relaxation") as err:
        make("concave", Problem(coverage, k=2))
    assert "lp_relaxation" in str(err.value) and "'lp'" in str(err.value)
    tabular = random_instance("tabular", 4, 3, rng).f
    with pytest.raises(relax.NotSupportedError, match="no convex relaxation"):
        make("lp", Problem(tabular, k=2))


@pytest.mark.parametrize(("options", "error", "match"), [
    ({"gama": 0.1}, TypeError, "unknown option"),
    ({"solver": "ECOS"}, TypeError, "solver"),
    ({"eps": "1e-6"}, TypeError, "eps"),
    ({"max_iters": 1.5}, TypeError, "max_iters"),
    ({"gamma": -1.0}, ValueError, "gamma"),
    ({"gamma": float("inf")}, ValueError, "gamma"),
    ({"eps": 0.0}, ValueError, "eps"),
    ({"max_iters": 0}, ValueError, "max_iters"),
    ({"n_jobs": 0}, ValueError, "n_jobs"),
])
def test_bad_options(options: dict, error: type, match: str, rng, random_instance) -> None:
    f = instance("coverage", rng, random_instance)
    with pytest.raises(error, match=match):
        make("lp", Problem(f, k=2), **options)


# ----------------------------------------------------------------------------- devices
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_costs_give_cuda_decisions_and_gradients(rng, random_instance) -> None:
    f = instance("probabilistic", rng, random_instance)
    layer = make("concave", Problem(f, k=2, lam=1.0))
    w_cpu = costs(f, rng, (3,)).float()
    w = w_cpu.cuda().requires_grad_()
    x = layer(w)
    assert x.device == w.device and x.dtype == torch.float32
    x.sum().backward()
    assert w.grad.device == w.device
    torch.testing.assert_close(x.cpu(), layer(w_cpu), atol=1e-6, rtol=0)
