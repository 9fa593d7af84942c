"""B7, threads: D-CSG's torch path with one intra-op thread, with one per core, and with
the count :mod:`relax.threads` plans, on an idle machine and beside one busy process.

Each point is one weighted-coverage function and batch, timed forward + backward (the
solver's own backward, fed a random cotangent: ``x.backward(probe)``) with
``fused=False`` (the batched torch ops that intra-op threads split; the compiled kernels
are serial). "1 thread" and "all threads" (``os.cpu_count()``) run with the thread policy
off (the function's ``threads_min_entries`` past every point); "planned" runs with the
policy on at the caller's count of ``os.cpu_count()`` threads, so its time includes the
load reading and the count it picked. The busy process is a Python busy loop started with
the benchmark and paused (``SIGSTOP``) except while a "busy" case runs, so the idle cases
run on an idle machine in the same rounds; the kept load reading is dropped
(:func:`relax.cpu_load.forget`) whenever the neighbour starts or stops. A row reports the
counts the policy planned in either condition (the most frequent over the rounds), each
case's time, the planned time beside the busy process over its idle time, and the faster
fixed count's time over the planned one's in either condition.

The timed call is the first after the neighbour's change (and the settle). Every visit
starts from the same history: one untimed call at one thread with the policy off, on the
idle machine (:func:`_reset`), so no case inherits the one before it. Without it the
first call after a two-thread case ran about 10% slower whatever its own count (in B7's
order "planned, busy" follows "planned, idle"; with "1 thread, busy" moved behind a
two-thread case, the penalty moved with it), with no worker running during the call.
Each visit then makes one more call in the same state, reported beside it as the "next
call": what a loop of calls meets once the neighbour's change is no longer news.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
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
    ratio,
    timed_forward_backward,
)

K = 10
# (n, m, nnz, rows): rows x (n + nnz) from 5e4 to 3e7 entries per step
POINTS = [(1_000, 10_000, 50_000, 1), (10_000, 100_000, 1_000_000, 1),
          (1_000, 10_000, 50_000, 64), (3_000, 30_000, 300_000, 16),
          (10_000, 100_000, 1_000_000, 8), (1_000, 10_000, 100_000, 256)]
TINY_POINTS = [(100, 1_000, 5_000, 1), (100, 1_000, 5_000, 8)]
COUNTS = {"1 thread": 1, "all threads": None, "planned": None}  # None: os.cpu_count()
FIXED = ("1 thread", "all threads")  # the counts run with the policy off
CONDITIONS = ("idle", "busy")
OFF = 1 << 62  # threads_min_entries past every point: the policy plans nothing
# Before each case's clock starts: the busy loop is running, and OpenMP workers that a
# parallel region left spinning (libgomp spins milliseconds after one, a third runnable
# thread beside the busy loop) have gone to sleep.
SETTLE = 0.02


class _Busy:
    """The busy process: started paused, resumed only while a "busy" case runs."""

    process: subprocess.Popen[bytes] | None = None

    @classmethod
    def signal(cls, sig: int) -> None:
        from relax import cpu_load

        if cls.process is not None:
            cls.process.send_signal(sig)
            if sig == signal.SIGSTOP:
                # a runnable process stops only once it next runs (on a loaded machine,
                # milliseconds later): wait for it, or the next idle case shares a core
                _wait_stopped(cls.process.pid)
        cpu_load.forget()  # the next plan reads the load as it is now


def _wait_stopped(pid: int, limit: float = 2.0) -> None:
    """Until the child ``pid`` reports its stop (``waitpid``, ``WUNTRACED``), at most
    ``limit`` seconds: polled, so a child that cannot report (already stopped, or gone)
    never hangs the benchmark."""
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        try:
            done, status = os.waitpid(pid, os.WUNTRACED | os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere: nothing to wait for
            return
        if done and (os.WIFSTOPPED(status) or os.WIFEXITED(status)
                     or os.WIFSIGNALED(status)):
            return
        time.sleep(0.0005)


@contextlib.contextmanager
def _session() -> Iterator[dict[str, Any]]:
    if not hasattr(signal, "SIGSTOP") or (os.cpu_count() or 1) < 2:
        raise Skipped("needs POSIX signals and at least two cores")
    process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    _Busy.process = process
    _Busy.signal(signal.SIGSTOP)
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
    # per condition, the count the policy planned in each round of the "planned" case
    planned: dict[str, list[int]] = dataclasses.field(
        default_factory=lambda: {d: [] for d in CONDITIONS})
    # per case, forward + backward of the call after the timed one, in the same state
    next_call: dict[str, list[float]] = dataclasses.field(
        default_factory=lambda: {case_name(c, d): [] for c in COUNTS for d in CONDITIONS})


def _instances(sizes: Sizes) -> list[Instance]:
    from relax import WeightedCoverage
    from solvers import Problem

    out = []
    for i, (n, m, nnz, rows) in enumerate(TINY_POINTS if sizes == TINY else POINTS):
        start = clock()
        f = WeightedCoverage(random_incidence(n, m, nnz, seed=700 + i))
        build = clock() - start
        rng = np.random.default_rng(i)
        w = torch.from_numpy(rng.uniform(0.0, 0.5, (rows, n))).to(DTYPE)
        probe = torch.from_numpy(rng.standard_normal((rows, n))).to(DTYPE)
        out.append(Instance(f"n={n} nnz={f.nnz} rows={rows}",
                            Point(Problem(f, k=K, lam=1.0), w, probe), build,
                            {"n": n, "nnz": f.nnz, "rows": rows, "entries": rows * f.entries}))
    return out


def case_name(count: str, condition: str) -> str:
    return f"{count}, {condition}"


@contextlib.contextmanager
def _threads(f: Any, count: int, plan: bool) -> Iterator[None]:
    """The block at ``count`` intra-op threads, with ``f``'s thread policy on (``plan``)
    or off (``threads_min_entries`` past every point); both restored after it."""
    before, policy = torch.get_num_threads(), f.tuning
    torch.set_num_threads(count)
    if not plan:
        f.tuning = dataclasses.replace(policy, threads_min_entries=OFF)
    try:
        yield
    finally:
        f.tuning = policy
        torch.set_num_threads(before)


def _reset(run: Run, f: Any) -> None:
    """One untimed call at one thread with the policy off, on the idle machine (the busy
    process is stopped between cases): the same history before every visit, whichever
    case ran last (its threads, the cores its data sits on)."""
    with _threads(f, 1, plan=False):
        run()


def _case(count: str, condition: str) -> Case:
    def make(point: Point) -> Run:
        from relax.threads import threads_for
        from solvers import make as make_solver

        threads = COUNTS[count] or os.cpu_count() or 1
        f = point.problem.f
        # The solver's backward fed the cotangent directly: a task loss around it would
        # add the caller's ops at the caller's count, which beside a busy process stall
        # for time slices whatever the solver plans.
        run = timed_forward_backward(make_solver("dcsg", point.problem, fused=False).eval(),
                                     point.w, point.probe, through_loss=False)
        entries = point.w.shape[0] * f.entries

        def timed() -> dict[str, float]:
            _reset(run, f)
            with _threads(f, threads, plan=count not in FIXED):
                if condition == "busy":
                    _Busy.signal(signal.SIGCONT)
                time.sleep(SETTLE)
                try:
                    if count == "planned":  # the reading the solver call will reuse
                        point.planned[condition].append(
                            threads_for(entries, f.tuning, threads) or threads)
                    first = run()
                    again = run()  # the neighbour's change is no longer news
                    point.next_call[case_name(count, condition)].append(sum(again.values()))
                    return first
                finally:
                    if condition == "busy":
                        _Busy.signal(signal.SIGSTOP)
        return timed
    return Case(make)


CASES = {case_name(c, d): _case(c, d) for c in COUNTS for d in CONDITIONS}


def _most_frequent(counts: list[int]) -> int | None:
    return collections.Counter(counts).most_common(1)[0][0] if counts else None


def _fastest_over_planned(time_of: Callable[[str], float | None], condition: str
                          ) -> tuple[str, float | None]:
    """The faster fixed count in ``condition`` and its time over the planned count's,
    from ``time_of(case name)``."""
    fastest = min(FIXED, key=lambda c: time_of(case_name(c, condition)) or math.inf)
    return fastest, ratio(time_of(case_name(fastest, condition)),
                          time_of(case_name("planned", condition)))


def _rows(measured: list[Measured]) -> list[dict[str, Any]]:
    out = []
    for m in measured:
        point = m.instance.value
        nexts = {case: statistics.median(times) if times else None
                 for case, times in point.next_call.items()}
        row = {**m.instance.fields,
               **{f"planned threads {d}": _most_frequent(point.planned[d])
                  for d in CONDITIONS},
               **{f"{c} {d} (s)": m.seconds(case_name(c, d))
                  for c in COUNTS for d in CONDITIONS},
               "planned_busy_over_idle": m.ratio(case_name("planned", "busy"),
                                                 case_name("planned", "idle"))}
        for d in CONDITIONS:
            row[f"fastest_fixed_{d}"], row[f"fastest_over_planned_{d}"] = (
                _fastest_over_planned(m.seconds, d))
        row.update({f"{c} {d} next call (s)": nexts[case_name(c, d)]
                    for c in COUNTS for d in CONDITIONS})
        for d in CONDITIONS:
            row[f"fastest_over_planned_{d}_next_call"] = _fastest_over_planned(nexts.get, d)[1]
        out.append(row)
    return out


def _result(sizes: Sizes, measured: dict[str, list[Measured]], echo: Any) -> dict[str, Any]:
    return {"rows": _rows(measured["points"])}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    from relax import tuning

    return {"solver": "dcsg (fused=False)", "k": K, "lam": 1.0,
            "timed": "forward + backward", "all threads": os.cpu_count(),
            "threads_min_entries": tuning.TUNING.threads_min_entries,
            "threads_unprobed_entries": tuning.TUNING.threads_unprobed_entries,
            "rounds": sizes.b7_repeats}


def _worst(key: str, best: bool = False) -> Any:
    def value(result: dict[str, Any]) -> float | None:
        values = [r[key] for r in result["rows"] if r[key] is not None]
        return (min(values) if best else max(values)) if values else None
    return value


B7 = Benchmark(
    name="B7", title="threads: one intra-op thread or one per core, idle and beside a busy "
                     "process",
    parts={"points": Part(_instances, CASES, rounds={"": "b7_repeats"})},
    baseline=case_name("1 thread", "idle"), result=_result, settings=_settings,
    session=_session,
    targets=(
        Target("issue 21: beside one busy process, no call at the planned thread count "
               "10x slower than idle (planned busy / idle < 10 at every point)",
               _worst("planned_busy_over_idle"), lambda r: r < 10),
        Target("idle: the planned count within 10% of the faster fixed count (fastest / "
               "planned >= 0.9 at every point)", _worst("fastest_over_planned_idle", best=True),
               lambda r: r >= 0.9),
        Target("busy: the planned count within 10% of the faster fixed count (fastest / "
               "planned >= 0.9 at every point)", _worst("fastest_over_planned_busy", best=True),
               lambda r: r >= 0.9),
    ),
    notes=("The busy process spins one core in pure Python. 'planned' is the policy at "
           "the caller's count of one thread per core, its load reading included; the "
           "planned threads columns are the counts it chose. A planned busy / idle near 1 "
           "means the call kept to the free core.",
           "Next call: each visit makes a second call in the same state, after the timed "
           "one (the first after the neighbour started or stopped); its medians and "
           "ratios are the second table. The targets read the first call.",),
)
