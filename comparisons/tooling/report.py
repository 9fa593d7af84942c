"""Reports built from a stored run, never during it: Markdown pages and PNG figures.

``write_report(run_dir, out_dir)`` reads ``results.sqlite`` and ``manifest.json`` and
writes, for whatever the run holds:

* ``e3_regret.md``: test regret vs training-set size per model, mean and 95% CI over
  replicates for every solver and reference, the paired difference to MSE, and the
  seed's metric beside it, with a figure (``figures/e3_regret.png``);
* ``noise_study.md`` instead, for a run over several noise levels (and
  ``noise_study.csv`` for its rows);
* ``e3_multirobot.md`` for the cells of the ``multi-robot`` kind (partition matroid: one
  route per robot), one section per task value and model, with its figure
  (``figures/e3_multirobot.png``), ``runtime_multirobot.md`` and ``multirobot.csv``;
* ``runtime.md``: training time and solver forward/backward time per solver;
* ``e1_algorithms.md``: the D-CSG/CSG and NG/CSG ratio distributions and runtime ratio;
* ``e2_qualitative.md``: the decision boundaries and the seed's Fig. 4-like figure;
* ``results.csv``: every cell row;
* ``manifests/NAME.json``: the run's manifest (``e3_RUN``, ``e1`` or ``e2``);
* ``performance.md`` (from a ``diffsub bench`` folder, which holds ``bench.json``): the
  benchmark tables and targets, with figures of B2's per-instance times and B3's scaling,
  and ``bench.json`` copied beside it;

each page ending with the run's machine, versions, git commit and wall time.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from comparisons.learning.experiments import loss_of
from comparisons.learning.losses import ORACLE_LOSSES
from comparisons.learning.scenarios import MULTI_ROBOT
from comparisons.tooling.report_e3 import (
    e3_page,
    multirobot_page,
    noise_page,
    solver_order,
    summary_table,
)
from comparisons.tooling.store import ResultStore
from comparisons.tooling.tables import markdown_table

__all__ = ["summary_table", "write_report"]


def _mean_std(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if arr.size == 0:
        return math.nan, math.nan
    return float(arr.mean()), float(arr.std())


def _fmt(mean: float, std: float, digits: int = 4) -> str:
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _runtime_rows(ok: list[dict[str, Any]]) -> list[list[str]]:
    """Per solver: mean train seconds, forward and backward ms per batch, cells, and the
    per-batch forward + backward time as a ratio to ``dcsg``'s in the same run."""
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in ok:
        by[r["solver"]].append(r)

    def per_batch(rs: list[dict[str, Any]]) -> float:
        return float(np.mean([r["forward_ms"] + r["backward_ms"] for r in rs]))

    base = per_batch(by["dcsg"]) if by.get("dcsg") else None
    out = []
    for s in solver_order(set(by)):
        rs = by[s]
        ratio = "-" if not base or loss_of(s) == "none" else f"{per_batch(rs) / base:.2f}"
        out.append([s, f"{np.mean([r['train_seconds'] for r in rs]):.2f}",
                    f"{np.mean([r['forward_ms'] for r in rs]):.2f}",
                    f"{np.mean([r['backward_ms'] for r in rs]):.2f}", ratio, str(len(rs))])
    return out


def _footer(run_dir: Path, rows: list[dict[str, Any]], experiment: str | None = None) -> str:
    path = run_dir / "manifest.json"
    info = json.loads(path.read_text()) if path.exists() else {}
    if experiment is not None:
        params = dict(info.get("experiments", {}).get(experiment, {}))
        seconds = params.pop("wall_seconds", None)
        info["run"] = params
        rows = []
        wall_text = "n/a" if seconds is None else f"{seconds:.0f} s"
    times = [(r.get("started_at"), r.get("finished_at")) for r in rows if r.get("started_at")]
    wall = wall_text if experiment is not None else "n/a"
    if times:
        start = min(dt.datetime.fromisoformat(a) for a, _ in times)
        end = max(dt.datetime.fromisoformat(b) for _, b in times if b)
        wall = f"{(end - start).total_seconds():.0f} s (first cell start to last cell end)"
    machine = info.get("machine", {})
    versions = ", ".join(f"{k} {v}" for k, v in info.get("versions", {}).items() if v)
    return "\n".join([
        "", "## Provenance", "",
        f"- machine: {machine.get('platform', 'n/a')}, {machine.get('cpus', '?')} CPUs, "
        f"Python {machine.get('python', '?')}",
        f"- versions: {versions or 'n/a'}",
        f"- git commit: {info.get('git_commit') or 'n/a'}",
        f"- {'parameters' if experiment else 'run'}: {info.get('run', {})}",
        f"- wall time: {wall}", ""])


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, out: Path, name: str) -> None:
    """Write ``fig`` to ``out/figures/name`` and release it."""
    fig.tight_layout()
    (out / "figures").mkdir(exist_ok=True)
    fig.savefig(out / "figures" / name, dpi=120)
    plt.close(fig)


def _runtime(ok: list[dict[str, Any]], out: Path, footer: str, stem: str = "runtime"
             ) -> Path:
    plt = _plt()
    rows = _runtime_rows(ok)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = [r[0] for r in rows]
    ax.bar(names, [float(r[2]) for r in rows], label="forward")
    ax.bar(names, [float(r[3]) for r in rows], bottom=[float(r[2]) for r in rows],
           label="backward")
    ax.set_ylabel("ms per training batch")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    _save(plt, fig, out, f"{stem}.png")
    page = out / f"{stem}.md"
    page.write_text("# Runtime per solver\n\nMeans over the run's cells. Forward is the "
                    "solver's forward pass per training batch (for an oracle loss, its "
                    "oracle's calls); backward is the whole backward pass of the loss "
                    "(model and solver). MSE has no solver. The ratio is forward + "
                    "backward per batch over `dcsg`'s in the same run.\n\n"
                    f"![runtime](figures/{stem}.png)\n\n" +
                    markdown_table(["solver", "train s (mean)", "forward ms/batch",
                                    "backward ms/batch", "(fwd + bwd) / dcsg", "cells"], rows)
                    + "\n" + footer)
    return page


_E1_ALGORITHMS = (("csg", "CSG"), ("greedy", "NG"), ("distorted_greedy", "distorted greedy"),
                  ("dcsg", "D-CSG (relaxed)"))


def _levels_text(levels: list[float]) -> str:
    return ", ".join(f"{v:g}" for v in levels) if levels else "none"


def _e1_sweep(sweep: list[dict[str, Any]], out: Path) -> str:
    """The cost-level sweep's section (table, figure, and where NG beats CSG)."""
    plt = _plt()
    levels = sorted({r["level"] for r in sweep})
    body, means = [], {key: [] for key, _ in _E1_ALGORITHMS}
    ng_better, ng_worse = [], []
    for level in levels:
        at = [r for r in sweep if r["level"] == level]
        cells = []
        for key, _ in _E1_ALGORITHMS:
            ratio = np.array([r[f"opt_{key}"] for r in at], dtype=float)
            means[key].append(float(np.nanmean(ratio)))
            cells.append(f"{np.nanmean(ratio):.4f}")
        ng = np.array([r["value_greedy"] for r in at])
        csg = np.array([r["value_csg"] for r in at])
        better, worse = float((ng > csg + 1e-9).mean()), float((ng < csg - 1e-9).mean())
        (ng_better if ng.mean() > csg.mean() else ng_worse).append(level)
        body.append([f"{level:g}", *cells, f"{better:.2f}", f"{worse:.2f}"])
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key, label in _E1_ALGORITHMS:
        ax.plot(levels, means[key], marker="o", label=label)
    ax.set_xlabel("cost level c (w_j = c f({j}) u_j)")
    ax.set_ylabel("mean value / exact optimum")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(plt, fig, out, "e1_cost_sweep.png")
    r0 = sweep[0]
    return (
        "\n\n## Cost sweep: where naive greedy beats CSG\n\n"
        f"{len({r['instance'] for r in sweep})} coverage instances (n = {r0['n']}, "
        f"k = {r0['k']}, lam = {r0['lam']}) with costs `w_j = c f({{j}}) u_j`, "
        "`u_j ~ U(0.75, 1.25)`, the same instances and `u` at every level `c`. Each "
        "column is the mean ratio of an algorithm's value to the exact optimum; the last "
        "two are the fractions of instances where NG's value is above and below CSG's.\n\n"
        "![cost sweep](figures/e1_cost_sweep.png)\n\n" +
        markdown_table(["cost level c", *[f"{label} / OPT" for _, label in _E1_ALGORITHMS],
                "NG > CSG", "NG < CSG"], body) +
        f"\n\nNaive greedy's mean value is above CSG's at cost levels "
        f"{_levels_text(ng_better)} and not above it at {_levels_text(ng_worse)}. CSG "
        "doubles every cost in its greedy score: that buys its guarantee "
        "`f(S) - lam c(S) >= f(OPT)/2 - lam c(OPT)`, but on instances where a route's cost "
        "is a sizeable share of its value it stops adding routes that are still worth "
        "their cost, which naive greedy adds.\n")


def _e1(records: list[dict[str, Any]], out: Path, footer: str,
        sweep: list[dict[str, Any]] | None = None) -> Path:
    plt = _plt()
    d = np.array([r["ratio_dcsg"] for r in records], dtype=float)
    g = np.array([r["ratio_ng"] for r in records], dtype=float)
    keep = ~np.isnan(d)
    d, g = d[keep], g[keep]
    csg = np.array([r["csg_ms"] for r in records])
    fwd = np.array([r["dcsg_forward_ms"] for r in records])
    fb = np.array([r["dcsg_forward_backward_ms"] for r in records])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(min(d.min(), g.min()), max(d.max(), g.max()), 30)
    ax.hist(d, bins=bins, alpha=0.6, label="D-CSG / CSG")
    ax.hist(g, bins=bins, alpha=0.6, label="NG / CSG")
    ax.axvline(1.0, color="k", lw=0.8)
    ax.set_xlabel("objective ratio to CSG")
    ax.set_ylabel("instances")
    ax.legend()
    _save(plt, fig, out, "e1_ratios.png")

    def stats(a: np.ndarray) -> list[str]:
        a = a[~np.isnan(a)]
        return [f"{a.mean():.4f}", f"{np.median(a):.4f}", f"{a.std():.4f}", f"{a.min():.4f}",
                f"{a.max():.4f}"]

    optimum = ""
    if "opt_csg" in records[0]:
        rows = [[f"value({label}) / OPT" if key != "dcsg" else "relaxed(D-CSG) / OPT",
                 *stats(np.array([r[f"opt_{key}"] for r in records], dtype=float))]
                for key, label in _E1_ALGORITHMS]
        better = float(np.mean(g > 1 + 1e-9))
        optimum = ("\n\nAgainst the exact optimum (enumeration) on the same instances:\n\n" +
                   markdown_table(["ratio", "mean", "median", "std", "min", "max"], rows) +
                   f"\n\nOn these costs naive greedy's value is above CSG's on "
                   f"{better:.0%} of the instances (mean NG/CSG {g.mean():.3f}): the seed's "
                   f"\"NG is worse\" {'does not hold' if g.mean() > 1 else 'holds'} on these "
                   "instances; the cost sweep below shows how the comparison depends on the "
                   "cost level.")
    r0 = records[0]
    page = out / "e1_algorithms.md"
    page.write_text(
        "# E1: D-CSG against CSG and naive greedy\n\n"
        f"{len(records)} random coverage instances (n = {r0['n']}, k = {r0['k']}, "
        f"lam = {r0['lam']}, costs `w_j = U(0.2, 0.8) f({{j}}) + 0.05`), D-CSG at "
        f"tau = {r0['tau']} in eval mode (no noise); "
        f"{int((~keep).sum())} instances with CSG value <= 0 excluded.\n\n"
        "![ratios](figures/e1_ratios.png)\n\n" +
        markdown_table(["ratio", "mean", "median", "std", "min", "max"],
               [["relaxed(D-CSG) / value(CSG)", *stats(d)], ["value(NG) / value(CSG)",
                                                              *stats(g)]]) + optimum +
        "\n\nSingle-instance runtime (median per instance, then median over instances):\n\n" +
        markdown_table(["CSG ms", "D-CSG forward ms", "D-CSG forward+backward ms",
                "forward / CSG", "forward+backward / CSG"],
               [[f"{np.median(csg):.3f}", f"{np.median(fwd):.3f}", f"{np.median(fb):.3f}",
                 f"{np.median(fwd / csg):.2f}", f"{np.median(fb / csg):.2f}"]]) +
        (_e1_sweep(sweep, out) if sweep else "\n") + footer)
    return page


def _e2(records: list[dict[str, Any]], out: Path, footer: str) -> Path:
    import torch

    from comparisons.learning.experiments import e2_ground_truth

    plt = _plt()
    seeds = sorted({r.get("seed", 0) for r in records})
    first = seeds[0]
    by = {r["model"]: r for r in records if r.get("seed", 0) == first}
    z = torch.linspace(0, 8, 400, dtype=torch.float64)
    truth = e2_ground_truth(z)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    titles = {"optimal": "(a) ground truth", "mse": "(b) linear fit by MSE",
              "dol": "(c) linear fit by DOL (D-CSG)"}
    for ax, name in zip(axes, ["optimal", "mse", "dol"], strict=True):
        if name == "optimal":
            ax.plot(z, truth[:, 0], label="w1(z)")
            ax.plot(z, truth[:, 1], label="w2(z)")
        else:
            r = by[name]
            ax.plot(z, r["slope_w1"] * z + r["bias_w1"], label="w1 model")
            ax.plot(z, r["slope_w2"] * z + r["bias_w2"], label="w2 model")
            ax.plot(z, truth[:, 0], color="C0", alpha=0.3, lw=0.8)
            ax.plot(z, truth[:, 1], color="C1", alpha=0.3, lw=0.8)
        r = by[name]
        ax.axvline(r["boundary_exact"], color="r", ls="--", lw=1, label="exact rule")
        ax.axvline(r["boundary_csg"], color="b", ls=":", lw=1, label="CSG rule")
        ax.set_title(titles[name])
        ax.set_xlabel("context z")
        ax.set_xlim(0, 8)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("cost")
    _save(plt, fig, out, "e2_boundaries.png")
    rows = [[name, f"{by[name]['boundary_exact']:.3f}", f"{by[name]['boundary_csg']:.3f}",
             f"{by[name]['regret_exact']:.4f}", f"{by[name]['regret_csg']:.4f}"]
            for name in ("optimal", "mse", "dol")]
    spread = ""
    if len(seeds) > 1:
        spread_rows = []
        for name in ("mse", "dol"):
            runs = sorted((r for r in records if r["model"] == name),
                          key=lambda r: r.get("seed", 0))
            for key, label, digits in (("boundary_exact", "boundary, exact rule", 3),
                                       ("regret_exact", "regret, exact rule", 4)):
                values = [r[key] for r in runs]
                mean, std = _mean_std(values)
                spread_rows.append([name, label, _fmt(mean, std, digits),
                                    ", ".join(f"{v:.{digits}f}" for v in values)])
        spread = (f"\n\n## Across {len(seeds)} seeds\n\nThe same experiment with seeds "
                  f"{seeds[0]} to {seeds[-1]} (training noise, batches and D-CSG's Gumbel "
                  f"noise): mean ± std, then every seed. DOL's training is sensitive to "
                  f"its seed (and to rounding: changing the last bit of one operation moves "
                  f"a seed's boundary), so a single seed is an anecdote; the figure above "
                  f"is seed {first}.\n\n" +
                  markdown_table(["model", "quantity", "mean ± std", "per seed"], spread_rows))
    page = out / "e2_qualitative.md"
    page.write_text(
        "# E2: the qualitative example\n\n"
        "The seed's Table I function (f(s1)=16, f(s2)=17, f(s3)=25, f(s1,s2)=21, "
        "f(s1,s3)=37, f(s2,s3)=38, f(all)=41), k = 2, lam = 1, w3 = 1. Ground truth "
        "w1(z) = 3 + sin(z)/2, w2(z) = w1(z) + exp((z - 4.45)/2): the exact optimum "
        "switches from {s2, s3} to {s1, s3} where w2 - w1 = 1, at z = 4.45. CSG doubles "
        "costs in its scores: after picking s3 it compares 12 - 2 w1 with 13 - 2 w2, so "
        "its own rule switches where w2 - w1 = 0.5. Each model's boundary is reported "
        "under both rules; regrets are mean g(exact(w)) - g(rule(w_hat)) on a grid of z "
        f"in [0, 8]. Seed {first}:\n\n![boundaries](figures/e2_boundaries.png)\n\n" +
        markdown_table(["model", "boundary, exact rule", "boundary, CSG rule",
                "regret, exact rule", "regret, CSG rule"], rows) + spread + "\n" + footer)
    return page


def _b2_figure(result: dict[str, Any], out: Path) -> str:
    plt = _plt()
    functions = list(dict.fromkeys(r["function"] for r in result["rows"]))
    fig, axes = plt.subplots(1, len(functions), figsize=(5.5 * len(functions), 3.8),
                             squeeze=False)
    for ax, function in zip(axes[0], functions, strict=True):
        rows = [r for r in result["rows"] if r["function"] == function]
        names = [r["solver"] for r in rows]
        y = np.arange(len(rows))
        forward = [r["forward_ms_per_instance"] for r in rows]
        backward = [r["backward_ms_per_instance"] for r in rows]
        ax.barh(y - 0.2, forward, height=0.4, label="forward", color="tab:blue")
        ax.barh(y[[b is not None for b in backward]] + 0.2,
                [b for b in backward if b is not None], height=0.4, label="backward",
                color="tab:orange")
        ax.set_yticks(y, names)
        ax.set_xscale("log")
        shown = [v for v in forward + backward if v]
        ax.set_xlim(min(shown) / 3, max(shown) * 3)
        ax.invert_yaxis()
        ax.set_xlabel("ms per instance (log scale)")
        ax.set_title(f"B2, {function}")
        ax.legend(loc="upper right", fontsize=8)
    _save(plt, fig, out, "performance_b2.png")
    return "figures/performance_b2.png"


def _b3_figure(result: dict[str, Any], out: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    colors = {}
    for case in dict.fromkeys(r["case"] for r in result["rows"]):
        rows = sorted((r for r in result["rows"] if r["case"] == case), key=lambda r: r["nnz"])
        (line,) = ax.plot([r["nnz"] for r in rows], [r["seconds"] for r in rows], marker="o",
                          label=case)
        colors[case] = line.get_color()
    # Probabilistic coverage: the same case's colour, dashed, square markers.
    for case in dict.fromkeys(r["case"] for r in result.get("probabilistic_rows", [])):
        rows = sorted((r for r in result["probabilistic_rows"] if r["case"] == case),
                      key=lambda r: r["nnz"])
        ax.plot([r["nnz"] for r in rows], [r["seconds"] for r in rows], marker="s",
                linestyle="--", color=colors.get(case), label=f"{case} (probabilistic)")
    fb = sorted((r for r in result["rows"] if r["case"] == "dcsg forward + backward"),
                key=lambda r: r["nnz"])
    if len(fb) >= 2:  # a line of slope 1 through the first D-CSG point: linear growth
        first, last = fb[0], fb[-1]
        ax.plot([first["nnz"], last["nnz"]],
                [first["seconds"], first["seconds"] * last["nnz"] / first["nnz"]],
                color="gray", linestyle=":", label="linear in nnz (reference)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("incidences (nnz)")
    ax.set_ylabel("seconds per solve (batch 1)")
    ax.set_title(f"B3, k = {result['settings'].get('k', '?')}")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # beside the lines
    _save(plt, fig, out, "performance_b3.png")
    return "figures/performance_b3.png"


def _performance(bench_json: Path, out: Path) -> Path:
    """``performance.md`` (and its figures) from a ``diffsub bench`` result."""
    from comparisons.tooling.bench import render_markdown

    report = json.loads(bench_json.read_text())
    figures: dict[str, str] = {}
    benchmarks = report.get("benchmarks", {})
    for name, draw in (("B2", _b2_figure), ("B3", _b3_figure)):
        result = benchmarks.get(name, {})
        if result.get("rows"):
            figures[name] = draw(result, out)
    page = out / "performance.md"
    page.write_text(render_markdown(report, figures))
    if bench_json.resolve() != (out / "bench.json").resolve():
        (out / "bench.json").write_text(bench_json.read_text())
    return page


def _distinct_decisions(run_dir: Path, rows: list[dict[str, Any]]) -> dict[str, int]:
    """Per cell with saved predictions, how many distinct sets its test decisions are
    (1: one fixed decision whatever the context). Empty without ``--save-predictions``."""
    import torch

    from comparisons.learning.metrics import decide
    from comparisons.tooling.instances import load_instance

    folder = run_dir / "predictions"
    if not folder.is_dir():
        return {}
    problems: dict[str, Any] = {}
    out = {}
    for r in rows:
        path = folder / f"{r['cell_key']}.npz"
        if not path.exists():
            continue
        with np.load(path, allow_pickle=False) as npz:
            w_hat, name = npz["w_hat"], str(npz["instance"])
        if name not in problems:
            problems[name] = load_instance(run_dir / "instances" / name)[0]
        masks = decide(problems[name], torch.from_numpy(w_hat), r.get("decide") or "csg")
        out[r["cell_key"]] = len({tuple(m) for m in masks.to(torch.int8).tolist()})
    return out


def _description(run_dir: Path) -> str:
    """The run's ``description`` (a run key), as a paragraph for the top of its pages."""
    path = run_dir / "manifest.json"
    info = json.loads(path.read_text()) if path.exists() else {}
    text = str(info.get("run", {}).get("description") or "").strip()
    return text + "\n\n" if text else ""


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the pages and figures for the run in ``run_dir``; returns the pages."""
    run_dir = Path(run_dir)
    db = run_dir / "results.sqlite"
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    if not db.exists():
        if (run_dir / "bench.json").exists():
            out.mkdir(parents=True, exist_ok=True)
            return [_performance(run_dir / "bench.json", out)]
        raise FileNotFoundError(f"run_dir: no results.sqlite (a sweep) or bench.json "
                                f"(diffsub bench) in {run_dir}")
    out.mkdir(parents=True, exist_ok=True)
    pages = []
    with ResultStore(db) as store:
        rows = store.rows()
        ok = [r for r in rows if r["status"] == "ok"]
        footer = _footer(run_dir, rows)
        names = []
        preamble = _description(run_dir)
        # The multi-robot cells (partition matroid) get their own pages; the rest as ever.
        robots = [r for r in ok if r.get("kind") == MULTI_ROBOT]
        ok = [r for r in ok if r.get("kind") != MULTI_ROBOT]
        if robots:
            pages.append(multirobot_page(robots, out, footer, _save, _plt(), preamble,
                                         _distinct_decisions(run_dir, robots)))
            pages.append(_runtime(robots, out, footer, "runtime_multirobot"))
            store.export_csv(out / "multirobot.csv")
            names.append(f"e3_{run_dir.name}")
        if ok and len({r.get("noise") for r in ok}) > 1:
            pages.append(noise_page(ok, out, footer, _save, _plt(), preamble))
            store.export_csv(out / "noise_study.csv")
            names.append(f"e3_{run_dir.name}")
        elif ok:
            # A run of the oracle losses gets its own pages beside the docs comparison's.
            losses = any(r["solver"] in ORACLE_LOSSES for r in ok)
            pages.append(e3_page(ok, out, footer, _save, _plt(), preamble,
                                 _distinct_decisions(run_dir, ok),
                                 stem="e3_losses" if losses else "e3_regret"))
            pages.append(_runtime(ok, out, footer, "runtime_losses" if losses else "runtime"))
            store.export_csv(out / ("losses.csv" if losses else "results.csv"))
            names.append(f"e3_{run_dir.name}")
        if "E1" in store.experiments():
            pages.append(_e1(store.records("E1"), out, _footer(run_dir, [], "E1"),
                             store.records("E1-sweep")))
            names.append("e1")
        if "E2" in store.experiments():
            pages.append(_e2(store.records("E2"), out, _footer(run_dir, [], "E2")))
            names.append("e2")
    manifest = run_dir / "manifest.json"
    if manifest.exists() and names:  # the pages' provenance, kept beside them
        (out / "manifests").mkdir(exist_ok=True)
        for name in dict.fromkeys(names):
            (out / "manifests" / f"{name}.json").write_text(manifest.read_text())
    return pages
