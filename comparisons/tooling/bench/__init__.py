"""The benchmark suite behind ``diffsub bench`` (also ``python -m comparisons.tooling.bench``).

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

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench.b1 import bench_b1
from comparisons.tooling.bench.b2 import bench_b2
from comparisons.tooling.bench.b3 import bench_b3, memory_probe
from comparisons.tooling.bench.b4 import bench_b4
from comparisons.tooling.bench.harness import BENCHMARKS, FULL, TINY, Echo, Sizes, clock
from comparisons.tooling.bench.render import echo_summary, provenance, render_markdown

__all__ = ["BENCHMARKS", "memory_probe", "render_markdown", "run_benchmarks", "select"]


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
        meta = provenance(tiny, command or "diffsub bench" + (" --tiny" if tiny else "")
                           + ("" if only is None else " --only " + ",".join(names)))
        meta["load_start"] = _load()
        results: dict[str, Any] = {}
        for name in names:
            echo(f"{name}: {BENCHMARKS[name]}")
            start = clock()
            results[name] = RUNNERS[name](sizes, echo)
            results[name]["wall_seconds"] = clock() - start
        meta["load_end"] = _load()
    finally:
        torch.set_num_threads(threads)
    report = {"meta": meta, "benchmarks": results}
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    (folder / "bench.md").write_text(render_markdown(report))
    echo_summary(report, echo)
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
