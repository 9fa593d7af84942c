"""B4, a peer: naive greedy at ``lam = 0`` (unweighted max coverage, the B3 instances)
against apricot's ``MaxCoverageSelection`` (its ``naive`` and ``lazy`` optimizers), called
as published, when apricot-select is importable (``pip install 'diffsub[bench]'``).

apricot compiles its numba kernels inside every ``fit`` (``cache=False``), so a fit as
published includes its compilation. Each round times a fit on a tiny matrix (its compile
cost) right before the fit on the instance, and apricot's selection time is estimated as
the median over the rounds of the difference of the pair; the target is set on that
estimate.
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
    Echo,
    Run,
    Sizes,
    b3_instance,
    clock,
    random_incidence,
    ratio,
    timed,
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
        yield {"jit_warmup_seconds": jit}
    finally:
        numba.set_num_threads(threads)
        torch.set_num_threads(torch_threads)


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
    return {"rows": [_row(m) for m in measured["peer"]]}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    return {"function": "WeightedCoverage, unweighted (the B3 instances)", "lam": 0.0,
            "k": sizes.b3_k, "apricot": version_of("apricot-select"),
            "numba": version_of("numba"), "rounds": sizes.b4_repeats,
            "compile_fit": "n = {}, m = {}, nnz = {}, k = {}".format(*TINY_FIT)}


def _ties_note(result: dict[str, Any]) -> str:
    same_lazy = all(r["identical_lazy"] for r in result["rows"])
    return ("Unweighted coverage has many exact ties. apricot's lazy optimizer breaks them "
            "in its priority queue's order, not by lowest index, so its selection can "
            "differ from both naive greedies "
            + ("(it did not here)." if same_lazy else "(it did here; the coverage of "
               "each selection is in the JSON)."))


B4 = Benchmark(
    name="B4", title="a peer: greedy max coverage against apricot",
    parts={"peer": Part(_instances, CASES, rounds={"": "b4_repeats"}, together=False)},
    baseline="greedy (ours)", result=_result, settings=_settings, session=_session,
    targets=(
        Target(lambda r: f"greedy >= 5x faster than apricot's fastest optimizer, net of its "
                         f"compilation (n = {r['rows'][-1]['n']})",
               lambda r: r["rows"][-1]["speedup_vs_fastest_apricot"], lambda s: s >= 5),
        Target("identical selections to apricot's naive greedy (same rule: the best gain, "
               "ties to the lowest index)",
               lambda r: all(row["identical_naive"] for row in r["rows"]), lambda same: same),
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
    ),
)
