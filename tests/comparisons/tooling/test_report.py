"""comparisons/tooling/report.py: the pages of a run with the oracle losses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from comparisons.tooling.config import load_config
from comparisons.tooling.report import write_report
from comparisons.tooling.runner import run_sweep
from comparisons.tooling.store import ResultStore

TINY = {"n_train": 30, "n_val": 40, "n_test": 60, "epochs": 1, "seed": 0}


@pytest.fixture(scope="module")
def losses_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("losses")
    config = load_config(None, {**TINY, "solver": ["mse", "dcsg"],
                                "loss": ["auto", "spo+", "nce"]})
    result = run_sweep(config, run_dir)
    assert result.failed == [] and result.ran == 4
    return run_dir


def test_a_losses_run_gets_its_own_pages_with_the_losses_as_rows(losses_run: Path,
                                                                   tmp_path: Path) -> None:
    pages = write_report(losses_run, tmp_path)
    assert [p.name for p in pages] == ["e3_losses.md", "runtime_losses.md"]
    assert not (tmp_path / "e3_regret.md").exists() and (tmp_path / "losses.csv").exists()
    e3 = pages[0].read_text()
    assert e3.startswith("# E3 with the decision losses")
    assert "| n_train | mse | dcsg | spo+ | nce |" in e3
    assert "](figures/e3_losses.png)" in e3 and (tmp_path / "figures/e3_losses.png").exists()


def test_the_runtime_table_gives_each_row_its_ratio_to_dcsg(losses_run: Path,
                                                            tmp_path: Path) -> None:
    write_report(losses_run, tmp_path)
    lines = (tmp_path / "runtime_losses.md").read_text().splitlines()
    assert "| solver | train s (mean) | forward ms/batch | backward ms/batch | " \
           "(fwd + bwd) / dcsg | cells |" in lines
    table = {line.split(" | ")[0].strip("| "): line.strip("|").split(" | ")
             for line in lines if line.startswith("| ") and "---" not in line}
    with ResultStore(losses_run / "results.sqlite") as store:
        rows = {r["solver"]: r for r in store.rows("ok")}
    base = rows["dcsg"]["forward_ms"] + rows["dcsg"]["backward_ms"]
    for solver in ("mse", "spo+", "nce"):
        want = (rows[solver]["forward_ms"] + rows[solver]["backward_ms"]) / base
        assert float(table[solver][4]) == pytest.approx(want, abs=0.006), solver
    assert float(table["dcsg"][4]) == 1.0
    assert np.isfinite(float(table["spo+"][2])) and float(table["spo+"][2]) > 0


def test_a_multi_robot_run_gets_its_own_pages(tmp_path_factory: pytest.TempPathFactory,
                                              tmp_path: Path) -> None:
    from solvers import get

    missing = [s for s in ("csg", "exact", "dcsg") if not get(s).supports_groups]
    if missing:
        pytest.skip(f"{', '.join(missing)} does not support the partition matroid yet")
    run_dir = tmp_path_factory.mktemp("robots")
    config = load_config(None, {**TINY, "kind": "multi-robot", "robots": 2,
                                "routes_per_robot": 3, "d": 3,
                                "task_value": ["coverage", "probabilistic"],
                                "solver": ["mse", "oracle", "dcsg"], "seed": [0, 1]})
    assert run_sweep(config, run_dir).failed == []
    pages = write_report(run_dir, tmp_path)
    assert [p.name for p in pages] == ["e3_multirobot.md", "runtime_multirobot.md"]
    assert not (tmp_path / "e3_regret.md").exists()
    assert (tmp_path / "multirobot.csv").read_text().count("multi-robot") >= 12
    assert (tmp_path / "figures" / "e3_multirobot.png").stat().st_size > 1000
    assert (tmp_path / "manifests" / f"e3_{run_dir.name}.json").exists()
    text = pages[0].read_text()
    assert text.startswith("# E3 under a partition matroid: multi-robot regret")
    assert "2 robots x 3 routes (n = 6, 16 feasible sets), one route per robot" in text
    assert "reference decision `S*`: exact on `mu`" in text
    for value in ("coverage", "probabilistic"):  # one section per task value and model
        assert f"## Task value {value}, nn1" in text
    assert text.count("| n_train | mse | oracle | dcsg |") == 4  # regret and seed's metric
    assert text.count("### Paired difference to two-stage MSE") == 2
    assert text.count("| n_train | oracle | dcsg |") == 2
    from comparisons.tooling.report_e3 import summary_table

    with ResultStore(run_dir / "results.sqlite") as store:
        summary = summary_table(store.rows())
    assert "| scenario | model | noise | n_train | mse | oracle | dcsg |" in summary
    assert "| multi-robot (probabilistic) | nn1 |" in summary
