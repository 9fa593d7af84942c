"""The diffsub command line, end to end through subprocesses."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

TINY = ["--n", "6", "--k", "3", "--d", "3", "--n-val", "20", "--n-test", "50",
        "--epochs", "2", "--n-train", "20", "--quiet", "--no-report"]
ENV = {**os.environ, "PYTHONWARNINGS": "ignore"}


def diffsub(*args: str, cwd: Path | None = None, timeout: float = 300
            ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "comparisons.tooling.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=ENV,
                          check=False)


def rows(run_dir: Path) -> list[tuple]:
    with sqlite3.connect(run_dir / "results.sqlite") as conn:
        return conn.execute("SELECT cell_key, solver, seed, status, regret, mse "
                            "FROM cells ORDER BY cell_key").fetchall()


def test_help_and_solver_listing() -> None:
    out = diffsub("--help")
    assert out.returncode == 0
    for cmd in ("solvers", "compare", "experiment", "report", "bench", "solve"):
        assert cmd in out.stdout
    listing = diffsub("solvers")
    assert listing.returncode == 0
    for name in ("csg", "dcsg", "lp", "concave", "perturbed", "dbb", "smoothed-greedy"):
        assert name in listing.stdout
    assert "tau: float = 0.1" in listing.stdout


def test_tiny_grid_end_to_end_and_resume(tmp_path: Path) -> None:
    run = tmp_path / "run"
    out = diffsub("compare", "--solver", "mse,dcsg", "--seed", "0,1", "--run-dir", str(run),
                  *[a for a in TINY if a not in ("--quiet", "--no-report")])
    assert out.returncode == 0, out.stderr
    got = rows(run)
    assert len(got) == 4 and all(r[3] == "ok" for r in got)
    assert "| model | noise | n_train | mse | dcsg |" in out.stdout
    assert (run / "report" / "e3_regret.md").exists()
    assert (run / "report" / "figures" / "e3_regret.png").exists()
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["versions"]["torch"] and manifest["machine"]["cpus"]
    # Resume: the same command runs nothing new and leaves the rows untouched.
    again = diffsub("compare", "--solver", "mse,dcsg", "--seed", "0,1", "--run-dir", str(run),
                    *TINY[:-2])
    assert again.returncode == 0
    assert "0 cell(s) run, 4 already stored" in again.stdout
    assert rows(run) == got
    # A different config on the same run directory is refused as a usage error.
    other = diffsub("compare", "--solver", "mse", "--run-dir", str(run), *TINY)
    assert other.returncode == 2 and "different config" in other.stderr
    # report as its own command, and a CSV export
    rep = diffsub("report", str(run), "--out", str(tmp_path / "rep"))
    assert rep.returncode == 0 and (tmp_path / "rep" / "results.csv").exists()


@pytest.mark.parametrize("toml,needle", [
    ("solver = 'mse'\nbogus = 1\n", "bogus"),
    ("solver = 'mse'\nepochs = 'many'\n", "epochs"),
    ("solver = ['mse', 'nope']\n", "nope"),
    ("solver = 'csg'\n", "differentiable"),
    ("model = 'rnn'\n", "model"),
    ("solver = 'dcsg'\n[solver_options.dcsg]\ntau = -1.0\n", "tau"),
    ("solver = 'dcsg'\n[solver_options.dcsg]\ntemperature = 1.0\n", "temperature"),
    ("solver = [\n", "TOML"),
    ("decide = 'lp'\n", "decide"),
    ("decide = 'exact'\nn = 30\n", "decide"),
])
def test_config_errors_are_usage_errors(tmp_path: Path, toml: str, needle: str) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = diffsub("compare", str(cfg), "--run-dir", str(tmp_path / "r"), "--quiet")
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr
    assert not (tmp_path / "r" / "results.sqlite").exists()


def test_flag_errors_are_usage_errors(tmp_path: Path) -> None:
    out = diffsub("compare", "--n-train", "ten", "--run-dir", str(tmp_path / "r"))
    assert out.returncode == 2 and "--n-train" in out.stderr
    out = diffsub("compare", "missing-preset-or-file", "--run-dir", str(tmp_path / "r"))
    assert out.returncode == 2 and "preset" in out.stderr


def test_failing_cell_is_recorded_and_the_rest_go_on(tmp_path: Path) -> None:
    cfg = tmp_path / "fail.toml"
    cfg.write_text("solver = ['mse', 'lp']\n[solver_options.lp]\nmax_iters = 1\n")
    run = tmp_path / "run"
    out = diffsub("compare", str(cfg), "--run-dir", str(run), *TINY)
    assert out.returncode == 1
    assert "failed cells" in out.stderr and "lp" in out.stderr
    with sqlite3.connect(run / "results.sqlite") as conn:
        got = dict(conn.execute("SELECT solver, status FROM cells").fetchall())
        error = conn.execute("SELECT error FROM cells WHERE solver = 'lp'").fetchone()[0]
    assert got == {"mse": "ok", "lp": "failed"}
    assert "SolverError" in error and "MaxIterations" in error
    # The end of the run names each failed cell with its reason, the error's first line.
    reason = next(line for line in out.stderr.splitlines() if "/lp/" in line)
    assert reason.strip().endswith(error.split("\n", 1)[0]) and "SolverError" in reason


MULTI_ROBOT = ["--kind", "multi-robot", "--robots", "3", "--routes-per-robot", "2",
               "--d", "3", "--n-val", "20", "--n-test", "40", "--epochs", "2",
               "--n-train", "20"]


def _needs_groups(*names: str) -> None:
    from solvers import get

    missing = [name for name in names if not get(name).supports_groups]
    if missing:
        pytest.skip(f"{', '.join(missing)} does not support the partition matroid yet "
                    "(issue 18: their commits land on main)")


def test_multi_robot_end_to_end_decisions_are_feasible(tmp_path: Path) -> None:
    _needs_groups("csg", "exact", "dcsg")
    import torch

    from comparisons.learning.metrics import decide
    from comparisons.tooling.instances import load_instance

    run = tmp_path / "robots"
    out = diffsub("compare", "--solver", "mse,dcsg", "--seed", "0,1", "--run-dir", str(run),
                  "--save-predictions", *MULTI_ROBOT)
    assert out.returncode == 0, out.stderr
    got = rows(run)
    assert len(got) == 4 and all(r[3] == "ok" for r in got)
    with sqlite3.connect(run / "results.sqlite") as conn:
        stored = conn.execute("SELECT kind, reference, params FROM cells").fetchall()
    for kind, reference, params in stored:
        cell = json.loads(params)["params"]
        assert kind == "multi-robot" and reference == "exact"
        assert (cell["n"], cell["k"], cell["robots"], cell["routes_per_robot"]) == (6, 3, 3, 2)
    (instance,) = (run / "instances").iterdir()
    problem, _ = load_instance(instance)
    assert problem.has_groups and problem.groups.tolist() == [0, 0, 1, 1, 2, 2]
    for path in (run / "predictions").iterdir():
        with np.load(path) as npz:
            w_hat = torch.from_numpy(npz["w_hat"])
        masks = decide(problem, w_hat)
        assert bool(problem.is_feasible(masks).all()), path.name
        assert problem.group_sums(masks.double()).max() <= 1
    assert (run / "report" / "e3_multirobot.md").exists()
    # the same command again: reproducible seeds, nothing new to run
    again = diffsub("compare", "--solver", "mse,dcsg", "--seed", "0,1", "--run-dir", str(run),
                    "--save-predictions", *MULTI_ROBOT)
    assert again.returncode == 0 and "0 cell(s) run, 4 already stored" in again.stdout
    clean = tmp_path / "clean"
    subprocess.run([sys.executable, "-m", "comparisons.tooling.cli", "compare", "--solver",
                    "mse,dcsg", "--seed", "0,1", "--run-dir", str(clean), "--quiet",
                    "--no-report", *MULTI_ROBOT], check=True, env=ENV, timeout=300,
                   capture_output=True)
    assert rows(clean) == got  # the same seeds, the same numbers


def test_multi_robot_usage_errors_name_the_solver_or_key(tmp_path: Path) -> None:
    _needs_groups("csg", "exact")
    run = tmp_path / "r"
    out = diffsub("compare", "--solver", "mse,concave", "--run-dir", str(run), "--quiet",
                  *MULTI_ROBOT)
    assert out.returncode == 2 and "'concave' cannot run on kind 'multi-robot'" in out.stderr
    out = diffsub("compare", "--solver", "mse", "--n", "10", "--run-dir", str(run),
                  "--quiet", *MULTI_ROBOT)
    assert out.returncode == 2 and "n: does not apply to kind 'multi-robot'" in out.stderr
    out = diffsub("compare", "--solver", "mse", "--robots", "3", "--run-dir", str(run),
                  "--quiet")
    assert out.returncode == 2 and "robots: applies to kind 'multi-robot' only" in out.stderr
    assert not (run / "results.sqlite").exists()


def _count(run: Path) -> int:
    try:
        with sqlite3.connect(f"file:{run / 'results.sqlite'}?mode=ro", uri=True) as conn:
            return conn.execute("SELECT COUNT(*) FROM cells").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_sigkill_at_random_moments_then_resume(tmp_path: Path) -> None:
    """Five SIGKILLs mid-sweep, each followed by a resume: one row per cell, file sound."""
    run = tmp_path / "run"
    slow = [a if a != "2" else "6" for a in TINY]  # 6 epochs per cell
    args = [sys.executable, "-m", "comparisons.tooling.cli", "compare", "--solver", "mse,dcsg",
            "--seed", "0,1,2,3,4", "--run-dir", str(run), *slow]
    rng = random.Random(1234)
    counts = []
    for _ in range(5):
        before = _count(run)
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=ENV)
        # Kill at a random moment after this run has stored a random number of new rows.
        wanted = before + rng.randint(0, 1)
        deadline = time.monotonic() + 120
        while _count(run) < wanted and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.4))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        counts.append(_count(run))
    assert any(0 < c < 10 for c in counts), counts  # the kills landed mid-sweep
    final = subprocess.run(args, capture_output=True, text=True, env=ENV, timeout=300,
                           check=False)
    assert final.returncode == 0, final.stderr
    got = rows(run)
    keys = [r[0] for r in got]
    assert len(got) == 10 and len(set(keys)) == 10
    assert all(r[3] == "ok" for r in got)
    with sqlite3.connect(run / "results.sqlite") as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    # Killed and resumed, the numbers equal an uninterrupted run's.
    clean = tmp_path / "clean"
    subprocess.run([a if a != str(run) else str(clean) for a in args], check=True, env=ENV,
                   timeout=300, capture_output=True)
    assert rows(clean) == got


def test_executors_give_the_same_rows(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    common = ["compare", "--solver", "mse,dcsg", "--seed", "0,1", *TINY]
    results = {}
    for executor in ("local", "process", "ray"):
        run = tmp_path / executor
        out = diffsub(*common, "--executor", executor, "--workers", "2", "--run-dir", str(run))
        assert out.returncode == 0, out.stderr
        results[executor] = rows(run)
    assert results["local"] == results["process"] == results["ray"]
    assert len(results["local"]) == 4


def _instance() -> dict:
    return {"function": "coverage", "incidence_format": "lists",
            "incidence": [[0, 1], [1, 2], [2, 3], [0, 3]],
            "weights": [1.0, 2.0, 1.0, 1.0], "k": 2, "lam": 0.5,
            "w": [[0.2, 0.9, 0.3, 0.4], [5.0, 5.0, 5.0, 5.0]]}


def test_solve_json_and_npz(tmp_path: Path) -> None:
    inst = tmp_path / "inst.json"
    inst.write_text(json.dumps(_instance()))
    out = diffsub("solve", str(inst), "--solver", "csg")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    # Row 0, scaled gains f(e) - 2 * 0.5 * w_e: element 0 (3 - 0.2 = 2.8) first, then
    # element 2 (covers targets 2 and 3: 2 - 0.3 = 1.7); row 1: costs too high, nothing.
    assert res["selected"] == [[0, 2], []]
    assert res["value"][0] == pytest.approx(5.0 - 0.5 * 0.5)
    dcsg = json.loads(diffsub("solve", str(inst), "--solver", "dcsg",
                              "--option", "tau=0.01").stdout)
    assert dcsg["selected"] == [[0, 2], []]
    npz = tmp_path / "inst.npz"
    A = np.zeros((4, 4))
    for i, t in enumerate(_instance()["incidence"]):
        A[i, t] = 1
    np.savez(npz, function=np.array("coverage"), incidence=A, weights=np.ones(4),
             k=np.array(2), lam=np.array(0.5), w=np.array([0.2, 0.9, 0.3, 0.4]))
    res = json.loads(diffsub("solve", str(npz)).stdout)
    assert len(res["selected"]) == 2  # costs (n,): one list of indices


def test_solve_refuses_pickles_and_malformed_files(tmp_path: Path) -> None:
    pickled = tmp_path / "evil.npz"
    np.savez(pickled, function=np.array("coverage"), incidence=np.array([{"a": 1}],
                                                                         dtype=object))
    out = diffsub("solve", str(pickled))
    assert out.returncode == 2 and "pickle" in out.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    out = diffsub("solve", str(bad))
    assert out.returncode == 2 and "JSON" in out.stderr
    inst = _instance()
    inst["k"] = -1
    bad.write_text(json.dumps(inst))
    out = diffsub("solve", str(bad))
    assert out.returncode == 2 and "k" in out.stderr
    inst = _instance()
    del inst["w"]
    bad.write_text(json.dumps(inst))
    assert "w" in diffsub("solve", str(bad)).stderr
    out = diffsub("solve", str(tmp_path / "inst.json"), "--solver", "nope")
    assert out.returncode == 2


def test_experiments_e1_e2_and_their_report(tmp_path: Path) -> None:
    run = tmp_path / "exp"
    e1 = diffsub("experiment", "e1", "--instances", "3", "--sweep-instances", "2",
                 "--run-dir", str(run))
    assert e1.returncode == 0, e1.stderr
    e2 = diffsub("experiment", "e2", "--n-train", "40", "--epochs", "3", "--seeds", "2",
                 "--run-dir", str(run))
    assert e2.returncode == 0, e2.stderr
    assert "boundary exact rule" in e2.stdout and "seed 1  dol" in e2.stdout
    for page in ("e1_algorithms.md", "e2_qualitative.md"):
        text = (run / "report" / page).read_text()
        assert "| " in text and "git commit" in text
    assert (run / "report" / "figures" / "e2_boundaries.png").exists()
    assert (run / "report" / "figures" / "e1_ratios.png").exists()
    e1_page = (run / "report" / "e1_algorithms.md").read_text()
    assert "Cost sweep" in e1_page and "/ OPT" in e1_page
    assert (run / "report" / "figures" / "e1_cost_sweep.png").exists()
    e2_page = (run / "report" / "e2_qualitative.md").read_text()
    assert "## Across 2 seeds" in e2_page and "Seed 0:" in e2_page
    manifest = json.loads((run / "report" / "manifests" / "e2.json").read_text())
    assert manifest["experiments"]["E2"]["seeds"] == 2
