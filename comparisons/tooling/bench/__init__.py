"""The benchmark suite behind ``diffsub bench`` (also ``python -m comparisons.tooling.bench``).

Seven benchmarks, each a declarative :class:`~.definition.Benchmark` in its own module and
timed as ratios against a baseline measured in the same process:

* **B1** (:mod:`.b1`), the seed's setting: CSG and D-CSG at ``n = 15``, ``k = 5``;
* **B2** (:mod:`.b2`), batched: every registered solver on 256 instances, per instance;
* **B3** (:mod:`.b3`), scale: CSG variants and D-CSG up to 10^6 incidences at batch 1,
  with peak memory, growth in nnz, D-CSG's per-step statistics and a profile;
* **B4** (:mod:`.b4`), a peer: greedy max coverage against apricot, called as published
  (skipped without apricot-select);
* **B5** (:mod:`.b5`), kernel cut-offs: both kernels of each choice in
  :mod:`relax.tuning`, on either side of its cut-off;
* **B6** (:mod:`.b6`), the constraint's cost: each solver on a multi-robot instance with
  and without its partition matroid (groups), the ratio constrained / unconstrained;
* **B7** (:mod:`.b7`), threads: D-CSG's torch path at one intra-op thread and at one per
  core, on an idle machine and beside a busy process, either side of the thread policy's
  cut-off (:mod:`relax.threads`).

Protocol (benchopt's lesson), the same for all through :func:`~.definition.run_benchmark`
and the one timing harness :mod:`.harness`: building the instance and the solver is timed
apart from solving; every case gets a warm-up call, then the cases of one measurement run
in interleaved rounds (so a change in machine load hits them alike) and each figure is
the median over the rounds. Costs and decisions are float32 (the training pipeline's
dtype), torch runs one intra-op thread, glibc's heap thresholds are fixed for the run
(:mod:`.allocator`: a heap trim would otherwise charge one case for another's freed
temporaries), and the machine's load average is recorded with the results: other
processes inflate absolute times (ratios less so). ``--tiny`` runs
every benchmark at tiny sizes in a few seconds (a CI smoke test, not a measurement).

Outputs: ``bench.json`` (every figure, the targets and the provenance,
:mod:`comparisons.tooling.provenance`) and ``bench.md`` (the same as Markdown, meant for
``docs/results/performance.md`` through ``diffsub report``) in the output folder.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench.allocator import steady_heap
from comparisons.tooling.bench.b1 import B1
from comparisons.tooling.bench.b2 import B2
from comparisons.tooling.bench.b3 import B3, memory_probe
from comparisons.tooling.bench.b4 import B4
from comparisons.tooling.bench.b5 import B5
from comparisons.tooling.bench.b6 import B6
from comparisons.tooling.bench.b7 import B7
from comparisons.tooling.bench.definition import Benchmark, run_benchmark
from comparisons.tooling.bench.harness import FULL, TINY, Echo, clock
from comparisons.tooling.bench.render import echo_summary, provenance, render_markdown

__all__ = ["BENCHMARKS", "memory_probe", "render_markdown", "run_benchmarks", "select"]

BENCHMARKS: dict[str, Benchmark] = {b.name: b for b in (B1, B2, B3, B4, B5, B6, B7)}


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
        meta["heap"] = steady_heap()
        results: dict[str, Any] = {}
        for name in names:
            echo(BENCHMARKS[name].heading)
            start = clock()
            results[name] = run_benchmark(BENCHMARKS[name], sizes, echo)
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
