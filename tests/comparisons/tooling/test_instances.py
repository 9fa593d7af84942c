"""Instance files (comparisons.tooling.instances) and the ``diffsub solve`` command.

The reported bug: a 12 x 100 integer 0/1 matrix in JSON was solved as 12 index lists
(m = 2) with exit code 0. Now the layout is explicit (``incidence_format``) wherever both
readings are possible, every malformed file is an InstanceError naming its key, saved
instances re-read as the same function, and ``selected`` is nested like ``x``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from comparisons.tooling.cli import cli
from comparisons.tooling.instances import InstanceError, instance_dict, load_instance
from relax import FacilityLocation, ProbabilisticCoverage, WeightedCoverage
from solvers import Problem, available

DOCS_CLI = Path(__file__).resolve().parents[3] / "docs" / "cli.md"


def _matrix(n: int = 12, m: int = 100, seed: int = 0) -> np.ndarray:
    A = (np.random.default_rng(seed).random((n, m)) < 0.3).astype(np.int64)
    A[:, -1] = 1  # a target at index m - 1, so the matrix reading has m columns in use
    return A


def _write(tmp: Path, data: dict[str, Any], name: str = "inst.json") -> Path:
    path = tmp / name
    path.write_text(json.dumps(data))
    return path


def _coverage(**changes: Any) -> dict[str, Any]:
    A = _matrix()
    data: dict[str, Any] = {"function": "coverage", "incidence": A.tolist(), "k": 3,
                            "lam": 1.0, "w": [0.1] * A.shape[0]}
    data.update(changes)
    return {k: v for k, v in data.items() if v is not None}


def _masks(n: int, seed: int = 1) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).random((16, n)) < 0.4).double()


# ----------------------------------------------------------------- the reported matrix
def test_the_reported_integer_matrix_is_refused_naming_both_readings(tmp_path):
    with pytest.raises(InstanceError) as info:
        load_instance(_write(tmp_path, _coverage()))
    msg = str(info.value)
    assert msg.startswith("incidence_format: missing")
    assert "a 12 x 100 matrix" in msg and "12 lists of 100 target indices" in msg
    assert 'incidence_format = "matrix"' in msg and '"lists"' in msg


def test_incidence_format_reads_the_reported_file_either_way(tmp_path):
    A = _matrix()
    problem, w = load_instance(_write(tmp_path, _coverage(incidence_format="matrix")))
    f = problem.f
    assert (f.n, f.m, f.nnz) == (12, 100, int(A.sum()))
    X = _masks(12)
    torch.testing.assert_close(f.value(X), WeightedCoverage(A.astype(float)).value(X))
    assert w.dtype == torch.float64 and w.shape == (12,)
    lists, _ = load_instance(_write(tmp_path, _coverage(incidence_format="lists")))
    assert (lists.f.n, lists.f.m) == (12, 2)  # the 0/1 entries read as target indices


@pytest.mark.parametrize("convert", [lambda A: A.astype(float).tolist(),
                                     lambda A: A.astype(bool).tolist()], ids=["float", "bool"])
def test_float_and_bool_matrices_need_no_key(tmp_path, convert):
    A = _matrix()
    problem, _ = load_instance(_write(tmp_path, _coverage(incidence=convert(A))))
    assert (problem.f.m, problem.f.nnz) == (100, int(A.sum()))


def test_ragged_lists_need_no_key_and_num_targets_adds_trailing_targets(tmp_path):
    data = _coverage(incidence=[[0, 3], [1], [2, 3]], w=[0.1, 0.2, 0.3], k=2)
    problem, _ = load_instance(_write(tmp_path, data))
    assert (problem.f.n, problem.f.m) == (3, 4)
    data.update(num_targets=6, weights=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    problem, _ = load_instance(_write(tmp_path, data))
    assert problem.f.m == 6
    assert problem.f.weights.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_npz_layouts(tmp_path):
    A = _matrix()
    common = {"function": np.array("coverage"), "k": np.array(3), "w": np.full(12, 0.1)}
    path = tmp_path / "inst.npz"
    np.savez(path, incidence=A, **common)
    with pytest.raises(InstanceError, match=r"^incidence_format: missing.*12 x 100 matrix"):
        load_instance(path)
    np.savez(path, incidence=A, incidence_format=np.array("matrix"), **common)
    assert load_instance(path)[0].f.m == 100
    np.savez(path, incidence=A, incidence_format=np.array("lists"), **common)
    assert load_instance(path)[0].f.m == 2
    for dtype in (bool, np.float32):
        np.savez(path, incidence=A.astype(dtype), **common)
        assert load_instance(path)[0].f.m == 100
    np.savez(path, incidence=A.astype(float), incidence_format=np.array("lists"), **common)
    with pytest.raises(InstanceError, match=r'^incidence: incidence_format = "lists" needs '
                                            r"integer"):
        load_instance(path)
    np.savez(path, incidence=A[0], incidence_format=np.array("matrix"), **common)
    with pytest.raises(InstanceError, match=r"^incidence: expected a 2-D array"):
        load_instance(path)


# ------------------------------------------------------------- malformed: key named
RAGGED = [[1, 0, 1]] * 11 + [[1, 0]]
BAD: list[tuple[str, dict[str, Any], str]] = [
    ("ragged matrix", {"incidence": RAGGED, "incidence_format": "matrix"},
     r'^incidence: a matrix \(incidence_format = "matrix"\) needs rows of one length, but '
     r"row 0 has 3 entries and row 11 2"),
    ("ragged float matrix", {"incidence": [[1.0, 0.0]] * 11 + [[1.0]]},
     r"^incidence: a matrix \(non-integer entries: not index lists\) needs rows of one "
     r"length, but row 0 has 2 entries and row 11 1"),
    ("non-0/1 matrix", {"incidence": [[0, 2]] * 12, "incidence_format": "matrix"},
     r'^incidence: incidence_format = "matrix" needs 0/1 entries.*found 2'),
    ("negative index", {"incidence": [[0, -2]] * 12, "incidence_format": "lists"},
     r'^incidence: row 0 holds target index -2; index lists \(incidence_format = "lists"\)'),
    ("float index", {"incidence": [[0, 2.5]] + [[1]] * 11},
     r"^incidence: a matrix \(non-integer entries: not index lists\) needs rows"),
    ("float index in lists", {"incidence": [[0, 2.5]] * 12, "incidence_format": "lists"},
     r'^incidence: incidence_format = "lists" needs integer target indices, found float'),
    ("bool index in lists", {"incidence": [[True]] * 12, "incidence_format": "lists"},
     r'^incidence: incidence_format = "lists" needs integer target indices, found bool'),
    ("index past num_targets", {"incidence": [[0, 5]] * 11 + [[1]], "num_targets": 3},
     r"^num_targets: 3 targets, but incidence names target 5"),
    ("negative num_targets", {"incidence": [[0, 5]] * 11 + [[1]], "num_targets": -1},
     r"^num_targets: expected a count >= 0"),
    ("weights longer than m", {"incidence": [[0, 5]] * 11 + [[1]], "weights": [1.0] * 7},
     r"^weights: expected one weight per target, m = 6 \(largest target index \+ 1\), got "
     r"shape \(7,\); .*give num_targets = 7"),
    ("weights shorter than m", {"incidence": [[0, 5]] * 11 + [[1]], "weights": [1.0] * 5},
     r"^weights: expected one weight per target, m = 6"),
    ("weights vs num_targets", {"incidence": [[0], [1, 2]] * 6, "num_targets": 8,
                                "weights": [1.0] * 7},
     r"^weights: expected one weight per target, m = 8 \(num_targets\), got shape \(7,\)"),
    ("weights vs columns", {"incidence_format": "matrix", "weights": [1.0] * 99},
     r"^weights: expected one weight per target, m = 100 \(columns\), got shape \(99,\)"),
    ("unknown incidence_format", {"incidence_format": "rows"},
     r'^incidence_format: expected "matrix" or "lists", got \'rows\''),
    ("incidence_format not a str", {"incidence_format": 1},
     r"^incidence_format: expected str, got int"),
    ("num_targets with a matrix", {"incidence_format": "matrix", "num_targets": 100},
     r'^num_targets: only with incidence_format = "lists"'),
    ("incidence_format for probabilistic",
     {"function": "probabilistic", "incidence": None, "probs": [[0.5]] * 12,
      "incidence_format": "matrix"},
     r'^incidence_format: only for function = "coverage"; a probabilistic instance\'s probs '
     r"is always a matrix"),
    ("incidence_format for facility",
     {"function": "facility", "incidence": None, "similarity": [[0.5]] * 12,
      "incidence_format": "lists"},
     r'^incidence_format: only for function = "coverage"'),
    ("num_targets for probabilistic",
     {"function": "probabilistic", "incidence": None, "probs": [[0.5]] * 12,
      "num_targets": 1}, r'^num_targets: only for function = "coverage"'),
    ("ragged probs", {"function": "probabilistic", "incidence": None,
                      "probs": [[0.5]] * 11 + [[0.5, 0.5]]},
     r"^probs: a matrix needs rows of one length"),
    ("non-number entry", {"incidence": [[0, "1"]] * 12}, r"^incidence: row 0 holds '1'"),
    ("row not a list", {"incidence": [0] * 12}, r"^incidence: row 0 is a int"),
    ("no rows", {"incidence": []}, r"^incidence: no rows"),
    ("incidence not a list", {"incidence": {"0": [1]}}, r"^incidence: expected a list"),
    ("3-D costs", {"incidence_format": "matrix", "w": [[[0.1] * 12]]},
     r"^w: expected costs of shape \(n,\) or \(B, n\), got shape \(1, 1, 12\)"),
    ("costs of the wrong n", {"incidence_format": "matrix", "w": [0.1] * 5},
     r"^w: expected shape \(\.\.\., 12\)"),
    ("misspelt key", {"incidence_fromat": "matrix"}, r"^instance: unknown key"),
]


@pytest.mark.parametrize(("changes", "pattern"), [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_malformed_instances_name_the_key(tmp_path, changes, pattern):
    with pytest.raises(InstanceError, match=pattern):
        load_instance(_write(tmp_path, _coverage(**changes)))


def test_instance_error_is_a_value_error():
    assert issubclass(InstanceError, ValueError)


# -------------------------------------------------------------------- round trip
def _functions() -> list[Any]:
    rng = np.random.default_rng(7)
    A = rng.random((9, 15)) < 0.3
    A[:, -3:] = False  # trailing targets covered by nobody, with their own weights
    same = np.zeros((6, 10), dtype=bool)
    for i in range(6):  # three targets each: the index lists have one length
        same[i, rng.choice(10, 3, replace=False)] = True
    P = rng.random((7, 11)) * (rng.random((7, 11)) < 0.5)
    return [WeightedCoverage(A, rng.uniform(0.5, 2.0, 15)), WeightedCoverage(same),
            ProbabilisticCoverage(P, rng.uniform(0.5, 2.0, 11)),
            FacilityLocation(rng.random((8, 5)))]


@pytest.mark.parametrize("f", _functions(), ids=repr)
@pytest.mark.parametrize("batch", [False, True])
def test_instance_dict_round_trips_through_json(tmp_path, f, batch):
    rng = np.random.default_rng(11)
    w = rng.uniform(0.1, 0.9, (3, f.n) if batch else f.n)
    problem = Problem(f, k=3, lam=0.75)
    data = instance_dict(problem, w)
    if isinstance(f, WeightedCoverage):
        assert data["incidence_format"] == "lists" and data["num_targets"] == f.m
    again, w2 = load_instance(_write(tmp_path, data))
    assert type(again.f) is type(f) and (again.f.n, again.f.m) == (f.n, f.m)
    assert (again.k, again.lam) == (3, 0.75)
    torch.testing.assert_close(w2, torch.from_numpy(w))
    X = _masks(f.n)
    torch.testing.assert_close(again.f.value(X), f.value(X))
    torch.testing.assert_close(again.value(X[:3], w2), problem.value(X[:3], w2))


def test_a_saved_instance_without_its_format_would_be_ambiguous(tmp_path):
    """The equal-length lists of the second function: the written key is what saves them."""
    f = _functions()[1]
    data = instance_dict(Problem(f, k=2), np.full(f.n, 0.5))
    del data["incidence_format"], data["num_targets"]
    with pytest.raises(InstanceError, match=r"^incidence_format: missing.*6 lists of 3"):
        load_instance(_write(tmp_path, data))


# --------------------------------------------------------------------- the docs page
def test_the_documented_examples_load(tmp_path, monkeypatch):
    text = DOCS_CLI.read_text()
    section = text[text.index("## Instance files"):]
    example = re.search(r"echo '(\{.*?\})' > instance.json", section, re.S)
    assert example is not None
    problem, w = load_instance(_write(tmp_path, json.loads(example.group(1))))
    assert (problem.f.n, problem.f.m, problem.k) == (3, 4, 2)
    code = re.search(r"```python\n(.*?)```", section, re.S)
    assert code is not None
    monkeypatch.chdir(tmp_path)
    exec(code.group(1), {})
    from_npz, w_npz = load_instance(tmp_path / "instance.npz")
    X = _masks(3)
    torch.testing.assert_close(from_npz.value(X, w_npz), problem.value(X, w))


# ---------------------------------------------------------------------- diffsub solve
def _solve(*args: str) -> Any:
    return CliRunner().invoke(cli, ["solve", *args])


def test_solve_selected_is_nested_like_x(tmp_path):
    data = {"function": "coverage", "incidence": [[0, 1], [1, 2, 3], [3]], "k": 2,
            "lam": 0.5, "w": [0.2, 0.9, 0.3]}
    single = _solve(str(_write(tmp_path, data, "one.json")), "--solver", "greedy")
    assert single.exit_code == 0, single.output
    res = json.loads(single.stdout)
    assert np.shape(res["x"]) == (3,)
    assert res["selected"] == [0, 1]  # one list for costs (n,)
    assert res["function"] == "WeightedCoverage(n=3, m=4, nnz=6)"
    assert isinstance(res["value"], float)
    data["w"] = [[0.2, 0.9, 0.3], [10.0, 10.0, 10.0], [0.2, 5.0, 0.3]]
    batch = _solve(str(_write(tmp_path, data, "batch.json")), "--solver", "greedy")
    assert batch.exit_code == 0, batch.output
    res = json.loads(batch.stdout)
    assert np.shape(res["x"]) == (3, 3) and len(res["value"]) == 3
    assert res["selected"] == [[0, 1], [], [0, 2]]  # one list per row of (B, n)


def test_solve_unknown_solver_names_the_option(tmp_path):
    path = _write(tmp_path, _coverage(incidence_format="matrix"))
    out = _solve(str(path), "--solver", "foo")
    assert out.exit_code == 2
    assert "--solver: unknown solver 'foo'; choose from " + ", ".join(available()) in out.output


def test_solve_refuses_the_reported_file_with_a_usage_error(tmp_path):
    out = _solve(str(_write(tmp_path, _coverage())))
    assert out.exit_code == 2 and out.stdout == ""
    assert "incidence_format: missing" in out.output and "12 x 100 matrix" in out.output
    fixed = _solve(str(_write(tmp_path, _coverage(incidence_format="matrix"))))
    assert fixed.exit_code == 0, fixed.output
    assert json.loads(fixed.stdout)["function"].startswith("WeightedCoverage(n=12, m=100,")


# ------------------------------------------------------------- partition matroid
GROUPS = [0, 0, 0, 1, 1, 2]


def _grouped(**changes: Any) -> dict[str, Any]:
    """Six elements over seven targets in three groups (capacities 1, 2, 1): without the
    groups, csg takes three elements of group 0."""
    data: dict[str, Any] = {"function": "coverage", "incidence": [[0], [1], [2], [3], [4],
                                                                  [5, 6]],
                            "weights": [5.0, 4.0, 3.0, 6.0, 2.0, 1.0, 1.5], "lam": 1.0,
                            "w": [[0.5] * 6, [0.1, 3.0, 0.1, 0.1, 0.1, 0.1]],
                            "groups": GROUPS, "capacity": [1, 2, 1]}
    data.update(changes)
    return {k: v for k, v in data.items() if v is not None}


def test_groups_and_capacity_reach_the_problem(tmp_path):
    problem, _ = load_instance(_write(tmp_path, _grouped()))
    assert problem.has_groups and problem.groups.tolist() == GROUPS
    assert problem.capacity.tolist() == [1, 2, 1]
    assert problem.k == 4  # k left out: the sum of the capacities
    problem, _ = load_instance(_write(tmp_path, _grouped(capacity=2, k=3)))
    assert problem.capacity.tolist() == [2, 2, 2] and problem.k == 3
    problem, _ = load_instance(_write(tmp_path, _grouped(capacity=None)))
    assert problem.capacity.tolist() == [1, 1, 1]  # Problem's default
    path = tmp_path / "grouped.npz"
    data = _grouped()
    np.savez(path, **{key: np.asarray(v) for key, v in data.items()
                      if key not in ("incidence", "weights", "capacity")},
             incidence=np.arange(6)[:, None], incidence_format=np.array("lists"),
             capacity=np.array(2))
    problem, _ = load_instance(path)
    assert problem.groups.tolist() == GROUPS and problem.capacity.tolist() == [2, 2, 2]


def test_grouped_instance_solved_by_csg_from_a_file_equals_the_direct_call(tmp_path):
    from solvers import get, make

    if not get("csg").supports_groups:
        pytest.skip("csg does not declare supports_groups yet (issue 18, another change)")
    data = _grouped()
    out = _solve(str(_write(tmp_path, data)), "--solver", "csg")
    assert out.exit_code == 0, out.output
    res = json.loads(out.stdout)
    f = WeightedCoverage(data["incidence"], data["weights"], num_targets=7)
    problem = Problem(f, lam=1.0, groups=GROUPS, capacity=[1, 2, 1])
    w = torch.tensor(data["w"], dtype=torch.float64)
    solver = make("csg", problem)
    solver.eval()
    with torch.no_grad():
        x = solver(w)
    assert res["x"] == x.tolist() and res["k"] == 4
    assert res["selected"] == [row.nonzero().flatten().tolist() for row in x]
    assert bool(problem.is_feasible(torch.tensor(res["x"], dtype=torch.float64)).all())
    # The groups bind: the same costs without them overfill group 0.
    free = make("csg", Problem(f, k=4, lam=1.0))(w)
    assert not bool(problem.is_feasible(free).all())


def test_solve_with_a_solver_without_groups_is_a_usage_error(tmp_path, monkeypatch):
    from solvers import get

    # Issue 18 gives every shipped solver groups; pretend one has not got them.
    monkeypatch.setattr(get("greedy"), "supports_groups", False)
    out = _solve(str(_write(tmp_path, _grouped())), "--solver", "greedy")
    assert out.exit_code == 2 and out.stdout == ""
    assert isinstance(out.exception, SystemExit)  # a usage error, not a traceback
    assert "greedy: does not support the partition-matroid constraint" in out.output
    # Without groups the same solver runs.
    plain = _solve(str(_write(tmp_path, _grouped(groups=None, capacity=None, k=2))),
                   "--solver", "greedy")
    assert plain.exit_code == 0, plain.output


BAD_GROUPS: list[tuple[str, dict[str, Any], str]] = [
    ("groups too short", {"groups": [0, 0, 1, 1, 2]},
     r"^groups: expected one group id per element, shape \(6,\), got \(5,\)"),
    ("negative group id", {"groups": [0, 0, -1, 1, 1, 2]}, r"^groups: expected ids 0\.\.G-1"),
    ("unused group id", {"groups": [0, 0, 0, 1, 1, 3], "capacity": 1},
     r"^groups: ids must be 0\.\.G-1 with every id used; no element in group\(s\) \[2\]"),
    ("float group ids", {"groups": [0, 0, 0.5, 1, 1, 2]}, r"^groups: expected .*integers"),
    ("bool group ids", {"groups": [0, 0, True, 1, 1, 2]},
     r"^groups: expected integers, found the boolean True \(entry 2\)"),
    ("string groups", {"groups": "robots"}, r"^groups: expected .*integers"),
    ("nested groups", {"groups": [[0, 0, 0], [1, 1, 2]]}, r"^groups: expected .*got shape"),
    ("negative capacity", {"capacity": [1, -2, 1]}, r"^capacity: must be >= 0, got -2"),
    ("capacity of the wrong length", {"capacity": [1, 2]},
     r"^capacity: expected one capacity per group, shape \(3,\), got \(2,\)"),
    ("float capacity", {"capacity": 1.5}, r"^capacity: expected an int >= 0"),
    ("bool capacity", {"capacity": True}, r"^capacity: expected integers, found the boolean"),
    ("bool in capacity", {"capacity": [1, False, 1]},
     r"^capacity: expected integers, found the boolean False \(entry 1\)"),
    ("capacity without groups", {"groups": None, "k": 2},
     r"^capacity: only with groups"),
    ("k still checked", {"k": -1}, r"^k: must be an int >= 0"),
]


@pytest.mark.parametrize(("changes", "pattern"), [c[1:] for c in BAD_GROUPS],
                         ids=[c[0] for c in BAD_GROUPS])
def test_bad_groups_and_capacity_name_the_key(tmp_path, changes, pattern):
    path = _write(tmp_path, _grouped(**changes))
    with pytest.raises(InstanceError, match=pattern):
        load_instance(path)
    out = _solve(str(path), "--solver", "csg")
    assert out.exit_code == 2 and re.search(pattern[1:], out.output), out.output


def test_instance_dict_round_trips_groups(tmp_path):
    f = _functions()[0]
    groups = np.arange(f.n) % 4
    problem = Problem(f, k=3, lam=0.5, groups=groups, capacity=[1, 2, 1, 1])
    data = instance_dict(problem, np.full(f.n, 0.3))
    assert data["groups"] == groups.tolist() and data["capacity"] == [1, 2, 1, 1]
    again, _ = load_instance(_write(tmp_path, data))
    assert again.groups.tolist() == groups.tolist()
    assert again.capacity.tolist() == [1, 2, 1, 1] and again.k == 3
    assert "groups" not in instance_dict(Problem(f, k=3), np.full(f.n, 0.3))


def test_the_documented_grouped_example_loads(tmp_path):
    section = DOCS_CLI.read_text()
    section = section[section.index("## Instance files"):]
    example = re.search(r"echo '(\{[^']*\})' > robots.json", section, re.S)
    assert example is not None
    problem, w = load_instance(_write(tmp_path, json.loads(example.group(1))))
    assert problem.has_groups and problem.k == problem.capacity.sum()
    assert w.shape == (problem.n,)
