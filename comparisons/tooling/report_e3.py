"""The E3 pages: regret with confidence intervals, paired differences to MSE, references.

``e3_page`` writes ``e3_regret.md`` (one section per model), ``noise_page`` writes
``noise_study.md`` for a run whose grid spans several noise levels, ``multirobot_page``
writes ``e3_multirobot.md`` for the cells of the ``multi-robot`` kind (one section per
task value and model); ``summary_table`` is what ``diffsub compare`` prints. Every
figure is mean regret with its 95% confidence interval over replicates (data seed x
instance seed); see :mod:`comparisons.learning.statistics`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from comparisons.learning.experiments import REFERENCES
from comparisons.learning.losses import ORACLE_LOSSES
from comparisons.learning.statistics import Interval, group_rows, mean_interval, paired_difference
from comparisons.tooling.tables import markdown_table

__all__ = ["METRIC_TEXT", "MULTIROBOT_TEXT", "e3_page", "multirobot_page", "noise_page",
           "solver_order", "summary_table"]

Rows = list[dict[str, Any]]

METRIC_TEXT = (
    "**Regret** is `sum_i [g(S*_i, mu_i) - g(S(w_hat_i), mu_i)] / sum_i |g(S*_i, mu_i)|` "
    "over the test split: the decisions `S` of the deciding rule on predicted costs, scored "
    "with the expected costs `mu(z)` (the cost map without its noise) against the reference "
    "decision `S*` on `mu`. It is signed and a ratio of sums (PyEPO's normalized regret); "
    "lower is better, 0 is the reference, and a negative value beats it.")
SEED_TEXT = (
    "The seed's metric `|g(S_csg(w), w) - g(S_csg(w_hat), w)| / g(S_csg(w), w)` on noisy "
    "test costs, for comparison: it takes CSG on the true costs as the best decision, so a "
    "decision that beats CSG counts as regret (the absolute value), and its floor is the "
    "test noise; it is not monotone in decision quality.")
REFERENCE_TEXT = (
    "References: `oracle` decides on the expected costs themselves, `constant` on the "
    "training costs' mean, and `mse-scaled` on the `mse` model's predictions times one "
    "scalar chosen on the validation split by realized decision value: it separates "
    "\"learned to undo CSG's doubled cost term\" from learning the cost structure.")

MULTIROBOT_TEXT = (
    "Each robot flies at most one of its own candidate routes: the decision is constrained "
    "by a partition matroid (one group of routes per robot, capacity 1) besides `k`. "
    "Every step runs under it: the DOL solver layers are built on the constrained problem, "
    "the deciding rule (CSG on the matroid) and model selection see feasible sets only, "
    "and `S*` is the exact optimum over the feasible sets.")


def solver_order(solvers: set[str]) -> list[str]:
    """``mse``, then the references, then the DOL solvers alphabetically, then the
    oracle losses in their registry's order."""
    rank = {"mse": 0, **{r: 1 + i for i, r in enumerate(REFERENCES)}}
    last = {name: i for i, name in enumerate(ORACLE_LOSSES)}
    return sorted(solvers, key=lambda s: (rank.get(s, len(rank) + 1 + (s in last)),
                                          last.get(s, 0), s))


def _label(solver: str) -> str:
    if solver == "mse":
        return "two-stage (MSE)"
    if solver in ORACLE_LOSSES:
        return f"loss: {solver}"
    return solver if solver in REFERENCES else f"DOL: {solver}"


_REF_STYLE = {"oracle": ("k", "--"), "constant": ("0.5", ":"), "mse-scaled": ("C7", "-.")}


def _grid_tables(rows: Rows, solvers: list[str], key: str, values: list[Any]
                 ) -> tuple[list[list[str]], list[list[str]], list[list[str]]]:
    """Per value of axis ``key``: regret intervals, paired differences to mse, the seed's
    metric (rows of the Markdown tables, labelled by the value)."""
    regret, paired, seed = [], [], []
    by_value = group_rows(rows, key)
    for value in values:
        group = by_value.get((value,), [])
        per = group_rows(group, "solver")
        label = str(value) if isinstance(value, int) else f"{value:g}"
        regret.append([label] + [
            mean_interval(r["regret"] for r in per.get((s,), [])).format() for s in solvers])
        seed.append([label] + [
            mean_interval(r["seed_regret"] for r in per.get((s,), [])).format()
            for s in solvers])
        paired.append([label] + [
            paired_difference(group, s).format(mark=True) for s in solvers if s != "mse"])
    return regret, paired, seed


def _draw(ax: Any, rows: Rows, solvers: list[str], key: str, values: list[Any], title: str,
          xlabel: str, log: bool) -> None:
    """Mean regret and its 95% CI band against axis ``key``, one line per solver."""
    for s in solvers:
        stats = [mean_interval(r["regret"] for r in rows
                               if r["solver"] == s and r[key] == v) for v in values]
        color, style = _REF_STYLE.get(s, (None, "-"))
        line, = ax.plot(values, [i.mean for i in stats],
                        marker="o" if s not in REFERENCES else None, linestyle=style,
                        color=color, label=_label(s))
        ax.fill_between(values, [i.low for i in stats], [i.high for i in stats], alpha=0.12,
                        color=line.get_color())
    ax.axhline(0, color="k", lw=0.5)
    if log:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("test regret (95% CI)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)


def _coverage_text(rows: Rows, solvers: list[str], sizes: list[int]) -> str:
    """How many replicates each solver has, and at which sizes where not at all."""
    parts = []
    for s in solvers:
        mine = [r for r in rows if r["solver"] == s]
        reps = len({(r["seed"], r.get("instance_seed")) for r in mine})
        at = sorted({r["n_train"] for r in mine})
        where = "" if at == sizes else f" at n_train {', '.join(map(str, at))} only"
        parts.append(f"{s} {reps}{where}")
    return "; ".join(parts)


def _epochs_table(rows: Rows, solvers: list[str]) -> str:
    """Which epoch model selection kept (0 is the untrained network)."""
    body = []
    for s in solvers:
        epochs = [r["best_epoch"] for r in rows if r["solver"] == s
                  and r.get("best_val_value") is not None]
        if not epochs:
            continue
        body.append([s, f"{np.median(epochs):g}", f"{np.mean(np.asarray(epochs) == 0):.0%}",
                     str(len(epochs))])
    if not body:
        return ""
    scales = [r["scale"] for r in rows if r["solver"] == "mse-scaled" and r.get("scale")]
    scale_text = ""
    if scales:
        scale_text = (f" `mse-scaled`'s scalar on the MSE predictions: median "
                      f"{np.median(scales):.3f}, from {min(scales):.3f} to {max(scales):.3f} "
                      f"over {len(scales)} cells.")
    return ("\n### Selected epochs\n\n" +
            markdown_table(["solver", "median best epoch", "cells keeping epoch 0", "cells"],
                           body) +
            "\n\nModel selection keeps the epoch with the best mean realized decision value "
            "on the validation split; epoch 0 is the untrained network." + scale_text + "\n")


def _fixed_table(rows: Rows, solvers: list[str], sizes: list[int],
                 distinct: dict[str, int]) -> str:
    """Share of cells whose test decisions are one fixed set, per n_train and solver."""
    if not distinct:
        return ""
    shown = [s for s in solvers if s != "oracle"]
    body = []
    for n_train in sizes:
        cells = []
        for s in shown:
            keys = [r["cell_key"] for r in rows if r["solver"] == s and r["n_train"] == n_train
                    and r["cell_key"] in distinct]
            fixed = sum(distinct[k] == 1 for k in keys)
            cells.append(f"{fixed}/{len(keys)}" if keys else "n/a")
        body.append([str(n_train), *cells])
    return ("\n### One decision for every context\n\n" + markdown_table(["n_train", *shown], body) +
            "\n\nCells whose decisions on the whole test split are one and the same set, "
            "whatever the context (recomputed from the saved predictions). Such a predictor "
            "has learned a good fixed decision, not the cost structure (as the `constant` "
            "reference always does).\n")


def _section(rows: Rows, solvers: list[str], sizes: list[int],
             distinct: dict[str, int] | None = None) -> str:
    regret, paired, seed = _grid_tables(rows, solvers, "n_train", sizes)
    return ("### Regret\n\n" + markdown_table(["n_train", *solvers], regret) +
            "\n\nMean [95% CI] over replicates (data seed x instance seed) per cell. "
            f"Replicates: {_coverage_text(rows, solvers, sizes)}.\n\n"
            "### Paired difference to two-stage MSE\n\n" +
            markdown_table(["n_train", *[s for s in solvers if s != "mse"]], paired) +
            "\n\n`regret(solver) - regret(mse)` on the same data, mean [95% CI] over shared "
            "replicates; negative is better than MSE; `*` marks an interval that excludes "
            "0.\n" + _epochs_table(rows, solvers) +
            _fixed_table(rows, solvers, sizes, distinct or {}) + "\n### The seed's metric\n\n" +
            markdown_table(["n_train", *solvers], seed) + f"\n\n{SEED_TEXT}\n")


def _settings(rows: Rows) -> str:
    r0 = rows[0]
    params = r0["params"]["params"] if isinstance(r0.get("params"), dict) else {}
    reference = sorted({r.get("reference") or "?" for r in rows})
    decide = sorted({r.get("decide") or "?" for r in rows})
    noise = sorted({r.get("noise") for r in rows if r.get("noise") is not None})
    text = (f"Decisions by `{', '.join(decide)}`; reference decision `S*`: "
            f"{', '.join(reference)} on `mu`")
    if params.get("instance"):
        return text + _own_data_text(params)
    if params.get("kind") == "multi-robot":
        shapes = sorted({(r["params"]["params"]["robots"],
                          r["params"]["params"]["routes_per_robot"]) for r in rows})
        values = sorted({r["params"]["params"]["task_value"] for r in rows})
        text += ("; multi-robot instances with " + ", ".join(
            f"{a} robots x {b} routes (n = {a * b}, {(b + 1) ** a} feasible sets)"
            for a, b in shapes) + f", one route per robot, task value "
            f"{', '.join(values)}, lam = {params.get('lam')}, {params.get('epochs')} epochs")
    elif params:
        text += (f"; {params.get('kind')} instances with n = {params.get('n')}, "
                 f"k = {params.get('k')}, lam = {params.get('lam')}, "
                 f"{params.get('epochs')} epochs")
    if noise:
        text += f"; training noise {', '.join(f'{v:g}' for v in noise)}"
    return text + "."


def _own_data_text(params: dict[str, Any]) -> str:
    """The settings of a run on your own instance and samples (read back from the files)."""
    from comparisons.tooling.datafiles import read_data
    from comparisons.tooling.instances import load_instance

    try:
        problem = load_instance(params["instance"], costs=False)[0]
        expected = read_data(params["data"])["w_mean"] is not None
    except (OSError, ValueError):
        return (f"; your instance `{params['instance']}` and samples `{params['data']}` "
                f"(no longer readable here), {params.get('epochs')} epochs.")
    scored = ("`mu` is the data's expected costs `w_mean`" if expected else
              "the data has no `w_mean`, so `mu` is the observed test costs: an unbiased "
              "estimate of the expected-cost score, not the score itself")
    return (f"; your instance `{Path(params['instance']).name}` ({problem.f!r}, "
            f"k = {problem.k}, lam = {problem.lam:g}) with the samples "
            f"`{Path(params['data']).name}`, {params.get('epochs')} epochs; {scored}.")


def e3_page(rows: Rows, out: Path, footer: str, save: Callable[..., None], plt: Any,
            preamble: str = "", distinct: dict[str, int] | None = None,
            stem: str = "e3_regret") -> Path:
    """``<stem>.md`` and ``figures/<stem>.png`` (``e3_regret`` by default) for a
    single-noise run; with ``distinct`` (cell key -> distinct test decisions) a table of
    fixed-decision cells."""
    models = sorted({r["model"] for r in rows})
    solvers = solver_order({r["solver"] for r in rows})
    fig, axes = plt.subplots(1, len(models), figsize=(6 * len(models), 4.2), squeeze=False)
    sections = []
    for ax, model in zip(axes[0], models, strict=True):
        rows_m = [r for r in rows if r["model"] == model]
        sizes = sorted({r["n_train"] for r in rows_m})
        present = [s for s in solvers if any(r["solver"] == s for r in rows_m)]
        _draw(ax, rows_m, present, "n_train", sizes, model, "training samples", log=True)
        sections.append(f"## {model}\n\n" + _section(rows_m, present, sizes, distinct))
    save(plt, fig, out, f"{stem}.png")
    page = out / f"{stem}.md"
    title = ("E3: decision regret vs training-set size" if stem == "e3_regret" else
             "E3 with the decision losses: regret vs training-set size")
    page.write_text(f"# {title}\n\n" + METRIC_TEXT + " " +
                    REFERENCE_TEXT + "\n\n" + _settings(rows) + "\n\n" + preamble +
                    f"![regret vs samples](figures/{stem}.png)\n\n" + "\n".join(sections)
                    + footer)
    return page


def _task_value(row: dict[str, Any]) -> str:
    params = row["params"]["params"] if isinstance(row.get("params"), dict) else {}
    return str(params.get("task_value", "coverage"))


def multirobot_page(rows: Rows, out: Path, footer: str, save: Callable[..., None], plt: Any,
                    preamble: str = "", distinct: dict[str, int] | None = None) -> Path:
    """``e3_multirobot.md`` and ``figures/e3_multirobot.png``: the regret of the
    ``multi-robot`` cells against the training-set size, one section (and panel) per task
    value and model, with the paired differences to MSE."""
    groups = sorted({(_task_value(r), r["model"]) for r in rows})
    solvers = solver_order({r["solver"] for r in rows})
    fig, axes = plt.subplots(1, len(groups), figsize=(6 * len(groups), 4.2), squeeze=False)
    sections = []
    for ax, (value, model) in zip(axes[0], groups, strict=True):
        mine = [r for r in rows if r["model"] == model and _task_value(r) == value]
        sizes = sorted({r["n_train"] for r in mine})
        present = [s for s in solvers if any(r["solver"] == s for r in mine)]
        _draw(ax, mine, present, "n_train", sizes, f"{value}, {model}", "training samples",
              log=True)
        sections.append(f"## Task value {value}, {model}\n\n" +
                        _section(mine, present, sizes, distinct))
    save(plt, fig, out, "e3_multirobot.png")
    page = out / "e3_multirobot.md"
    page.write_text("# E3 under a partition matroid: multi-robot regret vs training-set "
                    "size\n\n" + MULTIROBOT_TEXT + "\n\n" + METRIC_TEXT + " " +
                    REFERENCE_TEXT + "\n\n" + _settings(rows) + "\n\n" + preamble +
                    "![regret vs samples](figures/e3_multirobot.png)\n\n" +
                    "\n".join(sections) + footer)
    return page


def noise_page(rows: Rows, out: Path, footer: str, save: Callable[..., None], plt: Any,
               preamble: str = "") -> Path:
    """``noise_study.md`` and ``figures/noise_study.png``: regret against training noise."""
    noises = sorted({r["noise"] for r in rows})
    sizes = sorted({r["n_train"] for r in rows})
    solvers = solver_order({r["solver"] for r in rows})
    fig, axes = plt.subplots(1, len(sizes), figsize=(6 * len(sizes), 4.2), squeeze=False)
    sections = []
    for ax, n_train in zip(axes[0], sizes, strict=True):
        group = [r for r in rows if r["n_train"] == n_train]
        body, paired, _ = _grid_tables(group, solvers, "noise", noises)
        _draw(ax, group, solvers, "noise", noises, f"n_train = {n_train}",
              "training noise (half-width of the multiplicative noise)", log=False)
        sections.append(f"## n_train = {n_train}\n\n### Regret\n\n" +
                        markdown_table(["noise", *solvers], body) +
                        "\n\n### Paired difference to two-stage MSE\n\n" +
                        markdown_table(["noise", *[s for s in solvers if s != "mse"]], paired) +
                        "\n\nMean [95% CI] over seeds; `*`: the interval excludes 0.\n" +
                        _epochs_table(group, solvers))
    save(plt, fig, out, "noise_study.png")
    page = out / "noise_study.md"
    page.write_text("# Noise study: regret against the training data's noise\n\n" +
                    METRIC_TEXT + " Test decisions are always scored on the expected costs, "
                    "so the noise reaches a model only through its training and validation "
                    "data. " + REFERENCE_TEXT + "\n\n" + _settings(rows) + "\n\n" + preamble
                    + "![regret vs noise](figures/noise_study.png)\n\n" +
                    "\n".join(sections) + footer)
    return page


def _scenario_label(row: dict[str, Any]) -> str:
    """The row's kind, with the task value for ``multi-robot``."""
    kind = str(row.get("kind"))
    return f"{kind} ({_task_value(row)})" if kind == "multi-robot" else kind


def summary_table(rows: Rows) -> str:
    """Regret mean [95% CI] per (model, n_train) x solver (what ``compare`` prints); per
    scenario too (kind, and the task value of ``multi-robot``) where a run has several."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return "no finished cells"
    solvers = solver_order({r["solver"] for r in ok})
    labelled = [{**r, "scenario": _scenario_label(r)} for r in ok]
    several = len({r["scenario"] for r in labelled}) > 1
    body = []
    groups = group_rows(labelled, "scenario", "model", "noise", "n_train").items()
    for (scenario, model, noise, n_train), group in sorted(groups, key=lambda kv: (
            kv[0][0], kv[0][1], -1.0 if kv[0][2] is None else kv[0][2], kv[0][3])):
        per = group_rows(group, "solver")
        body.append(([scenario] if several else []) +
                    [model, "-" if noise is None else f"{noise:g}", str(n_train)] + [
            mean_interval(r["regret"] for r in per.get((s,), [])).format() for s in solvers])
    return ("test regret against the best decision on expected costs, mean [95% CI]:\n" +
            markdown_table([*(["scenario"] if several else []), "model", "noise", "n_train",
                            *solvers], body))


def interval_of(rows: Rows, **where: Any) -> Interval:
    """The regret interval of the rows matching ``where`` (for pages that cite a cell)."""
    return mean_interval(r["regret"] for r in rows
                         if all(r.get(k) == v for k, v in where.items()))
