"""B2, batched: every registered solver on 256 instances, as ratios to ``dcsg``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from comparisons.tooling.bench.harness import (
    BENCHMARKS,
    DTYPE,
    Echo,
    Sizes,
    clock,
    interleaved,
    make_target,
    random_costs,
    ratio,
    timed_forward,
    timed_forward_backward,
)


# ------------------------------------------------------------------------------- B2
def _b2_instance(sizes: Sizes, kind: str = "probabilistic") -> tuple[Any, float]:
    """The B2 instance: random sparse detection probabilities (``kind="probabilistic"``)
    or the same incidence pattern as plain weighted coverage (``kind="coverage"``)."""
    from relax import ProbabilisticCoverage, WeightedCoverage

    rng = np.random.default_rng(2)
    probs = sp.random(sizes.b2_n, sizes.b2_m, density=sizes.b2_density, random_state=3,
                      format="csr")
    probs.data = rng.uniform(0.2, 0.9, probs.nnz)
    weights = rng.uniform(0.5, 1.5, sizes.b2_m)
    start = clock()
    if kind == "probabilistic":
        f: Any = ProbabilisticCoverage(probs, weights)
    else:
        probs.data[:] = 1.0
        f = WeightedCoverage(probs, weights)
    return f, clock() - start


B2_SOLVERS: dict[str, dict[str, Any]] = {
    "csg": {}, "dcsg": {"seed": 0}, "perturbed": {"seed": 0},
    "smoothed-greedy": {"seed": 0}, "dbb": {}, "lp": {}, "concave": {},
}
_CONVEX = ("lp", "concave")


def _b2_table(sizes: Sizes, kind: str) -> tuple[Any, float, list[dict[str, Any]]]:
    from solvers import Problem, get, make

    f, build = _b2_instance(sizes, kind)
    problem = Problem(f, k=sizes.b2_k, lam=1.0)
    rng = np.random.default_rng(4)
    W = random_costs(f, rng, (sizes.b2_batch,), 0.2, 0.8)
    probe = torch.from_numpy(rng.standard_normal((sizes.b2_batch, f.n))).to(DTYPE)
    names = [name for name in B2_SOLVERS
             if get(name).__name__ != "ConcaveRelaxationSolver" or f.has_concave_relaxation]
    rows_of = {name: (sizes.b2_convex_rows if name in _CONVEX else sizes.b2_batch)
               for name in names}
    setup: dict[str, float] = {}
    fast: dict[str, Callable[[], dict[str, float]]] = {}
    slow: dict[str, Callable[[], dict[str, float]]] = {}
    for name in names:
        start = clock()
        solver = make(name, problem, **B2_SOLVERS[name]).eval()
        if name in _CONVEX:
            with torch.no_grad():
                solver(W[:2])  # builds the cvxpylayers program (canonicalization)
        setup[name] = clock() - start
        rows = rows_of[name]
        case = (timed_forward_backward(solver, W[:rows], probe[:rows]) if solver.differentiable
                else timed_forward(solver, W[:rows]))
        (slow if name in _CONVEX else fast)[name] = case
    times = interleaved(fast, sizes.b2_repeats)
    times.update(interleaved(slow, sizes.b2_convex_repeats))
    per = {}
    for name in names:
        t, rows = times[name], rows_of[name]
        forward = t.get("forward", t.get("solve"))
        backward = t.get("backward")
        per[name] = {"forward": forward / rows,
                     "backward": None if backward is None else backward / rows,
                     "total": (forward if backward is None else t["total"]) / rows}
    base = per["dcsg"]
    table = []
    for name in names:
        p = per[name]
        table.append({
            "function": kind, "solver": name, "rows_timed": rows_of[name],
            "setup_seconds": setup[name],
            "forward_ms_per_instance": 1e3 * p["forward"],
            "backward_ms_per_instance": None if p["backward"] is None else 1e3 * p["backward"],
            "total_ms_per_instance": 1e3 * p["total"],
            "forward_ratio_to_dcsg": ratio(p["forward"], base["forward"]),
            "backward_ratio_to_dcsg": ratio(p["backward"], base["backward"]),
            "total_ratio_to_dcsg": ratio(p["total"], base["total"]),
        })
    return f, build, table


def bench_b2(sizes: Sizes, echo: Echo) -> dict[str, Any]:
    """B2: per-instance forward and backward time of every solver, batched.

    The main table uses probabilistic coverage, which every solver accepts (``concave``
    needs it); a second table repeats it on weighted coverage with the same incidence
    pattern (every solver but ``concave``).
    """
    table, functions, builds, targets = [], {}, {}, []
    for kind in ("probabilistic", "coverage"):
        echo(f"  B2 on {kind}")
        f, build, rows = _b2_table(sizes, kind)
        table += rows
        functions[kind], builds[kind] = repr(f), build
        speedup = next(r for r in rows if r["solver"] == "lp")["total_ratio_to_dcsg"]
        targets.append(make_target(f"dcsg per instance (forward + backward) >= 300x faster than "
                               f"lp ({kind})", speedup, speedup is not None and speedup >= 300))
    return {
        "title": "B2: " + BENCHMARKS["B2"],
        "settings": {"functions": functions, "k": sizes.b2_k, "lam": 1.0,
                     "batch": sizes.b2_batch, "probabilities": "U(0.2, 0.9)",
                     "weights": "U(0.5, 1.5)", "costs": "U(0.2, 0.8) x singleton value",
                     "options": {k: v for k, v in B2_SOLVERS.items() if v},
                     "convex_rows": sizes.b2_convex_rows, "rounds": sizes.b2_repeats,
                     "convex_rounds": sizes.b2_convex_repeats},
        "build_seconds": builds,
        "rows": table,
        "targets": targets,
        "notes": [
            "First table: one probabilistic-coverage instance serves every solver (concave "
            "needs it). Second: weighted coverage on the same incidence pattern (p = 1), "
            "every solver but concave. Default solver options, seeded where random.",
            f"lp and concave solve one cone program per row (CLARABEL through diffcp); they "
            f"are timed on the first {sizes.b2_convex_rows} rows and reported per instance. "
            f"Their setup time includes building the cvxpylayers program.",
            "csg is discrete: no backward. perturbed and smoothed-greedy run 32 samples per "
            "instance.",
        ],
    }
