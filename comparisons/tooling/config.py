"""Sweep configuration: TOML files and flags with the same keys, expanded to a grid.

A configuration is a flat table whose keys equal the ``diffsub compare`` flag names
(with ``-`` read as ``_``). Every cell parameter accepts one value or a list; lists
expand to the Cartesian grid. ``solver`` names ``"mse"`` (two-stage), a registered
differentiable solver (DOL through it) or a reference (``oracle``, ``constant``,
``mse-scaled``); ``[solver_options.NAME]`` tables pass typed options to that solver, and
``[solver_grid.NAME]`` tables narrow grid axes for that solver's cells only (e.g. fewer
seeds for a slow solver: ``[solver_grid.lp] seed = [0, 1, 2, 3, 4]``). ``loss`` is the
training loss: ``"auto"`` (the one the solver implies: MSE, DOL, none for references),
or an oracle loss (``spo+``, ``pfyl``, ``nce``, ``ltr-listwise``, ``ltr-pairwise``) that
trains through the discrete ``oracle_solver`` (csg, greedy or exact) whatever the solver
axis says: its cells are labelled by the loss on the solver column, once per
combination of the other axes, with ``[loss_options.NAME]`` as options.
``kind = "multi-robot"`` is the partition-matroid scenario: ``robots`` robots with
``routes_per_robot`` candidate routes each, one route per robot, on the task value
``task_value`` (``coverage`` or ``probabilistic``); its cells' ``n`` and ``k`` follow
(``robots x routes_per_robot`` and ``robots``), and every solver, deciding rule and
oracle on its axes must support the constraint. Unknown keys, wrong types and unknown
solvers are :class:`ConfigError` naming the key, raised before anything runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from comparisons.learning.experiments import REFERENCES, loss_of
from comparisons.learning.losses import ORACLE_LOSSES, make_loss, make_oracle
from comparisons.learning.metrics import check_decide
from comparisons.learning.models import MODELS, model_factory
from comparisons.learning.scenarios import KINDS, MULTI_ROBOT, TASK_VALUES
from solvers import available, get
from solvers.options import parse_options

__all__ = ["CELL_KEYS", "RUN_KEYS", "Cell", "ConfigError", "SweepConfig", "load_config",
           "preset_names"]


_UNSET = object()


class ConfigError(ValueError):
    """A configuration key, value or type is invalid (a CLI usage error)."""


# key -> (type, default). Each may be given as one value or a list (a grid axis).
CELL_KEYS: dict[str, tuple[type, Any]] = {
    "experiment": (str, "E3"),
    "kind": (str, "coverage"),
    "n": (int, 15),
    "k": (int, 5),
    "lam": (float, 1.0),
    "d": (int, 6),
    "degree": (int, 4),
    "noise": (float, 0.5),
    "n_train": (int, 100),
    "n_val": (int, 200),
    "n_test": (int, 1000),
    "model": (str, "nn1"),
    "solver": (str, "dcsg"),
    "epochs": (int, 30),
    "batch_size": (int, 32),
    "lr": (float, 0.01),
    "mse_weight": (float, 0.0),
    "seed": (int, 0),
    "instance_seed": (int, 0),
    "scale_output": (bool, True),
    "decide": (str, "csg"),
    "threads": (int, 1),
    "loss": (str, "auto"),
    "oracle_solver": (str, "csg"),
    "instance": (str, ""),
    "data": (str, ""),
    "val_fraction": (float, 0.2),
    "test_fraction": (float, 0.2),
    "robots": (int, 4),
    "routes_per_robot": (int, 5),
    "task_value": (str, "coverage"),
}
# Keys added after runs were stored: at these values they stay out of a cell's identity,
# so the cells (and resumes) of earlier runs keep their keys.
_LATER_KEYS: dict[str, Any] = {"loss": "auto", "oracle_solver": "csg", "instance": "",
                               "data": "", "val_fraction": 0.2, "test_fraction": 0.2,
                               "robots": 4, "routes_per_robot": 5, "task_value": "coverage"}
# The multi-robot kind's own keys (its cells' n and k follow from them).
_MULTI_ROBOT_KEYS = ("robots", "routes_per_robot", "task_value")
# Keys that shape how a run executes, not what it computes (excluded from the identity).
RUN_KEYS: dict[str, tuple[type, Any]] = {
    "name": (str, "sweep"),
    "executor": (str, "local"),
    "workers": (int, 2),
    "ray_address": (str, ""),
    "save_predictions": (bool, False),
    "description": (str, ""),
    "imports": (list, []),
}
EXECUTORS = ("local", "process", "ray")
# Grid axes in the order cells are enumerated (slowest first).
_AXIS_ORDER = ["experiment", "kind", "model", "n_train", "solver", "instance_seed", "seed"]


def _check_type(key: str, value: Any, tp: type) -> Any:
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if (isinstance(value, bool) and tp is not bool) or not isinstance(value, tp):
        raise ConfigError(f"{key}: expected {tp.__name__}, got {value!r} "
                          f"({type(value).__name__})")
    return value


@dataclass(frozen=True)
class Cell:
    """One grid point: every parameter of one training run."""

    params: dict[str, Any]
    solver_options: dict[str, Any]

    @property
    def key(self) -> str:
        """A stable identity, hashed from the parameters and the solver's (or oracle
        loss's) options."""
        params = {k: v for k, v in self.params.items() if _LATER_KEYS.get(k, _UNSET) != v}
        blob = json.dumps({"params": params, "solver_options": self.solver_options},
                          sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    def label(self) -> str:
        """Short human-readable name for progress bars and error lists."""
        p = self.params
        return (f"{p['model']}/{p['solver']}/n_train={p['n_train']}/seed={p['seed']}"
                f"/instance={p['instance_seed']}")


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep: grid values per key, solver options, run settings."""

    grid: dict[str, list[Any]]
    solver_options: dict[str, dict[str, Any]]
    run: dict[str, Any]
    solver_grid: dict[str, dict[str, list[Any]]] = dataclasses.field(default_factory=dict)
    loss_options: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def cells(self) -> list[Cell]:
        """The Cartesian grid, narrowed by ``solver_grid``, in a deterministic order.

        An oracle loss's cell puts the loss's name on the solver axis (the solver axis
        does not apply to it) and ``oracle_solver`` applies to those cells only; so
        combinations that would repeat a cell are dropped, as are explicit ``mse`` /
        ``dol`` losses paired with a solver that implies another loss.
        """
        keys = [k for k in _AXIS_ORDER if k in self.grid] + sorted(
            k for k in self.grid if k not in _AXIS_ORDER)
        out, seen = [], set()
        for combo in itertools.product(*(self.grid[k] for k in keys)):
            params = _normalized(dict(zip(keys, combo, strict=True)))
            if params is None:
                continue
            narrow = self.solver_grid.get(params["solver"], {})
            if any(params[key] not in values for key, values in narrow.items()):
                continue
            source = (self.loss_options if params["loss"] in ORACLE_LOSSES
                      else self.solver_options)
            opts = source.get(params["solver"], {})
            cell = Cell(params=params, solver_options=dict(sorted(opts.items())))
            if cell.key not in seen:
                seen.add(cell.key)
                out.append(cell)
        return out

    def identity(self) -> dict[str, Any]:
        """What determines the results (the run settings excluded): the resume check."""
        grid = {k: v for k, v in self.grid.items() if v != [_LATER_KEYS.get(k, _UNSET)]}
        identity: dict[str, Any] = {"grid": grid, "solver_options": self.solver_options}
        if self.solver_grid:
            identity["solver_grid"] = self.solver_grid
        if self.loss_options:
            identity["loss_options"] = self.loss_options
        files = sorted({p for key in ("instance", "data") for p in self.grid.get(key, [])
                        if p})
        if files:  # a changed file is a different run, whatever its name
            identity["files"] = {p: hashlib.sha1(Path(p).read_bytes()).hexdigest()
                                 for p in files}
        return identity


def _normalized(params: dict[str, Any]) -> dict[str, Any] | None:
    """One grid combination as the cell it runs (``None``: a pairing that runs nothing)."""
    params = _scenario_normalized(params)
    loss = params.get("loss", "auto")
    if loss in ORACLE_LOSSES:
        return {**params, "solver": loss}
    if loss != "auto" and loss != loss_of(params["solver"]):
        return None
    return {**params, "loss": "auto", "oracle_solver": _LATER_KEYS["oracle_solver"]}


def _scenario_normalized(params: dict[str, Any]) -> dict[str, Any]:
    """A multi-robot cell's ``n`` and ``k`` follow from its robots and routes; the other
    kinds' cells hold the multi-robot keys at their defaults (they do not apply, so they
    neither multiply those cells nor change their keys)."""
    if "kind" not in params:
        return params
    if params["kind"] == MULTI_ROBOT and not params.get("instance"):
        robots = params.get("robots", _LATER_KEYS["robots"])
        routes = params.get("routes_per_robot", _LATER_KEYS["routes_per_robot"])
        return {**params, "n": robots * routes, "k": robots}
    return {**params, **{key: _LATER_KEYS[key] for key in _MULTI_ROBOT_KEYS if key in params}}


def multi_robot_sizes(grid: dict[str, list[Any]]) -> list[int]:
    """The ground-set sizes of the grid's multi-robot cells (empty without that kind)."""
    if MULTI_ROBOT not in grid.get("kind", []):
        return []
    return sorted({r * p for r in grid["robots"] for p in grid["routes_per_robot"]})


def scenario_sizes(grid: dict[str, list[Any]]) -> list[int]:
    """Every ground-set size a built-in scenario of the grid has."""
    plain = grid["n"] if any(kind != MULTI_ROBOT for kind in grid["kind"]) else []
    return sorted(set(plain) | set(multi_robot_sizes(grid)))


def preset_names() -> list[str]:
    """The shipped presets (``comparisons/tooling/presets/*.toml``)."""
    folder = resources.files("comparisons.tooling") / "presets"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _read_toml(source: str | Path) -> dict[str, Any]:
    name = str(source)
    if name in preset_names():
        text = (resources.files("comparisons.tooling") / "presets" / f"{name}.toml").read_text()
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config: {name!r} is neither a preset "
                              f"({', '.join(preset_names())}) nor a TOML file")
        text = path.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config: {name} is not valid TOML: {err}") from None


def _validate_solver_options(table: Any) -> dict[str, dict[str, Any]]:
    if not isinstance(table, dict):
        raise ConfigError("solver_options: expected a table of [solver_options.NAME] tables")
    out = {}
    for name, opts in table.items():
        if name not in available():
            raise ConfigError(f"solver_options.{name}: unknown solver; available: "
                              f"{', '.join(available())}")
        if not isinstance(opts, dict):
            raise ConfigError(f"solver_options.{name}: expected a table of options")
        try:
            parse_options(get(name).Options, dict(opts), name)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"solver_options.{name}: {err}") from None
        out[name] = dict(opts)
    return out


def load_config(source: str | Path | None = None, overrides: dict[str, Any] | None = None
                ) -> SweepConfig:
    """Read a preset or TOML file (or nothing), apply flag ``overrides``, validate."""
    raw: dict[str, Any] = _read_toml(source) if source is not None else {}
    for key, value in (overrides or {}).items():
        if value is not None:
            raw[key] = value
    solver_options = _validate_solver_options(raw.pop("solver_options", {}))
    loss_options = _validate_loss_options(raw.pop("loss_options", {}))
    solver_grid_raw = raw.pop("solver_grid", {})
    unknown = sorted(set(raw) - set(CELL_KEYS) - set(RUN_KEYS))
    if unknown:
        tables = ["solver_options", "solver_grid", "loss_options"]
        raise ConfigError(f"config: unknown key(s) {', '.join(unknown)}; valid keys: "
                          f"{', '.join([*CELL_KEYS, *RUN_KEYS, *tables])}")
    run = {}
    for key, (tp, default) in RUN_KEYS.items():
        run[key] = _check_type(key, raw.get(key, default), tp)
    if not all(isinstance(m, str) and m for m in run["imports"]):
        raise ConfigError(f"imports: expected a list of module names, got {run['imports']!r}")
    try:  # your solvers must be registered before the solver axis is checked
        from comparisons.tooling.plugins import load_plugins

        run["imports"] = load_plugins(run["imports"])
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if run["executor"] not in EXECUTORS:
        raise ConfigError(f"executor: expected one of {', '.join(EXECUTORS)}, "
                          f"got {run['executor']!r}")
    if run["workers"] < 1:
        raise ConfigError(f"workers: must be >= 1, got {run['workers']}")
    grid: dict[str, list[Any]] = {}
    for key, (tp, default) in CELL_KEYS.items():
        value = raw.get(key, default)
        values = value if isinstance(value, list) else [value]
        if not values:
            raise ConfigError(f"{key}: an empty list leaves nothing to run")
        grid[key] = [_check_type(key, v, tp) for v in values]
    for key in ("instance", "data"):  # absolute: workers and reports may run elsewhere
        grid[key] = [str(Path(p).resolve()) if p else p for p in grid[key]]
    own = _check_own_data(grid)
    _check_multi_robot(grid, raw, own)
    _check_values(grid, own)
    solver_grid = _validate_solver_grid(solver_grid_raw, grid)
    _check_compatibility(grid, solver_options, own, solver_grid)
    config = SweepConfig(grid=grid, solver_options=solver_options, run=run,
                         solver_grid=solver_grid, loss_options=loss_options)
    _check_losses(config, [p.n for p in own] if own else scenario_sizes(grid))
    _check_constraint_rules(config, own)
    return config


def _check_compatibility(grid: dict[str, list[Any]],
                         solver_options: dict[str, dict[str, Any]],
                         own: list[Any] | None = None,
                         solver_grid: dict[str, dict[str, list[Any]]] | None = None) -> None:
    """Every solver on the axis accepts every scenario kind's problem (``concave`` needs a
    concave relaxation, which weighted coverage and facility location lack; a
    ``multi-robot`` problem needs a solver that supports its groups): built once on a
    small instance of each kind (of each task value for ``multi-robot``), so a mismatch is
    a usage error naming the solver, not failed cells. A ``[solver_grid.NAME]`` table
    that leaves a kind or task value out of a solver's cells spares it that check."""
    import warnings

    from relax import NotSupportedError
    from solvers import make

    names = [s for s in grid["solver"] if s in available()]
    for kind, task_value, problem in _probe_problems(grid, own):
        for name in names:
            narrow = (solver_grid or {}).get(name, {})
            if kind not in narrow.get("kind", [kind]) or (
                    task_value is not None
                    and task_value not in narrow.get("task_value", [task_value])):
                continue
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    make(name, problem, **solver_options.get(name, {}))
            except NotSupportedError as err:
                what = f"kind {kind!r}" + (f" with task_value {task_value!r}"
                                           if task_value is not None else "")
                raise ConfigError(f"solver: {name!r} cannot run on {what} "
                                  f"({type(problem.f).__name__}): {err}") from None


def _probe_problems(grid: dict[str, list[Any]], own: list[Any] | None
                    ) -> list[tuple[str, str | None, Any]]:
    """``(kind, task_value, problem)``: one small problem per kind of the grid (per task
    value for ``multi-robot``, with its groups), or your own problems."""
    from comparisons.learning.scenarios import make_scenario
    from solvers import Problem

    if own:
        return [("instance", None, p) for p in own]
    out: list[tuple[str, str | None, Any]] = []
    for kind in grid["kind"]:
        if kind == MULTI_ROBOT:
            for task_value in grid["task_value"]:
                scenario = make_scenario(kind, seed=0, robots=min(grid["robots"]),
                                         routes_per_robot=min(grid["routes_per_robot"]),
                                         task_value=task_value)
                out.append((kind, task_value, scenario.problem(lam=1.0)))
        else:
            f = make_scenario(kind, n=min(grid["n"]), seed=0).f
            out.append((kind, None, Problem(f, k=min(grid["k"]) or 1, lam=1.0)))
    return out


def _check_multi_robot(grid: dict[str, list[Any]], raw: dict[str, Any],
                       own: list[Any]) -> None:
    """The multi-robot keys: valid values, given only where that kind is on the axis,
    and no ``n`` or ``k`` for a grid of multi-robot cells only (they follow from
    ``robots`` and ``routes_per_robot``)."""
    for key in ("robots", "routes_per_robot"):
        for v in grid[key]:
            if v < 1:
                raise ConfigError(f"{key}: must be >= 1, got {v}")
    for v in grid["task_value"]:
        if v not in TASK_VALUES:
            raise ConfigError(f"task_value: expected one of {', '.join(TASK_VALUES)} (the "
                              f"multi-robot kind's task value), got {v!r}")
    multi = MULTI_ROBOT in grid["kind"] and not own
    if not multi:
        given = [key for key in _MULTI_ROBOT_KEYS if key in raw]
        if given:
            raise ConfigError(f"{given[0]}: applies to kind {MULTI_ROBOT!r} only (kind: "
                              f"{', '.join(grid['kind'])})")
        return
    if all(kind == MULTI_ROBOT for kind in grid["kind"]):
        for key in ("n", "k"):
            if key in raw:
                raise ConfigError(f"{key}: does not apply to kind {MULTI_ROBOT!r}: its n is "
                                  "robots x routes_per_robot and k = robots (one route per "
                                  f"robot); drop {key}")


def _check_constraint_rules(config: SweepConfig, own: list[Any]) -> None:
    """On a multi-robot grid, the discrete rules every cell runs support its groups:
    CSG (the cost map's calibration and the seed's metric), the deciding rules, the
    oracle of an oracle loss, and ``exact`` (the reference ``S*``)."""
    if own or MULTI_ROBOT not in config.grid["kind"]:
        return
    needed = [("csg", "the cost map's calibration")]
    needed += [(rule, "decide") for rule in config.grid["decide"]]
    if any(loss in ORACLE_LOSSES for loss in config.grid["loss"]):
        needed += [(name, "oracle_solver") for name in config.grid["oracle_solver"]]
    needed.append(("exact", "the reference decision S*"))
    for name, role in needed:
        if not get(name).supports_groups:
            key = role if role in ("decide", "oracle_solver") else "kind"
            raise ConfigError(f"{key}: {name!r} ({role}) does not support the "
                              f"partition-matroid constraint of kind {MULTI_ROBOT!r} yet")


def _validate_loss_options(table: Any) -> dict[str, dict[str, Any]]:
    """``[loss_options.NAME]``: typed options of an oracle loss (checked by building it
    on a one-element problem, so unknown options and bad values fail here)."""
    if not isinstance(table, dict):
        raise ConfigError("loss_options: expected a table of [loss_options.NAME] tables")
    probe = _probe(1)
    out = {}
    for name, opts in table.items():
        if name not in ORACLE_LOSSES:
            raise ConfigError(f"loss_options.{name}: not an oracle loss; available: "
                              f"{', '.join(ORACLE_LOSSES)}")
        if not isinstance(opts, dict):
            raise ConfigError(f"loss_options.{name}: expected a table of options")
        try:
            make_loss(name, probe, "csg", **opts)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"loss_options.{name}: {err}") from None
        out[name] = dict(opts)
    return out


def _probe(n: int) -> Any:
    """A trivial problem with ``n`` elements, for building a solver or loss to check it."""
    from relax import WeightedCoverage
    from solvers import Problem

    return Problem(WeightedCoverage([[0]] * n, num_targets=1), k=1)


def _check_losses(config: SweepConfig, sizes: list[int]) -> None:
    """Every loss on the axis runs some cell; the oracle is a discrete solver that
    accepts problems of the grid's ``sizes``; options only for losses on the axis."""
    losses = config.grid["loss"]
    for loss in losses:
        if loss != "auto" and loss not in ("mse", "dol") and loss not in ORACLE_LOSSES:
            raise ConfigError(f"loss: expected auto, mse, dol or an oracle loss "
                              f"({', '.join(ORACLE_LOSSES)}), got {loss!r}")
        if loss in ("mse", "dol") and not any(loss_of(s) == loss for s in config.grid["solver"]):
            need = "'mse' or 'mse-scaled'" if loss == "mse" else "a differentiable solver"
            raise ConfigError(f"loss: {loss!r} needs {need} on the solver axis "
                              f"({', '.join(config.grid['solver'])})")
    if any(loss in ORACLE_LOSSES for loss in losses):
        for name in config.grid["oracle_solver"]:
            for n in sorted(set(sizes)):
                try:
                    make_oracle(_probe(n), name)
                except (TypeError, ValueError) as err:
                    raise ConfigError(str(err)) from None
    elif config.grid["oracle_solver"] != [_LATER_KEYS["oracle_solver"]]:
        raise ConfigError("oracle_solver: given but no oracle loss is on the loss axis")
    unused = sorted(set(config.loss_options) - set(losses))
    if unused:
        raise ConfigError(f"loss_options.{unused[0]}: {unused[0]!r} is not on the loss axis "
                          f"({', '.join(losses)})")


def _validate_solver_grid(table: Any, grid: dict[str, list[Any]]
                          ) -> dict[str, dict[str, list[Any]]]:
    """``[solver_grid.NAME]``: per-solver subsets of grid axes (each value in the grid)."""
    if not isinstance(table, dict):
        raise ConfigError("solver_grid: expected a table of [solver_grid.NAME] tables")
    out: dict[str, dict[str, list[Any]]] = {}
    for name, axes in table.items():
        where = f"solver_grid.{name}"
        if name not in grid["solver"] and name not in grid["loss"]:
            raise ConfigError(f"{where}: {name!r} is not on the solver axis "
                              f"({', '.join(grid['solver'])}) nor an oracle loss on the "
                              f"loss axis")
        if not isinstance(axes, dict):
            raise ConfigError(f"{where}: expected a table of axis = [values]")
        out[name] = {}
        for key, value in axes.items():
            if key not in CELL_KEYS or key == "solver":
                raise ConfigError(f"{where}.{key}: not a grid axis it can narrow")
            values = value if isinstance(value, list) else [value]
            checked = [_check_type(f"{where}.{key}", v, CELL_KEYS[key][0]) for v in values]
            outside = [v for v in checked if v not in grid[key]]
            if not checked or outside:
                raise ConfigError(f"{where}.{key}: expected values of the grid's {key} "
                                  f"axis {grid[key]}, got {values}")
            out[name][key] = checked
    return out


def _check_own_data(grid: dict[str, list[Any]]) -> list[Any]:
    """``instance`` and ``data`` (your own problem and samples): both or neither, files
    that read, costs with one column per element, expected costs for ``oracle``, enough
    training samples. Returns the problems (empty for the built-in scenarios)."""
    from comparisons.learning.data import Dataset
    from comparisons.tooling.datafiles import read_data
    from comparisons.tooling.instances import load_instance

    pairs = [(i, d) for i in grid["instance"] for d in grid["data"]]
    if all(not i and not d for i, d in pairs):
        return []
    problems = []
    for instance, data in pairs:
        if not instance or not data:
            raise ConfigError("instance, data: give both (your own problem and its samples) "
                              "or neither (a built-in scenario)")
        try:
            problem, _ = load_instance(instance, costs=False)
            samples = read_data(data)
            for fractions in itertools.product(grid["val_fraction"], grid["test_fraction"]):
                Dataset.from_arrays(**samples, val_fraction=fractions[0],
                                    test_fraction=fractions[1], n_train=max(grid["n_train"]))
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None
        if samples["w"].shape[1] != problem.n:
            raise ConfigError(f"data: {data}'s w has {samples['w'].shape[1]} columns, "
                              f"{instance} has {problem.n} elements")
        if "oracle" in grid["solver"] and samples["w_mean"] is None:
            raise ConfigError(f"solver: 'oracle' needs expected costs, and {data} has no "
                              f"w_mean")
        problems.append(problem)
    return problems


def _check_values(grid: dict[str, list[Any]], own: list[Any] | None = None) -> None:
    differentiable = sorted(name for name in available() if get(name).differentiable)
    for s in grid["solver"]:
        if s != "mse" and s not in REFERENCES and s not in differentiable:
            raise ConfigError(f"solver: {s!r} is not 'mse', a reference or a differentiable "
                              f"solver; choose from mse, {', '.join(REFERENCES)}, "
                              f"{', '.join(differentiable)}")
    largest = max(p.n for p in own) if own else max(scenario_sizes(grid))
    for rule in grid["decide"]:
        try:
            check_decide(rule, largest)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    for m in grid["model"]:
        if ":" in m:
            try:
                model_factory(m)
            except ValueError as err:
                raise ConfigError(str(err)) from None
        elif m not in MODELS:
            raise ConfigError(f"model: expected one of {', '.join(MODELS)} or "
                              f"'package.module:factory', got {m!r}")
    for kind in grid["kind"]:
        if kind not in KINDS:
            raise ConfigError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    for e in grid["experiment"]:
        if e != "E3":
            raise ConfigError(f"experiment: compare runs the E3 grid; got {e!r} "
                              "(use `diffsub experiment e1|e2`)")
    positive = ["n", "d", "degree", "n_train", "n_val", "n_test", "epochs", "batch_size",
                "threads"]
    for key in positive:
        for v in grid[key]:
            if v < 1:
                raise ConfigError(f"{key}: must be >= 1, got {v}")
    for key in ("k", "seed", "instance_seed", "lam", "mse_weight"):
        for v in grid[key]:
            if v < 0:
                raise ConfigError(f"{key}: must be >= 0, got {v}")
    for v in grid["lr"]:
        if v <= 0:
            raise ConfigError(f"lr: must be > 0, got {v}")
    for v in grid["noise"]:
        if not 0 <= v < 1:
            raise ConfigError(f"noise: must be in [0, 1), got {v}")

