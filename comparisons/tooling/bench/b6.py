"""B6, the constraint's cost: each solver with and without the partition matroid.

One multi-robot instance (:func:`~comparisons.learning.scenarios.make_scenario`, kind
``multi-robot``: each robot may fly one of its own candidate routes) is solved by every
solver twice in the same interleaved rounds: on the constrained problem (groups, capacity
1) and on the same function with the cardinality constraint alone, ``k = robots``. The
table gives per-instance times and the ratio constrained / unconstrained. ``lp`` solves
one cone program per row, so it is timed on a sub-batch in rounds of its own. A solver
that refuses groups (``supports_groups`` unset) is listed as not applicable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench.definition import Benchmark, Case, Instance, Measured, Part, Target
from comparisons.tooling.bench.harness import (
    DTYPE,
    TINY,
    Run,
    Sizes,
    clock,
    random_costs,
    ratio,
    timed_forward,
    timed_forward_backward,
)

LAM = 1.0
# solver -> (options, timed forward + backward)
B6_SOLVERS: dict[str, tuple[dict[str, Any], bool]] = {
    "csg": ({}, False),
    "greedy": ({}, False),
    "dcsg": ({"seed": 0}, True),
    "perturbed": ({"seed": 0}, True),
    "dbb": ({}, True),
    "smoothed-greedy": ({"seed": 0}, True),
    "lp": ({}, True),
}
CONVEX = ("lp",)
VARIANTS = ("groups", "no groups")


@dataclass(frozen=True)
class Shape:
    """B6's instance size: robots x routes per robot on a grid, and the rows timed."""

    robots: int
    routes_per_robot: int
    grid: int
    route_length: int
    batch: int
    convex_rows: int


FULL_SHAPE = Shape(robots=8, routes_per_robot=25, grid=30, route_length=20, batch=64,
                   convex_rows=4)
TINY_SHAPE = Shape(robots=3, routes_per_robot=4, grid=8, route_length=5, batch=4,
                   convex_rows=2)


def shape_of(sizes: Sizes) -> Shape:
    """The instance size of a suite run (tiny for ``--tiny``)."""
    return TINY_SHAPE if sizes == TINY else FULL_SHAPE


@dataclass(frozen=True)
class Pair:
    """The instance's two problems on one function and the same cost rows."""

    problems: dict[str, Any]  # variant -> Problem
    W: torch.Tensor
    probe: torch.Tensor
    convex_rows: int


def _instances(sizes: Sizes) -> list[Instance]:
    from comparisons.learning.scenarios import MULTI_ROBOT, make_scenario
    from solvers import Problem

    shape = shape_of(sizes)
    start = clock()
    scenario = make_scenario(MULTI_ROBOT, grid=shape.grid, route_length=shape.route_length,
                             seed=0, robots=shape.robots,
                             routes_per_robot=shape.routes_per_robot)
    build = clock() - start
    f = scenario.f
    rng = np.random.default_rng(6)
    W = random_costs(f, rng, (shape.batch,), 0.2, 0.8)
    probe = torch.from_numpy(rng.standard_normal((shape.batch, f.n))).to(DTYPE)
    problems = {"groups": scenario.problem(lam=LAM),
                "no groups": Problem(f, k=shape.robots, lam=LAM)}
    fields = {"n": f.n, "robots": shape.robots, "routes_per_robot": shape.routes_per_robot,
              "nnz": f.nnz, "batch": shape.batch}
    return [Instance(f"{shape.robots} robots x {shape.routes_per_robot} routes",
                     Pair(problems, W, probe, shape.convex_rows), build, fields)]


def case_name(solver: str, variant: str) -> str:
    """The case of ``solver`` on the ``variant`` problem (``"groups"``/``"no groups"``)."""
    return f"{solver} ({variant})"


def _case(name: str, variant: str) -> Case:
    """``name`` on the variant's problem, forward + backward where differentiable;
    ``None`` (not applicable) where the solver refuses groups."""
    def make(pair: Pair) -> Run | None:
        from relax import NotSupportedError
        from solvers import make as make_solver

        options, backward = B6_SOLVERS[name]
        try:
            solver = make_solver(name, pair.problems[variant], **options).eval()
        except NotSupportedError:
            return None
        rows = pair.convex_rows if name in CONVEX else pair.W.shape[0]
        if name in CONVEX:
            with torch.no_grad():
                solver(pair.W[:2])  # builds the cvxpylayers program (canonicalization)
        if backward:
            return timed_forward_backward(solver, pair.W[:rows], pair.probe[:rows])
        return timed_forward(solver, pair.W[:rows])
    return Case(make, group="convex" if name in CONVEX else "")


CASES = {case_name(name, variant): _case(name, variant)
         for name in B6_SOLVERS for variant in VARIANTS}


def _rows(m: Measured) -> list[dict[str, Any]]:
    """One row per solver: per-instance times with and without groups, and their ratio."""
    pair: Pair = m.instance.value
    out = []
    for name, (_, backward) in B6_SOLVERS.items():
        rows = pair.convex_rows if name in CONVEX else pair.W.shape[0]
        with_groups, without = case_name(name, "groups"), case_name(name, "no groups")
        per: dict[str, float | None] = {}
        for key, case in (("groups", with_groups), ("free", without)):
            per[key] = m.seconds(case) / rows if case in m.times else None
        out.append({
            **m.instance.fields, "solver": name,
            "timed": "forward + backward" if backward else "forward", "rows_timed": rows,
            "unconstrained_ms_per_instance": None if per["free"] is None
            else 1e3 * per["free"],
            "constrained_ms_per_instance": None if per["groups"] is None
            else 1e3 * per["groups"],
            "constrained_over_unconstrained": ratio(per["groups"], per["free"]),
            "supports_groups": with_groups in m.times,
        })
    return out


def _result(sizes: Sizes, measured: dict[str, list[Measured]], echo: Any) -> dict[str, Any]:
    (m,) = measured["pair"]
    return {"build_seconds": m.instance.build_seconds, "rows": _rows(m)}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    (m,) = measured["pair"]
    pair: Pair = m.instance.value
    shape = shape_of(sizes)
    return {"function": repr(pair.problems["groups"].f),
            "constrained": repr(pair.problems["groups"]),
            "unconstrained": repr(pair.problems["no groups"]), "lam": LAM,
            "grid": shape.grid, "route_length": shape.route_length, "batch": shape.batch,
            "costs": "U(0.2, 0.8) x singleton value",
            "options": {k: v for k, (v, _) in B6_SOLVERS.items() if v},
            "convex_rows": shape.convex_rows, "rounds": sizes.b2_repeats,
            "convex_rounds": sizes.b2_convex_repeats}


def _dcsg_ratio(result: dict[str, Any]) -> float | None:
    return next(r for r in result["rows"] if r["solver"] == "dcsg"
                )["constrained_over_unconstrained"]


B6 = Benchmark(
    name="B6", title="constraint cost: each solver with and without the partition matroid",
    parts={"pair": Part(_instances, CASES,
                        rounds={"": "b2_repeats", "convex": "b2_convex_repeats"})},
    baseline=case_name("csg", "no groups"), result=_result, settings=_settings,
    targets=(Target("D-CSG forward + backward with groups <= 2x without",
                    _dcsg_ratio, lambda r: r <= 2),),
    notes=(
        "Both problems share the function and the cost rows; the unconstrained one keeps "
        "the cardinality k = robots only, so its decisions may give a robot several routes. "
        "Ratio > 1: the constraint's bookkeeping costs that much per solve.",
        "lp is timed on its own sub-batch (one cone program per row), its setup including "
        "the cvxpylayers program; csg and greedy are discrete: forward only.",
    ),
)
