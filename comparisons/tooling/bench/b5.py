"""B5, kernel cut-offs: both kernels of every choice in :mod:`relax.tuning`, on either
side of its cut-off, so a machine where a cut-off no longer holds shows it.

Each point is one instance and batch; the two kernels are forced through the function's
``tuning`` (``dataclasses.replace``) or D-CSG's ``fused`` option, both exact, and the
row reports which one the default plan picks and the other's time over the planned one
(>= 1: the plan picked the faster).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench.definition import Benchmark, Case, Instance, Part, Target
from comparisons.tooling.bench.harness import (
    DTYPE,
    Setting,
    Sizes,
    clock,
    random_incidence,
    timed_forward,
    timed_forward_backward,
)

_HUGE = 1 << 60
CPU = torch.device("cpu")


@dataclasses.dataclass(frozen=True)
class Choice:
    """One cut-off's two kernels: how to force each, and how to read the plan's pick."""

    field: str
    kernels: tuple[str, str]
    force: Callable[[Any, str], Any]  # (function, kernel) -> the function, tuned for it
    planned: Callable[[Setting], str]
    solver: str
    points: Callable[[bool], list[tuple[int, int, int, int]]]  # (n, m, nnz, rows)
    kind: str = "coverage"
    backward: bool = False
    options: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Cut-offs of the shared sparse kernels live in the module's TUNING: the kernel's
    # values, installed only while its case runs.
    shared: Callable[[str], dict[str, int]] | None = None
    # A solver option that picks the kernel instead: True for the first, False for the
    # second (D-CSG's ``fused``).
    option: str | None = None

    def solver_options(self, kernel: str) -> dict[str, Any]:
        """The solver's options for the case of ``kernel``."""
        if self.option is None:
            return dict(self.options)
        return {**self.options, self.option: kernel == self.kernels[0]}


def _tuned(f: Any, **cutoffs: int) -> Any:
    f.tuning = dataclasses.replace(f.tuning, **cutoffs)
    return f


def _plan(setting: Setting) -> Any:
    return setting.f.plan(tuple(setting.w.shape), setting.w.dtype, CPU)


def _build(n: int, m: int, nnz: int, kind: str, seed: int) -> Any:
    from relax import ProbabilisticCoverage, WeightedCoverage

    incidence = random_incidence(n, m, nnz, seed=seed)
    if kind == "coverage":
        return WeightedCoverage(incidence)
    incidence.data = np.random.default_rng(seed).uniform(0.1, 0.9, incidence.nnz)
    return ProbabilisticCoverage(incidence)


def _plan_without_compiled_greedy(setting: Setting) -> Any:
    # The default setting's function is its own (built for planning only): tune it.
    _tuned(setting.f, greedy_compiled_min_elements=_HUGE)
    return _plan(setting)


def _columns_planned(setting: Setting) -> str:
    from relax import tuning

    rows = setting.w.shape[0]
    return "embedding-bag" if rows > 1 and rows >= tuning.TUNING.bag_columns else "csr"


_FUSED_FUNCTIONS = [(15, 60, 412), (100, 1000, 2000), (1000, 10_000, 10_000),
                    (300, 3000, 30_000), (1000, 10_000, 100_000), (3000, 30_000, 100_000)]

CHOICES: dict[str, Choice] = {
    "greedy-compiled": Choice(
        field="greedy_compiled_min_elements", kernels=("compiled", "torch"),
        force=lambda f, k: _tuned(f, greedy_compiled_min_elements=0 if k == "compiled"
                                  else _HUGE),
        planned=lambda s: "compiled" if _plan(s).greedy == "compiled" else "torch",
        solver="csg",
        points=lambda tiny: [(30, 300, 600, 1), (30, 300, 600, 64), (60, 600, 1200, 1),
                             (60, 600, 1200, 64), (100, 1000, 2000, 1), (100, 1000, 2000, 64),
                             (1000, 10_000, 20_000, 16)][: 2 if tiny else None]),
    # The torch greedy states, where the compiled greedy does not run (other devices,
    # numba missing): planned as if it were absent.
    "greedy-incremental": Choice(
        field="greedy_incremental_entries",
        kernels=("incremental", "reevaluate"),
        force=lambda f, k: _tuned(f, greedy_incremental_entries=0,
                                  greedy_incremental_min_elements=0,
                                  greedy_compiled_min_elements=_HUGE)
        if k == "incremental" else _tuned(f, greedy_incremental_entries=_HUGE,
                                          greedy_compiled_min_elements=_HUGE),
        planned=lambda s: _plan_without_compiled_greedy(s).greedy, solver="csg",
        points=lambda tiny: [(30, 300, 600, 4), (30, 300, 600, 256), (100, 1000, 2000, 2),
                             (100, 1000, 2000, 64), (200, 2000, 4000, 16),
                             (200, 2000, 4000, 128), (400, 4000, 8000, 4),
                             (400, 4000, 8000, 64), (1000, 10_000, 20_000, 1),
                             (1000, 10_000, 20_000, 16)][: 2 if tiny else None]),
    "zero-counts": Choice(
        field="local_zero_entries", kernels=("local", "products"),
        force=lambda f, k: _tuned(f, local_zero_entries=0 if k == "local" else _HUGE),
        planned=lambda s: _plan(s).zero_counts, solver="dcsg", backward=True,
        options={"fused": False, "tau": 0.01},
        points=lambda tiny: [(100, 1000, 2000, 4), (100, 1000, 2000, 128),
                             (1000, 10_000, 20_000, 1), (1000, 10_000, 100_000, 1),
                             (1000, 10_000, 100_000, 8), (1000, 10_000, 100_000, 32),
                             (3000, 30_000, 300_000, 1), (10_000, 100_000, 1_000_000, 1)
                             ][: 2 if tiny else None]),
    "row-products": Choice(
        field="row_product_entries", kernels=("row-products", "trees"),
        force=lambda f, k: _tuned(f, row_product_entries=1, row_product_min_nnz=0)
        if k == "row-products" else _tuned(f, row_product_entries=_HUGE,
                                           row_product_min_nnz=_HUGE),
        planned=lambda s: _plan(s).gains_vjp, solver="dcsg", backward=True,
        kind="probabilistic",
        points=lambda tiny: [(100, 1000, 2000, 2), (100, 1000, 2000, 7), (100, 1000, 9000, 8),
                             (100, 1000, 9000, 32), (200, 2000, 20_000, 64),
                             (200, 2000, 30_000, 128), (300, 3000, 60_000, 64),
                             (300, 3000, 60_000, 128)][: 2 if tiny else None]),
    # D-CSG's engines: a cost model over n, nnz and rows (relax.tuning's fused_* and
    # torch_* fields), fitted to these points (_cost_fit); six functions, four batches.
    "fused-rows": Choice(
        field="fused_*, torch_*", kernels=("fused", "torch"),
        force=lambda f, k: f, planned=lambda s: "fused" if _fused_planned(s) else "torch",
        solver="dcsg", backward=True, option="fused",
        points=lambda tiny: [(n, m, nnz, rows) for n, m, nnz in _FUSED_FUNCTIONS
                             for rows in (1, 8, 32, 128)][: 2 if tiny else None]),
    # The compiled D-CSG kernels' row prefetch (solvers._prefetch), on or off: it pays
    # where the index array outgrows a core's L2, costs where the rows sit in cache.
    "prefetch": Choice(
        field="prefetch_min_entries", kernels=("prefetch", "plain"),
        force=lambda f, k: _tuned(f, prefetch_min_entries=0 if k == "prefetch" else _HUGE),
        planned=lambda s: ("prefetch" if s.f.entries - s.f.n >= s.f.tuning.prefetch_min_entries
                           else "plain"),
        solver="dcsg", backward=True, options={"fused": True},
        points=lambda tiny: [(100, 1000, 2000, 32), (1000, 10_000, 10_000, 32),
                             (1000, 10_000, 30_000, 8), (1000, 10_000, 50_000, 8),
                             (3000, 30_000, 100_000, 8), (3000, 30_000, 300_000, 1),
                             (10_000, 100_000, 1_000_000, 1)][: 2 if tiny else None]),
    "bag-columns": Choice(
        field="bag_columns", kernels=("embedding-bag", "csr"),
        force=lambda f, k: f, planned=_columns_planned, solver="dcsg", backward=True,
        options={"fused": False},
        shared=lambda k: {"bag_columns": 0 if k == "embedding-bag" else _HUGE},
        points=lambda tiny: [(200, 2000, 20_000, 8), (200, 2000, 20_000, 16),
                             (200, 2000, 20_000, 128), (1000, 10_000, 100_000, 16),
                             (1000, 10_000, 100_000, 64)][: 2 if tiny else None]),
}


def _fused_planned(setting: Setting) -> bool:
    from solvers import make

    return make("dcsg", setting.problem).plan(setting.w) == "fused"


def _instances(choice: Choice) -> Callable[[Sizes], list[Instance]]:
    def build(sizes: Sizes) -> list[Instance]:
        from solvers import Problem

        tiny = sizes.b3_repeats < 5
        out = []
        for i, (n, m, nnz, rows) in enumerate(choice.points(tiny)):
            start = clock()
            made = [_build(n, m, nnz, choice.kind, seed=100 + i) for _ in choice.kernels]
            build_s = clock() - start
            k = 5 if n <= 15 else 10
            w = torch.from_numpy(np.random.default_rng(i).uniform(0.0, 0.5, (rows, n))).to(DTYPE)
            probe = torch.from_numpy(np.random.default_rng(i + 1).standard_normal((rows, n))
                                     ).to(DTYPE)
            settings = {kernel: Setting(Problem(choice.force(f, kernel), k=k, lam=1.0), w, probe)
                        for kernel, f in zip(choice.kernels, made, strict=True)}
            default = Setting(Problem(_build(n, m, nnz, choice.kind, seed=100 + i), k=k,
                                      lam=1.0), w, probe)
            out.append(Instance(f"n={n} nnz={made[0].nnz} rows={rows}",
                                {"settings": settings, "default": default}, build_s,
                                {"n": n, "nnz": made[0].nnz, "rows": rows, "k": k,
                                 "planned": choice.planned(default)}))
        return out
    return build


def _case(choice: Choice, kernel: str) -> Case:
    def make(value: dict[str, Any]) -> Any:
        from solvers import make as make_solver

        setting = value["settings"][kernel]
        solver = make_solver(choice.solver, setting.problem,
                             **choice.solver_options(kernel)).eval()
        if choice.backward:
            run = timed_forward_backward(solver, setting.w, setting.probe)
        else:
            run = timed_forward(solver, setting.w)
        return run if choice.shared is None else _with_shared(run, choice.shared(kernel))
    return Case(make)


def _with_shared(run: Any, cutoffs: dict[str, int]) -> Any:
    """``run`` with the module's TUNING replaced by ``cutoffs`` while it runs."""
    from relax import tuning

    def wrapped() -> Any:
        before = tuning.TUNING
        tuning.TUNING = dataclasses.replace(before, **cutoffs)
        try:
            return run()
        finally:
            tuning.TUNING = before
    return wrapped


def _result(sizes: Sizes, measured: dict[str, Any], echo: Any) -> dict[str, Any]:
    rows = []
    for name, choice in CHOICES.items():
        first, second = choice.kernels
        for m in measured[name]:
            planned = m.instance.fields["planned"]
            other = second if planned == first else first
            rows.append({"cutoff": name, "field": choice.field, **m.instance.fields,
                         f"{first}_seconds": m.seconds(first),
                         f"{second}_seconds": m.seconds(second),
                         "other_over_planned": m.ratio(other, planned)})
    from relax import tuning

    return {"rows": rows, "tuning": tuning.describe(tuning.TUNING),  # the table as run
            "cost_fit": _cost_fit(measured["fused-rows"])}


def _cost_fit(measured: list[Any]) -> list[dict[str, Any]]:
    """The D-CSG cost model fitted to this run's fused-rows times: non-negative least
    squares on relative errors (each point's equation divided by its time), per engine;
    the fields' values as run beside the fitted ones (picoseconds, rounded)."""
    from scipy.optimize import nnls

    from relax import tuning
    from solvers.dcsg import COST_TERMS

    out = []
    for kernel, terms in COST_TERMS.items():
        design, target = [], []
        for m in measured:
            f = m.instance.fields
            steps = min(f["k"], f["n"])
            seconds = m.seconds(kernel)
            design.append([term(f["rows"], steps, f["n"], f["nnz"]) / seconds
                           for _, term in terms])
            target.append(1e12)  # the times in picoseconds
        if len(design) < len(terms):
            continue
        fitted, _ = nnls(np.asarray(design), np.asarray(target))
        out += [{"name": name, "value": getattr(tuning.TUNING, name), "fitted": round(value)}
                for (name, _), value in zip(terms, fitted, strict=True)]
    return out


def _settings(sizes: Sizes, measured: dict[str, Any]) -> dict[str, Any]:
    return {name: {"kernels": list(c.kernels), "solver": c.solver, "kind": c.kind,
                   "timed": "forward + backward" if c.backward else "forward",
                   "field": c.field} for name, c in CHOICES.items()} | {
        "rounds": sizes.b3_repeats, "dtype": "float32", "lam": 1.0}


def _worst(result: dict[str, Any]) -> float | None:
    ratios = [r["other_over_planned"] for r in result["rows"]
              if r["other_over_planned"] is not None]
    return min(ratios) if ratios else None


B5 = Benchmark(
    name="B5", title="kernel cut-offs: both kernels of each relax.tuning choice, either side",
    parts={name: Part(_instances(c), {k: _case(c, k) for k in c.kernels},
                      rounds={"": "b3_repeats"}) for name, c in CHOICES.items()},
    baseline="", result=_result, settings=_settings,
    targets=(Target("every point: the planned kernel within 10% of the faster "
                    "(other / planned >= 0.9)", _worst, lambda r: r >= 0.9),),
    notes=("other_over_planned < 1 marks a point where the default plan picked the slower "
           "kernel on this machine: the cut-off (the field) would move.",
           "D-CSG's engines are chosen by a cost model (solvers.dcsg.engine_costs) whose "
           "fields the last table fits to this run's fused-rows times: copy the fitted "
           "values into relax.tuning to retune a machine."),
)
