"""Convex-relaxation layers ``lp`` and ``concave``: a cone program per row, via cvxpylayers.

For costs ``w`` (one row of a batch) the layer returns the unique maximizer of

    maximize   R(x) - lam * w.x - gamma * ||x||^2
    subject to 0 <= x <= 1,   sum(x) <= k,   A x <= c   (with groups),

where ``R`` is a concave relaxation of ``f`` that is exact at 0/1 points:

* ``lp``: ``R = f.lp_relaxation``, piecewise linear (coverage: ``sum_u a_u min(1, A_u.x)``;
  facility location: the assignment LP);
* ``concave``: ``R = f.concave_relaxation``, smooth (probabilistic coverage:
  ``sum_u a_u (1 - exp(sum_i x_i log(1 - p_iu)))``, an exponential-cone program).

With a partition matroid (:class:`~solvers.problem.Problem`'s ``groups``), ``A`` is the
constant 0/1 group-membership matrix ``(G, n)`` and ``c`` the constant capacities: the
constraint ``sum_{j in r} x_j <= c_r`` is linear in ``x`` with no parameter, so the
program stays DPP (``w`` remains its only parameter).

The map ``w -> x*(w)`` is differentiated implicitly through the cone program's optimality
conditions (diffcp, Agrawal et al. 2019): ``x.backward()`` costs one sparse least-squares
solve per row. ``gamma > 0`` matters: without it the ``lp`` program is a linear program whose
optimum is a vertex, piecewise constant in ``w``, so ``dx/dw = 0`` almost everywhere; the
quadratic term makes ``x*`` unique and piecewise affine in ``w`` (Wilder, Dilkina, Tambe 2019).

Every row is solved and checked on its own. A row whose solver status is anything but
solved (infeasible, inaccurate, iteration limit, an exception inside the solver or diffcp),
whose answer is not finite, or whose answer violates ``0 <= x <= 1, sum(x) <= k`` (or a
group's capacity) by more than ``feas_tol`` makes the call raise
:class:`~solvers.base.SolverError` naming the rows and the status; so does a failed or
non-finite backward pass. Answers within ``feas_tol`` are projected into the feasible set
(clamp, scale each group with ``sum > c_r`` down to ``c_r``, then the row if ``sum > k``)
with an identity gradient, so the output is feasible to rounding.

Solver choice (the ``solver`` option): CLARABEL (default) is the fastest of the cone
solvers cvxpylayers can call here and stops within about ``1e-5``-``1e-4`` of the
optimum on degenerate (piecewise-linear) programs; it cannot be tightened much (at
``1e-10`` it returns AlmostSolved, rejected as inaccurate). For high accuracy use
``solver="SCS"`` (default ``eps`` 1e-8). SCS at its own default 1e-4, which cvxpylayers'
stock path runs, is off by about ``1e-3`` in ``x`` and returns bound violations.

Reference: Wilder, Dilkina, Tambe, "Melding the data-decisions pipeline: decision-focused
learning for combinatorial optimization", AAAI 2019; Agrawal, Amos, Barratt, Boyd, Diamond,
Kolter, "Differentiable convex optimization layers", NeurIPS 2019.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, ClassVar, Literal

import numpy as np
import scipy.sparse as sp
import torch

from relax.base import NotSupportedError
from relax.validation import check_real
from solvers.base import Solver, SolverError
from solvers.problem import Problem
from solvers.registry import register

__all__ = ["ConcaveRelaxationSolver", "ConvexOptions", "ConvexRelaxationSolver",
           "LPRelaxationSolver"]

# Solver tolerance when ``eps`` is not given. CLARABEL's own defaults are 1e-8; SCS's own
# default (1e-4) leaves x off by ~1e-3 and gradients by up to 16%, so it is tightened.
_DEFAULT_EPS = {"CLARABEL": 1e-8, "SCS": 1e-8}
# CLARABEL's own iteration limit, to recognize "MaxIterations" (diffcp reports "Failure").
_CLARABEL_MAX_ITER = 200
_SCS_STATUS = re.compile(r"returned status (.+)$")


# ----------------------------------------------------------------------------- options
@dataclasses.dataclass(frozen=True)
class ConvexOptions:
    """Options of the ``lp`` and ``concave`` layers.

    Attributes:
        gamma: weight of the smoothing term ``-gamma * ||x||^2`` (``>= 0``), in the units of
            the objective: a coordinate is fractional when its net gain ``f``-gain minus
            ``lam * w`` lies within about ``2 * gamma`` of the trade-off, so ``gamma`` should be
            on the scale of the marginal gains. The default 1 suits unit-weight coverage: on
            random n=8, m=16 instances (singleton values 2-4, costs 0.2-1 times them) the
            share of rows whose gradient is exactly zero (a vertex optimum) was 0-7% with
            ``gamma = 1`` and 36-64% with ``gamma = 0.1``. ``0`` gives the unregularized
            relaxation (warned: zero gradients almost everywhere for ``lp``).
        solver: the cone solver diffcp runs, ``"CLARABEL"`` (interior point, default:
            fastest) or ``"SCS"`` (first-order: slower, but its answers are exact to ``eps``).
        eps: solver tolerance (CLARABEL: ``tol_gap_abs = tol_gap_rel = tol_feas``; SCS:
            ``eps_abs = eps_rel``). ``None``: 1e-8 (CLARABEL's own default; SCS's own 1e-4 is
            too loose, see the module docstring).
        max_iters: iteration limit (``None``: the solver's default: CLARABEL 200, SCS 1e5).
        feas_tol: largest bound violation accepted before projecting the answer back;
            ``None``: ``max(1e-6, 100 * eps)``.
        mode: diffcp's derivative mode, ``"lsqr"`` (sparse, default and fastest here),
            ``"lsmr"`` or ``"dense"``.
        n_jobs: threads solving (and differentiating) rows in parallel. ``1`` (serial) by
            default: extra threads gained little and noisily on 2 cores, and a training
            loop usually has other uses for the cores.
        fallback: with ``solver="CLARABEL"``, re-solve a row CLARABEL leaves unsolved
            ("Optimal Inaccurate", its iteration limit) with ``"SCS"`` at ``eps`` (default
            1e-8), which converges where the interior point stalls on near-degenerate
            programs; ``None``: such a row raises ``SolverError`` at once. Rows that fell
            back are counted in the solver's ``fallback_rows``.
    """

    gamma: float = 1.0
    solver: Literal["CLARABEL", "SCS"] = "CLARABEL"
    eps: float | None = None
    max_iters: int | None = None
    feas_tol: float | None = None
    mode: Literal["lsqr", "lsmr", "dense"] = "lsqr"
    n_jobs: int = 1
    fallback: Literal["SCS"] | None = "SCS"

    def validate(self) -> None:
        """Finite ``gamma >= 0``; positive finite ``eps`` and ``feas_tol``; counts >= 1."""
        check_real(self.gamma, "gamma", minimum=0.0)
        for name in ("eps", "feas_tol"):
            if getattr(self, name) is not None:
                check_real(getattr(self, name), name, minimum=0.0, strict=True)
        if self.max_iters is not None and self.max_iters < 1:
            raise ValueError(f"max_iters: must be >= 1, got {self.max_iters}")
        if self.n_jobs < 1:
            raise ValueError(f"n_jobs: must be >= 1, got {self.n_jobs}")

    @property
    def tolerance(self) -> float:
        """The solver tolerance in effect."""
        return self.eps if self.eps is not None else _DEFAULT_EPS[self.solver]

    @property
    def feasibility_tolerance(self) -> float:
        """The bound violation accepted in effect."""
        return self.feas_tol if self.feas_tol is not None else max(1e-6, 100 * self.tolerance)

    def solver_kwargs(self, solver: str | None = None) -> dict[str, Any]:
        """Keyword arguments for diffcp's ``solve_internal`` (passed on to ``solver``, by
        default the ``solver`` option)."""
        solver = solver or self.solver
        eps = self.eps if self.eps is not None else _DEFAULT_EPS[solver]
        if solver == "CLARABEL":
            kwargs: dict[str, Any] = {"tol_gap_abs": eps, "tol_gap_rel": eps, "tol_feas": eps}
            if self.max_iters is not None:
                kwargs["max_iter"] = self.max_iters
        else:
            kwargs = {"eps_abs": eps, "eps_rel": eps}
            if self.max_iters is not None:
                kwargs["max_iters"] = self.max_iters
        return kwargs


# ------------------------------------------------------------- per-row diffcp backend
@dataclasses.dataclass
class _Row:
    """One row's solve: primal/dual solution or the reason it failed."""

    status: str
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    adjoint: Callable[..., Any] | None = None
    detail: str = ""


def _adjoint(adjoint: Callable[..., Any], dx: np.ndarray, dy: np.ndarray, ds: np.ndarray
             ) -> tuple[Any, np.ndarray, np.ndarray]:
    """diffcp's adjoint derivative ``(dx, dy, ds) -> (dA, db, dc)`` of one row."""
    return adjoint(dx, dy, ds)


def _map(fn: Callable[[int], Any], count: int, n_jobs: int) -> list[Any]:
    if n_jobs <= 1 or count <= 1:
        return [fn(i) for i in range(count)]
    with ThreadPoolExecutor(max_workers=min(n_jobs, count)) as pool:
        return list(pool.map(fn, range(count)))


def _failure(what: str, statuses: dict[int, str], total: int, detail: str) -> SolverError:
    rows = sorted(statuses)
    shown = ", ".join(map(str, rows[:10])) + (", ..." if len(rows) > 10 else "")
    counts = "; ".join(f"{s!r} x{c}" for s, c in Counter(statuses.values()).most_common())
    message = f"{what}: {len(rows)} of {total} rows failed (rows {shown}); status {counts}"
    if detail:
        message += f"; first failure: {detail}"
    return SolverError(message, status=statuses[rows[0]], rows=rows)


class _DiffcpRows:
    """The solve/derivative half of a cvxpylayers ``SolverInterface``, one row at a time.

    cvxpylayers' built-in diffcp path drops the solver's status (diffcp only raises for SCS
    failures; CLARABEL's iteration limit comes back as a silent, wrong answer), so rows are
    solved here through diffcp's ``solve_and_derivative_internal``, which keeps the status.
    The problem data arrive in cvxpylayers' DIFFCP layout: ``A`` holds the non-zeros of
    ``[-A | b]`` (CSC, structure from canonicalization), ``q`` is ``[c, offset]``.
    """

    canon_solver = "DIFFCP"
    supports_quad_obj = False

    def __init__(self, options: ConvexOptions) -> None:
        self.method = options.solver
        self.kwargs = options.solver_kwargs()
        self.max_iters = options.max_iters
        self.mode = options.mode
        self.n_jobs = options.n_jobs
        self.fallback = options.fallback if options.solver == "CLARABEL" else None
        self.fallback_kwargs = options.solver_kwargs(self.fallback) if self.fallback else {}
        self.fallback_rows = 0  # rows re-solved by the fallback solver, over all calls

    def setup(self, ctx: Any) -> None:
        """Keep the canonical structure: CSC indices of ``[-A | b]`` and the cone sizes."""
        from cvxpy.reductions.solvers.conic_solvers.scs_conif import dims_to_solver_dict

        if ctx.reduced_P.reduced_mat is not None:
            raise ValueError("convex layer: a quadratic objective reached the cone solver")
        indices, indptr, shape = ctx.reduced_A.problem_data_index
        pattern = sp.csc_matrix((np.ones(len(indices)), indices, indptr), shape=shape)
        if not pattern.has_canonical_format:
            # The backward pass reads diffcp's dA (canonical CSC) in the layer's entry order.
            raise ValueError("convex layer: canonicalization gave a non-canonical CSC matrix")
        self.structure = (indices, indptr)
        self.shape = tuple(shape)
        self.b_index = indices[indptr[-2]:indptr[-1]]
        self.cones = dims_to_solver_dict(ctx.cone_dims)

    def set_params(self, params: list) -> None:
        """No use for raw parameter values."""

    # ------------------------------------------------------------------ forward
    def _status(self, result: dict[str, Any], method: str) -> str:
        status = str(result["info"]["status"])
        if method == "CLARABEL" and status == "Failure":
            limit = self.max_iters if self.max_iters is not None else _CLARABEL_MAX_ITER
            if int(result["info"].get("iter", -1)) >= limit:
                status = "MaxIterations"  # CLARABEL's name; diffcp maps it to "Failure"
        return status

    def _solve_row(self, q: np.ndarray, a: np.ndarray, needs_grad: bool) -> _Row:
        row = self._solve_row_with(q, a, needs_grad, self.method, self.kwargs)
        if row.x is None and self.fallback is not None:
            again = self._solve_row_with(q, a, needs_grad, self.fallback, self.fallback_kwargs)
            if again.x is not None:
                self.fallback_rows += 1
                return again
            row.detail += f"; {self.fallback} fallback: {again.detail}"
        return row

    def _solve_row_with(self, q: np.ndarray, a: np.ndarray, needs_grad: bool, method: str,
                        kwargs: dict[str, Any]) -> _Row:
        from diffcp import cone_program

        data = sp.csc_matrix((a, *self.structure), shape=self.shape)
        A, b, c = -data[:, :-1], data[:, -1].toarray().ravel(), q[:-1]
        try:
            if needs_grad:
                result = cone_program.solve_and_derivative_internal(
                    A, b, c, self.cones, solve_method=method, mode=self.mode, **kwargs)
            else:
                A.eliminate_zeros()
                result = cone_program.solve_internal(
                    A, b, c, self.cones, solve_method=method, **kwargs)
        except Exception as err:  # diffcp raises for SCS failures, the solvers for bad data
            found = _SCS_STATUS.search(str(err))
            status = found.group(1) if found else f"error ({type(err).__name__})"
            return _Row(status=status, detail=f"{type(err).__name__}: {err}")
        status = self._status(result, method)
        if status.lower() != "solved":
            return _Row(status=status, detail=f"{method} returned status {status!r} "
                        f"after {result['info'].get('iter', '?')} iterations")
        return _Row(status=status, x=np.asarray(result["x"]), y=np.asarray(result["y"]),
                    adjoint=result.get("DT"))

    def solve_torch_batch(self, P: Any, q: torch.Tensor, A: torch.Tensor, dims: Any,
                          solver_args: dict, needs_grad: bool) -> tuple[Any, Any, Any]:
        """Solve every row (batch first); raise ``SolverError`` naming the rows that fail."""
        q_np = q.detach().cpu().numpy().astype(np.float64, copy=False)
        a_np = A.detach().cpu().numpy().astype(np.float64, copy=False)
        with warnings.catch_warnings():
            # diffcp warns for SCS's inaccurate answers; the status check below rejects them.
            warnings.filterwarnings("ignore", message="Solved/Inaccurate")
            rows: list[_Row] = _map(lambda i: self._solve_row(q_np[i], a_np[i], needs_grad),
                                    q_np.shape[0], self.n_jobs)
        bad = {i: r.status for i, r in enumerate(rows) if r.x is None}
        if bad:
            raise _failure(f"{self.method} solve", bad, len(rows), rows[min(bad)].detail)
        primal = torch.from_numpy(np.stack([r.x for r in rows]))
        dual = torch.from_numpy(np.stack([r.y for r in rows]))
        return primal, dual, [r.adjoint for r in rows]

    # ----------------------------------------------------------------- backward
    def _adjoint_row(self, adjoint: Any, dx: np.ndarray, dy: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray] | str:
        if adjoint is None:
            return "no derivative (solved without gradient tracking)"
        try:
            dA, db, dc = _adjoint(adjoint, dx, dy, np.zeros(self.shape[0]))
            dA_values = -np.asarray(sp.csc_matrix(dA).data)
            grad_q = np.append(np.asarray(dc, dtype=np.float64), 0.0)
            grad_a = np.concatenate([dA_values, np.asarray(db)[self.b_index]])
        except Exception as err:  # lsqr, shape mismatches, anything inside diffcp
            return f"{type(err).__name__}: {err}"
        if grad_a.shape[0] != len(self.structure[0]):
            return (f"adjoint has {grad_a.shape[0]} constraint entries, "
                    f"expected {len(self.structure[0])}")
        if not (np.isfinite(grad_q).all() and np.isfinite(grad_a).all()):
            return "non-finite derivative"
        return grad_q, grad_a

    def derivative_torch_batch(self, dprimal: torch.Tensor, ddual: torch.Tensor,
                               state: Sequence[Any]) -> tuple[None, torch.Tensor, torch.Tensor]:
        """Adjoint derivative per row: ``(dx, dy) -> (dq, dA)``; ``SolverError`` on failure."""
        dx = dprimal.detach().cpu().numpy().astype(np.float64, copy=False)
        dy = ddual.detach().cpu().numpy().astype(np.float64, copy=False)
        out = _map(lambda i: self._adjoint_row(state[i], dx[i], dy[i]), len(state), self.n_jobs)
        bad = {i: "backward failed" for i, r in enumerate(out) if isinstance(r, str)}
        if bad:
            raise _failure("diffcp backward", bad, len(out), str(out[min(bad)]))
        grad_q = torch.from_numpy(np.stack([r[0] for r in out])).to(dprimal.dtype)
        grad_a = torch.from_numpy(np.stack([r[1] for r in out])).to(dprimal.dtype)
        return None, grad_q, grad_a


@functools.cache
def _interface_class() -> type:
    # Built on first use so that importing solvers does not import cvxpylayers.
    from cvxpylayers.interfaces.base import SolverInterface

    return type("DiffcpRowsInterface", (_DiffcpRows, SolverInterface),
                {"__module__": __name__, "__doc__": _DiffcpRows.__doc__})


# ------------------------------------------------------------------ output projection
class _ProjectFeasible(torch.autograd.Function):
    """Forward: clamp into ``[0, 1]``, scale groups with ``sum > c_r`` down to ``c_r``, then
    rows with ``sum > k`` down to ``k``.

    Backward: identity. Applied only to answers already within ``feas_tol`` of feasible,
    so it removes solver round-off without changing the layer's derivative. Every step only
    shrinks coordinates, so a later step keeps the earlier bounds.
    """

    @staticmethod
    def forward(x: torch.Tensor, k: float, groups: torch.Tensor | None,
                capacity: torch.Tensor | None) -> torch.Tensor:
        y = x.clamp(0.0, 1.0)
        if groups is not None and capacity is not None:
            sums = y.new_zeros((*y.shape[:-1], capacity.shape[0])).index_add(-1, groups, y)
            caps = capacity.to(y.dtype)
            over = sums > caps
            scale = torch.where(over, caps / torch.where(over, sums, 1.0), 1.0)
            y = y * scale.index_select(-1, groups)
        total = y.sum(-1, keepdim=True)
        over = total > k
        scale = torch.where(over, k / torch.where(over, total, 1.0), 1.0)
        return y * scale

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: torch.Tensor) -> None:
        pass

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        return grad, None, None, None


# ---------------------------------------------------------------------------- solvers
class ConvexRelaxationSolver(Solver):
    """``argmax_x R(x) - lam w.x - gamma ||x||^2`` over ``{0 <= x <= 1, sum(x) <= k}``,
    intersected with the group capacities ``A x <= c`` when the problem has groups.

    A ``cvxpylayers.torch.CvxpyLayer`` over the program (``w`` a DPP parameter), built once
    on first call; a ``(..., n)`` batch is solved as one ``(B, n)`` layer call. The layer
    works in float64 on the CPU; results go back to ``w``'s device and dtype. Subclasses
    choose the relaxation ``R`` by ``relaxation`` (the name of the ``SetFunction`` method).

    Raises:
        NotSupportedError: at construction, when ``f`` lacks the relaxation.
        SolverError: from a call, when a row fails (see the module docstring).
    """

    relaxation: ClassVar[str] = ""
    differentiable = True
    supports_groups = True
    Options = ConvexOptions

    def __init__(self, problem: Problem, **options: Any) -> None:
        super().__init__(problem, **options)
        f = problem.f
        if not getattr(f, f"has_{self.relaxation}", False):
            others = [f"{r} (solver {_BY_RELAXATION[r]!r})" if r in _BY_RELAXATION else r
                      for r in f.relaxations()]
            raise NotSupportedError(
                f"{self.name}: {type(f).__name__} has no {self.relaxation}; it provides: "
                f"{', '.join(others) or 'no convex relaxation'}")
        if self.options.gamma == 0:
            warnings.warn(f"{self.name}: gamma=0 solves the unregularized relaxation; its "
                          f"solution is piecewise constant in w, so gradients are zero almost "
                          f"everywhere (Wilder et al. 2019); use gamma > 0 to learn through it",
                          stacklevel=2)
        # A plain dict, not a submodule: the layer's buffers must stay on the CPU.
        self._cache: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Copies and pickles drop the built layer (torch sparse buffers and a class made at
        # run time do not copy); it is rebuilt on the next call.
        state = dict(super().__getstate__())
        state["_cache"] = {}
        return state

    def _layer(self) -> Any:
        layer = self._cache.get("layer")
        if layer is None:
            self._cache["program"], layer = self._build()
            self._cache["layer"] = layer
        return layer

    @property
    def program(self) -> Any:
        """The layer's ``cvxpy.Problem`` (parameter ``cost`` = ``lam * w``), built on first use."""
        self._layer()
        return self._cache["program"]

    @property
    def fallback_rows(self) -> int:
        """Rows the ``fallback`` solver re-solved so far (0 before the first call)."""
        interface = self._cache.get("interface")
        return 0 if interface is None else interface.fallback_rows

    def group_matrix(self) -> sp.csr_matrix:
        """The constant 0/1 membership matrix ``A`` ``(G, n)``: ``A[r, j] = 1`` iff element
        ``j`` is in group ``r`` (the problem must have groups)."""
        groups = self.problem.groups
        if groups is None:
            raise ValueError(f"{self.name}: the problem has no groups")
        n = self.problem.n
        return sp.csr_matrix((np.ones(n), (groups.numpy(), np.arange(n))),
                             shape=(self.problem.num_groups, n))

    def _build(self) -> tuple[Any, Any]:
        import cvxpy as cp
        from cvxpylayers.torch import CvxpyLayer

        n, k, gamma = self.problem.n, self.problem.k, self.options.gamma
        x = cp.Variable(n, name="x")
        cost = cp.Parameter(n, name="cost")  # lam * w, so lam = 0 keeps the program DPP
        value, constraints = getattr(self.problem.f, self.relaxation)(x)
        objective = value - cost @ x
        if gamma > 0:
            objective = objective - gamma * cp.sum_squares(x)
        feasible = [x >= 0, x <= 1, cp.sum(x) <= k]
        if self.problem.capacity is not None:
            # Constants only (no parameter): the partition matroid keeps the program DPP.
            capacity = self.problem.capacity.numpy().astype(np.float64)
            feasible.append(self.group_matrix() @ x <= capacity)
        program = cp.Problem(cp.Maximize(objective), [*feasible, *constraints])
        if not program.is_dcp(dpp=True):
            raise ValueError(f"{self.name}: {type(self.problem.f).__name__}.{self.relaxation} "
                             f"does not give a DPP-compliant concave program")
        interface = self._cache["interface"] = _interface_class()(self.options)
        return program, CvxpyLayer(program, parameters=[cost], variables=[x], solver=interface)

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        n = self.problem.n
        flat = w.reshape(-1, n)
        if flat.shape[0] == 0:
            return 0 * w  # keeps the graph: an empty batch has an (empty) zero gradient
        cost = self.problem.lam * flat.to(device="cpu", dtype=torch.float64)
        (x,) = self._layer()(cost)
        x = self._checked(x)
        return x.to(device=w.device, dtype=w.dtype).reshape(w.shape)

    def _checked(self, x: torch.Tensor) -> torch.Tensor:
        """Reject non-finite or infeasible rows; project the rest onto the feasible set."""
        tol, k = self.options.feasibility_tolerance, float(self.problem.k)
        groups = capacity = None
        if self.problem.has_groups:
            groups, capacity = self.problem.partition_on(x.device)
        with torch.no_grad():
            finite = torch.isfinite(x).all(-1)
            safe = torch.where(finite.unsqueeze(-1), x, 0.0)
            violation = safe.sum(-1) - k
            if safe.shape[-1]:
                violation = violation.maximum((-safe).amax(-1)).maximum((safe - 1).amax(-1))
            if capacity is not None:
                excess = self.problem.group_sums(safe) - capacity.to(safe.dtype)
                violation = violation.maximum(excess.amax(-1))
            inside = violation <= tol
        if not bool(finite.all()):
            bad = {i: "non-finite solution" for i in torch.nonzero(~finite).flatten().tolist()}
            raise _failure(f"{self.name} output", bad, x.shape[0], "")
        if not bool(inside.all()):
            rows = torch.nonzero(~inside).flatten().tolist()
            worst = float(violation[rows].max())
            bad = {i: "infeasible solution" for i in rows}
            raise _failure(f"{self.name} output", bad, x.shape[0],
                           f"violation {worst:.3g} > feas_tol {tol:.3g}")
        return _ProjectFeasible.apply(x, k, groups, capacity)


@register
class LPRelaxationSolver(ConvexRelaxationSolver):
    """``lp``: the piecewise-linear relaxation plus quadratic smoothing (Wilder et al. 2019)."""

    name = "lp"
    description = ("LP relaxation with quadratic smoothing, cvxpylayers convex layer "
                   "(Wilder et al., AAAI 2019)")
    relaxation = "lp_relaxation"


@register
class ConcaveRelaxationSolver(ConvexRelaxationSolver):
    """``concave``: the smooth (exponential-cone) relaxation plus quadratic smoothing."""

    name = "concave"
    description = ("smooth concave (exponential-cone) relaxation with quadratic smoothing, "
                   "cvxpylayers convex layer")
    relaxation = "concave_relaxation"


_BY_RELAXATION = {"lp_relaxation": "lp", "concave_relaxation": "concave"}
