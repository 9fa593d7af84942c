"""The Markdown page and the terminal summary of a benchmark report, and its provenance."""

from __future__ import annotations

from typing import Any

import torch

from comparisons.tooling import provenance as origin
from comparisons.tooling.bench.harness import DTYPE, Echo
from comparisons.tooling.tables import fmt, markdown_table, text_table

PACKAGES = ("torch", "numpy", "scipy", "cvxpy", "cvxpylayers", "diffcp", "apricot-select",
            "numba")


def provenance(tiny: bool, command: str) -> dict[str, Any]:
    """The report's ``meta``: :func:`comparisons.tooling.provenance.collect` in the bench's
    keys, with the run's settings (tiny sizes, torch threads, dtype)."""
    record = origin.collect(PACKAGES, command)
    return {
        "command": command,
        "tiny": tiny,
        "date": record.created_at,
        "machine": record.architecture,
        "platform": record.platform,
        "processor": record.processor or None,
        "cpu_count": record.cpus,
        "torch_threads": torch.get_num_threads(),
        "python": record.python,
        "packages": record.versions,
        "git_commit": record.git_commit,
        "git_dirty": record.git_dirty,
        "dtype": str(DTYPE).replace("torch.", ""),
    }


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
        return _b4_tables(rows) + _b4_submodlib_tables(result)
    if name == "B6":
        return [(["solver", "timed", "rows timed", "no groups (ms/inst.)",
                  "groups (ms/inst.)", "groups / no groups"],
                 [[r["solver"], r["timed"], r["rows_timed"], r["unconstrained_ms_per_instance"],
                   r["constrained_ms_per_instance"] if r["supports_groups"]
                   else "not supported", r["constrained_over_unconstrained"]]
                  for r in rows])]
    if name == "B7":
        counts = ("1 thread", "all threads", "planned")
        tables = [(["n", "nnz", "rows", "entries", "planned threads, idle / busy",
                    *[f"{c} {d} (ms)" for c in counts for d in ("idle", "busy")],
                    "planned busy / idle", "fastest / planned, idle",
                    "fastest / planned, busy"],
                   [[r["n"], r["nnz"], r["rows"], r["entries"],
                     f"{r['planned threads idle']} / {r['planned threads busy']}",
                     *[_scaled(r[f"{c} {d} (s)"], 1e3) for c in counts
                       for d in ("idle", "busy")],
                     r["planned_busy_over_idle"], r["fastest_over_planned_idle"],
                     r["fastest_over_planned_busy"]] for r in rows])]
        if rows and "fastest_over_planned_busy_next_call" in rows[0]:  # older runs lack it
            tables.append((["n", "nnz", "rows",
                            *[f"{c} {d}, next call (ms)" for c in counts
                              for d in ("idle", "busy")],
                            "fastest / planned, idle, next call",
                            "fastest / planned, busy, next call"],
                           [[r["n"], r["nnz"], r["rows"],
                             *[_scaled(r[f"{c} {d} next call (s)"], 1e3) for c in counts
                               for d in ("idle", "busy")],
                             r["fastest_over_planned_idle_next_call"],
                             r["fastest_over_planned_busy_next_call"]] for r in rows]))
        return tables
    if name == "B5":
        tables = [(["cut-off", "field", "n", "nnz", "rows", "planned", "kernel A (ms)",
                    "kernel B (ms)", "other / planned"],
                   [[r["cutoff"], r["field"], r["n"], r["nnz"], r["rows"], r["planned"],
                     *[_scaled(v, 1e3) for k, v in r.items() if k.endswith("_seconds")],
                     r["other_over_planned"]] for r in rows])]
        if result.get("tuning"):  # relax.tuning as the run had it
            tables.append((["field", "value", "bench case", "rule"],
                           [[t["name"], t["value"], t["case"], t["rule"]]
                            for t in result["tuning"]]))
        if result.get("cost_fit"):  # D-CSG's cost model, fitted to this run
            tables.append((["field", "value", "fitted to this run (ps)"],
                           [[t["name"], t["value"], t["fitted"]] for t in result["cost_fit"]]))
        return tables
    return []


def _b4_tables(rows: list[dict[str, Any]]) -> list[tuple[list[str], list[list[Any]]]]:
    """B4's selection times (net of apricot's compilation) and, where the report has
    them, apricot's times as published and its compile cost per fit."""
    tables = [(["n", "nnz", "k", "greedy (s)", "build (s)", "apricot naive, net (s)",
                "apricot lazy, net (s)", "speedup", "speedup incl. build", "same as naive",
                "same as lazy"],
               [[r["n"], r["nnz"], r["k"], r["greedy_seconds"], r["build_seconds"],
                 r["apricot_naive_seconds"], r["apricot_lazy_seconds"],
                 r["speedup_vs_fastest_apricot"], r["speedup_including_build"],
                 r["identical_naive"], r["identical_lazy"]] for r in rows])]
    if rows and "apricot_naive_seconds_as_published" in rows[0]:
        tables.append((["n", "nnz", "apricot naive as published (s)",
                        "apricot lazy as published (s)", "compile per fit, naive (s)",
                        "compile per fit, lazy (s)", "speedup as published"],
                       [[r["n"], r["nnz"], r["apricot_naive_seconds_as_published"],
                         r["apricot_lazy_seconds_as_published"],
                         r["apricot_naive_compile_seconds"], r["apricot_lazy_compile_seconds"],
                         r["speedup_vs_fastest_apricot_as_published"]] for r in rows]))
    return tables


def _b4_submodlib_tables(result: dict[str, Any]) -> list[tuple[list[str], list[list[Any]]]]:
    """B4's submodlib part: per-instance times in ms and SpMV units, speedups, selections."""
    rows = result.get("submodlib_rows")
    if not rows:
        return []
    return [(["n", "nnz", "batch", "SpMV (ms)", "greedy (ms/inst.)", "csg (ms/inst.)",
              "submodlib LazyGreedy (ms/inst.)", "greedy (SpMV)", "csg (SpMV)",
              "submodlib (SpMV)", "submodlib / greedy", "submodlib / csg",
              "submodlib build (s)", "same as submodlib (greedy, csg)", "closest tie"],
             [[r["n"], r["nnz"], r["batch"], _scaled(r["spmv_seconds"], 1e3),
               _scaled(r["greedy_seconds_per_instance"], 1e3),
               _scaled(r["csg_seconds_per_instance"], 1e3),
               _scaled(r["submodlib_seconds_per_instance"], 1e3), r["greedy_spmv_units"],
               r["csg_spmv_units"], r["submodlib_spmv_units"],
               r["speedup_greedy_vs_submodlib"], r["speedup_csg_vs_submodlib"],
               r["submodlib_build_seconds"],
               f"{fmt(r['identical_greedy'])}, {fmt(r['identical_csg'])}", r["closest_tie"]]
              for r in rows])]


def _b3_spmv_tables(result: dict[str, Any]) -> list[tuple[list[str], list[list[Any]]]]:
    """B3's times in SpMV units (every part), and the flat-gain D-CSG cases."""
    tables = []
    timed = [("coverage", r) for r in result.get("rows", [])] + [
        ("probabilistic", r) for r in result.get("probabilistic_rows", [])]
    if timed and "spmv_units" in timed[0][1]:
        tables.append((["function", "n", "nnz", "case", "SpMV (ms)", "time (SpMV)",
                        "forward (SpMV)", "backward (SpMV)"],
                       [[kind, r["n"], r["nnz"], r["case"], _scaled(r["spmv_seconds"], 1e3),
                         r["spmv_units"], r["forward_spmv_units"], r["backward_spmv_units"]]
                        for kind, r in timed]))
    flat = result.get("flat_gain_rows")
    if flat:
        tables.append((["n", "nnz", "costs (flat gain)", "case", "time (ms)", "forward (ms)",
                        "backward (ms)", "time (SpMV)", "forward (SpMV)", "backward (SpMV)",
                        "/ csg"],
                       [[r["n"], r["nnz"], r["costs"], r["case"], _scaled(r["seconds"], 1e3),
                         _scaled(r["forward_seconds"], 1e3),
                         _scaled(r["backward_seconds"], 1e3), r["spmv_units"],
                         r["forward_spmv_units"], r["backward_spmv_units"], r["ratio_to_csg"]]
                        for r in flat]))
    floors = result.get("dcsg_floor_rows")
    if floors:
        tables.append((["D-CSG instance", "n", "nnz", "support per step", "reached per step",
                        "moved per step", "forward (passes)", "backward (passes)",
                        "floor (passes)", "measured (SpMV)", "SpMV per pass",
                        "forward SpMV per pass", "backward SpMV per pass",
                        "one gain pass (SpMV)", "one scatter pass (SpMV)",
                        "index stream (SpMV)", "floor at one gain pass each (SpMV)",
                        "floor at bare pass costs (SpMV)"],
                       [[r["instance"], r["n"], r["nnz"], r["support_mean"], r["reach_mean"],
                         r["moved_mean"], r["forward_passes"], r["backward_passes"],
                         r["passes"], r["spmv_units"], r["spmv_per_pass"],
                         r["forward_spmv_per_pass"], r["backward_spmv_per_pass"],
                         r["gain_pass_spmv"], r.get("scatter_pass_spmv"),
                         r["index_stream_spmv"], r["floor_at_gain_pass_spmv"],
                         r.get("floor_at_pass_costs_spmv")]
                        for r in floors]))
    return tables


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
    tables += _b3_spmv_tables(result)
    profile = result.get("dcsg_profile")
    if profile and profile.get("top_ops"):
        case = profile.get("case", "dcsg forward + backward")
        tables.append(([f"op ({case}, n = {profile['n']})", "calls", "self CPU (ms)", "share"],
                       [[e["op"], e["calls"], e["self_ms"], e["share"]]
                        for e in profile["top_ops"]]))
    return tables


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def _heap_line(heap: dict[str, Any] | None) -> list[str]:
    """The run's allocator setting (:mod:`.allocator`), as a paragraph."""
    if not heap:
        return []
    if "trim_threshold_bytes" not in heap:
        return [f"Heap: {heap['allocator']} ({heap.get('why', 'thresholds not fixed')}).", ""]
    return [f"Heap: {heap['allocator']} with fixed thresholds (mmap from "
            f"{heap['mmap_threshold_bytes'] >> 20} MiB, trim past "
            f"{heap['trim_threshold_bytes'] >> 20} MiB free), so no case pays for a heap "
            f"trim after another's temporaries.", ""]


def render_markdown(report: dict[str, Any], figures: dict[str, str] | None = None) -> str:
    """The report as a Markdown page (the benchmarks, their targets, the provenance).

    ``figures``: an image path per benchmark name, shown after its tables
    (:func:`comparisons.tooling.report.write_report` draws them from ``bench.json``).
    """
    meta = report["meta"]
    lines = ["# Performance", "",
             f"Written by `{meta['command']}`"
             + (" at tiny sizes (a smoke run, not a measurement)" if meta["tiny"] else "")
             + f" on {meta['date']}. Every figure is the median of interleaved rounds after a "
             f"warm-up, in {meta['dtype']} with one torch thread; ratios are taken within this "
             f"one run. Build time is reported apart from solve time.",
             "",
             f"Load average when the run started and ended: {fmt(meta.get('load_start'))} and "
             f"{fmt(meta.get('load_end'))} on {meta['cpu_count']} cores; other processes "
             f"inflate absolute times.", "", *_heap_line(meta.get("heap"))]
    for name, result in report["benchmarks"].items():
        lines += [f"## {result['title']}", ""]
        if "skipped" in result:
            lines += [f"Skipped: {result['skipped']}", ""]
            continue
        settings = "; ".join(f"{k} {v}" for k, v in result.get("settings", {}).items())
        lines += [f"Settings: {settings}.", ""]
        for header, rows in _tables(name, result):
            lines += [markdown_table(header, rows, fmt, rule=" --- "), ""]
        if figures and name in figures:
            lines += [f"![{name}]({figures[name]})", ""]
        if name == "B3" and result.get("scaling_exponent"):
            lines += ["Time against nnz (exponent between the two sizes): " + ", ".join(
                f"{case} {fmt(e)}" for case, e in result["scaling_exponent"].items()) + ".", ""]
        if name == "B3" and result.get("affine_fit"):
            lines += ["Time as a line through both sizes (fixed s per solve + ns per "
                      "incidence): " + ", ".join(
                          f"{case} {fmt(fit['fixed_seconds'])} s + "
                          f"{fmt(fit['per_incidence_ns'])} ns"
                          for case, fit in result["affine_fit"].items()) + ".", ""]
        for target in result.get("targets", []):
            mark = "met" if target["met"] else "**not met**"
            lines.append(f"- Target: {target['target']}: {fmt(target['value'])}, {mark}.")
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


def echo_summary(report: dict[str, Any], echo: Echo) -> None:
    for name, result in report["benchmarks"].items():
        echo("")
        echo(result["title"])
        if "skipped" in result:
            echo(f"  skipped: {result['skipped']}")
            continue
        for header, rows in _tables(name, result):
            for line in text_table(header, rows, fmt):
                echo(line)
        for target in result.get("targets", []):
            echo(f"  target: {target['target']}: {fmt(target['value'])} "
                 f"[{'met' if target['met'] else 'NOT MET'}]")
