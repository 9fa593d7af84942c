"""The benchmark suite behind ``diffsub bench`` (also ``python -m comparisons.bench``).

Four benchmarks, each timed as ratios against a baseline measured in the same process:

* **B1**, the seed's setting: coverage with ``n = 15`` routes, ``k = 5``, one instance.
  CSG, D-CSG forward, D-CSG forward + backward, as ratios to CSG (the seed reports D-CSG
  20-30x slower than CSG).
* **B2**, batched: ``B = 256`` cost vectors, ``n = 100``, ``m = 1000``, ``k = 10``, a
  probabilistic-coverage instance for every solver (``concave`` needs one). Per-instance
  forward and backward time of every registered solver, as ratios to ``dcsg``; ``lp`` and
  ``concave`` solve one cone program per row through cvxpylayers and are timed on a
  sub-batch of rows, reported per instance.
* **B3**, scale: ``n`` in {1,000; 10,000}, ``m = 10 n``, 100 incidences per element (up to
  10^6), ``k = 50``, batch 1: CSG (incremental gains, the default), CSG re-evaluating every
  gain at every step, lazy CSG, D-CSG forward and forward + backward; peak memory of each,
  measured in a fresh subprocess per case (``ru_maxrss``, minus the process's peak before
  the case ran), and how time grows with ``nnz``.
* **B4**, a peer: naive greedy at ``lam = 0`` (unweighted max coverage, the B3 instances)
  against apricot's ``MaxCoverageSelection`` with its ``naive`` and ``lazy`` optimizers
  when apricot-select is importable (``pip install 'diffsub[bench]'``); identical
  selections and the time ratio. Without apricot, B4 is reported as skipped.

Protocol (benchopt's lesson): building the instance and the solver is timed apart from
solving; every case gets a warm-up call, then the cases of one benchmark run in
interleaved rounds (so a change in machine load hits them alike) and each figure is the
median over the rounds. Costs and decisions are float32 (the training pipeline's dtype),
torch runs one intra-op thread, and the machine's load average is recorded with the
results: other processes inflate absolute times (ratios less so). ``--tiny`` runs every
benchmark at tiny sizes in a few seconds (a CI smoke test, not a measurement).

Backward time is that of ``(x * g).sum().backward()`` for a fixed random ``g``: one
vector-Jacobian product of the solver, without any task loss around it.

Outputs: ``bench.json`` (every figure, the targets and the provenance) and ``bench.md``
(the same as Markdown, meant for ``docs/results/performance.md``) in the output folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

__all__ = ["BENCHMARKS", "main", "memory_probe", "render_markdown", "run_benchmarks", "select"]

BENCHMARKS: dict[str, str] = {
    "B1": "the seed's setting: n = 15, k = 5, one instance",
    "B2": "batched: 256 instances, n = 100, m = 1000, k = 10",
    "B3": "scale: n up to 10,000, m = 10 n, up to 10^6 incidences, k = 50",
    "B4": "a peer: greedy max coverage against apricot",
}

DTYPE = torch.float32
Echo = Callable[[str], Any]


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes and repetition counts of one suite run (full or tiny)."""

    b1_repeats: int = 200
    b2_batch: int = 256
    b2_n: int = 100
    b2_m: int = 1000
    b2_k: int = 10
    b2_density: float = 0.02
    b2_convex_rows: int = 16
    b2_repeats: int = 5
    b2_convex_repeats: int = 2
    b3_sizes: tuple[tuple[int, int, int], ...] = ((1_000, 10_000, 100_000),
                                                 (10_000, 100_000, 1_000_000))
    b3_k: int = 50
    b3_repeats: int = 5
    memory_all_cases: bool = True


FULL = Sizes()
TINY = Sizes(b1_repeats=10, b2_batch=8, b2_n=20, b2_m=100, b2_k=4, b2_density=0.1,
             b2_convex_rows=2, b2_repeats=2, b2_convex_repeats=1,
             b3_sizes=((100, 1_000, 5_000), (300, 3_000, 15_000)), b3_k=10, b3_repeats=2,
             memory_all_cases=False)


# ---------------------------------------------------------------------------- timing
def _clock() -> float:
    return time.perf_counter()


def _interleaved(cases: dict[str, Callable[[], dict[str, float]]], repeats: int,
                 warmup: int = 1) -> dict[str, dict[str, float]]:
    """Run every case ``warmup`` times, then ``repeats`` interleaved rounds.

    Each case returns its phase times (``{"forward": s, "backward": s}`` or
    ``{"solve": s}``); the result holds, per case and phase, the median over the rounds
    (and ``"total"``, the median of the per-round sums, where there are several phases).
    """
    for _ in range(warmup):
        for fn in cases.values():
            fn()
    samples: dict[str, list[dict[str, float]]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            samples[name].append(fn())
    out: dict[str, dict[str, float]] = {}
    for name, runs in samples.items():
        phases = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
        if len(runs[0]) > 1:
            phases["total"] = statistics.median(sum(r.values()) for r in runs)
        phases["rounds"] = len(runs)
        out[name] = phases
    return out


def _timed(fn: Callable[[], Any]) -> Callable[[], dict[str, float]]:
    def run() -> dict[str, float]:
        start = _clock()
        fn()
        return {"solve": _clock() - start}
    return run


def _timed_forward_backward(solver: Any, w: torch.Tensor, probe: torch.Tensor
                            ) -> Callable[[], dict[str, float]]:
    """Forward with gradient tracking, then ``(x * probe).sum().backward()``."""
    def run() -> dict[str, float]:
        leaf = w.detach().requires_grad_()
        start = _clock()
        x = solver(leaf)
        mid = _clock()
        (x * probe).sum().backward()
        return {"forward": mid - start, "backward": _clock() - mid}
    return run


def _timed_forward(solver: Any, w: torch.Tensor) -> Callable[[], dict[str, float]]:
    def run() -> dict[str, float]:
        with torch.no_grad():
            start = _clock()
            solver(w)
            return {"solve": _clock() - start}
    return run


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b <= 0:
        return None
    return a / b


# ------------------------------------------------------------------------- instances
def _random_incidence(n: int, m: int, nnz: int, seed: int) -> sp.csr_array:
    """``nnz`` distinct (element, target) pairs drawn uniformly: a 0/1 ``(n, m)`` matrix."""
    rng = np.random.default_rng(seed)
    nnz = min(nnz, n * m)
    flat = np.unique(rng.integers(0, n * m, size=int(nnz * 1.02) + 16, dtype=np.int64))
    while flat.size < nnz:  # dense corner cases: top up
        flat = np.unique(np.concatenate([flat, rng.integers(0, n * m, size=nnz)]))
    flat = rng.permutation(flat)[:nnz]
    return sp.csr_array((np.ones(nnz), (flat // m, flat % m)), shape=(n, m))


def _costs(f: Any, rng: np.random.Generator, shape: tuple[int, ...], low: float,
           high: float) -> torch.Tensor:
    """Costs a random fraction ``[low, high)`` of each element's singleton value."""
    single = f.gains(torch.zeros(f.n, dtype=torch.float64)).numpy()
    return torch.from_numpy(rng.uniform(low, high, shape + (f.n,)) * single).to(DTYPE)


def _b3_instance(n: int, m: int, nnz: int, kind: str = "coverage"
                 ) -> tuple[Any, torch.Tensor, float]:
    """The B3/B4 instance: unweighted coverage (``kind="probabilistic"``: the same
    incidences with detection probabilities U(0.2, 0.9)) and batch-1 costs; also its
    build time."""
    from relax import ProbabilisticCoverage, WeightedCoverage

    incidence = _random_incidence(n, m, nnz, seed=n)
    start = _clock()
    if kind == "probabilistic":
        incidence.data = np.random.default_rng(n + 2).uniform(0.2, 0.9, incidence.nnz)
        f: Any = ProbabilisticCoverage(incidence)
    else:
        f = WeightedCoverage(incidence)
    build = _clock() - start
    w = _costs(f, np.random.default_rng(n + 1), (), 0.05, 0.4)
    return f, w, build


# ------------------------------------------------------------------------------- B1
def bench_b1(sizes: Sizes, echo: Echo) -> dict[str, Any]:
    """B1: CSG against D-CSG on the seed's ``n = 15, k = 5`` coverage instance."""
    from comparisons.scenarios import make_scenario
    from solvers import Problem, make

    start = _clock()
    scenario = make_scenario("coverage", n=15, seed=0)
    build = _clock() - start
    f = scenario.f
    problem = Problem(f, k=5, lam=1.0)
    w = _costs(f, np.random.default_rng(0), (), 0.2, 0.8)
    probe = torch.from_numpy(np.random.default_rng(1).standard_normal(f.n)).to(DTYPE)
    csg = make("csg", problem)
    dcsg = make("dcsg", problem, seed=0).eval()
    times = _interleaved({
        "csg": _timed_forward(csg, w),
        "dcsg forward": _timed_forward(dcsg, w),
        "dcsg forward + backward": _timed_forward_backward(dcsg, w, probe),
    }, sizes.b1_repeats, warmup=3)
    base = times["csg"]["solve"]
    rows = [
        {"case": "csg", "seconds": base, "ratio_to_csg": 1.0},
        {"case": "dcsg forward", "seconds": times["dcsg forward"]["solve"],
         "ratio_to_csg": _ratio(times["dcsg forward"]["solve"], base)},
        {"case": "dcsg forward + backward", "seconds": times["dcsg forward + backward"]["total"],
         "forward_seconds": times["dcsg forward + backward"]["forward"],
         "backward_seconds": times["dcsg forward + backward"]["backward"],
         "ratio_to_csg": _ratio(times["dcsg forward + backward"]["total"], base)},
    ]
    fb = rows[2]["ratio_to_csg"]
    return {
        "title": "B1: " + BENCHMARKS["B1"],
        "settings": {"function": repr(f), "k": 5, "lam": 1.0, "batch": 1,
                     "costs": "U(0.2, 0.8) x singleton value", "dcsg": "tau=0.1, eval mode",
                     "rounds": sizes.b1_repeats},
        "build_seconds": build,
        "rows": rows,
        "targets": [_target("D-CSG forward + backward <= 3x CSG", fb, fb is not None and fb <= 3)],
        "notes": ["The seed reports D-CSG 20-30x slower than CSG in this setting."],
    }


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
    start = _clock()
    if kind == "probabilistic":
        f: Any = ProbabilisticCoverage(probs, weights)
    else:
        probs.data[:] = 1.0
        f = WeightedCoverage(probs, weights)
    return f, _clock() - start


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
    W = _costs(f, rng, (sizes.b2_batch,), 0.2, 0.8)
    probe = torch.from_numpy(rng.standard_normal((sizes.b2_batch, f.n))).to(DTYPE)
    names = [name for name in B2_SOLVERS
             if get(name).__name__ != "ConcaveRelaxationSolver" or f.has_concave_relaxation]
    rows_of = {name: (sizes.b2_convex_rows if name in _CONVEX else sizes.b2_batch)
               for name in names}
    setup: dict[str, float] = {}
    fast: dict[str, Callable[[], dict[str, float]]] = {}
    slow: dict[str, Callable[[], dict[str, float]]] = {}
    for name in names:
        start = _clock()
        solver = make(name, problem, **B2_SOLVERS[name]).eval()
        if name in _CONVEX:
            with torch.no_grad():
                solver(W[:2])  # builds the cvxpylayers program (canonicalization)
        setup[name] = _clock() - start
        rows = rows_of[name]
        case = (_timed_forward_backward(solver, W[:rows], probe[:rows]) if solver.differentiable
                else _timed_forward(solver, W[:rows]))
        (slow if name in _CONVEX else fast)[name] = case
    times = _interleaved(fast, sizes.b2_repeats)
    times.update(_interleaved(slow, sizes.b2_convex_repeats))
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
            "forward_ratio_to_dcsg": _ratio(p["forward"], base["forward"]),
            "backward_ratio_to_dcsg": _ratio(p["backward"], base["backward"]),
            "total_ratio_to_dcsg": _ratio(p["total"], base["total"]),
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
        targets.append(_target(f"dcsg per instance (forward + backward) >= 300x faster than "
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


# ------------------------------------------------------------------------------- B3
B3_CASES = ("csg", "csg full re-evaluation", "csg lazy", "dcsg forward",
            "dcsg forward + backward", "dcsg torch path forward + backward",
            "sparse products of dcsg alone")


def _b3_solver(case: str, problem: Any) -> Any:
    from solvers import make

    if case == "csg":
        return make("csg", problem)
    if case == "csg full re-evaluation":
        return make("csg", problem, incremental=False)
    if case == "csg lazy":
        return make("csg", problem, lazy=True)
    if case.startswith("dcsg torch path"):
        return make("dcsg", problem, seed=0, fused=False).eval()
    return make("dcsg", problem, seed=0).eval()


def _sparse_products_alone(problem: Any) -> Callable[[], dict[str, float]]:
    """The ``4 k`` sparse products of D-CSG's batch-1 closed form, and nothing else: per
    step ``A^T r`` and ``A diag(a) P`` forward, ``diag(a) A^T v`` and ``A y`` backward
    (:meth:`relax.WeightedCoverage._gains_vjp`): the floor of that form with
    torch's sparse kernels."""
    f, k = problem.f, problem.budget
    plain, weighted = f._incidence(), f._weighted_incidence()
    column = torch.from_numpy(np.random.default_rng(9).random((f.n, 1))).to(DTYPE)

    def run() -> dict[str, float]:
        start = _clock()
        for _ in range(k):
            weighted.apply(plain.transposed.apply(column))
        mid = _clock()
        for _ in range(k):
            plain.apply(weighted.transposed.apply(column))
        return {"forward": mid - start, "backward": _clock() - mid}
    return run


def _dcsg_step_changes(problem: Any, w: torch.Tensor) -> dict[str, float]:
    """How much of the instance each D-CSG step touches, averaged over its ``k`` steps:
    the coordinates whose factor ``1 - s_i`` moves (the forward's change) and those with
    a non-zero softmax probability (the support of the backward's cotangent), each with
    the share of targets they cover. An update restricted to them (CSG's incremental
    trick) could skip only the other targets."""
    from relax.denormals import flush_denormals
    from solvers.dcsg import _forward

    tau = _b3_solver("dcsg forward", problem).options.tau  # the timed solver's
    with torch.no_grad(), flush_denormals():  # as D-CSG runs
        last, tapes = _forward(problem, w, tau, False, None)
    steps = tapes[0][1]
    incidence_t = problem.f._incidence().transposed

    def share(mask: torch.Tensor) -> float:
        return float((incidence_t.apply(mask.to(DTYPE).unsqueeze(-1)) > 0).to(DTYPE).mean())

    rests = [rest.reshape(-1) for rest, _, _, _ in steps]  # 1 - s before each step
    rests.append(torch.rsub(last.reshape(-1), 1))
    moved = [before != after for before, after in itertools.pairwise(rests)]
    support = [p.reshape(-1)[:-1] > 0 for _, p, _, _ in steps]
    changed = statistics.fmean(share(m) for m in moved)
    restricted, full = _restricted_update_seconds(problem.f, changed)
    return {"steps": len(steps),
            "coordinates_changed_mean": statistics.fmean(float(m.sum()) for m in moved),
            "coordinates_changed_max": max(float(m.sum()) for m in moved),
            "targets_changed_mean_fraction": changed,
            "softmax_support_mean": statistics.fmean(float(m.sum()) for m in support),
            "targets_in_support_mean_fraction": statistics.fmean(share(m) for m in support),
            "restricted_gains_update_seconds": restricted,
            "full_gains_product_seconds": full}


def _restricted_update_seconds(f: Any, share: float, repeats: int = 20
                               ) -> tuple[float, float]:
    """The gains update an incremental D-CSG step would make, ``gains += A diag(a) dP``
    over only ``share`` of the targets (random ones: their entries expanded, then one
    ``index_add_`` into the elements), against the whole product ``A diag(a) P`` (one
    CSR product). Medians of ``repeats`` interleaved rounds, in seconds."""
    from relax.segments import expand_ranges

    _, by_target = f._compressed(torch.zeros(1, dtype=DTYPE))
    covered = f._segments.covered
    generator = torch.Generator().manual_seed(11)
    count = max(1, round(share * len(covered)))
    targets = covered[torch.randperm(len(covered), generator=generator)[:count].sort().values]
    delta = torch.rand(count, generator=generator, dtype=DTYPE)
    weighted = f._weighted_incidence()
    column = torch.rand((len(covered), 1), generator=generator, dtype=DTYPE)

    def restricted() -> None:
        entries, owner = expand_ranges(by_target.start[targets], by_target.count[targets])
        torch.zeros(f.n, dtype=DTYPE).index_add_(0, by_target.index[entries], delta[owner])

    times = _interleaved({"restricted": _timed(restricted),
                          "whole": _timed(lambda: weighted.apply(column))}, repeats)
    return times["restricted"]["solve"], times["whole"]["solve"]


def _profile(fn: Callable[[], Any], top: int = 8) -> list[dict[str, Any]]:
    """The ``top`` operations of one run of ``fn`` by self CPU time (torch.profiler, whose
    own overhead inflates the many small ops), with their share of the total."""
    from torch.profiler import profile

    fn()
    with profile() as prof:
        fn()
    events = list(prof.key_averages())
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return [{"op": e.key, "calls": e.count, "self_ms": e.self_cpu_time_total / 1e3,
             "share": e.self_cpu_time_total / total} for e in events[:top]]


def _b3_case(case: str, problem: Any, w: torch.Tensor, probe: torch.Tensor
             ) -> Callable[[], dict[str, float]]:
    if case == "sparse products of dcsg alone":
        return _sparse_products_alone(problem)
    solver = _b3_solver(case, problem)
    if case.endswith("forward + backward"):
        return _timed_forward_backward(solver, w, probe)
    return _timed_forward(solver, w)


def _peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # Linux reports KiB


def _proc_status(field: str) -> int | None:
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024  # kB
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS mark (``VmHWM``) to the current RSS (Linux)."""
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
    except OSError:
        return False
    return _proc_status("VmHWM") is not None


def memory_probe(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one B3 case once in this process: the peak RSS, and the RSS just before.

    Called in a fresh subprocess per case. Building the instance has its own transient
    peak, so on Linux the peak mark is reset after the build (``/proc/self/clear_refs``)
    and read back from ``VmHWM``; elsewhere ``ru_maxrss`` is used, which cannot see below
    the build's peak (``method`` says which). With ``spec["profile"]``, the case is then
    profiled too (:func:`_profile`; in the subprocess, kineto's log lines stay out of the
    bench's output).
    """
    from solvers import Problem

    torch.set_num_threads(1)
    f, w, _ = _b3_instance(spec["n"], spec["m"], spec["nnz"])
    problem = Problem(f, k=spec["k"], lam=1.0)
    probe = torch.ones(f.n, dtype=DTYPE)
    run = _b3_case(spec["case"], problem, w, probe)
    if _reset_peak():
        before = _proc_status("VmRSS") or 0
        run()
        result = {"peak_rss_bytes": _proc_status("VmHWM"), "baseline_rss_bytes": before,
                  "method": "VmHWM after clear_refs"}
    else:
        before = _peak_rss_bytes()
        run()
        result = {"peak_rss_bytes": _peak_rss_bytes(), "baseline_rss_bytes": before,
                  "method": "ru_maxrss"}
    if spec.get("profile"):
        result["profile"] = _profile(run)
    return result


def _measure_memory(spec: dict[str, Any]) -> dict[str, Any]:
    code = ("import json, sys; from comparisons.bench import memory_probe; "
            "print(json.dumps(memory_probe(json.loads(sys.argv[1]))))")
    root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS="1")
    try:
        done = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], env=env,
                              capture_output=True, text=True, timeout=1800, check=True)
        return json.loads(done.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError) as err:
        return {"error": f"{type(err).__name__}: {err}"}


def bench_b3(sizes: Sizes, echo: Echo) -> dict[str, Any]:
    """B3: CSG variants and D-CSG at scale, time and peak memory."""
    from solvers import Problem

    table = []
    per_size = []
    profile: list[dict[str, Any]] = []
    instances = []
    for n, m, nnz in sizes.b3_sizes:
        f, w, build = _b3_instance(n, m, nnz)
        instances.append((n, m, nnz, f, w, build, Problem(f, k=sizes.b3_k, lam=1.0)))
    all_times = _interleaved_sizes(instances, B3_CASES, sizes.b3_repeats)
    for (n, m, nnz, f, w, build, problem), times in zip(instances, all_times, strict=True):
        seconds = {case: times[case].get("total", times[case].get("solve")) for case in times}
        base = seconds["csg"]
        full = seconds["csg full re-evaluation"]
        picked = int(_b3_solver("csg", problem)(w).sum())
        largest = (n, m, nnz) == sizes.b3_sizes[-1]
        for case in B3_CASES:
            memory: dict[str, Any] = {}
            # The compiled path is one call to torch.profiler: the torch path is profiled.
            profiled = largest and case == "dcsg torch path forward + backward"
            if sizes.memory_all_cases or profiled:
                echo(f"  B3 n={n}: peak memory of {case!r} in a subprocess"
                     + (", then its profile" if profiled else ""))
                memory = _measure_memory({"n": n, "m": m, "nnz": nnz, "k": sizes.b3_k,
                                          "case": case, "profile": profiled})
                profile = memory.get("profile", profile)
            t = times[case]
            table.append({
                "n": n, "m": m, "nnz": f.nnz, "case": case, "seconds": seconds[case],
                "forward_seconds": t.get("forward"), "backward_seconds": t.get("backward"),
                "ratio_to_csg": _ratio(seconds[case], base),
                "ratio_to_full_csg": _ratio(seconds[case], full),
                "peak_rss_mib": _mib(memory.get("peak_rss_bytes")),
                "extra_rss_mib": _mib(None if "peak_rss_bytes" not in memory else
                                      memory["peak_rss_bytes"] - memory["baseline_rss_bytes"]),
                "memory_error": memory.get("error"),
            })
        per_size.append({"n": n, "m": m, "nnz": f.nnz, "build_seconds": build,
                         "csg_selected": picked, "seconds": seconds,
                         "dcsg_step_changes": _dcsg_step_changes(problem, w)})
    probabilistic = _b3_probabilistic(sizes)
    targets = []
    last = per_size[-1]
    fb = last["seconds"]["dcsg forward + backward"]
    r_csg = _ratio(fb, last["seconds"]["csg"])
    r_full = _ratio(fb, last["seconds"]["csg full re-evaluation"])
    floor = _ratio(last["seconds"]["sparse products of dcsg alone"], last["seconds"]["csg"])
    torch_path = _ratio(last["seconds"]["dcsg torch path forward + backward"],
                        last["seconds"]["csg"])
    targets.append(_target(f"D-CSG forward + backward <= 5x CSG (n = {last['n']}, incremental "
                           f"CSG; D-CSG's torch path: {_fmt(torch_path)}x, its sparse "
                           f"products alone: {_fmt(floor)}x)", r_csg,
                           r_csg is not None and r_csg <= 5))
    targets.append(_target(f"D-CSG forward + backward <= 5x CSG (n = {last['n']}, CSG "
                           f"re-evaluating every gain)", r_full,
                           r_full is not None and r_full <= 5))
    peak = next((r["peak_rss_mib"] for r in table if r["n"] == last["n"]
                 and r["case"] == "dcsg forward + backward"), None)
    targets.append(_target(f"n = {last['n']} at batch 1 under 2 GiB peak (D-CSG forward + "
                           f"backward, whole process)", peak, peak is not None and peak < 2048))
    scaling: dict[str, float] = {}
    affine: dict[str, dict[str, float]] = {}
    if len(per_size) >= 2:
        a, b = per_size[0], per_size[-1]
        for case in B3_CASES:
            ta, tb = a["seconds"][case], b["seconds"][case]
            scaling[case] = math.log(tb / ta) / math.log(b["nnz"] / a["nnz"])
            # The line through both sizes, t = fixed + per_incidence * nnz: an exponent
            # below 1 with a positive fixed part is sub-linear growth (a per-solve cost
            # independent of nnz), above 1 super-linear.
            slope = (tb - ta) / (b["nnz"] - a["nnz"])
            affine[case] = {"fixed_seconds": ta - slope * a["nnz"],
                            "per_incidence_ns": 1e9 * slope}
        e = scaling["dcsg forward + backward"]
        targets.append(_target("D-CSG time grows about linearly in nnz (exponent of time "
                               "against nnz in 0.8-1.2)", e, 0.8 <= e <= 1.2))
    return {
        "title": "B3: " + BENCHMARKS["B3"],
        "settings": {"function": "WeightedCoverage, unweighted, uniformly random incidences "
                                 "(the probabilistic-coverage table: the same incidences with "
                                 "detection probabilities U(0.2, 0.9))",
                     "k": sizes.b3_k, "lam": 1.0, "batch": 1,
                     "costs": "U(0.05, 0.4) x singleton value", "rounds": sizes.b3_repeats,
                     "sizes": [list(s) for s in sizes.b3_sizes]},
        "build_seconds": {str(s["n"]): s["build_seconds"] for s in per_size},
        "rows": table,
        "sizes": per_size,
        "scaling_exponent": scaling,
        "affine_fit": affine,
        "dcsg_profile": {"n": per_size[-1]["n"], "case": "dcsg torch path forward + backward",
                         "top_ops": profile},
        "probabilistic_rows": probabilistic,
        "targets": targets,
        "notes": [
            "csg updates only the gains of elements sharing a target with the chosen one "
            "(incremental); 'csg full re-evaluation' evaluates every gain at every step, as "
            "each D-CSG step must (its relaxed point moves in every coordinate).",
            "Peak memory: a fresh subprocess per case, which builds the instance, resets the "
            "kernel's peak-RSS mark (Linux clear_refs) and runs the case once; peak_rss_mib "
            "is the whole process's peak during the case (Python, torch, the instance "
            "included), extra_rss_mib that peak minus the RSS just before the case.",
            "'dcsg forward' and 'dcsg forward + backward' run the default solver: on CPU "
            "the compiled kernels of solvers.dcsg_fused (numba; per step only the moved, "
            "re-evaluated and supported coordinates' entries are touched). 'dcsg torch "
            "path' is the same solver with fused=False: four sparse products per step.",
            "'sparse products of dcsg alone': the 4 k sparse matrix-vector products of the torch "
            "path's batch-1 closed form (2 per step forward, 2 backward) and nothing else, the "
            "floor of that form; dcsg_step_changes: per D-CSG step, the coordinates whose factor 1"
            " - s_i changes, those with a non-zero softmax probability (the backward's cotangent "
            "lives there) and the share of targets each covers: what an update restricted to them "
            "would still have to touch. 'restricted gains update': that share of random targets' "
            "entries added into the gains (expand + index_add), against 'whole gains product', one"
            " CSR product over every incidence; each the median of 20 interleaved rounds.",
            "The profile: torch.profiler over one torch-path D-CSG forward + backward at "
            "the largest size (in the memory subprocess, after its measured run), "
            "operations by self CPU time (the profiler's overhead inflates small ops; "
            "_UnrolledDCSG's self time is the Python of its steps).",
            "scaling_exponent: log(time ratio) / log(nnz ratio) between the two sizes; "
            "affine_fit: the line through both sizes, fixed seconds per solve plus "
            "nanoseconds per incidence (a large fixed part makes the exponent sub-linear).",
            "probabilistic_rows: the same incidences as probabilistic coverage (detection "
            "probabilities U(0.2, 0.9)), CSG (incremental) and D-CSG forward + backward, "
            "timed the same way; no target is set on them.",
        ],
    }


B3_PROBABILISTIC_CASES = ("csg", "dcsg forward + backward")


def _interleaved_sizes(instances: list[tuple[Any, ...]], case_names: tuple[str, ...],
                       repeats: int) -> list[dict[str, dict[str, float]]]:
    """:func:`_interleaved` over every case of every size at once, per size.

    ``instances``: ``(n, m, nnz, f, w, build, problem)`` per size. The exponent compares
    sizes, so each round visits all of them: a slowdown of the machine while one size's
    cases alone ran (measured: one moved B3's exponent from 0.78 to 0.885) then hits
    every size alike.
    """
    cases = {}
    for n, _, _, _, w, _, problem in instances:
        probe = torch.from_numpy(np.random.default_rng(5).standard_normal(n)).to(DTYPE)
        for case in case_names:
            cases[f"{n}|{case}"] = _b3_case(case, problem, w, probe)
    times = _interleaved(cases, repeats)
    return [{case: times[f"{n}|{case}"] for case in case_names} for n, *_ in instances]


def _b3_probabilistic(sizes: Sizes) -> list[dict[str, Any]]:
    """B3's sizes on probabilistic coverage: CSG and D-CSG forward + backward."""
    from solvers import Problem

    rows = []
    instances = []
    for n, m, nnz in sizes.b3_sizes:
        f, w, build = _b3_instance(n, m, nnz, "probabilistic")
        instances.append((n, m, nnz, f, w, build, Problem(f, k=sizes.b3_k, lam=1.0)))
    all_times = _interleaved_sizes(instances, B3_PROBABILISTIC_CASES, sizes.b3_repeats)
    for (n, m, _, f, _, _, _), times in zip(instances, all_times, strict=True):
        seconds = {case: t.get("total", t.get("solve")) for case, t in times.items()}
        for case in B3_PROBABILISTIC_CASES:
            rows.append({"n": n, "m": m, "nnz": f.nnz, "case": case,
                         "seconds": seconds[case],
                         "forward_seconds": times[case].get("forward"),
                         "backward_seconds": times[case].get("backward"),
                         "ratio_to_csg": _ratio(seconds[case], seconds["csg"])})
    return rows


def _mib(value: int | None) -> float | None:
    return None if value is None else value / 2**20


# ------------------------------------------------------------------------------- B4
def bench_b4(sizes: Sizes, echo: Echo) -> dict[str, Any]:
    """B4: greedy max coverage against apricot's MaxCoverageSelection."""
    try:
        from apricot import MaxCoverageSelection
    except Exception as err:  # ImportError, or apricot's own imports failing
        return {"title": "B4: " + BENCHMARKS["B4"],
                "skipped": f"apricot-select is not importable ({type(err).__name__}: {err}); "
                           f"pip install 'diffsub[bench]'"}

    # apricot compiles its numba kernels (explicit signatures, no cache) inside every fit,
    # about a second each time: memoize the kernel factories so that the timed fits
    # measure selection, and time the first compilation apart.
    restore = _memoize_apricot_kernels()
    threads = _numba_threads(1)  # one thread, as torch
    start = _clock()
    small = _apricot_matrix(_random_incidence(50, 200, 1000, seed=0))
    try:
        for optimizer in ("naive", "lazy"):
            MaxCoverageSelection(5, optimizer=optimizer).fit(small)
    except Exception as err:  # numba or numpy incompatibilities surface here
        restore()
        _numba_threads(threads)
        return {"title": "B4: " + BENCHMARKS["B4"],
                "skipped": f"apricot-select is importable but fails ({type(err).__name__}: "
                           f"{err})"}
    jit = _clock() - start
    try:
        return _b4_rows(sizes, jit, MaxCoverageSelection)
    finally:
        restore()
        _numba_threads(threads)


def _memoize_apricot_kernels() -> Callable[[], None]:
    import functools
    import importlib

    mc = importlib.import_module("apricot.functions.maxCoverage")

    names = [n for n in ("calculate_gains", "calculate_gains_sparse", "calculate_gains_sieve",
                         "calculate_gains_sieve_sparse") if callable(getattr(mc, n, None))]
    saved = {n: getattr(mc, n) for n in names}
    for n, fn in saved.items():
        setattr(mc, n, functools.cache(fn))

    def restore() -> None:
        for n, fn in saved.items():
            setattr(mc, n, fn)

    return restore


def _numba_threads(count: int | None) -> int | None:
    try:
        import numba
    except ImportError:
        return None
    before = numba.get_num_threads()
    if count is not None:
        numba.set_num_threads(count)
    return before


def _b4_rows(sizes: Sizes, jit: float, MaxCoverageSelection: Any) -> dict[str, Any]:
    from solvers import Problem, make

    table = []
    for n, m, nnz in sizes.b3_sizes:
        f, _, build = _b3_instance(n, m, nnz)
        X = _apricot_matrix(_random_incidence(n, m, nnz, seed=n))  # the matrix f was built from
        k = sizes.b3_k
        greedy = make("greedy", Problem(f, k=k, lam=0.0))
        w = torch.zeros(n, dtype=DTYPE)
        picks: dict[str, set[int]] = {}

        def ours(greedy: Any = greedy, w: torch.Tensor = w,
                 picks: dict[str, set[int]] = picks) -> None:
            picks["ours"] = set(torch.nonzero(greedy(w)).flatten().tolist())

        def peer(optimizer: str, X: Any = X, k: int = k,
                 picks: dict[str, set[int]] = picks) -> Callable[[], None]:
            def run() -> None:
                selector = MaxCoverageSelection(k, optimizer=optimizer).fit(X)
                picks[optimizer] = {int(i) for i in selector.ranking}
            return run

        times = _interleaved({"greedy (ours)": _timed(ours),
                              "apricot naive": _timed(peer("naive")),
                              "apricot lazy": _timed(peer("lazy"))}, sizes.b3_repeats)
        value = {name: float(f.value(_mask(n, s))) for name, s in picks.items()}
        ours_t = times["greedy (ours)"]["solve"]
        fastest = min(times["apricot naive"]["solve"], times["apricot lazy"]["solve"])
        table.append({
            "n": n, "m": m, "nnz": f.nnz, "k": k, "build_seconds": build,
            "greedy_seconds": ours_t,
            "apricot_naive_seconds": times["apricot naive"]["solve"],
            "apricot_lazy_seconds": times["apricot lazy"]["solve"],
            "speedup_vs_fastest_apricot": _ratio(fastest, ours_t),
            "speedup_including_build": _ratio(fastest, ours_t + build),
            "identical_naive": picks["ours"] == picks["naive"],
            "identical_lazy": picks["ours"] == picks["lazy"],
            "coverage": value,
        })
    last = table[-1]
    s = last["speedup_vs_fastest_apricot"]
    same = all(r["identical_naive"] for r in table)
    same_lazy = all(r["identical_lazy"] for r in table)
    return {
        "title": "B4: " + BENCHMARKS["B4"],
        "settings": {"function": "WeightedCoverage, unweighted (the B3 instances)", "lam": 0.0,
                     "k": sizes.b3_k, "apricot": _version("apricot-select"),
                     "numba": _version("numba"), "rounds": sizes.b3_repeats},
        "jit_warmup_seconds": jit,
        "rows": table,
        "targets": [
            _target(f"greedy >= 5x faster than apricot's fastest optimizer (n = {last['n']})",
                    s, s is not None and s >= 5),
            _target("identical selections to apricot's naive greedy (same rule: the best gain, "
                    "ties to the lowest index)", same, same),
        ],
        "notes": ["apricot's time is one fit (its optimizers read the matrix directly); "
                  "ours excludes building the WeightedCoverage, reported apart (and in "
                  "speedup_including_build).",
                  "apricot compiles its numba kernels inside every fit (about 1 s); here the "
                  "kernel factories are memoized so the timed fits measure selection, and "
                  "the first compilation is reported apart (jit_warmup_seconds). numba runs "
                  "one thread, as torch does.",
                  "Unweighted coverage has many exact ties. apricot's lazy optimizer breaks them "
                  "in its priority queue's order, not by lowest index, so its selection can "
                  "differ from both naive greedies "
                  + ("(it did not here)." if same_lazy else "(it did here; the coverage of "
                     "each selection is in the JSON).")],
    }


def _apricot_matrix(incidence: sp.csr_array) -> sp.csr_matrix:
    """apricot's numba kernels take ``csr_matrix`` with int32 indices."""
    X = sp.csr_matrix(incidence)
    X.indices = X.indices.astype(np.int32)
    X.indptr = X.indptr.astype(np.int32)
    return X


def _mask(n: int, chosen: set[int]) -> torch.Tensor:
    mask = torch.zeros(n, dtype=torch.float64)
    mask[sorted(chosen)] = 1.0
    return mask


# ------------------------------------------------------------------------ reporting
def _target(text: str, value: Any, met: bool) -> dict[str, Any]:
    return {"target": text, "value": value, "met": bool(met)}


def _version(package: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parent, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def _provenance(tiny: bool, command: str) -> dict[str, Any]:
    status = _git("status", "--porcelain")
    return {
        "command": command,
        "tiny": tiny,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": platform.machine(),
        "platform": platform.platform(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "packages": {p: _version(p) for p in ("torch", "numpy", "scipy", "cvxpy", "cvxpylayers",
                                              "diffcp", "apricot-select", "numba")},
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "dtype": str(DTYPE).replace("torch.", ""),
    }


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value == 0:
            return "0"
        if abs(value) >= 100:
            return f"{value:,.0f}"
        return f"{value:.{digits}g}"
    return str(value)


def _md_table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]
    return lines


def _tables(name: str, result: dict[str, Any]) -> list[tuple[list[str], list[list[Any]]]]:
    rows = result.get("rows", [])
    if name == "B1":
        return [(["case", "time (us)", "forward (us)", "backward (us)", "ratio to csg"],
                 [[r["case"], 1e6 * r["seconds"], _scaled(r.get("forward_seconds"), 1e6),
                   _scaled(r.get("backward_seconds"), 1e6), r["ratio_to_csg"]] for r in rows])]
    if name == "B2":
        return [(["function", "solver", "rows timed", "forward (ms/inst.)",
                  "backward (ms/inst.)", "total (ms/inst.)", "forward / dcsg",
                  "backward / dcsg", "total / dcsg", "setup (s)"],
                 [[r["function"], r["solver"], r["rows_timed"], r["forward_ms_per_instance"],
                   r["backward_ms_per_instance"], r["total_ms_per_instance"],
                   r["forward_ratio_to_dcsg"], r["backward_ratio_to_dcsg"],
                   r["total_ratio_to_dcsg"], r["setup_seconds"]]
                  for r in rows if r["function"] == kind])
                for kind in dict.fromkeys(r["function"] for r in rows)]
    if name == "B3":
        return _b3_tables(result)
    if name == "B4":
        return [(["n", "nnz", "k", "greedy (s)", "build (s)", "apricot naive (s)",
                  "apricot lazy (s)", "speedup", "speedup incl. build", "same as naive",
                  "same as lazy"],
                 [[r["n"], r["nnz"], r["k"], r["greedy_seconds"], r["build_seconds"],
                   r["apricot_naive_seconds"], r["apricot_lazy_seconds"],
                   r["speedup_vs_fastest_apricot"], r["speedup_including_build"],
                   r["identical_naive"], r["identical_lazy"]] for r in rows])]
    return []


def _b3_tables(result: dict[str, Any]) -> list[tuple[list[str], list[list[Any]]]]:
    """B3's times, its per-step D-CSG statistics and its profile (those present)."""
    tables = [(["n", "nnz", "case", "time (s)", "forward (s)", "backward (s)", "/ csg",
                "/ csg full", "peak RSS (MiB)", "extra RSS (MiB)"],
               [[r["n"], r["nnz"], r["case"], r["seconds"], r["forward_seconds"],
                 r["backward_seconds"], r["ratio_to_csg"], r["ratio_to_full_csg"],
                 r["peak_rss_mib"], r["extra_rss_mib"]] for r in result.get("rows", [])])]
    steps = []
    for size in result.get("sizes", []):
        c = size.get("dcsg_step_changes")
        if c:
            steps.append([size["n"], size["nnz"], c["steps"], c["coordinates_changed_mean"],
                          c["coordinates_changed_max"], c["targets_changed_mean_fraction"],
                          c["softmax_support_mean"], c["targets_in_support_mean_fraction"],
                          _scaled(c.get("restricted_gains_update_seconds"), 1e3),
                          _scaled(c.get("full_gains_product_seconds"), 1e3)])
    if steps:
        tables.append((["n", "nnz", "D-CSG steps", "coordinates changed per step (mean)",
                        "(max)", "their targets (share)", "softmax support (mean)",
                        "its targets (share)", "restricted gains update (ms)",
                        "whole gains product (ms)"], steps))
    probabilistic = result.get("probabilistic_rows")
    if probabilistic:
        tables.append((["n", "nnz", "case (probabilistic coverage)", "time (s)", "forward (s)",
                        "backward (s)", "/ csg"],
                       [[r["n"], r["nnz"], r["case"], r["seconds"], r["forward_seconds"],
                         r["backward_seconds"], r["ratio_to_csg"]] for r in probabilistic]))
    profile = result.get("dcsg_profile")
    if profile and profile.get("top_ops"):
        case = profile.get("case", "dcsg forward + backward")
        tables.append(([f"op ({case}, n = {profile['n']})", "calls", "self CPU (ms)", "share"],
                       [[e["op"], e["calls"], e["self_ms"], e["share"]]
                        for e in profile["top_ops"]]))
    return tables


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def render_markdown(report: dict[str, Any], figures: dict[str, str] | None = None) -> str:
    """The report as a Markdown page (the benchmarks, their targets, the provenance).

    ``figures``: an image path per benchmark name, shown after its tables
    (:func:`comparisons.report.write_report` draws them from ``bench.json``).
    """
    meta = report["meta"]
    lines = ["# Performance", "",
             f"Written by `{meta['command']}`"
             + (" at tiny sizes (a smoke run, not a measurement)" if meta["tiny"] else "")
             + f" on {meta['date']}. Every figure is the median of interleaved rounds after a "
             f"warm-up, in {meta['dtype']} with one torch thread; ratios are taken within this "
             f"one run. Build time is reported apart from solve time.",
             "",
             f"Load average when the run started and ended: {_fmt(meta.get('load_start'))} and "
             f"{_fmt(meta.get('load_end'))} on {meta['cpu_count']} cores; other processes "
             f"inflate absolute times.", ""]
    for name, result in report["benchmarks"].items():
        lines += [f"## {result['title']}", ""]
        if "skipped" in result:
            lines += [f"Skipped: {result['skipped']}", ""]
            continue
        settings = "; ".join(f"{k} {v}" for k, v in result.get("settings", {}).items())
        lines += [f"Settings: {settings}.", ""]
        for header, rows in _tables(name, result):
            lines += _md_table(header, rows) + [""]
        if figures and name in figures:
            lines += [f"![{name}]({figures[name]})", ""]
        if name == "B3" and result.get("scaling_exponent"):
            lines += ["Time against nnz (exponent between the two sizes): " + ", ".join(
                f"{case} {_fmt(e)}" for case, e in result["scaling_exponent"].items()) + ".", ""]
        if name == "B3" and result.get("affine_fit"):
            lines += ["Time as a line through both sizes (fixed s per solve + ns per "
                      "incidence): " + ", ".join(
                          f"{case} {_fmt(fit['fixed_seconds'])} s + "
                          f"{_fmt(fit['per_incidence_ns'])} ns"
                          for case, fit in result["affine_fit"].items()) + ".", ""]
        for target in result.get("targets", []):
            mark = "met" if target["met"] else "**not met**"
            lines.append(f"- Target: {target['target']}: {_fmt(target['value'])}, {mark}.")
        for note in result.get("notes", []):
            lines.append(f"- {note}")
        lines.append("")
    packages = ", ".join(f"{k} {v}" for k, v in meta["packages"].items() if v)
    lines += ["## Provenance", "",
              f"- Machine: {meta['platform']} ({meta['machine']}), {meta['cpu_count']} cores, "
              f"{meta['torch_threads']} torch thread(s), Python {meta['python']}.",
              f"- Packages: {packages}.",
              f"- Git commit: {meta['git_commit'] or 'unknown'}"
              + (" (with uncommitted changes)" if meta.get("git_dirty") else "") + ".", ""]
    return "\n".join(lines)


def _echo_summary(report: dict[str, Any], echo: Echo) -> None:
    for name, result in report["benchmarks"].items():
        echo("")
        echo(result["title"])
        if "skipped" in result:
            echo(f"  skipped: {result['skipped']}")
            continue
        for header, rows in _tables(name, result):
            widths = [max(len(h), *(len(_fmt(r[i])) for r in rows)) for i, h in enumerate(header)]
            echo("  " + "  ".join(h.ljust(wd) for h, wd in zip(header, widths, strict=True)))
            for row in rows:
                echo("  " + "  ".join(_fmt(c).ljust(wd) for c, wd in zip(row, widths,
                                                                         strict=True)))
        for target in result.get("targets", []):
            echo(f"  target: {target['target']}: {_fmt(target['value'])} "
                 f"[{'met' if target['met'] else 'NOT MET'}]")


RUNNERS: dict[str, Callable[[Sizes, Echo], dict[str, Any]]] = {
    "B1": bench_b1, "B2": bench_b2, "B3": bench_b3, "B4": bench_b4,
}


def select(only: list[str] | None) -> list[str]:
    """The benchmark names ``only`` asks for (all when ``None``), checked, in order given."""
    names = list(BENCHMARKS) if only is None else [s.strip().upper() for s in only]
    unknown = [s for s in names if s not in BENCHMARKS]
    if unknown or not names:
        raise ValueError(f"only: unknown benchmark(s) {', '.join(unknown) or '(none given)'}; "
                         f"choose from {', '.join(BENCHMARKS)}")
    return list(dict.fromkeys(names))


def run_benchmarks(out: str | Path = "runs/bench", tiny: bool = False,
                   only: list[str] | None = None, echo: Echo = print,
                   command: str | None = None) -> dict[str, Any]:
    """Run the benchmarks and write ``bench.json`` and ``bench.md`` into ``out``.

    Args:
        out: output folder (created).
        tiny: tiny sizes, a smoke run in a few seconds.
        only: benchmark names to run (``["B1", "B3"]``); ``None`` runs all.
        echo: where progress and the summary table go.
        command: the command line recorded in the provenance.

    Returns:
        The report: ``{"meta": provenance, "benchmarks": {name: result}}``.

    Raises:
        ValueError: an unknown benchmark name in ``only``.
    """
    names = select(only)
    sizes = TINY if tiny else FULL
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        meta = _provenance(tiny, command or "diffsub bench" + (" --tiny" if tiny else "")
                           + ("" if only is None else " --only " + ",".join(names)))
        meta["load_start"] = _load()
        results: dict[str, Any] = {}
        for name in names:
            echo(f"{name}: {BENCHMARKS[name]}")
            start = _clock()
            results[name] = RUNNERS[name](sizes, echo)
            results[name]["wall_seconds"] = _clock() - start
        meta["load_end"] = _load()
    finally:
        torch.set_num_threads(threads)
    report = {"meta": meta, "benchmarks": results}
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    (folder / "bench.md").write_text(render_markdown(report))
    _echo_summary(report, echo)
    echo(f"\nwrote {folder / 'bench.json'} and {folder / 'bench.md'}")
    return report


def _load() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, set):
        return sorted(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def main(argv: list[str] | None = None) -> None:
    """``python -m comparisons.bench [--out DIR] [--tiny] [--only B1,B3]``."""
    parser = argparse.ArgumentParser(prog="python -m comparisons.bench",
                                     description="The diffsub benchmark suite.")
    parser.add_argument("--out", default="runs/bench", help="output folder (default runs/bench)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (CI smoke run)")
    parser.add_argument("--only", default=None, help="comma list of benchmarks (B1,B2,B3,B4)")
    args = parser.parse_args(argv)
    try:
        names = None if args.only is None else select(args.only.split(","))
    except ValueError as err:
        parser.error(str(err))
    command = "python -m comparisons.bench " + " ".join(argv if argv is not None else sys.argv[1:])
    run_benchmarks(args.out, tiny=args.tiny, only=names, command=command.strip())


if __name__ == "__main__":
    main()
