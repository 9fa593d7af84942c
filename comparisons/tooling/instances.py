"""One problem instance as JSON or ``.npz`` (never pickle): read for ``diffsub solve``,
written for saved predictions (:func:`instance_dict`).

Keys (JSON object or ``.npz`` arrays):

* ``function``: ``"coverage"``, ``"probabilistic"``, ``"facility"`` or ``"tabular"``;
* the function's data: ``incidence`` (0/1 matrix or index lists) and optional
  ``weights`` for coverage, ``probs`` and optional ``weights`` for probabilistic,
  ``similarity`` for facility, ``values`` (2^n numbers) for tabular;
* ``k`` (int), optional ``lam`` (default 1.0), and ``w``: costs ``(n,)`` or ``(B, n)``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from relax import (
    FacilityLocation,
    ProbabilisticCoverage,
    SetFunction,
    TabularFunction,
    WeightedCoverage,
)
from solvers import Problem

__all__ = ["InstanceError", "instance_dict", "load_instance"]

_FUNCTIONS = {"coverage": ("incidence", True), "probabilistic": ("probs", True),
              "facility": ("similarity", False), "tabular": ("values", False)}


class InstanceError(ValueError):
    """An instance file is unreadable or malformed; the message names the key."""


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InstanceError(f"instance: no such file {str(path)!r}")
    if path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InstanceError(f"instance: {path.name} is not valid JSON ({err})") from None
        if not isinstance(data, dict):
            raise InstanceError("instance: the JSON top level must be an object")
        return data
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                return {key: npz[key] for key in npz.files}
        except ValueError as err:  # object arrays need pickle: refused
            raise InstanceError(f"instance: {path.name} holds pickled objects, which are "
                                f"refused ({err})") from None
        except (OSError, zipfile.BadZipFile) as err:
            raise InstanceError(f"instance: {path.name} is not a valid .npz ({err})") from None
    raise InstanceError(f"instance: expected a .json or .npz file, got {path.name!r}")


def _scalar(data: dict[str, Any], key: str, tp: type, default: Any = None) -> Any:
    if key not in data:
        if default is None:
            raise InstanceError(f"{key}: missing from the instance")
        return default
    value = data[key]
    if isinstance(value, np.ndarray):
        if value.ndim != 0:
            raise InstanceError(f"{key}: expected a scalar, got an array of shape {value.shape}")
        value = value.item()
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, tp):
        raise InstanceError(f"{key}: expected {tp.__name__}, got {type(value).__name__}")
    return value


def load_instance(path: str | Path) -> tuple[Problem, torch.Tensor]:
    """``(problem, w)`` from an instance file; ``w`` is float64."""
    data = _read(Path(path))
    kind = _scalar(data, "function", str)
    if kind not in _FUNCTIONS:
        raise InstanceError(f"function: expected one of {', '.join(_FUNCTIONS)}, got {kind!r}")
    key, weighted = _FUNCTIONS[kind]
    if key not in data:
        raise InstanceError(f"{key}: missing; a {kind} instance needs it")
    unknown = set(data) - {"function", key, "weights", "k", "lam", "w"}
    if unknown:
        raise InstanceError(f"instance: unknown key(s) {', '.join(sorted(unknown))}")
    if "weights" in data and not weighted:
        raise InstanceError(f"weights: a {kind} instance takes no weights")
    matrix = data[key]
    if isinstance(matrix, list) and kind in ("probabilistic", "facility"):
        matrix = np.asarray(matrix, dtype=np.float64)
    f: SetFunction
    try:
        if kind == "coverage":
            f = WeightedCoverage(matrix, data.get("weights"))
        elif kind == "probabilistic":
            f = ProbabilisticCoverage(matrix, data.get("weights"))
        elif kind == "facility":
            f = FacilityLocation(matrix)
        else:
            f = TabularFunction(matrix)
        problem = Problem(f, k=_scalar(data, "k", int), lam=_scalar(data, "lam", float, 1.0))
    except (TypeError, ValueError) as err:
        if isinstance(err, InstanceError):
            raise
        raise InstanceError(str(err)) from None
    if "w" not in data:
        raise InstanceError("w: missing; the instance needs costs")
    try:
        w = torch.as_tensor(np.asarray(data["w"], dtype=np.float64))
    except (TypeError, ValueError):
        raise InstanceError("w: expected numbers of shape (n,) or (B, n)") from None
    try:
        problem.check_costs(w)
    except (TypeError, ValueError) as err:
        raise InstanceError(str(err)) from None
    return problem, w


def instance_dict(problem: Problem, w: torch.Tensor | np.ndarray) -> dict[str, Any]:
    """The instance-file keys of ``(problem, w)`` as JSON-ready values (the inverse of
    :func:`load_instance`, for weighted and probabilistic coverage and facility location)."""
    f = problem.f
    out: dict[str, Any]
    if isinstance(f, WeightedCoverage):
        csr = f.matrix()
        # Index lists imply m = largest index + 1: targets past it are covered by no
        # element and add nothing to f, so their weights are left out.
        m = int(csr.indices.max()) + 1 if csr.nnz else 0
        out = {"function": "coverage",
               "incidence": [csr.indices[csr.indptr[i]:csr.indptr[i + 1]].tolist()
                             for i in range(f.n)],
               "weights": f.weights[:m].tolist()}
    elif isinstance(f, ProbabilisticCoverage):
        out = {"function": "probabilistic", "probs": f.matrix().toarray().tolist(),
               "weights": f.weights.tolist()}
    elif isinstance(f, FacilityLocation):
        out = {"function": "facility", "similarity": f.matrix().toarray().tolist()}
    else:
        raise TypeError(f"problem: no instance format for {type(f).__name__}")
    out.update(k=int(problem.k), lam=float(problem.lam),
               w=np.asarray(torch.as_tensor(w, dtype=torch.float64)).tolist())
    return out
