"""The sweep runner: cells on an executor, each result stored the moment it ends.

``run_sweep(config, run_dir)`` writes ``manifest.json`` (config, versions, git commit,
machine), skips cells already stored as ``ok`` (resume), runs the rest on the chosen
executor and stores each row as it arrives. Executors:

* ``local``: one cell after another in this process;
* ``process``: a pool of worker processes on this machine (spawned, not forked, so
  torch's thread pools start clean);
* ``ray``: Ray tasks, on the cluster at ``ray_address`` or on a local Ray started with
  ``workers`` CPUs, dashboard off, bound to loopback.

Workers only compute; the driver alone writes the store. Each cell fixes torch's thread
count (``threads``) and every seed, so the same cell gives the same row on every
executor (timing columns aside).
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comparisons.tooling import provenance
from comparisons.tooling.config import Cell, ConfigError, SweepConfig
from comparisons.tooling.store import ResultStore

__all__ = ["SweepResult", "instance_file_name", "manifest", "run_cell", "run_sweep",
           "write_experiment_manifest"]


# The record fields a cell row keeps (beside its identity and status).
_RECORD_COLUMNS = ("instance_seed", "noise", "decide", "reference", "regret", "seed_regret",
                   "value", "reference_value", "abs_regret", "mse", "n_excluded", "n_samples",
                   "scale", "train_seconds", "forward_ms", "backward_ms", "best_epoch",
                   "best_val_value")


@functools.cache
def _warm_up_once() -> None:
    """Compile (or load) the numba kernels before this process times its first cell:
    otherwise that cell's first batch pays seconds of compilation in its per-batch times
    (:mod:`solvers.warmup`). Cached: once per process."""
    from solvers.warmup import warm_up

    warm_up()


def run_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """Run one E3 cell (``{"key", "params", "solver_options"}``) and return its store row.

    Never raises for a failing cell: the row carries ``status = "failed"`` and the error.
    With ``cell["save_predictions"]`` the row also carries ``predictions`` (the test
    split's arrays) and ``instance`` (the instance file's keys) for the driver to write.
    """
    import torch

    from comparisons.learning.experiments import e3_cell, loss_of, multi_robot_args, setting
    from comparisons.tooling.instances import instance_dict

    params = dict(cell["params"])
    torch.set_num_threads(int(params.pop("threads", 1)))
    _warm_up_once()
    for module in cell.get("imports", ()):  # your solvers and models, in this worker too
        importlib.import_module(module)
    params.pop("experiment", None)
    save = bool(cell.get("save_predictions", False))
    kind = "instance" if params.get("instance") else params["kind"]
    base = {"cell_key": cell["key"], "experiment": "E3", "kind": kind,
            "solver": params["solver"], "loss": loss_of(params["solver"]),
            "model": params["model"], "n_train": params["n_train"], "seed": params["seed"],
            "params": {"params": cell["params"], "solver_options": cell["solver_options"]},
            "started_at": provenance.now()}
    try:
        instance, data = params.pop("instance", ""), params.pop("data", "")
        if instance:  # your own problem and samples (config checked both are given)
            params["problem"], params["samples"] = _own_files(
                instance, data, _stamp(instance), _stamp(data))
        record = e3_cell(solver_options=cell["solver_options"], return_predictions=save,
                         **params)
        extra: dict[str, Any] = {}
        if save:
            if instance:  # your own: its costs are the training data's mean
                problem = params["problem"]
                w0 = np.asarray(params["samples"]["w"], dtype=np.float64).mean(0)
            else:
                problem, cost_map = setting(params["kind"], params["n"], params["k"],
                                            float(params["lam"]), params["d"],
                                            params["degree"], float(params["noise"]),
                                            params["instance_seed"],
                                            *multi_robot_args(params))
                # The instance's costs: the expected costs at the mean context z = 0.
                w0 = cost_map.mean(np.zeros((1, cost_map.d)))[0]
            extra = {"predictions": record["predictions"],
                     "instance": instance_dict(problem, w0)}
    except Exception as err:  # a failing cell is recorded; the sweep goes on
        tail = traceback.format_exc(limit=-3)
        return {**base, "status": "failed", "error": f"{type(err).__name__}: {err}\n{tail}",
                "finished_at": provenance.now()}
    keep = {k: record[k] for k in _RECORD_COLUMNS}
    return {**base, **keep, "status": "ok", "error": None, "finished_at": provenance.now(), **extra}


def _stamp(path: str) -> tuple[int, int]:
    info = os.stat(path)
    return info.st_mtime_ns, info.st_size


@functools.lru_cache(maxsize=4)
def _own_files(instance: str, data: str, *stamps: tuple[int, int]) -> tuple[Any, Any]:
    """Your problem and samples, read once per worker while the files are unchanged
    (``stamps``: their modification times and sizes, part of the cache key)."""
    from comparisons.tooling.datafiles import read_data
    from comparisons.tooling.instances import load_instance

    return load_instance(instance, costs=False)[0], read_data(data)


def instance_file_name(params: dict[str, Any]) -> str:
    """The file under ``RUN_DIR/instances/`` of a cell's instance (one per instance)."""
    if params.get("instance"):
        return Path(params["instance"]).stem + ".json"
    if params["kind"] == "multi-robot":  # robots x routes per robot, its task value
        return (f"multi-robot-{params['task_value']}-robots{params['robots']}"
                f"-routes{params['routes_per_robot']}-lam{params['lam']:g}-d{params['d']}"
                f"-degree{params['degree']}-noise{params['noise']:g}"
                f"-instance{params['instance_seed']}.json")
    return (f"{params['kind']}-n{params['n']}-k{params['k']}-lam{params['lam']:g}"
            f"-d{params['d']}-degree{params['degree']}-noise{params['noise']:g}"
            f"-instance{params['instance_seed']}.json")


def _write_predictions(run_dir: Path, row: dict[str, Any]) -> None:
    """``predictions/<cell_key>.npz`` and the instance file it names (atomically)."""
    preds, instance = row.pop("predictions", None), row.pop("instance", None)
    if preds is None or instance is None:
        return
    name = instance_file_name(row["params"]["params"])
    path = run_dir / "instances" / name
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_json_atomic(path, instance)
    folder = run_dir / "predictions"
    folder.mkdir(exist_ok=True)
    tmp = folder / f"{row['cell_key']}.tmp.npz"
    np.savez(tmp, w_hat=preds["w_hat"], w=preds["w"], mu=preds["mu"],
             instance=np.array(name))
    os.replace(tmp, folder / f"{row['cell_key']}.npz")


# ----------------------------------------------------------------- executors
def _local(fn: Callable[[Any], Any], items: list[Any], _config: SweepConfig) -> Iterator[Any]:
    for item in items:
        yield fn(item)


def _process(fn: Callable[[Any], Any], items: list[Any], config: SweepConfig
             ) -> Iterator[Any]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(max_workers=config.run["workers"],
                               mp_context=mp.get_context("spawn"))
    try:
        futures = [pool.submit(fn, item) for item in items]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _ray(fn: Callable[[Any], Any], items: list[Any], config: SweepConfig) -> Iterator[Any]:
    try:
        import ray
    except ImportError:
        raise ConfigError("executor: 'ray' needs Ray; install it with "
                          "pip install -e '.[ray]'") from None
    started = False
    if not ray.is_initialized():
        address = config.run["ray_address"] or None
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=config.run["workers"], include_dashboard=False,
                     _node_ip_address="127.0.0.1", log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(item) for item in items]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


EXECUTORS: dict[str, Callable[..., Iterator[Any]]] = {
    "local": _local, "process": _process, "ray": _ray}


# ------------------------------------------------------------------ manifest
_MANIFEST_PACKAGES = ("diffsub", "torch", "numpy", "scipy", "cvxpy", "cvxpylayers", "diffcp")


def manifest(config: SweepConfig) -> dict[str, Any]:
    """Config, package versions, git commit and machine of a run."""
    origin = provenance.collect(_MANIFEST_PACKAGES)
    return {
        "config": config.identity(), "run": config.run, "versions": origin.versions,
        "git_commit": origin.git_commit, "created_at": origin.created_at,
        "machine": origin.machine(),
    }


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write JSON through a temporary file and a rename: a kill never leaves half a file."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


def _check_manifest(run_dir: Path, config: SweepConfig) -> None:
    path = run_dir / "manifest.json"
    if path.exists():
        try:
            info = json.loads(path.read_text())
            stored = info["config"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ConfigError(f"run_dir: {path} is not a diffsub manifest; use a new "
                              "run directory") from None
        if stored != json.loads(json.dumps(config.identity())):
            raise ConfigError(f"run_dir: {run_dir} holds a run of a different config; "
                              "rerun with the same config to resume, or choose a new "
                              "--run-dir")
        # A resume may run with other settings (executor, workers, description) and other
        # code: the manifest keeps the latest settings and a log of every resume's commit.
        info["run"] = config.run
        info.setdefault("resumed", []).append({"git_commit": provenance.git_commit(),
                                               "at": provenance.now()})
        _write_json_atomic(path, info)
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_json_atomic(path, manifest(config))


def write_experiment_manifest(run_dir: str | Path, experiment: str,
                              params: dict[str, Any]) -> None:
    """Record an experiment's parameters (and versions, commit, machine) in the manifest."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "manifest.json"
    info = json.loads(path.read_text()) if path.exists() else None
    if not isinstance(info, dict):
        from comparisons.tooling.config import load_config

        info = manifest(load_config(None))
        info["config"] = None
    info.setdefault("experiments", {})[experiment] = params
    info["git_commit"] = provenance.git_commit()
    _write_json_atomic(path, info)


# --------------------------------------------------------------------- sweep
@dataclass
class SweepResult:
    """What a sweep did: cells run now, skipped (already stored), failed (their labels,
    and in ``reasons`` each one's exception as ``"Type: message"``, its first line)."""

    total: int
    skipped: int
    ran: int = 0
    failed: list[str] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)


def run_sweep(config: SweepConfig, run_dir: str | Path, *,
              on_cell: Callable[[Cell, dict[str, Any]], None] | None = None,
              progress: Callable[[Iterable[Any], list[Cell], bool], Iterable[Any]] | None = None
              ) -> SweepResult:
    """Run the missing cells of ``config`` into ``run_dir`` (see module docstring).

    Args:
        on_cell: called after each stored row (cell, row), e.g. to update a progress bar.
        progress: optional wrapper around the result stream (``tqdm``-like), called as
            ``progress(stream, cells_to_run, in_order)``; ``in_order`` is true when cells
            finish in the order given (the local executor), so the next one is running.
    """
    run_dir = Path(run_dir)
    _check_manifest(run_dir, config)
    cells = config.cells()
    with ResultStore(run_dir / "results.sqlite") as store:
        done = store.finished_keys()
        todo = [c for c in cells if c.key not in done]
        result = SweepResult(total=len(cells), skipped=len(cells) - len(todo))
        by_key = {c.key: c for c in todo}
        save = bool(config.run.get("save_predictions", False))
        imports = list(config.run.get("imports", []))
        items = [{"key": c.key, "params": c.params, "solver_options": c.solver_options,
                  "save_predictions": save, "imports": imports} for c in todo]
        stream = EXECUTORS[config.run["executor"]](run_cell, items, config)
        if progress is not None:
            stream = progress(stream, todo, config.run["executor"] == "local")
        for row in stream:
            _write_predictions(run_dir, row)  # before the row: a stored row has its file
            store.write_cell(row)
            result.ran += 1
            cell = by_key[row["cell_key"]]
            if row["status"] != "ok":
                result.failed.append(cell.label())
                result.reasons[cell.label()] = (row.get("error") or "").split("\n", 1)[0]
            if on_cell is not None:
                on_cell(cell, row)
    return result
