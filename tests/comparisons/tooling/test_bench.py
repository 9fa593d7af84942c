"""The benchmark suite at tiny sizes, end to end: through the function and the CLI."""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from comparisons.tooling import bench
from comparisons.tooling.bench import b3 as scale
from comparisons.tooling.bench import definition, harness, passes, sparse

ROOT = Path(__file__).resolve().parents[3]
ENV = {**os.environ, "PYTHONWARNINGS": "ignore"}
ROW_KEYS = {
    "B1": {"case", "seconds", "ratio_to_csg"},
    "B2": {"function", "solver", "rows_timed", "setup_seconds", "forward_ms_per_instance",
           "backward_ms_per_instance", "total_ms_per_instance", "forward_ratio_to_dcsg",
           "backward_ratio_to_dcsg", "total_ratio_to_dcsg"},
    "B3": {"n", "m", "nnz", "case", "seconds", "forward_seconds", "backward_seconds",
           "ratio_to_csg", "ratio_to_full_csg", "peak_rss_mib", "extra_rss_mib"},
    "B4": {"n", "m", "nnz", "k", "build_seconds", "greedy_seconds", "apricot_naive_seconds",
           "apricot_lazy_seconds", "speedup_vs_fastest_apricot", "speedup_including_build",
           "identical_naive", "identical_lazy", "coverage", "apricot_naive_seconds_as_published",
           "apricot_lazy_seconds_as_published", "apricot_naive_compile_seconds",
           "apricot_lazy_compile_seconds", "speedup_vs_fastest_apricot_as_published"},
    "B5": {"cutoff", "field", "n", "nnz", "rows", "planned", "other_over_planned"},
    "B6": {"solver", "timed", "rows_timed", "n", "robots", "routes_per_robot",
           "unconstrained_ms_per_instance", "constrained_ms_per_instance",
           "constrained_over_unconstrained", "supports_groups"},
    "B7": {"n", "nnz", "rows", "entries", "planned threads idle", "planned threads busy",
           "planned_busy_over_idle", "fastest_over_planned_idle",
           "fastest_over_planned_busy", "fastest_over_planned_idle_next_call",
           "fastest_over_planned_busy_next_call"},
}
ALL = ["B1", "B2", "B3", "B4", "B5", "B6", "B7"]


def check_report(report: dict, names: list[str]) -> None:
    meta = report["meta"]
    for key in ("command", "tiny", "date", "platform", "cpu_count", "torch_threads", "python",
                "packages", "git_commit", "dtype", "load_start", "load_end", "heap"):
        assert key in meta, key
    assert meta["tiny"] is True and meta["dtype"] == "float32"
    assert list(report["benchmarks"]) == names
    for name, result in report["benchmarks"].items():
        assert result["title"].startswith(name + ": ")
        if "skipped" in result:
            expected = {"B4": "apricot", "B7": "POSIX"}  # the peer, or signals and cores
            assert expected.get(name, "not skippable") in result["skipped"], name
            continue
        assert result["rows"], name
        for row in result["rows"]:
            assert ROW_KEYS[name] <= set(row), (name, ROW_KEYS[name] - set(row))
        for target in result["targets"]:
            assert set(target) == {"target", "value", "met"}
            assert isinstance(target["met"], bool)
        assert result["wall_seconds"] > 0
    if "B1" in names:
        cases = [r["case"] for r in report["benchmarks"]["B1"]["rows"]]
        assert cases == ["csg", "dcsg forward", "dcsg forward + backward"]
        assert all(r["seconds"] > 0 for r in report["benchmarks"]["B1"]["rows"])
    if "B2" in names:
        rows = report["benchmarks"]["B2"]["rows"]
        solvers = {(r["function"], r["solver"]) for r in rows}
        assert ("probabilistic", "concave") in solvers and ("coverage", "lp") in solvers
        assert ("coverage", "concave") not in solvers  # weighted coverage has no conic form
        for r in rows:
            assert (r["backward_ms_per_instance"] is None) == (r["solver"] == "csg")
            if r["solver"] == "dcsg":
                assert r["total_ratio_to_dcsg"] == pytest.approx(1.0)
    if "B3" in names:
        b3 = report["benchmarks"]["B3"]
        assert {r["case"] for r in b3["rows"]} == set(scale.B3_CASES)
        measured = [r for r in b3["rows"] if r["peak_rss_mib"] is not None]
        assert measured, "no case had its peak memory measured"
        assert all(r["peak_rss_mib"] > 0 and r["extra_rss_mib"] >= 0 for r in measured)
        assert set(b3["scaling_exponent"]) == set(scale.B3_CASES)
        for size in b3["sizes"]:
            changes = size["dcsg_step_changes"]
            assert changes["steps"] == b3["settings"]["k"]
            assert 0 < changes["coordinates_changed_mean"] <= changes["coordinates_changed_max"]
            assert changes["coordinates_changed_max"] <= size["n"]
            # every coordinate that moves had a non-zero probability
            assert changes["coordinates_changed_mean"] <= changes["softmax_support_mean"]
            assert 0 < changes["targets_changed_mean_fraction"] <= 1
            assert (changes["targets_changed_mean_fraction"]
                    <= changes["targets_in_support_mean_fraction"] <= 1)
            assert changes["restricted_gains_update_seconds"] > 0
            assert changes["full_gains_product_seconds"] > 0
        profile = b3["dcsg_profile"]
        assert profile["n"] == b3["sizes"][-1]["n"] and profile["top_ops"]
        shares = [op["share"] for op in profile["top_ops"]]
        assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1 + 1e-9
        assert any(op["op"] == "aten::addmv" for op in profile["top_ops"])
        prob = b3["probabilistic_rows"]
        assert [(r["n"], r["case"]) for r in prob] == [
            (n, case) for n, _, _ in b3["settings"]["sizes"]
            for case in scale.B3_PROBABILISTIC_CASES]
        for r in prob:
            assert r["seconds"] > 0 and r["ratio_to_csg"] > 0
            assert (r["backward_seconds"] is None) == (r["case"] == "csg")
            if r["case"] == "csg":
                assert r["ratio_to_csg"] == pytest.approx(1.0)
        check_b3_spmv(b3)
    if "B6" in names:
        check_b6(report["benchmarks"]["B6"])
    if "B7" in names and "skipped" not in report["benchmarks"]["B7"]:
        check_b7(report["benchmarks"]["B7"])
    if "B4" in names and "skipped" not in report["benchmarks"]["B4"]:
        for r in report["benchmarks"]["B4"]["rows"]:
            assert r["identical_naive"], "greedy and apricot's naive greedy differ"
            for optimizer in ("naive", "lazy"):  # net = as published - compile cost per fit
                published = r[f"apricot_{optimizer}_seconds_as_published"]
                compiled = r[f"apricot_{optimizer}_compile_seconds"]
                assert published > 0 and compiled > 0
                assert r[f"apricot_{optimizer}_seconds"] == pytest.approx(published - compiled)
            fastest = min(r["apricot_naive_seconds_as_published"],
                          r["apricot_lazy_seconds_as_published"])
            assert r["speedup_vs_fastest_apricot_as_published"] == pytest.approx(
                fastest / r["greedy_seconds"])
        check_b4_submodlib(report["benchmarks"]["B4"])


def check_b3_spmv(b3: dict) -> None:
    """Every B3 figure also in SpMV units, the unit its own instance's; the flat-gain
    cases on both cost ranges; issue 21's SpMV targets stated."""
    for r in b3["rows"] + b3["probabilistic_rows"] + b3["flat_gain_rows"]:
        assert r["spmv_seconds"] > 0
        assert r["spmv_units"] == pytest.approx(r["seconds"] / r["spmv_seconds"])
        if r["backward_seconds"] is not None:
            assert r["backward_spmv_units"] == pytest.approx(
                r["backward_seconds"] / r["spmv_seconds"])
    for size in b3["sizes"]:
        assert {r["spmv_seconds"] for r in b3["rows"] if r["n"] == size["n"]} == {
            size["spmv_seconds"]}
    n, m, per_element = harness.TINY.weighted_sizes[-1]
    flat = b3["flat_gain_rows"]
    assert [(r["costs"], r["case"]) for r in flat] == [
        (costs, case) for costs in ("U(0, 20)", "U(0, 0.5)") for case in scale.FLAT_CASES]
    assert all((r["n"], r["m"], r["nnz"]) == (n, m, n * per_element) for r in flat)
    texts = [t["target"] for t in b3["targets"]]
    for mode in ("eval", "train"):  # issue 21 asks for both modes
        assert sum(f"({mode}) <= 100 SpMV on the flat-gain instance" in t for t in texts) == 2
        assert sum(f"({mode}) <= 20 SpMV on B3's instance" in t for t in texts) == 1
    assert scale.TRAIN in {r["case"] for r in b3["rows"]}
    floors = b3["dcsg_floor_rows"]
    assert [r["instance"] for r in floors] == (
        ["B3"] * len(b3["sizes"]) + [f"flat gain, costs {c}" for c in ("U(0, 20)", "U(0, 0.5)")])
    for r in floors:
        assert 0 < r["forward_passes"] < r["backward_passes"]
        assert r["passes"] == pytest.approx(r["forward_passes"] + r["backward_passes"])
        assert r["spmv_per_pass"] == pytest.approx(r["spmv_units"] / r["passes"])
        # one pass's cost, timed beside the unit (no order asserted between timings)
        assert r["index_stream_spmv"] > 0 and r["gain_pass_spmv"] > 0
        assert r["floor_at_gain_pass_spmv"] == pytest.approx(r["passes"] * r["gain_pass_spmv"])
        assert r["scatter_pass_spmv"] > 0
        assert r["read_passes"] + r["add_passes"] + r["store_passes"] == pytest.approx(
            r["passes"])
        cheaper = min(r["gain_pass_spmv"], r["scatter_pass_spmv"])
        assert r["floor_at_pass_costs_spmv"] == pytest.approx(
            r["read_passes"] * r["gain_pass_spmv"] + r["add_passes"] * r["scatter_pass_spmv"]
            + r["store_passes"] * cheaper)


def check_b4_submodlib(b4: dict) -> None:
    """The submodlib part: skipped with its reason, or one row per single size and one
    for the batch, identical selections, SpMV units and speedups from the same medians."""
    if "submodlib_skipped" in b4:
        assert "submodlib" in b4["submodlib_skipped"] and not b4["submodlib_rows"]
        assert not any("submodlib" in t["target"] for t in b4["targets"])
        return
    sizes = harness.TINY
    rows = b4["submodlib_rows"]
    assert [(r["n"], r["batch"]) for r in rows] == [
        *[(n, 1) for n, _, _ in sizes.weighted_sizes],
        (sizes.weighted_sizes[0][0], sizes.b4_submodlib_batch)]
    for r in rows:
        assert r["identical_greedy"] and r["identical_csg"], "ours and submodlib differ"
        assert r["k"] == sizes.b4_submodlib_k and r["nnz"] == r["n"] * r["targets_per_element"]
        assert 0 <= r["closest_tie"] <= 1 and r["coverage_submodlib"] > 0
        for name in ("greedy", "csg", "submodlib"):
            per = r[f"{name}_seconds_per_instance"]
            assert per > 0
            assert r[f"{name}_spmv_units"] == pytest.approx(per / r["spmv_seconds"])
        assert r["speedup_greedy_vs_submodlib"] == pytest.approx(
            r["submodlib_seconds_per_instance"] / r["greedy_seconds_per_instance"])
    texts = [t["target"] for t in b4["targets"]]
    assert sum("issue 21" in t for t in texts) == 4
    assert any("identical selections to submodlib" in t for t in texts)


def check_b7(b7: dict) -> None:
    """Each point: six cases, the planned counts within the cores, the ratios theirs."""
    for r in b7["rows"]:
        assert r["entries"] == r["rows"] * (r["n"] + r["nnz"])
        for d in ("idle", "busy"):
            assert 1 <= r[f"planned threads {d}"] <= os.cpu_count()
        times = {(c, d): r[f"{c} {d} (s)"] for c in ("1 thread", "all threads", "planned")
                 for d in ("idle", "busy")}
        assert all(t > 0 for t in times.values())
        assert r["planned_busy_over_idle"] == pytest.approx(
            times[("planned", "busy")] / times[("planned", "idle")])
        for d in ("idle", "busy"):
            fastest = min(times[(c, d)] for c in ("1 thread", "all threads"))
            assert times[(r[f"fastest_fixed_{d}"], d)] == fastest
            assert r[f"fastest_over_planned_{d}"] == pytest.approx(
                fastest / times[("planned", d)])
        # the call after each timed one, in the same state: its own medians and ratios
        nexts = {(c, d): r[f"{c} {d} next call (s)"] for c, d in times}
        assert all(t > 0 for t in nexts.values())
        for d in ("idle", "busy"):
            fastest = min(nexts[(c, d)] for c in ("1 thread", "all threads"))
            assert r[f"fastest_over_planned_{d}_next_call"] == pytest.approx(
                fastest / nexts[("planned", d)])
    assert b7["settings"]["all threads"] == os.cpu_count()
    assert len(b7["targets"]) == 3


def check_b6(b6: dict) -> None:
    """One row per solver, timed with and without groups; the ratio is theirs."""
    from comparisons.tooling.bench import b6 as constraint
    from solvers import get

    rows = {r["solver"]: r for r in b6["rows"]}
    assert list(rows) == list(constraint.B6_SOLVERS)
    assert "groups=3" in b6["settings"]["constrained"]
    assert "groups" not in b6["settings"]["unconstrained"]
    for name, r in rows.items():
        assert (r["n"], r["robots"], r["routes_per_robot"]) == (12, 3, 4)
        assert r["supports_groups"] == get(name).supports_groups, name
        assert r["unconstrained_ms_per_instance"] > 0
        assert r["timed"] == ("forward" if name in ("csg", "greedy") else "forward + backward")
        if r["supports_groups"]:
            assert r["constrained_ms_per_instance"] > 0
            assert r["constrained_over_unconstrained"] == pytest.approx(
                r["constrained_ms_per_instance"] / r["unconstrained_ms_per_instance"])
        else:
            assert r["constrained_ms_per_instance"] is None
            assert r["constrained_over_unconstrained"] is None
    assert rows["lp"]["rows_timed"] == 2 and rows["csg"]["rows_timed"] == 4


def check_files(out: Path, names: list[str]) -> dict:
    data = json.loads((out / "bench.json").read_text())
    check_report(data, names)
    text = (out / "bench.md").read_text()
    assert text.startswith("# Performance\n")
    for name in names:
        assert f"## {name}: " in text
    if "B3" in names:
        assert "case (probabilistic coverage)" in text
        assert "| costs (flat gain) |" in text and "| time (SpMV) |" in text
    if "B4" in names and data["benchmarks"]["B4"].get("submodlib_rows"):
        assert "| submodlib LazyGreedy (ms/inst.) |" in text
    if "B7" in names and "skipped" not in data["benchmarks"]["B7"]:
        assert "| fastest / planned, busy, next call |" in text
    assert "## Provenance" in text and "Git commit" in text
    assert "| --- |" in text
    return data


def _apricot_kernels() -> dict[str, object]:
    try:
        import importlib

        module = importlib.import_module("apricot.functions.maxCoverage")
    except Exception:  # apricot absent or broken: B4 is skipped
        return {}
    return {name: getattr(module, name) for name in dir(module) if name.startswith("calc")}


def _submodlib_objects() -> dict[str, object]:
    """Every public name of submodlib's set-cover modules and its C++ extension, and the
    attributes of the classes B4 calls: what patching would have to replace."""
    try:
        import importlib

        modules = [importlib.import_module(name) for name in (
            "submodlib", "submodlib.functions.setCover", "submodlib.functions.setFunction",
            "submodlib_cpp")]
    except Exception:  # submodlib absent or broken: its part is skipped
        return {}
    found: dict[str, object] = {}
    for module in modules:
        found.update({f"{module.__name__}.{name}": getattr(module, name)
                      for name in dir(module) if not name.startswith("__")})
    for cls in (modules[1].SetCoverFunction, modules[2].SetFunction, modules[3].SetCover):
        found.update({f"{cls.__qualname__}.{name}": value
                      for name, value in vars(cls).items() if not name.startswith("__")})
    return found


def test_tiny_run_through_the_function(tmp_path: Path) -> None:
    lines: list[str] = []
    kernels, submodlib = _apricot_kernels(), _submodlib_objects()
    report = bench.run_benchmarks(tmp_path / "out", tiny=True, echo=lines.append)
    after = _apricot_kernels()
    assert after.keys() == kernels.keys()
    assert all(after[name] is fn for name, fn in kernels.items()), "apricot was patched"
    after = _submodlib_objects()
    assert after.keys() == submodlib.keys()
    assert all(after[name] is obj for name, obj in submodlib.items()), "submodlib was patched"
    check_report(report, ALL)
    data = check_files(tmp_path / "out", ALL)
    assert data["benchmarks"]["B1"]["rows"][0]["case"] == "csg"
    summary = "\n".join(lines)
    assert "target:" in summary and "bench.json" in summary
    # The report turns the folder into the docs page, with figures drawn from bench.json.
    from comparisons.tooling.report import write_report

    pages = write_report(tmp_path / "out", tmp_path / "site")
    assert pages == [tmp_path / "site" / "performance.md"]
    page = pages[0].read_text()
    assert page.startswith("# Performance\n") and "## Provenance" in page
    for name in ("b2", "b3"):
        assert f"](figures/performance_{name}.png)" in page
        assert (tmp_path / "site" / "figures" / f"performance_{name}.png").stat().st_size > 1000
    assert json.loads((tmp_path / "site" / "bench.json").read_text()) == data
    with pytest.raises(FileNotFoundError, match=r"bench\.json"):
        write_report(tmp_path / "site" / "figures")


def test_tiny_run_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    done = subprocess.run([sys.executable, "-m", "comparisons.tooling.cli", "bench", "--tiny",
                           "--out",
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=ENV, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    check_files(out, ALL)
    assert "B1: the seed's setting" in done.stdout


def test_only_selects_and_module_entry_point(tmp_path: Path) -> None:
    report = bench.run_benchmarks(tmp_path / "a", tiny=True, only=["b1"], echo=lambda s: None)
    assert list(report["benchmarks"]) == ["B1"]
    check_files(tmp_path / "a", ["B1"])
    done = subprocess.run([sys.executable, "-m", "comparisons.tooling.bench", "--tiny",
                           "--only", "B1",
                           "--out", str(tmp_path / "b")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=ENV, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    data = check_files(tmp_path / "b", ["B1"])
    assert data["meta"]["command"] == "diffsub bench --tiny --only B1"


def test_b6_alone_through_the_cli_and_its_page(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "comparisons.tooling.cli", "bench", "--tiny",
                           "--only", "B6", "--out", str(tmp_path / "b6")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300, env=ENV, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    data = check_files(tmp_path / "b6", ["B6"])
    assert data["meta"]["command"] == "diffsub bench --tiny --only B6"
    assert "B6: constraint cost" in done.stdout
    from comparisons.tooling.report import write_report

    (page,) = write_report(tmp_path / "b6", tmp_path / "site")
    text = page.read_text()
    assert "## B6: constraint cost" in text
    assert "| solver | timed | rows timed | no groups (ms/inst.) | groups (ms/inst.) | " \
           "groups / no groups |" in text
    assert "- Target: D-CSG forward + backward with groups <= 2x without" in text


def test_unknown_benchmark_is_a_usage_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="B9"):
        bench.run_benchmarks(tmp_path, tiny=True, only=["B1", "B9"])
    assert not (tmp_path / "bench.json").exists()
    done = subprocess.run([sys.executable, "-m", "comparisons.tooling.cli", "bench", "--tiny",
                           "--only",
                           "B9", "--out", str(tmp_path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=ENV, check=False)
    assert done.returncode == 2 and "B9" in done.stderr
    done = subprocess.run([sys.executable, "-m", "comparisons.tooling.bench", "--only", "nope"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=ENV,
                          check=False)
    assert done.returncode == 2 and "nope" in done.stderr.lower()


def test_b4_without_apricot_is_skipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "apricot", None)  # import apricot raises ImportError
    report = bench.run_benchmarks(tmp_path, tiny=True, only=["B4"], echo=lambda s: None)
    result = report["benchmarks"]["B4"]
    assert "skipped" in result and "apricot" in result["skipped"]
    text = (tmp_path / "bench.md").read_text()
    assert "Skipped:" in text


def test_b4_without_submodlib_skips_its_part_only(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("apricot")
    monkeypatch.setitem(sys.modules, "submodlib", None)  # import submodlib raises ImportError
    report = bench.run_benchmarks(tmp_path, tiny=True, only=["B4"], echo=lambda s: None)
    result = report["benchmarks"]["B4"]
    assert "skipped" not in result and result["rows"]  # apricot's part as before
    assert "submodlib-py is not importable" in result["submodlib_skipped"]
    assert result["submodlib_rows"] == []
    check_b4_submodlib(result)
    text = (tmp_path / "bench.md").read_text()
    assert "- The submodlib part was skipped: submodlib-py is not importable" in text
    assert "submodlib LazyGreedy (ms/inst.)" not in text


def test_b4_submodlib_is_skipped_cleanly_when_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    from comparisons.tooling.bench import b4

    monkeypatch.setitem(sys.modules, "submodlib", None)
    with pytest.raises(definition.Skipped, match="submodlib-py is not importable"):
        b4._import_submodlib()
    assert b4._submodlib_instances(harness.TINY) == []
    assert "submodlib_skipped" in b4._submodlib_status()


def test_regular_incidence_and_weighted_instance() -> None:
    for n, m, per_element in ((50, 400, 7), (20, 30, 12), (5, 6, 6)):
        A = harness.regular_incidence(n, m, per_element, seed=3)
        assert A.shape == (n, m) and A.nnz == n * per_element and A.has_sorted_indices
        assert (A.toarray().sum(axis=1) == per_element).all()  # distinct targets per row
        assert abs(A - harness.regular_incidence(n, m, per_element, seed=3)).sum() == 0
    f, incidence, weights, build = harness.weighted_instance(30, 200, 5)
    assert f.nnz == 150 and build >= 0 and ((weights >= 0) & (weights < 1)).all()
    assert (abs(f.matrix() - incidence)).sum() == 0
    assert torch.allclose(f.weights.double(), torch.from_numpy(weights))


def test_spmv_unit_times_one_product() -> None:
    A = harness.regular_incidence(40, 300, 6, seed=1)
    phases = harness.spmv_unit(A)()
    assert set(phases) == {"solve"} and phases["solve"] > 0
    assert harness.in_spmv(3.0, 1.5) == 2.0 and harness.in_spmv(None, 1.0) is None


def test_markdown_renders_every_value_kind() -> None:
    report = {
        "meta": {"command": "diffsub bench", "tiny": False, "date": "2026-01-01T00:00:00+00:00",
                 "dtype": "float32", "load_start": 1.5, "load_end": None, "cpu_count": 2,
                 "platform": "Linux", "machine": "x86_64", "torch_threads": 1,
                 "python": "3.11", "packages": {"torch": "2.13"}, "git_commit": None,
                 "git_dirty": None},
        "benchmarks": {
            "B1": {"title": "B1: x", "settings": {"k": 5},
                   "rows": [{"case": "csg", "seconds": 1e-4, "ratio_to_csg": 1.0}],
                   "targets": [{"target": "t", "value": 2.5, "met": True}], "notes": ["n"]},
            "B4": {"title": "B4: y", "skipped": "apricot-select is not importable"},
        },
    }
    text = bench.render_markdown(report)
    assert "| csg | 100 | - | - | 1 |" in text
    assert "- Target: t: 2.5, met." in text
    assert "Skipped: apricot-select is not importable" in text
    assert "Git commit: unknown" in text


def test_dcsg_step_changes_match_a_plain_loop() -> None:
    from solvers import Problem
    from solvers.dcsg import unroll

    f, w, _ = harness.b3_instance(40, 120, 600)
    problem = Problem(f, k=6, lam=1.0)
    changes = sparse.dcsg_step_changes(problem, w)
    incidence = f.matrix().toarray() != 0  # (n, m)
    covered = incidence.any(axis=0)
    moved_counts, target_shares = [], []
    previous = torch.zeros_like(w)
    for step in range(1, problem.budget + 1):
        with torch.no_grad():
            s = unroll(Problem(f, k=step, lam=1.0), w, 0.1, False)
        moved = ((1 - previous) != (1 - s)).numpy()
        moved_counts.append(moved.sum())
        target_shares.append(incidence[moved].any(axis=0)[covered].mean())
        previous = s
    assert changes["steps"] == problem.budget
    assert changes["coordinates_changed_mean"] == pytest.approx(np.mean(moved_counts))
    assert changes["coordinates_changed_max"] == max(moved_counts)
    assert changes["targets_changed_mean_fraction"] == pytest.approx(np.mean(target_shares))


@pytest.mark.skipif(passes.numba is None, reason="needs numba")
def test_bare_passes_compute_what_they_time() -> None:
    """The floor's bare passes do the work they stand for: the gain pass sums each row's
    table values (A t), the scatter pass adds each row's value at its targets (A^T v)."""
    f, _, _ = harness.b3_instance(50, 300, 900)
    layout = f.coverage_layout()
    dense = np.zeros((f.n, layout.weights.shape[0]))
    for j in range(f.n):
        dense[j, layout.e_tgt[layout.e_ptr[j]:layout.e_ptr[j + 1]]] = 1.0
    rng = np.random.default_rng(0)
    table = rng.random(layout.weights.shape[0]).astype(np.float32)
    out = np.empty(f.n)
    passes._gain_pass(layout.e_ptr, layout.e_tgt, table, out)
    np.testing.assert_allclose(out, dense @ table.astype(np.float64), rtol=1e-12)
    values = rng.random(f.n)
    spread = np.zeros(layout.weights.shape[0], np.float32)
    passes._scatter_pass(layout.e_ptr, layout.e_tgt, values, spread)
    np.testing.assert_allclose(spread, dense.T @ values, rtol=1e-5)


def test_dcsg_entry_passes_match_a_plain_loop() -> None:
    from solvers import Problem
    from solvers.dcsg import unroll

    f, w, _ = harness.b3_instance(40, 120, 600)
    w = w.double()
    problem = Problem(f, k=6, lam=1.0)
    passes = sparse.dcsg_entry_passes(problem, w)
    lengths = (f.matrix().toarray() != 0).sum(axis=1)  # |T_j|
    nnz = lengths.sum()
    forward = backward = reads = adds = stores = 0.0
    seen = np.zeros(f.n, dtype=bool)
    supports, reached = [], []
    for step in range(problem.budget):
        with torch.no_grad():
            s = unroll(Problem(f, k=step, lam=1.0), w, 0.1, False) if step else torch.zeros_like(w)
            s_next = unroll(Problem(f, k=step + 1, lam=1.0), w, 0.1, False)
        logits = torch.cat([f.gains(s) - 2 * w * (1 - s), torch.zeros(1, dtype=w.dtype)])
        support = (torch.softmax(logits / 0.1, -1)[:-1] > 0).numpy()
        moved = ((1 - s) != (1 - s_next)).numpy()
        forward += (lengths[support].sum() + lengths[moved].sum()) / nnz
        backward += (lengths[support].sum() + lengths[seen].sum() + lengths[moved].sum()) / nnz
        reads += (lengths[support].sum() + lengths[seen].sum()) / nnz  # gains, product
        adds += (lengths[support].sum() + lengths[moved].sum()) / nnz  # spread, update
        stores += lengths[moved].sum() / nnz  # the undo
        supports.append(support.sum())
        reached.append(seen.sum())
        seen |= support
    assert passes["forward_passes"] == pytest.approx(forward)
    assert passes["backward_passes"] == pytest.approx(backward)
    assert passes["passes"] == pytest.approx(forward + backward)
    assert (passes["read_passes"], passes["add_passes"], passes["store_passes"]) == (
        pytest.approx(reads), pytest.approx(adds), pytest.approx(stores))
    assert passes["support_mean"] == pytest.approx(np.mean(supports))
    assert passes["reach_mean"] == pytest.approx(np.mean(reached))
    assert 0 < passes["moved_mean"] <= passes["support_mean"]
    assert passes["backward_passes"] > passes["forward_passes"] > 0


def test_b3_rounds_visit_every_size() -> None:
    # The exponent compares sizes: each timed round must run every size's cases, so a
    # slowdown of the machine cannot land on one size alone.
    for part in scale.B3.parts.values():
        log: list[tuple[int, str]] = []

        def fake_case(case: str, log: list[tuple[int, str]] = log) -> definition.Case:
            def make(n: int):
                def run() -> dict[str, float]:
                    log.append((n, case))
                    return {"solve": float(n)}
                return run
            return definition.Case(make)

        def instances(sizes: harness.Sizes) -> list[definition.Instance]:
            return [definition.Instance(f"n={n}", n, 0.0, {"n": n}) for n in (3, 7)]

        fake = dataclasses.replace(part, instances=instances,
                                   cases={case: fake_case(case) for case in ("a", "b")})
        sizes = dataclasses.replace(harness.TINY, b3_repeats=2)
        measured = definition.measure(fake, sizes, baseline="a")
        one_round = [(3, "a"), (3, "b"), (7, "a"), (7, "b")]
        assert log == one_round * 3  # the warm-up, then two rounds, each over both sizes
        assert [m.times["a"]["solve"] for m in measured] == [3.0, 7.0]
        assert all(m.times["b"]["rounds"] == 2 for m in measured)
        assert [m.ratio("b") for m in measured] == [1.0, 1.0]


def test_groups_get_their_own_rounds_and_cases_may_not_apply() -> None:
    # B2's convex solvers run in rounds of their own; a case returning None (concave on
    # weighted coverage) is left out of that instance's times.
    log: list[str] = []

    def case(name: str, group: str = "", only: int | None = None) -> definition.Case:
        def make(n: int):
            if only is not None and n != only:
                return None

            def run() -> dict[str, float]:
                log.append(f"{n}{name}")
                return {"forward": 1.0, "backward": 2.0}
            return run
        return definition.Case(make, group)

    part = definition.Part(
        lambda sizes: [definition.Instance(str(n), n, 0.5) for n in (1, 2)],
        {"x": case("x"), "y": case("y", "slow"), "z": case("z", "slow", only=1)},
        rounds={"": "b2_repeats", "slow": "b2_convex_repeats"}, together=False)
    sizes = dataclasses.replace(harness.TINY, b2_repeats=2, b2_convex_repeats=1)
    first, second = definition.measure(part, sizes, baseline="x")
    assert log == ["1x"] * 3 + ["1y", "1z"] * 2 + ["2x"] * 3 + ["2y"] * 2
    assert set(first.times) == {"x", "y", "z"} and set(second.times) == {"x", "y"}
    assert first.times["y"]["rounds"] == 1 and first.times["x"]["rounds"] == 2
    assert first.seconds("x") == 3.0 and first.phase("x", "forward") == 1.0
    assert first.row("y")["ratio_to_x"] == 1.0 and first.instance.build_seconds == 0.5


def test_the_bench_reads_public_apis_only() -> None:
    # No private attribute or private import of relax or solvers (f._incidence(),
    # solvers.dcsg._forward, relax._kernels ...) and no patching of apricot.
    folder = Path(bench.__file__).parent
    sources = sorted(folder.glob("*.py"))
    assert {p.name for p in sources} >= {f"b{i}.py" for i in range(1, 8)} | {"harness.py"}
    for path in sources:
        text = path.read_text()
        assert "_kernels" not in text, path.name
        assert "setattr(" not in text, path.name
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Attribute):
                private = node.attr.startswith("_") and not node.attr.startswith("__")
                assert not private, f"{path.name}:{node.lineno} reads .{node.attr}"
            if isinstance(node, ast.ImportFrom) and node.module:
                private = [m for m in node.module.split(".") if m.startswith("_")
                           and not m.startswith("__")]
                assert not private, (
                    f"{path.name}:{node.lineno} imports {node.module}")
                if node.module.split(".")[0] in ("relax", "solvers", "apricot", "submodlib"):
                    names = [a.name for a in node.names if a.name.startswith("_")]
                    assert not names, f"{path.name}:{node.lineno} imports {names}"


def test_b4_session_keeps_torch_on_one_thread() -> None:
    # Importing apricot and launching numba's OpenMP threads can reset the thread count
    # torch reads; B4 times torch's greedy on one thread, as every other benchmark.
    pytest.importorskip("apricot")
    from comparisons.tooling.bench import b4

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with b4._session() as extra:
            assert torch.get_num_threads() == 1
            assert extra["jit_warmup_seconds"] > 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP") or not os.path.exists("/proc/self/stat"),
                    reason="needs POSIX signals and Linux /proc")
def test_b7_waits_for_its_neighbour_to_stop_and_never_hangs() -> None:
    from comparisons.tooling.bench import b7

    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        spinner.send_signal(signal.SIGSTOP)
        b7._wait_stopped(spinner.pid)
        with open(f"/proc/{spinner.pid}/stat") as stat:
            assert stat.read().rsplit(")", 1)[1].split()[0] == "T"
        # stopped already: nothing more will be reported, and the wait ends at its limit
        start = time.monotonic()
        spinner.send_signal(signal.SIGSTOP)
        b7._wait_stopped(spinner.pid, limit=0.1)
        assert time.monotonic() - start < 5
    finally:
        spinner.kill()
        spinner.wait()


def test_b7_reset_runs_one_thread_with_the_policy_off_and_restores_both() -> None:
    """Every B7 visit starts with one call at one thread, the plan off (threads_min_entries
    past every point); the caller's count and the function's tuning come back after it,
    also when the call raises."""
    from comparisons.tooling.bench import b7

    f, _, _ = harness.b3_instance(30, 90, 300)
    policy, threads = f.tuning, torch.get_num_threads()
    seen = []

    def run() -> dict[str, float]:
        seen.append((torch.get_num_threads(), f.tuning.threads_min_entries))
        return {}

    def failing() -> dict[str, float]:
        raise RuntimeError("boom")

    try:
        torch.set_num_threads(2)
        b7._reset(run, f)
        assert seen == [(1, b7.OFF)]
        assert (torch.get_num_threads(), f.tuning) == (2, policy)
        with pytest.raises(RuntimeError, match="boom"):
            b7._reset(failing, f)
        assert (torch.get_num_threads(), f.tuning) == (2, policy)
    finally:
        torch.set_num_threads(threads)
