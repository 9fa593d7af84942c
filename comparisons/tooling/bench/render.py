"""Provenance and the Markdown tables of a benchmark report."""

from __future__ import annotations

import os
import platform
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

from comparisons.tooling.bench.harness import DTYPE, Echo, fmt, version_of


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parent, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def provenance(tiny: bool, command: str) -> dict[str, Any]:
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
        "packages": {p: version_of(p) for p in ("torch", "numpy", "scipy", "cvxpy", "cvxpylayers",
                                              "diffcp", "apricot-select", "numba")},
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "dtype": str(DTYPE).replace("torch.", ""),
    }




def _md_table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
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
            widths = [max(len(h), *(len(fmt(r[i])) for r in rows)) for i, h in enumerate(header)]
            echo("  " + "  ".join(h.ljust(wd) for h, wd in zip(header, widths, strict=True)))
            for row in rows:
                echo("  " + "  ".join(fmt(c).ljust(wd) for c, wd in zip(row, widths,
                                                                         strict=True)))
        for target in result.get("targets", []):
            echo(f"  target: {target['target']}: {fmt(target['value'])} "
                 f"[{'met' if target['met'] else 'NOT MET'}]")
