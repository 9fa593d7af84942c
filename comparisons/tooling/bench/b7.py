"""B7, threads: D-CSG's torch path with one intra-op thread and with one per core, on an
idle machine and beside one busy process, at sizes either side of
``relax.tuning.threads_min_entries`` (:mod:`relax.threads`).

Each point is one weighted-coverage function and batch, timed forward + backward with
``fused=False`` (the batched torch ops that intra-op threads split; the compiled kernels
are serial). "all threads" runs ``os.cpu_count()`` threads with the thread policy off
(the function's ``threads_min_entries`` at 0), "1 thread" one thread. The busy process is
a Python busy loop started with the benchmark and paused (``SIGSTOP``) except while a
"busy" case runs, so the idle cases run on an idle machine in the same rounds. The row
reports which count the policy plans (``threads_for``), each case's time, the planned
count's time beside the busy process over its idle time, and the idle time of the other
count over the planned one's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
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
    TINY,
    Run,
    Sizes,
    clock,
    random_incidence,
    timed_forward_backward,
)

K = 10
# (n, m, nnz, rows): rows x (n + nnz) from 5e4 to 3e7 entries per step
POINTS = [(1_000, 10_000, 50_000, 1), (10_000, 100_000, 1_000_000, 1),
          (1_000, 10_000, 50_000, 64), (3_000, 30_000, 300_000, 16),
          (10_000, 100_000, 1_000_000, 8), (1_000, 10_000, 100_000, 256)]
TINY_POINTS = [(100, 1_000, 5_000, 1), (100, 1_000, 5_000, 8)]
COUNTS = {"1 thread": 1, "all threads": None}  # None: os.cpu_count()
CONDITIONS = ("idle", "busy")


class _Busy:
    """The busy process: started paused, resumed only while a "busy" case runs."""

    process: subprocess.Popen[bytes] | None = None

    @classmethod
    def signal(cls, sig: int) -> None:
        if cls.process is not None:
            cls.process.send_signal(sig)


@contextlib.contextmanager
def _session() -> Iterator[dict[str, Any]]:
    if not hasattr(signal, "SIGSTOP") or (os.cpu_count() or 1) < 2:
        raise Skipped("needs POSIX signals and at least two cores")
    process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    process.send_signal(signal.SIGSTOP)
    _Busy.process = process
    try:
        yield {"cores": os.cpu_count()}
    finally:
        _Busy.process = None
        process.kill()
        process.wait()


@dataclasses.dataclass(frozen=True)
class Point:
    problem: Any
    w: torch.Tensor
    probe: torch.Tensor


def _instances(sizes: Sizes) -> list[Instance]:
    from relax import WeightedCoverage
    from relax.threads import threads_for
    from solvers import Problem

    out = []
    for i, (n, m, nnz, rows) in enumerate(TINY_POINTS if sizes == TINY else POINTS):
        start = clock()
        f = WeightedCoverage(random_incidence(n, m, nnz, seed=700 + i))
        build = clock() - start
        rng = np.random.default_rng(i)
        w = torch.from_numpy(rng.uniform(0.0, 0.5, (rows, n))).to(DTYPE)
        probe = torch.from_numpy(rng.standard_normal((rows, n))).to(DTYPE)
        entries = rows * f.entries
        planned = "1 thread" if threads_for(entries, f.tuning) == 1 else "all threads"
        out.append(Instance(f"n={n} nnz={f.nnz} rows={rows}",
                            Point(Problem(f, k=K, lam=1.0), w, probe), build,
                            {"n": n, "nnz": f.nnz, "rows": rows, "entries": entries,
                             "planned": planned}))
    return out


def case_name(count: str, condition: str) -> str:
    return f"{count}, {condition}"


def _case(count: str, condition: str) -> Case:
    def make(point: Point) -> Run:
        from solvers import make as make_solver

        threads = COUNTS[count] or os.cpu_count() or 1
        f = point.problem.f
        run = timed_forward_backward(make_solver("dcsg", point.problem, fused=False).eval(),
                                     point.w, point.probe)

        def timed() -> dict[str, float]:
            before, policy = torch.get_num_threads(), f.tuning
            torch.set_num_threads(threads)
            f.tuning = dataclasses.replace(policy, threads_min_entries=0)  # policy off
            if condition == "busy":
                _Busy.signal(signal.SIGCONT)
                time.sleep(0.005)  # the busy loop is running before the clock starts
            try:
                return run()
            finally:
                if condition == "busy":
                    _Busy.signal(signal.SIGSTOP)
                f.tuning = policy
                torch.set_num_threads(before)
        return timed
    return Case(make)


CASES = {case_name(c, d): _case(c, d) for c in COUNTS for d in CONDITIONS}


def _rows(measured: list[Measured]) -> list[dict[str, Any]]:
    out = []
    for m in measured:
        planned = m.instance.fields["planned"]
        other = next(c for c in COUNTS if c != planned)
        out.append({**m.instance.fields,
                    **{f"{c} {d} (s)": m.seconds(case_name(c, d))
                       for c in COUNTS for d in CONDITIONS},
                    "planned_busy_over_idle": m.ratio(case_name(planned, "busy"),
                                                      case_name(planned, "idle")),
                    "other_busy_over_idle": m.ratio(case_name(other, "busy"),
                                                    case_name(other, "idle")),
                    "other_over_planned_idle": m.ratio(case_name(other, "idle"),
                                                       case_name(planned, "idle"))})
    return out


def _result(sizes: Sizes, measured: dict[str, list[Measured]], echo: Any) -> dict[str, Any]:
    return {"rows": _rows(measured["points"])}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    from relax import tuning

    return {"solver": "dcsg (fused=False)", "k": K, "lam": 1.0,
            "timed": "forward + backward", "all threads": os.cpu_count(),
            "threads_min_entries": tuning.TUNING.threads_min_entries,
            "rounds": sizes.b3_repeats}


def _worst(key: str, best: bool = False) -> Any:
    def value(result: dict[str, Any]) -> float | None:
        values = [r[key] for r in result["rows"] if r[key] is not None]
        return (min(values) if best else max(values)) if values else None
    return value


B7 = Benchmark(
    name="B7", title="threads: one intra-op thread or one per core, idle and beside a busy "
                     "process",
    parts={"points": Part(_instances, CASES, rounds={"": "b3_repeats"})},
    baseline=case_name("1 thread", "idle"), result=_result, settings=_settings,
    session=_session,
    targets=(
        Target("issue 21: beside one busy process, no call at the planned thread count "
               "10x slower than idle (planned busy / idle < 10 at every point)",
               _worst("planned_busy_over_idle"), lambda r: r < 10),
        Target("idle: the planned count within 10% of the faster (other / planned >= 0.9 "
               "at every point)", _worst("other_over_planned_idle", best=True),
               lambda r: r >= 0.9),
    ),
    notes=("The busy process spins one core in pure Python; 'other' is the count the "
           "policy did not plan. A planned busy / idle near 1 means the call kept to the "
           "free core.",),
)

