"""comparisons/tooling/config.py: the loss axis, its cells and its usage errors."""

from __future__ import annotations

import json

import pytest

from comparisons.tooling.config import ConfigError, load_config

QUICK_FIRST_KEY = "dc15a0e4a700bef7"  # the quick preset's first cell before the loss axis


def test_runs_without_the_new_keys_keep_their_cell_keys_and_identity() -> None:
    config = load_config("quick")
    assert config.cells()[0].key == QUICK_FIRST_KEY
    identity = json.dumps(config.identity(), sort_keys=True)
    assert "oracle_solver" not in identity and '"loss"' not in identity
    explicit = load_config("quick", {"loss": "auto", "oracle_solver": "csg"})
    assert [c.key for c in explicit.cells()] == [c.key for c in config.cells()]


def test_oracle_losses_add_one_cell_per_combination_of_the_other_axes() -> None:
    base = load_config("quick")
    config = load_config("quick", {"loss": ["auto", "spo+", "nce"],
                                   "oracle_solver": ["csg", "greedy"]})
    cells = config.cells()
    others = len(base.cells()) // len(base.grid["solver"])  # cells per solver
    oracle_cells = [c for c in cells if c.params["loss"] in ("spo+", "nce")]
    assert len(oracle_cells) == 2 * 2 * others  # two losses x two oracles, solver axis ignored
    assert {c.params["solver"] for c in oracle_cells} == {"spo+", "nce"}
    assert len(cells) == len(base.cells()) + len(oracle_cells)
    assert len({c.key for c in cells}) == len(cells)
    # the auto cells are the base cells, oracle_solver not multiplying them
    assert {c.key for c in cells if c.params["loss"] == "auto"} == {c.key for c in base.cells()}


def test_explicit_mse_and_dol_keep_the_solvers_that_imply_them() -> None:
    config = load_config("quick", {"loss": ["dol"], "solver": ["mse", "dcsg"]})
    assert {c.params["solver"] for c in config.cells()} == {"dcsg"}
    assert load_config("quick", {"solver": ["dcsg"]}).cells()[0].key == config.cells()[0].key


def test_loss_options_reach_the_oracle_cells_only() -> None:
    config = load_config("quick", {"loss": ["auto", "nce"],
                                   "loss_options": {"nce": {"cache_size": 50}}})
    for cell in config.cells():
        want = {"cache_size": 50} if cell.params["solver"] == "nce" else None
        if want is not None:
            assert cell.solver_options == want
        else:
            assert "cache_size" not in cell.solver_options


@pytest.mark.parametrize(("overrides", "message"), [
    ({"loss": "spo"}, r"^loss: expected auto, mse, dol or an oracle loss"),
    ({"loss": "spo+", "oracle_solver": "dcsg"}, r"^oracle_solver: 'dcsg' is differentiable"),
    ({"loss": "spo+", "oracle_solver": "nope"}, r"^oracle_solver: unknown solver 'nope'"),
    ({"loss": "spo+", "oracle_solver": "exact", "n": 30}, r"^oracle_solver: 'exact' refuses"),
    ({"oracle_solver": "greedy"}, r"^oracle_solver: given but no oracle loss"),
    ({"loss": "dol", "solver": "mse"}, r"^loss: 'dol' needs a differentiable solver"),
    ({"loss": "mse", "solver": "dcsg"}, r"^loss: 'mse' needs 'mse' or 'mse-scaled'"),
    ({"loss": "nce", "loss_options": {"nce": {"cache_size": 0}}},
     r"^loss_options\.nce: cache_size"),
    ({"loss": "nce", "loss_options": {"nce": {"colour": 1}}}, r"^loss_options\.nce: "),
    ({"loss": "nce", "loss_options": {"dcsg": {}}}, r"^loss_options\.dcsg: not an oracle loss"),
    ({"loss": "nce", "loss_options": {"spo+": {}}}, r"^loss_options\.spo\+: 'spo\+' is not on"),
])
def test_loss_usage_errors_name_the_key(overrides: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config("quick", overrides)


@pytest.mark.parametrize("kind", ["coverage", "facility"])
def test_a_solver_that_cannot_take_the_function_is_a_usage_error(kind: str) -> None:
    with pytest.raises(ConfigError, match=rf"^solver: 'concave' cannot run on kind '{kind}'"
                                          r" \(\w+\): concave: \w+ has no concave_relaxation"):
        load_config("quick", {"kind": kind, "solver": ["mse", "concave"]})
    assert load_config("quick", {"kind": "probabilistic", "solver": ["concave"]}).cells()


# ----------------------------------------------------------------- multi-robot
MULTI = {"kind": "multi-robot", "solver": ["mse", "dcsg"]}
PLUGIN = '''
from solvers import Solver, make
from solvers.registry import register


@register
class Ungrouped(Solver):
    name = "ungrouped-dcsg"
    description = "D-CSG that knows no groups (a test plug-in)"
    differentiable = True

    def _solve(self, w):
        return make("dcsg", self.problem)(w)
'''


def _groups_supported(*names: str) -> None:
    from solvers import get

    missing = [name for name in names if not get(name).supports_groups]
    if missing:
        pytest.skip(f"{', '.join(missing)} does not support groups yet (issue 18 in progress)")


def test_multi_robot_keys_set_n_and_k_and_leave_other_cells_alone() -> None:
    _groups_supported("csg", "exact", "dcsg")
    config = load_config(None, {**MULTI, "robots": [2, 3], "routes_per_robot": 4,
                                "task_value": "probabilistic"})
    cells = config.cells()
    assert len(cells) == 2 * 2
    for cell in cells:
        p = cell.params
        assert p["kind"] == "multi-robot" and p["task_value"] == "probabilistic"
        assert p["n"] == p["robots"] * 4 and p["k"] == p["robots"]
    assert len({c.key for c in cells}) == 4
    # the multi-robot keys at their defaults are no part of an earlier run's identity
    quick = load_config("quick")
    identity = json.dumps(quick.identity(), sort_keys=True)
    assert "robots" not in identity and "task_value" not in identity
    assert quick.cells()[0].key == QUICK_FIRST_KEY
    # a mixed kind axis: the coverage cells keep their keys, the robots axis not multiplying them
    mixed = load_config("quick", {"kind": ["coverage", "multi-robot"], "robots": [2, 3]})
    plain = [c for c in mixed.cells() if c.params["kind"] == "coverage"]
    assert [c.key for c in plain] == [c.key for c in quick.cells()]
    assert len(mixed.cells()) == 3 * len(quick.cells())


def test_multi_robot_cells_are_reproducible() -> None:
    _groups_supported("csg", "exact", "dcsg")
    a = load_config(None, {**MULTI, "seed": [0, 1]})
    b = load_config(None, {**MULTI, "seed": [0, 1]})
    assert [c.key for c in a.cells()] == [c.key for c in b.cells()]
    assert a.identity() == b.identity()


@pytest.mark.parametrize(("overrides", "message"), [
    ({"robots": 3}, r"^robots: applies to kind 'multi-robot' only"),
    ({"task_value": "probabilistic"}, r"^task_value: applies to kind 'multi-robot' only"),
    ({**MULTI, "n": 20}, r"^n: does not apply to kind 'multi-robot'"),
    ({**MULTI, "k": 2}, r"^k: does not apply to kind 'multi-robot'"),
    ({**MULTI, "robots": 0}, r"^robots: must be >= 1"),
    ({**MULTI, "routes_per_robot": 0}, r"^routes_per_robot: must be >= 1"),
    ({**MULTI, "task_value": "facility"}, r"^task_value: expected one of coverage, "
                                          r"probabilistic"),
    ({**MULTI, "solver": ["mse", "concave"]},
     r"^solver: 'concave' cannot run on kind 'multi-robot' with task_value 'coverage'"),
])
def test_multi_robot_usage_errors_name_the_key(overrides: dict, message: str) -> None:
    _groups_supported("csg", "exact", "dcsg", "concave")
    with pytest.raises(ConfigError, match=message):
        load_config(None, overrides)


def test_concave_narrowed_to_the_probabilistic_task_value_is_accepted() -> None:
    _groups_supported("csg", "exact", "concave")
    config = load_config(None, {"kind": "multi-robot", "solver": ["mse", "concave"],
                                "task_value": ["coverage", "probabilistic"],
                                "solver_grid": {"concave": {"task_value": ["probabilistic"]}}})
    pairs = {(c.params["solver"], c.params["task_value"]) for c in config.cells()}
    assert pairs == {("mse", "coverage"), ("mse", "probabilistic"),
                     ("concave", "probabilistic")}


def test_a_solver_without_groups_is_a_usage_error_naming_it(tmp_path, monkeypatch) -> None:
    _groups_supported("csg", "exact")
    (tmp_path / "ungrouped_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    imports = ["ungrouped_plugin"]
    assert load_config(None, {"solver": ["mse", "ungrouped-dcsg"], "imports": imports}).cells()
    with pytest.raises(ConfigError, match=r"^solver: 'ungrouped-dcsg' cannot run on kind "
                                          r"'multi-robot' .*does not support the "
                                          r"partition-matroid constraint"):
        load_config(None, {"kind": "multi-robot", "solver": ["mse", "ungrouped-dcsg"],
                           "imports": imports})


def test_the_multi_robot_preset() -> None:
    _groups_supported("csg", "exact", "dcsg", "lp", "concave", "perturbed", "dbb",
                      "smoothed-greedy")
    config = load_config("multi-robot")
    cells = config.cells()
    assert {(c.params["kind"], c.params["n"], c.params["k"]) for c in cells} == {
        ("multi-robot", 20, 4)}
    solvers = {c.params["solver"] for c in cells}
    assert {"mse", "dcsg", "lp", "perturbed", "dbb", "smoothed-greedy", "concave"} <= solvers
    assert {c.params["task_value"] for c in cells if c.params["solver"] == "concave"} == {
        "probabilistic"}
    assert {c.params["task_value"] for c in cells if c.params["solver"] == "dcsg"} == {
        "coverage", "probabilistic"}
    assert len(set(config.grid["n_train"])) >= 3 and len(cells) == len({c.key for c in cells})
