"""The ``diffsub`` command line.

    diffsub solvers                       list the registry with descriptions and options
    diffsub compare [CONFIG] [flags]      run a grid (default: the ``quick`` preset)
    diffsub experiment e1|e2 [flags]      the seed's algorithm and qualitative experiments
    diffsub report RUN_DIR [--out DIR]    Markdown pages and PNG figures from a stored run
    diffsub solve INSTANCE --solver NAME  one instance file (JSON/.npz), result as JSON
    diffsub bench [flags]                 the benchmark suite

Exit codes: 0 success, 1 some cells failed (listed), 2 usage error, 130 interrupted.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import click

from comparisons.tooling.config import CELL_KEYS, ConfigError, load_config, preset_names

__all__ = ["main"]


def _parse_list(key: str, tp: type, text: str) -> Any:
    values = []
    for part in text.split(","):
        part = part.strip()
        if tp is bool:
            if part.lower() not in ("true", "false", "1", "0"):
                raise click.UsageError(f"--{key.replace('_', '-')}: expected true or false, "
                                       f"got {part!r}")
            values.append(part.lower() in ("true", "1"))
            continue
        try:
            values.append(tp(part) if tp is not str else part)
        except ValueError:
            raise click.UsageError(f"--{key.replace('_', '-')}: expected "
                                   f"{tp.__name__} values, got {part!r}") from None
    return values if len(values) > 1 else values[0]


def _grid_options(fn: Any) -> Any:
    """One ``--key`` flag per cell key (comma-separated values make a grid axis)."""
    for key, (tp, default) in reversed(list(CELL_KEYS.items())):
        flag = "--" + key.replace("_", "-")
        fn = click.option(flag, key, default=None, metavar=tp.__name__.upper() + "[,...]",
                          help=f"{key} (default {default}); a comma list is a grid axis")(fn)
    return fn


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="diffsub")
@click.option("--import", "imports", multiple=True, metavar="MODULE",
              help="import a module first (repeatable): its @register-ed solvers and its "
                   "model factories become usable (also in sweep workers)")
@click.pass_context
def cli(ctx: click.Context, imports: tuple[str, ...]) -> None:
    """diffsub: decision-oriented learning with differentiable submodular maximization."""
    from comparisons.tooling.plugins import load_plugins

    try:
        ctx.obj = {"imports": load_plugins(imports)}
    except ValueError as err:
        raise click.UsageError(str(err)) from None


@cli.command("solvers")
def solvers_cmd() -> None:
    """List every registered solver, its kind and its options."""
    from solvers import available, get, options_of

    for name, description in available().items():
        kind = "differentiable" if get(name).differentiable else "discrete"
        click.echo(f"{name:18s} [{kind}] {description}")
        for opt, tp, default in options_of(name):
            click.echo(f"{'':20s}{opt}: {tp} = {default!r}")


def _progress(quiet: bool, name: str) -> Any:
    from tqdm import tqdm

    def wrap(stream: Iterable[Any], cells: list[Any], in_order: bool) -> Iterator[Any]:
        bar = tqdm(total=len(cells), desc=name, unit="cell", disable=quiet, file=sys.stderr,
                   dynamic_ncols=True)
        if in_order and cells:
            bar.set_postfix_str(f"running {cells[0].label()}")
        try:
            for done, row in enumerate(stream, start=1):
                bar.update(1)
                last = (f"{row['model']}/{row['solver']}/n_train={row['n_train']}"
                        f"/seed={row['seed']} {row['status']}")
                if in_order and done < len(cells):
                    bar.set_postfix_str(f"running {cells[done].label()} (last: {last})")
                else:
                    bar.set_postfix_str(f"last: {last}")
                yield row
        finally:
            bar.close()

    return wrap


@cli.command("compare")
@click.argument("config", required=False)
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="where results.sqlite and manifest.json live (default runs/NAME)")
@click.option("--executor", type=click.Choice(["local", "process", "ray"]), default=None)
@click.option("--workers", type=int, default=None, help="processes or Ray CPUs")
@click.option("--ray-address", default=None, help="join an existing Ray cluster")
@click.option("--name", default=None, help="run name (default: the preset's)")
@click.option("--quiet", is_flag=True, help="no progress bar and no summary")
@click.option("--no-report", is_flag=True, help="skip writing the report")
@click.option("--save-predictions", is_flag=True, default=None,
              help="each cell writes RUN_DIR/predictions/CELL_KEY.npz (w_hat, w, mu of its "
                   "test split) and its instance under RUN_DIR/instances/")
@_grid_options
def compare_cmd(config: str | None, run_dir: Path | None, executor: str | None,
                workers: int | None, ray_address: str | None, name: str | None, quiet: bool,
                no_report: bool, save_predictions: bool | None, **grid: str | None) -> None:
    """Run a grid of solvers x models x sample sizes x seeds (resumable).

    CONFIG is a preset (quick, paper, multi-robot, ...) or a TOML file whose keys equal
    these flags. With no CONFIG and no flags, runs the `quick` preset into runs/quick/.
    `--kind multi-robot --robots R --routes-per-robot P [--task-value probabilistic]`
    constrains the decision to one route per robot (n = R x P, k = R).
    """
    from comparisons.tooling.report import write_report
    from comparisons.tooling.report_e3 import summary_table
    from comparisons.tooling.runner import run_sweep
    from comparisons.tooling.store import ResultStore

    overrides: dict[str, Any] = {k: _parse_list(k, CELL_KEYS[k][0], v)
                                 for k, v in grid.items() if v is not None}
    for key, value in (("executor", executor), ("workers", workers),
                       ("ray_address", ray_address), ("name", name),
                       ("save_predictions", save_predictions)):
        if value is not None:
            overrides[key] = value
    imported = (click.get_current_context().find_root().obj or {}).get("imports", [])
    if imported:
        overrides["imports"] = list(imported)
    if config is None and not any(k in CELL_KEYS for k in overrides):
        config = "quick"
    try:
        cfg = load_config(config, overrides)
    except ConfigError as err:
        raise click.UsageError(str(err)) from None
    if config in preset_names() and name is None:
        cfg.run["name"] = config
    run_dir = run_dir or Path("runs") / cfg.run["name"]
    start = time.perf_counter()
    try:
        result = run_sweep(cfg, run_dir, progress=_progress(quiet, cfg.run["name"]))
    except ConfigError as err:
        raise click.UsageError(str(err)) from None
    except KeyboardInterrupt:
        click.echo(f"\ninterrupted: finished cells are stored in {run_dir}; rerun the same "
                   "command to resume", err=True)
        sys.exit(130)
    wall = time.perf_counter() - start
    with ResultStore(run_dir / "results.sqlite") as store:
        rows = store.rows()
    if not quiet:
        click.echo(summary_table(rows))
        click.echo(f"\n{result.ran} cell(s) run, {result.skipped} already stored, "
                   f"{len(result.failed)} failed, {wall:.1f} s; results in "
                   f"{run_dir / 'results.sqlite'}")
    if not no_report:
        pages = write_report(run_dir)
        if not quiet:
            click.echo(f"report: {pages[0].parent if pages else run_dir}")
    if result.failed:
        lines = [f"{label}: {result.reasons.get(label) or 'no message'}"
                 for label in result.failed]
        click.echo("failed cells (the traceback of each is in the store's error column):\n  "
                   + "\n  ".join(lines), err=True)
        sys.exit(1)


@cli.command("experiment")
@click.argument("which", type=click.Choice(["e1", "e2"]))
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="default runs/e1 or runs/e2")
@click.option("--instances", type=int, default=200, show_default=True, help="E1 instances")
@click.option("--sweep-instances", type=click.IntRange(min=0), default=100, show_default=True,
              help="E1 cost sweep: instances per cost level (0 skips the sweep)")
@click.option("--tau", type=float, default=None, help="D-CSG temperature")
@click.option("--n-train", type=int, default=200, show_default=True, help="E2 samples")
@click.option("--epochs", type=int, default=300, show_default=True, help="E2 DOL epochs")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--seeds", type=click.IntRange(min=1), default=5, show_default=True,
              help="E2: repetitions (seeds seed, seed + 1, ...); the report shows the spread")
@click.option("--no-report", is_flag=True)
def experiment_cmd(which: str, run_dir: Path | None, instances: int, sweep_instances: int,
                   tau: float | None, n_train: int, epochs: int, seed: int, seeds: int,
                   no_report: bool) -> None:
    """The seed's E1 (D-CSG vs CSG vs NG) or E2 (the qualitative example)."""
    from comparisons.learning.experiments import e1_algorithms, e1_cost_sweep, e2_qualitative
    from comparisons.tooling.report import write_report
    from comparisons.tooling.runner import write_experiment_manifest
    from comparisons.tooling.store import ResultStore

    run_dir = run_dir or Path("runs") / which
    start = time.perf_counter()
    if which == "e1":
        params = {"instances": instances, "sweep_instances": sweep_instances, "tau": tau,
                  "seed": seed}
        try:
            records = e1_algorithms(instances=instances, tau=tau, seed=seed)
            sweep = (e1_cost_sweep(instances=sweep_instances, tau=tau, seed=seed)
                     if sweep_instances else [])
        except (TypeError, ValueError) as err:
            raise click.UsageError(str(err)) from None
    else:
        params = {"n_train": n_train, "epochs": epochs, "seed": seed, "seeds": seeds,
                  "tau": 0.1 if tau is None else tau}
        records = []
        try:
            for s in range(seed, seed + seeds):
                records += e2_qualitative(n_train=n_train, epochs=epochs, seed=s,
                                          tau=params["tau"])
        except (TypeError, ValueError) as err:
            raise click.UsageError(str(err)) from None
    params["wall_seconds"] = round(time.perf_counter() - start, 1)
    write_experiment_manifest(run_dir, which.upper(), params)
    with ResultStore(run_dir / "results.sqlite") as store:
        store.write_records(which.upper(), records)
        if which == "e1":
            store.write_records("E1-sweep", sweep)
    for r in records if which == "e2" else []:
        click.echo(f"seed {r['seed']}  {r['model']:8s} boundary exact rule "
                   f"{r['boundary_exact']:.3f}  CSG rule {r['boundary_csg']:.3f}")
    if which == "e1":
        import numpy as np

        d = np.array([r["ratio_dcsg"] for r in records], dtype=float)
        g = np.array([r["ratio_ng"] for r in records], dtype=float)
        click.echo(f"D-CSG/CSG mean {np.nanmean(d):.4f}, NG/CSG mean {np.nanmean(g):.4f}, "
                   f"{len(records)} instances")
    if not no_report:
        write_report(run_dir)
    click.echo(f"records in {run_dir / 'results.sqlite'}")


@cli.command("report")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="output folder (default RUN_DIR/report)")
def report_cmd(run_dir: Path, out: Path | None) -> None:
    """Markdown pages and PNG figures from a stored run."""
    from comparisons.tooling.report import write_report

    try:
        pages = write_report(run_dir, out)
    except FileNotFoundError as err:
        raise click.UsageError(str(err)) from None
    for page in pages:
        click.echo(str(page))


def _parse_option(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise click.UsageError(f"--option: expected KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)  # numbers, true/false, null, "strings"
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


@cli.command("solve")
@click.argument("instance", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--solver", "solver_name", default="csg", show_default=True)
@click.option("--option", "options", multiple=True, help="solver option KEY=VALUE")
def solve_cmd(instance: Path, solver_name: str, options: tuple[str, ...]) -> None:
    """Solve one instance file (JSON or .npz) and print the result as JSON."""
    import torch

    from comparisons.tooling.instances import InstanceError, load_instance
    from solvers import available, make

    if solver_name not in available():
        raise click.UsageError(f"--solver: unknown solver {solver_name!r}; choose from "
                               f"{', '.join(available())}")
    parsed = dict(_parse_option(o) for o in options)
    try:
        problem, w = load_instance(instance)
        solver = make(solver_name, problem, **parsed)
    except (InstanceError, TypeError, ValueError) as err:
        raise click.UsageError(str(err)) from None
    solver.eval()
    with torch.no_grad():
        x = solver(w)
        mask = problem.round(x)  # x >= 0.5, feasible (a relaxed x may hold ties)
        out = {"solver": solver_name, "function": repr(problem.f), "n": problem.n,
               "k": problem.k, "lam": problem.lam, "x": x.tolist(),
               "selected": _selected(mask), "value": problem.value(mask, w).tolist(),
               "relaxed": problem.relaxed(x, w).tolist()}
        if problem.groups is not None and problem.capacity is not None:
            out |= {"groups": problem.groups.tolist(), "capacity": problem.capacity.tolist()}
    click.echo(json.dumps(out))


def _selected(mask: Any) -> Any:
    """The chosen indices of a 0/1 mask, nested like the mask less its last axis: one list
    for ``(n,)``, a list of lists for ``(B, n)``."""
    if mask.dim() == 1:
        return mask.nonzero().flatten().tolist()
    return [_selected(row) for row in mask]


@cli.command("bench")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              default=Path("runs/bench"), show_default=True)
@click.option("--tiny", is_flag=True, help="tiny sizes (CI smoke run)")
@click.option("--only", default=None,
              help="comma list of benchmarks (B1,B2,B3,B4,B5,B6,B7)")
def bench_cmd(out: Path, tiny: bool, only: str | None) -> None:
    """Benchmarks: ratios against a baseline measured in the same process."""
    from comparisons.tooling.bench import run_benchmarks

    names = None if only is None else [s.strip().upper() for s in only.split(",")]
    try:
        run_benchmarks(out, tiny=tiny, only=names, echo=click.echo)
    except ValueError as err:
        raise click.UsageError(str(err)) from None


def main() -> None:
    """Entry point of the ``diffsub`` console script."""
    cli()


if __name__ == "__main__":
    main()
