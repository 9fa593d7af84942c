"""B4, a peer: naive greedy at ``lam = 0`` (unweighted max coverage, the B3 instances)
against apricot's ``MaxCoverageSelection`` (its ``naive`` and ``lazy`` optimizers), called
as published, when apricot-select is importable (``pip install 'diffsub[bench]'``).

apricot compiles its numba kernels inside every ``fit`` (``cache=False``), so a fit as
published includes its compilation. Each round times a fit on a tiny matrix (its compile
cost) right before the fit on the instance, and apricot's selection time is estimated as
the median over the rounds of the difference of the pair; the target is set on that
estimate.

The submodlib part (issue 21), when submodlib-py is importable: weighted coverage (target
weights U(0, 1), each element covering exactly 50 or 100 random targets, n = 10^3 and
10^4, m = 10 n), ``k = 50``, ``lam = 0``: our ``greedy`` and ``csg`` against submodlib's
``SetCoverFunction(...).maximize(optimizer="LazyGreedy")`` as published, single instances
and a batch of 64 (ours one call on the batch, submodlib one call per instance), every
time also in SpMV units (:func:`~.harness.spmv_unit`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from comparisons.tooling.bench.definition import (
    Benchmark,
    Case,
    Instance,
    Measured,
    Part,
    Skipped,
    Target,
)
from comparisons.tooling.bench.harness import (
    DTYPE,
    SPMV,
    Echo,
    Run,
    Sizes,
    b3_instance,
    clock,
    in_spmv,
    random_incidence,
    ratio,
    spmv_unit,
    timed,
    timed_forward,
    weighted_instance,
)
from comparisons.tooling.provenance import version_of

OPTIMIZERS = ("naive", "lazy")
TINY_FIT = (50, 200, 1000, 5)  # n, m, nnz, k of the fit that measures compilation


@dataclass(frozen=True)
class Peer:
    """A B4 instance: our function and apricot's matrix of the same incidences, the
    tiny matrix, and the selections the timed runs made (filled as they run)."""

    f: Any
    X: sp.csr_matrix
    tiny: sp.csr_matrix
    k: int
    picks: dict[str, set[int]] = field(default_factory=dict)


def _apricot_matrix(incidence: sp.csr_array) -> sp.csr_matrix:
    """apricot's numba kernels take ``csr_matrix`` with int32 indices."""
    X = sp.csr_matrix(incidence)
    X.indices = X.indices.astype(np.int32)
    X.indptr = X.indptr.astype(np.int32)
    return X


def _tiny_matrix() -> sp.csr_matrix:
    n, m, nnz, _ = TINY_FIT
    return _apricot_matrix(random_incidence(n, m, nnz, seed=0))


def _instances(sizes: Sizes) -> list[Instance]:
    out = []
    for n, m, nnz in sizes.b3_sizes:
        f, _, build = b3_instance(n, m, nnz)
        X = _apricot_matrix(random_incidence(n, m, nnz, seed=n))  # the matrix f was built from
        out.append(Instance(f"n={n}", Peer(f, X, _tiny_matrix(), sizes.b3_k), build,
                            {"n": n, "m": m, "nnz": f.nnz, "k": sizes.b3_k}))
    return out


def _greedy(peer: Peer) -> Run:
    from solvers import Problem, make

    greedy = make("greedy", Problem(peer.f, k=peer.k, lam=0.0))
    w = torch.zeros(peer.f.n, dtype=DTYPE)

    def run() -> None:
        peer.picks["ours"] = set(torch.nonzero(greedy(w)).flatten().tolist())
    return timed(run)


def _apricot(optimizer: str) -> Callable[[Peer], Run]:
    """One round: ``MaxCoverageSelection(k, optimizer).fit`` as published on the tiny
    matrix (its compile cost), then on the instance's matrix; phases ``compile``,
    ``published`` and their difference ``net``, so the median of ``net`` is a median of
    paired differences (the pair shares the round's machine load)."""
    def make(peer: Peer) -> Run:
        from apricot import MaxCoverageSelection

        def run() -> dict[str, float]:
            start = clock()
            MaxCoverageSelection(TINY_FIT[3], optimizer=optimizer).fit(peer.tiny)
            middle = clock()
            selector = MaxCoverageSelection(peer.k, optimizer=optimizer).fit(peer.X)
            end = clock()
            peer.picks[optimizer] = {int(i) for i in selector.ranking}
            return {"compile": middle - start, "published": end - middle,
                    "net": (end - middle) - (middle - start)}
        return run
    return make


CASES = {
    "greedy (ours)": Case(_greedy),
    **{f"apricot {o}": Case(_apricot(o)) for o in OPTIMIZERS},
}


@contextlib.contextmanager
def _session() -> Iterator[dict[str, Any]]:
    """apricot importable and working, numba on one thread (as torch) while B4 runs;
    yields the time of the first tiny fits (numba's first compilation included)."""
    torch_threads = torch.get_num_threads()
    try:
        from apricot import MaxCoverageSelection
    except Exception as err:  # ImportError, or apricot's own imports failing
        raise Skipped(f"apricot-select is not importable ({type(err).__name__}: {err}); "
                      f"pip install 'diffsub[bench]'") from None
    import numba

    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        start = clock()
        try:
            for optimizer in OPTIMIZERS:
                MaxCoverageSelection(TINY_FIT[3], optimizer=optimizer).fit(_tiny_matrix())
        except Exception as err:  # numba or numpy incompatibilities surface here
            raise Skipped(f"apricot-select is importable but fails ({type(err).__name__}: "
                          f"{err})") from None
        jit = clock() - start
        # Importing apricot and launching numba's threads (its OpenMP layer) can reset the
        # OpenMP thread count that torch reads: set torch back to its one thread.
        torch.set_num_threads(torch_threads)
        yield {"jit_warmup_seconds": jit, **_submodlib_status()}
    finally:
        numba.set_num_threads(threads)
        torch.set_num_threads(torch_threads)


# ------------------------------------------------------------------- submodlib part
SUBMODLIB = "submodlib LazyGreedy"
OURS = ("greedy", "csg")  # at lam = 0 the same rule: the best gain, ties to the lowest index


def _import_submodlib() -> Any:
    """submodlib's ``SetCoverFunction``; :class:`Skipped` with the reason if it cannot be
    imported (submodlib-py absent, or its extension failing to load)."""
    try:
        from submodlib import SetCoverFunction
    except Exception as err:  # ImportError, or the compiled extension failing
        raise Skipped(f"submodlib-py is not importable ({type(err).__name__}: {err}); "
                      f"pip install 'diffsub[bench]'") from None
    return SetCoverFunction


def _submodlib_status() -> dict[str, Any]:
    """``{"submodlib_skipped": reason}`` where submodlib is not importable, else ``{}``."""
    try:
        _import_submodlib()
    except Skipped as skip:
        return {"submodlib_skipped": str(skip)}
    return {}


@dataclass(frozen=True)
class SubmodPeer:
    """A submodlib-part instance: our function, submodlib's inputs for the same
    incidence and weights (``cover_set``: the targets of each element), ``batch`` copies
    (0: a single instance, costs ``(n,)``; else costs ``(batch, n)``)."""

    f: Any
    incidence: sp.csr_array
    cover_set: list[set[int]]
    weights: list[float]
    k: int
    batch: int


def _submodlib_instances(sizes: Sizes) -> list[Instance]:
    """Each weighted size singly, then the first size as a batch; none without submodlib."""
    try:
        _import_submodlib()
    except Skipped:
        return []
    out = []
    k, batch = sizes.b4_submodlib_k, sizes.b4_submodlib_batch
    specs = [(size, 0) for size in sizes.weighted_sizes] + [(sizes.weighted_sizes[0], batch)]
    for (n, m, per_element), copies in specs:
        f, incidence, weights, build = weighted_instance(n, m, per_element)
        cover = [set(incidence.indices[a:b].tolist())
                 for a, b in zip(incidence.indptr[:-1], incidence.indptr[1:], strict=True)]
        label = f"n={n}" + (f", batch {copies}" if copies else "")
        out.append(Instance(label, SubmodPeer(f, incidence, cover, weights.tolist(), k, copies),
                            build, {"n": n, "m": m, "nnz": f.nnz, "k": k,
                                    "targets_per_element": per_element,
                                    "batch": max(copies, 1)}))
    return out


def _costs(peer: SubmodPeer) -> torch.Tensor:
    return torch.zeros((peer.batch, peer.f.n) if peer.batch else peer.f.n, dtype=DTYPE)


def _ours(name: str) -> Callable[[SubmodPeer], Run]:
    """``make(name, Problem(f, k, lam=0))`` called once on the instance's costs (the
    whole ``(batch, n)`` batch in one call)."""
    def make(peer: SubmodPeer) -> Run:
        from solvers import Problem
        from solvers import make as make_solver

        solver = make_solver(name, Problem(peer.f, k=peer.k, lam=0.0))
        return timed_forward(solver, _costs(peer))
    return make


def _submodlib_functions(peer: SubmodPeer) -> list[Any]:
    """``SetCoverFunction`` as documented: ``n``, ``cover_set`` (a list of sets),
    ``num_concepts``, ``concept_weights`` (a list): one per instance of the batch."""
    SetCoverFunction = _import_submodlib()
    return [SetCoverFunction(n=peer.f.n, cover_set=peer.cover_set,
                             num_concepts=peer.incidence.shape[1],
                             concept_weights=peer.weights)
            for _ in range(max(peer.batch, 1))]


def _maximize(function: Any, k: int) -> list[tuple[int, float]]:
    """submodlib's documented ``maximize`` with ``LazyGreedy``, every stopping rule off
    (as ours, ``k`` picks) and no progress bar: ``[(element, gain), ...]``."""
    return function.maximize(budget=k, optimizer="LazyGreedy", stopIfZeroGain=False,
                             stopIfNegativeGain=False, verbose=False, show_progress=False)


def _submodlib(peer: SubmodPeer) -> Run:
    """One ``maximize`` per instance, in a Python loop over the batch; building the
    ``SetCoverFunction`` objects is this case's setup, timed apart."""
    functions = _submodlib_functions(peer)

    def run() -> None:
        for function in functions:
            _maximize(function, peer.k)
    return timed(run)


SUBMODLIB_CASES = {
    **{f"{name} (ours)": Case(_ours(name)) for name in OURS},
    SUBMODLIB: Case(_submodlib),
    SPMV: Case(lambda peer: spmv_unit(peer.incidence)),
}


def _closest_tie(f: Any, order: list[int]) -> float:
    """Along the selection ``order``, the smallest gap between the best and second-best
    discrete gains, relative to the best (float64, ``f.gains`` at each prefix): near 0,
    a tie that rounding may break either way."""
    x = torch.zeros(f.n, dtype=torch.float64)
    gaps = []
    for element in order:
        gains = f.gains(x).masked_fill(x > 0, -torch.inf)
        top = torch.topk(gains, 2).values
        gaps.append(float((top[0] - top[1]) / top[0]) if top[0] > 0 else 0.0)
        x[element] = 1.0
    return min(gaps)


def _submodlib_row(m: Measured) -> dict[str, Any]:
    """Times per instance (and SpMV units); selections from one more call of each after
    the rounds: ours against submodlib's, every row of a batch against its instance."""
    from solvers import Problem
    from solvers import make as make_solver

    peer: SubmodPeer = m.instance.value
    copies = max(peer.batch, 1)
    unit = m.seconds(SPMV)
    picks = [[element for element, _ in _maximize(function, peer.k)]
             for function in _submodlib_functions(peer)]
    theirs = [set(p) for p in picks]
    row: dict[str, Any] = {**m.instance.fields, "build_seconds": m.instance.build_seconds,
                           "submodlib_build_seconds": m.setup[SUBMODLIB],
                           "spmv_seconds": unit,
                           "submodlib_seconds_per_instance": m.seconds(SUBMODLIB) / copies,
                           "submodlib_spmv_units": in_spmv(m.seconds(SUBMODLIB) / copies, unit)}
    for name in OURS:
        case = f"{name} (ours)"
        with torch.no_grad():
            x = make_solver(name, Problem(peer.f, k=peer.k, lam=0.0))(_costs(peer))
        ours = [set(torch.nonzero(r).flatten().tolist()) for r in x.reshape(copies, -1)]
        per = m.seconds(case) / copies
        row.update({f"{name}_seconds_per_instance": per,
                    f"{name}_spmv_units": in_spmv(per, unit),
                    f"{name}_setup_seconds": m.setup[case],
                    f"speedup_{name}_vs_submodlib": ratio(m.seconds(SUBMODLIB), m.seconds(case)),
                    f"identical_{name}": ours == theirs})
        if ours != theirs:
            row[f"coverage_{name}"] = [float(peer.f.value(_mask(peer.f.n, s))) for s in ours]
    row["coverage_submodlib"] = float(peer.f.value(_mask(peer.f.n, theirs[0])))
    row["closest_tie"] = _closest_tie(peer.f, picks[0])
    return row


def _submodlib_rows(measured: list[Measured]) -> list[dict[str, Any]]:
    return [_submodlib_row(m) for m in measured]


def _single(result: dict[str, Any], i: int) -> dict[str, Any] | None:
    rows = [r for r in result.get("submodlib_rows", []) if r["batch"] == 1]
    return rows[i] if rows and -len(rows) <= i < len(rows) else None


def _batched(result: dict[str, Any]) -> dict[str, Any] | None:
    return next((r for r in result.get("submodlib_rows", []) if r["batch"] > 1), None)


def _speed_target(i: int) -> Target:
    return Target(lambda r: f"issue 21: greedy at least as fast as submodlib's LazyGreedy "
                            f"(n = {_single(r, i)['n']}; submodlib / ours >= 1)",
                  lambda r: _single(r, i)["speedup_greedy_vs_submodlib"], lambda s: s >= 1.0,
                  applies=lambda r: _single(r, i) is not None)


SUBMODLIB_TARGETS = (
    _speed_target(0), _speed_target(-1),
    Target(lambda r: f"issue 21: greedy in at most 5 SpMV (n = {_single(r, -1)['n']})",
           lambda r: _single(r, -1)["greedy_spmv_units"], lambda v: v <= 5,
           applies=lambda r: _single(r, -1) is not None),
    Target(lambda r: f"issue 21: greedy on a batch of {_batched(r)['batch']} >= 10x faster "
                     f"per instance than a loop of submodlib calls (n = {_batched(r)['n']})",
           lambda r: _batched(r)["speedup_greedy_vs_submodlib"], lambda s: s >= 10,
           applies=lambda r: _batched(r) is not None),
    Target("identical selections to submodlib's LazyGreedy (greedy and csg, every instance "
           "and batch row)",
           lambda r: all(row["identical_greedy"] and row["identical_csg"]
                         for row in r["submodlib_rows"]), lambda same: same,
           applies=lambda r: bool(r.get("submodlib_rows"))),
)


def _submodlib_note(result: dict[str, Any]) -> str:
    """The submodlib part's skip reason, or its selections and closest ties."""
    if "submodlib_skipped" in result:
        return f"The submodlib part was skipped: {result['submodlib_skipped']}"
    ties = ", ".join(f"{r['closest_tie']:.3g} (n = {r['n']}, batch {r['batch']})"
                     for r in result["submodlib_rows"])
    same = all(r["identical_greedy"] and r["identical_csg"] for r in result["submodlib_rows"])
    return (f"Selections identical to submodlib's: {'yes' if same else 'no'}; closest ties "
            f"(relative gap of the two best gains along its selection): {ties}.")


def _row(m: Measured) -> dict[str, Any]:
    peer: Peer = m.instance.value
    ours = m.seconds("greedy (ours)")
    published = {o: m.phase(f"apricot {o}", "published") for o in OPTIMIZERS}
    compile_ = {o: m.phase(f"apricot {o}", "compile") for o in OPTIMIZERS}
    net = {o: m.phase(f"apricot {o}", "net") for o in OPTIMIZERS}
    fastest, fastest_published = min(net.values()), min(published.values())
    mask = {name: _mask(peer.f.n, s) for name, s in peer.picks.items()}
    return {
        **m.instance.fields, "build_seconds": m.instance.build_seconds,
        "greedy_seconds": ours,
        **{f"apricot_{o}_seconds": net[o] for o in OPTIMIZERS},
        **{f"apricot_{o}_seconds_as_published": published[o] for o in OPTIMIZERS},
        **{f"apricot_{o}_compile_seconds": compile_[o] for o in OPTIMIZERS},
        "speedup_vs_fastest_apricot": _speedup(fastest, ours),
        "speedup_vs_fastest_apricot_as_published": ratio(fastest_published, ours),
        "speedup_including_build": _speedup(fastest, ours + m.instance.build_seconds),
        **{f"identical_{o}": peer.picks["ours"] == peer.picks[o] for o in OPTIMIZERS},
        "coverage": {name: float(peer.f.value(x)) for name, x in mask.items()},
    }


def _speedup(apricot: float, ours: float) -> float | None:
    """``apricot / ours``; ``None`` where the estimate by subtraction is not positive (the
    compile cost's noise exceeds apricot's selection time)."""
    return ratio(apricot, ours) if apricot > 0 else None


def _mask(n: int, chosen: set[int]) -> torch.Tensor:
    mask = torch.zeros(n, dtype=torch.float64)
    mask[sorted(chosen)] = 1.0
    return mask


def _result(sizes: Sizes, measured: dict[str, list[Measured]], echo: Echo) -> dict[str, Any]:
    return {"rows": [_row(m) for m in measured["peer"]],
            "submodlib_rows": _submodlib_rows(measured["submodlib"])}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    return {"function": "WeightedCoverage, unweighted (the B3 instances)", "lam": 0.0,
            "k": sizes.b3_k, "apricot": version_of("apricot-select"),
            "numba": version_of("numba"), "rounds": sizes.b4_repeats,
            "compile_fit": "n = {}, m = {}, nnz = {}, k = {}".format(*TINY_FIT),
            "submodlib": version_of("submodlib-py"),
            "submodlib_instances": (
                f"WeightedCoverage / SetCoverFunction, (n, m, targets per element) "
                f"{[list(s) for s in sizes.weighted_sizes]}, target weights U(0, 1), "
                f"k = {sizes.b4_submodlib_k}, lam = 0, batch {sizes.b4_submodlib_batch} at "
                f"n = {sizes.weighted_sizes[0][0]}"),
            "submodlib_rounds": sizes.b4_submodlib_repeats}


def _ties_note(result: dict[str, Any]) -> str:
    same_lazy = all(r["identical_lazy"] for r in result["rows"])
    return ("Unweighted coverage has many exact ties. apricot's lazy optimizer breaks them "
            "in its priority queue's order, not by lowest index, so its selection can "
            "differ from both naive greedies "
            + ("(it did not here)." if same_lazy else "(it did here; the coverage of "
               "each selection is in the JSON)."))


B4 = Benchmark(
    name="B4", title="a peer: greedy max coverage against apricot and submodlib",
    parts={"peer": Part(_instances, CASES, rounds={"": "b4_repeats"}, together=False),
           "submodlib": Part(_submodlib_instances, SUBMODLIB_CASES,
                             rounds={"": "b4_submodlib_repeats"}, together=False)},
    baseline="greedy (ours)", result=_result, settings=_settings, session=_session,
    targets=(
        Target(lambda r: f"greedy >= 5x faster than apricot's fastest optimizer, net of its "
                         f"compilation (n = {r['rows'][-1]['n']})",
               lambda r: r["rows"][-1]["speedup_vs_fastest_apricot"], lambda s: s >= 5),
        Target("identical selections to apricot's naive greedy (same rule: the best gain, "
               "ties to the lowest index)",
               lambda r: all(row["identical_naive"] for row in r["rows"]), lambda same: same),
        *SUBMODLIB_TARGETS,
    ),
    notes=(
        "apricot's time is one fit (its optimizers read the matrix directly); ours excludes "
        "building the WeightedCoverage, reported apart (and in speedup_including_build).",
        "apricot is called as published: every fit compiles its numba kernels (cache=False). "
        "apricot_*_seconds_as_published is the time of one fit as a user pays it; "
        "apricot_*_compile_seconds, its compile cost per fit, is the time of a fit on a tiny "
        "matrix (settings: compile_fit) timed right before each fit on the instance; "
        "apricot_naive_seconds and apricot_lazy_seconds are the selection time net of "
        "compilation, the median over the rounds of the paired differences (fit minus tiny "
        "fit; no speedup is given where it is not positive), which speedup_vs_fastest_apricot "
        "and the target use. Medians are per column, so net need not equal as published "
        "minus compile. jit_warmup_seconds: the first tiny fits (naive, then lazy), before "
        "the rounds. numba runs one thread, as torch does.",
        _ties_note,
        "submodlib (issue 21) is called as published: SetCoverFunction(n, cover_set (the "
        "targets of each element, a list of sets), num_concepts = m, concept_weights) and "
        "its documented maximize(budget = k, optimizer = 'LazyGreedy', stopIfZeroGain = "
        "False, stopIfNegativeGain = False, verbose = False, show_progress = False); "
        "building the SetCoverFunction is timed apart (submodlib_build_seconds, as our "
        "WeightedCoverage's build_seconds). Its C++ engine runs one thread, as torch here.",
        "The batch: one function with a (batch, n) cost matrix, the only batch our solvers "
        "take; at lam = 0 the costs do not enter, so its rows are copies of one problem. "
        "Ours solves them in one call; submodlib is called once per row, each on its own "
        "SetCoverFunction (built in setup). Times are per instance.",
        "SpMV units: the time over one scipy CSR product over the instance's incidence "
        "(float32) timed in the same rounds. closest_tie: along submodlib's selection, the "
        "smallest relative gap between the best and the second-best gain (float64): near 0 "
        "a tie that float32 rounding may break either way, explaining a different selection.",
        lambda r: _submodlib_note(r),
    ),
)
