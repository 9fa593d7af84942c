"""Config expansion, the results store and the sweep runner, in process."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import comparisons.learning.experiments as experiments
from comparisons.learning.training import TrainingDivergedError
from comparisons.tooling.config import ConfigError, load_config, preset_names
from comparisons.tooling.runner import run_cell, run_sweep
from comparisons.tooling.store import COLUMNS, ResultStore

TINY = {"n": 5, "k": 2, "d": 3, "n_train": 12, "n_val": 12, "n_test": 20, "epochs": 1}


def test_presets_load_and_quick_has_the_required_solvers() -> None:
    assert {"quick", "docs", "paper"} <= set(preset_names())
    quick = load_config("quick")
    assert {"mse", "dcsg", "lp", "perturbed"} <= set(quick.grid["solver"])
    paper = load_config("paper")
    assert set(paper.grid["model"]) == {"nn1", "nn2"} and len(paper.grid["seed"]) >= 5
    assert min(paper.grid["n_train"]) == 50 and max(paper.grid["n_train"]) >= 1000


def test_lists_expand_to_the_grid_with_stable_keys() -> None:
    cfg = load_config(None, {"solver": ["mse", "dcsg"], "seed": [0, 1, 2], "n_train": [10, 20],
                             "lam": [0.5, 1.0]})
    cells = cfg.cells()
    assert len(cells) == 2 * 3 * 2 * 2
    assert len({c.key for c in cells}) == len(cells)
    again = load_config(None, {"solver": ["mse", "dcsg"], "seed": [0, 1, 2],
                               "n_train": [10, 20], "lam": [0.5, 1.0]})
    assert [c.key for c in again.cells()] == [c.key for c in cells]
    # Run settings do not change what a cell is.
    other = load_config(None, {"solver": ["mse", "dcsg"], "seed": [0, 1, 2],
                               "n_train": [10, 20], "lam": [0.5, 1.0], "executor": "process"})
    assert [c.key for c in other.cells()] == [c.key for c in cells]


def test_int_given_for_float_is_accepted_and_bool_for_int_is_not() -> None:
    assert load_config(None, {"lam": 2}).grid["lam"] == [2.0]
    with pytest.raises(ConfigError, match="epochs"):
        load_config(None, {"epochs": True})
    with pytest.raises(ConfigError, match="executor"):
        load_config(None, {"executor": "slurm"})
    with pytest.raises(ConfigError, match="n_train"):
        load_config(None, {"n_train": []})


def test_solver_grid_narrows_one_solvers_cells() -> None:
    cfg = load_config(None, {"solver": ["mse", "lp"], "seed": [0, 1, 2], "n_train": [10, 20],
                             "solver_grid": {"lp": {"seed": [0, 1], "n_train": 10}}})
    lp = [c for c in cfg.cells() if c.params["solver"] == "lp"]
    mse = [c for c in cfg.cells() if c.params["solver"] == "mse"]
    assert len(mse) == 6 and len(lp) == 2
    assert {(c.params["seed"], c.params["n_train"]) for c in lp} == {(0, 10), (1, 10)}
    assert cfg.identity()["solver_grid"] == {"lp": {"seed": [0, 1], "n_train": [10]}}
    for bad, needle in (({"dcsg": {"seed": [0]}}, "solver_grid.dcsg"),
                        ({"lp": {"seed": [7]}}, "solver_grid.lp.seed"),
                        ({"lp": {"colour": [1]}}, "solver_grid.lp.colour"),
                        ({"lp": {"solver": ["mse"]}}, "solver_grid.lp.solver")):
        with pytest.raises(ConfigError, match=needle):
            load_config(None, {"solver": ["mse", "lp"], "seed": [0, 1], "solver_grid": bad})


def test_references_and_deciding_rules_are_validated() -> None:
    cfg = load_config(None, {"solver": ["mse", "oracle", "constant", "mse-scaled"],
                             "decide": ["csg", "greedy", "exact"]})
    assert len(cfg.cells()) == 12
    with pytest.raises(ConfigError, match="decide"):
        load_config(None, {"decide": "lp"})
    with pytest.raises(ConfigError, match=r"decide.*n <= 25"):
        load_config(None, {"decide": "exact", "n": 26})
    with pytest.raises(ConfigError, match="solver"):
        load_config(None, {"solver": "oracles"})


def test_saved_predictions_reproduce_the_stored_regret(tmp_path: Path) -> None:
    import numpy as np
    import torch

    from comparisons.learning.metrics import evaluate
    from comparisons.tooling.instances import load_instance

    cfg = load_config(None, {"solver": ["mse", "oracle", "constant", "dcsg"],
                             "save_predictions": True, **TINY})
    run_sweep(cfg, tmp_path)
    with ResultStore(tmp_path / "results.sqlite") as store:
        rows = store.rows()
    assert len(rows) == 4
    for row in rows:
        with np.load(tmp_path / "predictions" / f"{row['cell_key']}.npz",
                     allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        assert all(arrays[k].dtype == np.float64 and arrays[k].shape == (20, 5)
                   for k in ("w_hat", "w", "mu"))
        problem, _ = load_instance(tmp_path / "instances" / str(arrays["instance"]))
        again = evaluate(problem, *(torch.from_numpy(arrays[k]) for k in ("w_hat", "mu", "w")),
                         decide_rule=row["decide"])
        assert again.regret == pytest.approx(row["regret"], rel=1e-12, abs=1e-15)
        assert again.seed_regret == pytest.approx(row["seed_regret"], rel=1e-12, abs=1e-15)
    # The report recounts the decisions from the saved predictions.
    from comparisons.tooling.report import write_report

    write_report(tmp_path, tmp_path / "report")
    page = (tmp_path / "report" / "e3_regret.md").read_text()
    table = page.split("### One decision for every context")[1].split("\n\n")[1].splitlines()
    assert table[0] == "| n_train | mse | constant | dcsg |"
    assert table[2].split(" | ")[2] == "1/1"  # the constant reference: one fixed decision


def test_store_roundtrip_replace_and_csv(tmp_path: Path) -> None:
    with ResultStore(tmp_path / "r.sqlite") as store:
        store.write_cell({"cell_key": "a", "solver": "mse", "status": "failed",
                          "error": "boom", "params": {"x": 1}})
        store.write_cell({"cell_key": "a", "solver": "mse", "status": "ok", "regret": 0.1,
                          "params": {"x": 1}})
        store.write_cell({"cell_key": "b", "solver": "dcsg", "status": "ok",
                          "params": {"x": 2}})
        assert store.finished_keys() == {"a", "b"}
        rows = store.rows()
        assert len(rows) == 2 and rows[0]["params"] == {"x": 1}
        assert store.integrity() == "ok"
        path = store.export_csv(tmp_path / "r.csv")
        store.write_records("E1", [{"ratio": 1.0}])
        store.write_records("E1", [{"ratio": 0.5}, {"ratio": 0.7}])
        assert store.records("E1") == [{"ratio": 0.5}, {"ratio": 0.7}]
        with pytest.raises(ValueError, match="column"):
            store.write_cell({"cell_key": "c", "colour": "red"})
    with path.open() as fh:
        table = list(csv.DictReader(fh))
    assert [r["cell_key"] for r in table] == ["a", "b"] and list(table[0]) == list(COLUMNS)


def test_a_diverging_cell_is_recorded_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    def diverge(**kwargs: object) -> dict:
        raise TrainingDivergedError("training diverged: the training loss is NaN at epoch 1")

    monkeypatch.setattr(experiments, "e3_cell", diverge)
    cell = load_config(None, {"solver": "dcsg", **TINY}).cells()[0]
    row = run_cell({"key": cell.key, "params": cell.params,
                    "solver_options": cell.solver_options})
    assert row["status"] == "failed" and "TrainingDivergedError" in row["error"]
    assert row["finished_at"] and row["cell_key"] == cell.key


def test_run_sweep_resumes_and_refuses_another_config(tmp_path: Path) -> None:
    cfg = load_config(None, {"solver": ["mse", "dcsg"], **TINY})
    seen = []
    first = run_sweep(cfg, tmp_path, on_cell=lambda c, r: seen.append(r["status"]))
    assert first.ran == 2 and first.skipped == 0 and seen == ["ok", "ok"]
    second = run_sweep(cfg, tmp_path)
    assert second.ran == 0 and second.skipped == 2
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["config"] == json.loads(json.dumps(cfg.identity()))
    with pytest.raises(ConfigError, match="different config"):
        run_sweep(load_config(None, {"solver": "mse", **TINY}), tmp_path)


def test_a_run_over_noise_levels_gets_the_noise_page(tmp_path: Path) -> None:
    from comparisons.tooling.report import write_report

    cfg = load_config(None, {"solver": ["mse", "oracle"], "noise": [0.0, 0.5],
                             "description": "Two noise levels.", **TINY})
    run_sweep(cfg, tmp_path)
    pages = write_report(tmp_path, tmp_path / "report")
    assert [p.name for p in pages] == ["noise_study.md"]
    text = pages[0].read_text()
    assert "Two noise levels." in text and "| noise | mse | oracle |" in text
    assert "| 0 |" in text and "| 0.5 |" in text
    assert (tmp_path / "report" / "figures" / "noise_study.png").exists()
    assert (tmp_path / "report" / "noise_study.csv").exists()
    # A resume with another description refreshes the manifest's run settings.
    again = load_config(None, {"solver": ["mse", "oracle"], "noise": [0.0, 0.5],
                               "description": "Resumed.", **TINY})
    assert run_sweep(again, tmp_path).ran == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["run"]["description"] == "Resumed." and len(manifest["resumed"]) == 1
