"""Reliability: bad inputs across the public API fail early, clearly and in our code.

Each case must raise ``ValueError`` or ``TypeError`` whose message names the offending
argument, raised from diffsub's own code (not from deep inside torch, numpy or cvxpy),
and never produce NaN or hang.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from comparisons.learning.data import make_cost_map, make_dataset
from comparisons.learning.metrics import evaluate
from comparisons.learning.models import make_model
from comparisons.learning.scenarios import make_scenario
from comparisons.learning.training import train
from comparisons.tooling.config import ConfigError, load_config
from comparisons.tooling.instances import InstanceError, load_instance
from relax import (
    FacilityLocation,
    MonteCarlo,
    ProbabilisticCoverage,
    TabularFunction,
    WeightedCoverage,
    is_submodular,
)
from solvers import Problem, make

A = np.array([[1, 0, 1], [0, 1, 1]])
COV = WeightedCoverage(A)
PROB = Problem(COV, k=1, lam=1.0)
W = torch.tensor([0.5, 0.5], dtype=torch.float64)


def _nan_w() -> None:
    make("csg", PROB)(torch.tensor([float("nan"), 0.0]))


def _inf_w() -> None:
    make("dcsg", PROB)(torch.tensor([float("inf"), 0.0]))


def _tiny_setting() -> tuple[Problem, Any]:
    problem = Problem(make_scenario(n=4, grid=4, seed=0).f, k=2)
    return problem, make_cost_map(problem, d=2, seed=0, calibration_samples=50)


def _write(tmp: Path, name: str, text: str | bytes) -> Path:
    path = tmp / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _instance_json(tmp: Path, **changes: Any) -> Path:
    inst = {"function": "coverage", "incidence": [[0], [1]], "k": 1, "w": [0.1, 0.2]}
    inst.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del inst[key]
    return _write(tmp, "inst.json", json.dumps(inst))


# (id, callable(tmp_path), expected exception, the argument named in the message)
CASES: list[tuple[str, Callable[[Path], Any], type, str]] = [
    ("incidence not 0/1", lambda t: WeightedCoverage(np.array([[0, 2]])), ValueError,
     "incidence"),
    ("incidence not numeric", lambda t: WeightedCoverage(np.array([["a"]])), TypeError,
     "incidence"),
    ("incidence 3-D", lambda t: WeightedCoverage(np.ones((2, 2, 2))), ValueError, "incidence"),
    ("empty ground set", lambda t: WeightedCoverage(np.zeros((0, 4))), ValueError,
     "incidence"),
    ("negative weights", lambda t: WeightedCoverage(A, [1, -1, 1]), ValueError, "weights"),
    ("NaN weights", lambda t: WeightedCoverage(A, [1, np.nan, 1]), ValueError, "weights"),
    ("inf weights", lambda t: ProbabilisticCoverage(A * 0.5, [1, np.inf, 1]), ValueError,
     "weights"),
    ("weights wrong length", lambda t: WeightedCoverage(A, [1, 1]), ValueError, "weights"),
    ("probability > 1", lambda t: ProbabilisticCoverage([[0.5, 1.5]]), ValueError, "probs"),
    ("probability < 0", lambda t: ProbabilisticCoverage([[-0.1, 0.5]]), ValueError, "probs"),
    ("NaN probability", lambda t: ProbabilisticCoverage([[np.nan, 0.5]]), ValueError, "probs"),
    ("negative similarity", lambda t: FacilityLocation([[1.0, -2.0]]), ValueError,
     "similarity"),
    ("table wrong length", lambda t: TabularFunction([0, 1, 2]), ValueError, "values"),
    ("table of one entry", lambda t: TabularFunction([0]), ValueError, "values"),
    ("f(empty) != 0", lambda t: TabularFunction([1, 2, 3, 4]), ValueError, "values"),
    ("table too large", lambda t: TabularFunction(np.zeros(1 << 21)), ValueError, "values"),
    ("mask wrong last dim", lambda t: COV.value(torch.ones(3)), ValueError, "mask"),
    ("mask not 0/1", lambda t: COV.value(torch.tensor([0.5, 1.0])), ValueError, "mask"),
    ("x outside [0,1]", lambda t: COV.multilinear(torch.tensor([1.5, 0.0])), ValueError, "x"),
    ("x NaN", lambda t: COV.gains(torch.tensor([float("nan"), 0.0])), ValueError, "x"),
    ("x wrong last dim", lambda t: COV.gains(torch.zeros(2, 5)), ValueError, "x"),
    ("x not a tensor", lambda t: COV.multilinear("0.5"), TypeError, "x"),
    ("k < 0", lambda t: Problem(COV, k=-1), ValueError, "k"),
    ("k not an int", lambda t: Problem(COV, k=2.5), TypeError, "k"),
    ("lam < 0", lambda t: Problem(COV, k=1, lam=-1.0), ValueError, "lam"),
    ("lam inf", lambda t: Problem(COV, k=1, lam=float("inf")), ValueError, "lam"),
    ("f not a set function", lambda t: Problem(lambda s: 0, k=1), TypeError, "f"),
    ("unknown solver", lambda t: make("simplex", PROB), ValueError, "name"),
    ("tau = 0", lambda t: make("dcsg", PROB, tau=0.0), ValueError, "tau"),
    ("tau < 0", lambda t: make("dcsg", PROB, tau=-1.0), ValueError, "tau"),
    ("tau wrong type", lambda t: make("dcsg", PROB, tau="hot"), TypeError, "tau"),
    ("unknown option", lambda t: make("dcsg", PROB, temperature=1.0), TypeError,
     "temperature"),
    ("samples = 0", lambda t: make("perturbed", PROB, samples=0), ValueError, "samples"),
    ("sigma NaN", lambda t: make("perturbed", PROB, sigma=float("nan")), ValueError, "sigma"),
    ("w NaN", lambda t: _nan_w(), ValueError, "w"),
    ("w inf", lambda t: _inf_w(), ValueError, "w"),
    ("w wrong shape", lambda t: make("csg", PROB)(torch.ones(3)), ValueError, "w"),
    ("w integer dtype", lambda t: make("csg", PROB)(torch.ones(2, dtype=torch.int64)),
     TypeError, "w"),
    ("w a list", lambda t: make("dcsg", PROB)([0.1, 0.2]), TypeError, "w"),
    ("lp without relaxation", lambda t: make("lp", Problem(TabularFunction([0, 1, 1, 1]), k=1)),
     ValueError, "lp_relaxation"),
    ("concave without relaxation", lambda t: make("concave", PROB), ValueError,
     "concave_relaxation"),
    ("exact on n > 25", lambda t: make("exact", Problem(WeightedCoverage(np.eye(26)), k=2)),
     ValueError, "problem"),
    ("MonteCarlo samples", lambda t: MonteCarlo(COV, samples=0), ValueError, "samples"),
    ("MonteCarlo f", lambda t: MonteCarlo("f"), TypeError, "f"),
    ("is_submodular n > 16", lambda t: is_submodular(WeightedCoverage(np.eye(17))),
     ValueError, "n"),
    ("scenario kind", lambda t: make_scenario("maze"), ValueError, "kind"),
    ("cost noise >= 1", lambda t: make_cost_map(PROB, noise=1.0), ValueError, "noise"),
    ("n_train = 0", lambda t: make_dataset(_tiny_setting()[1], 0), ValueError, "n_train"),
    ("model name", lambda t: make_model("rnn", 2, 2), ValueError, "model"),
    ("training loss", lambda t: train(make_model("linear", 2, 4),
                                      make_dataset(_tiny_setting()[1], 4, 4, 4),
                                      _tiny_setting()[0], "hinge"), ValueError, "loss"),
    ("regret shapes", lambda t: evaluate(PROB, torch.ones(3, 2), torch.ones(2, 2)), ValueError,
     "mu"),
    ("unknown deciding rule", lambda t: evaluate(PROB, torch.ones(2, 2), torch.ones(2, 2),
                                                 decide_rule="lp"), ValueError, "decide"),
    ("config unknown key", lambda t: load_config(_write(t, "c.toml", "colour = 1\n")),
     ConfigError, "colour"),
    ("config wrong type", lambda t: load_config(_write(t, "c.toml", "n_train = 'many'\n")),
     ConfigError, "n_train"),
    ("config malformed TOML", lambda t: load_config(_write(t, "c.toml", "seed = [\n")),
     ConfigError, "TOML"),
    ("config unknown solver", lambda t: load_config(None, {"solver": "nope"}), ConfigError,
     "solver"),
    ("config bad solver option", lambda t: load_config(
        _write(t, "c.toml", "[solver_options.dcsg]\ntau = 'x'\n")), ConfigError, "tau"),
    ("instance malformed JSON", lambda t: load_instance(_write(t, "i.json", "{oops")),
     InstanceError, "JSON"),
    ("instance missing k", lambda t: load_instance(_instance_json(t, k=None)), InstanceError,
     "k"),
    ("instance bad function", lambda t: load_instance(_instance_json(t, function="maze")),
     InstanceError, "function"),
    ("instance NaN costs", lambda t: load_instance(_instance_json(t, w=[0.1, "nan"])),
     InstanceError, "w"),
    ("instance corrupt npz", lambda t: load_instance(_write(t, "i.npz", b"PK\x03\x04junk")),
     InstanceError, "npz"),
    ("instance pickled npz", lambda t: load_instance(_pickled_npz(t)), InstanceError,
     "pickle"),
    ("instance wrong suffix", lambda t: load_instance(_write(t, "i.pkl", b"")), InstanceError,
     "instance"),
]


def _pickled_npz(tmp: Path) -> Path:
    path = tmp / "evil.npz"
    np.savez(path, function=np.array("coverage"), incidence=np.array([{"x": 1}], dtype=object))
    return path


def test_at_least_thirty_cases() -> None:
    assert len(CASES) >= 30


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_a_clear_error_from_our_code(case: tuple, tmp_path: Path) -> None:
    _, call, expected, argument = case
    with pytest.raises(expected) as info:
        call(tmp_path)
    assert issubclass(info.type, ValueError | TypeError)
    assert argument in str(info.value), str(info.value)
    # Raised by diffsub itself, not from deep inside a dependency.
    origin = Path(str(info.traceback[-1].path)).resolve()
    package = origin.relative_to(Path(__file__).resolve().parents[1]).parts[0]
    assert package in {"relax", "solvers", "comparisons"}, origin


def test_pickle_payload_in_npz_is_refused_not_executed(tmp_path: Path) -> None:
    """An object array that would run code when unpickled is refused before unpickling."""
    marker = tmp_path / "executed"

    class Payload:
        def __reduce__(self) -> tuple:
            return (Path.touch, (marker,))

    path = tmp_path / "payload.npz"
    np.savez(path, function=np.array("coverage"), incidence=np.array([Payload()],
                                                                     dtype=object))
    with pytest.raises(InstanceError, match="pickle"):
        load_instance(path)
    assert not marker.exists()
    # Sanity: the payload is real (unpickling it would have created the marker).
    pickle.loads(pickle.dumps(Payload()))
    assert marker.exists()


def test_numerics_at_the_edges_stay_finite() -> None:
    # Every x_i = 1 and p = 1 (exclusive products, no division).
    probs = np.array([[1.0, 0.5, 0.0], [1.0, 1.0, 0.3]])
    f = ProbabilisticCoverage(probs)
    x = torch.ones(2, dtype=torch.float64, requires_grad=True)
    gains = f.gains(x)
    (f.multilinear(x) + gains.sum()).backward()
    assert torch.isfinite(gains).all() and torch.isfinite(x.grad).all()
    for dtype in (torch.float16, torch.bfloat16):
        w = torch.tensor([0.3, 0.2], dtype=dtype)
        for name in ("csg", "dcsg", "perturbed", "smoothed-greedy", "dbb"):
            out = make(name, Problem(f, k=2), seed=0)(w) if name not in ("csg", "dbb") \
                else make(name, Problem(f, k=2))(w)
            assert out.dtype == dtype and torch.isfinite(out).all(), name


def test_same_seed_gives_bitwise_identical_cells() -> None:
    from comparisons.learning.experiments import e3_cell

    kwargs = {"n_train": 20, "n_val": 20, "n_test": 30, "epochs": 2, "n": 5, "k": 2, "d": 3,
              "solver": "dcsg", "seed": 3}
    a, b = e3_cell(**kwargs), e3_cell(**kwargs)
    keys = ["regret", "seed_regret", "value", "abs_regret", "mse", "n_excluded",
            "best_epoch", "best_val_value"]
    assert [a[k] for k in keys] == [b[k] for k in keys]
    c = e3_cell(**{**kwargs, "seed": 4})
    assert [a[k] for k in keys] != [c[k] for k in keys]
