"""One problem instance as JSON or ``.npz`` (never pickle): read for ``diffsub solve``,
written for saved predictions (:func:`instance_dict`). The format is documented once, in
the command-line guide's "Instance files" section.

Keys (JSON object or ``.npz`` arrays):

* ``function``: ``"coverage"``, ``"probabilistic"``, ``"facility"`` or ``"tabular"``;
* coverage: ``incidence``, ``incidence_format`` (``"matrix"``: an ``(n, m)`` 0/1 matrix;
  ``"lists"``: ``incidence[i]`` = the target indices element ``i`` covers), optional
  ``num_targets`` (lists only: ``m``, for trailing targets covered by nobody) and optional
  ``weights`` (``(m,)``). ``incidence_format`` may be left out only where one reading is
  possible: rows of different lengths are lists, float or bool entries a matrix (so a 2-D
  ``.npz`` array of a float or bool dtype); equal-length rows of integers need it;
* probabilistic: ``probs`` (an ``(n, m)`` matrix) and optional ``weights``;
* facility: ``similarity`` (an ``(n, m)`` matrix); tabular: ``values`` (2^n numbers);
* ``k`` (int), optional ``lam`` (default 1.0), and ``w``: costs ``(n,)`` or ``(B, n)``;
* optional partition matroid: ``groups`` (one int group id ``0..G-1`` per element) and
  ``capacity`` (an int for every group, or one int per group; default 1), passed to
  :class:`~solvers.Problem`; with ``groups``, ``k`` may be left out (the sum of the
  capacities).

A malformed file is an :class:`InstanceError` (a ``ValueError``) naming the key.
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
# Coverage only: how ``incidence`` is laid out, and m for index lists.
_LAYOUT_KEYS = ("incidence_format", "num_targets")
_FORMATS = ("matrix", "lists")
# The optional partition matroid (solvers.Problem's groups and capacity).
_PARTITION_KEYS = ("groups", "capacity")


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


def load_instance(path: str | Path, costs: bool = True) -> tuple[Problem, torch.Tensor | None]:
    """``(problem, w)`` from an instance file; ``w`` is float64. With ``costs=False``
    (``diffsub compare``, whose costs come from a data file) ``w`` is optional and
    ``None`` where absent."""
    data = _read(Path(path))
    kind = _scalar(data, "function", str)
    if kind not in _FUNCTIONS:
        raise InstanceError(f"function: expected one of {', '.join(_FUNCTIONS)}, got {kind!r}")
    key, weighted = _FUNCTIONS[kind]
    if key not in data:
        raise InstanceError(f"{key}: missing; a {kind} instance needs it")
    unknown = set(data) - {"function", key, "weights", "k", "lam", "w", *_LAYOUT_KEYS,
                           *_PARTITION_KEYS}
    if unknown:
        raise InstanceError(f"instance: unknown key(s) {', '.join(sorted(unknown))}")
    if "weights" in data and not weighted:
        raise InstanceError(f"weights: a {kind} instance takes no weights")
    for extra in _LAYOUT_KEYS:
        if extra in data and kind != "coverage":
            raise InstanceError(f'{extra}: only for function = "coverage"; a {kind} '
                                f"instance's {key} is always a matrix")
    if "capacity" in data and "groups" not in data:
        raise InstanceError("capacity: only with groups (the partition matroid: one group id "
                            "per element)")
    # The scalars and the costs first: a file with several faults reports the simple one.
    k = _scalar(data, "k", int) if "k" in data or "groups" not in data else None
    lam = _scalar(data, "lam", float, 1.0)
    groups = _int_entries(data, "groups")
    capacity = _int_entries(data, "capacity", 1)
    w = _costs(data) if costs or "w" in data else None
    f: SetFunction
    try:
        if kind == "coverage":
            f = _coverage(data)
        elif kind == "probabilistic":
            f = ProbabilisticCoverage(_matrix(data[key], key), data.get("weights"))
        elif kind == "facility":
            f = FacilityLocation(_matrix(data[key], key))
        else:
            f = TabularFunction(data[key])
        problem = _problem(f, k, lam, groups, capacity)
        if w is not None:
            problem.check_costs(w)
    except (TypeError, ValueError) as err:
        if isinstance(err, InstanceError):
            raise
        raise InstanceError(str(err)) from None
    return problem, w


def _int_entries(data: dict[str, Any], key: str, default: Any = None) -> Any:
    """``groups`` or ``capacity`` as read: an int, a list or array of ints, or ``default``
    when absent. JSON booleans, which numpy would read as 0 and 1, are refused here; every
    other check is :class:`~solvers.Problem`'s."""
    if key not in data:
        return default
    value = data[key]
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    entries = value if isinstance(value, list) else [value]
    for i, v in enumerate(entries):
        if isinstance(v, bool | np.bool_):
            where = f" (entry {i})" if isinstance(value, list) else ""
            raise InstanceError(f"{key}: expected integers, found the boolean {v!r}{where}")
    return value


def _problem(f: SetFunction, k: int | None, lam: float, groups: Any, capacity: Any
             ) -> Problem:
    """``Problem(f, ...)``; its errors name ``k``, ``lam``, ``groups`` or ``capacity``, and
    one that does not is given the key it came from."""
    try:
        return Problem(f, k=k, lam=lam, groups=groups, capacity=capacity)
    except (TypeError, ValueError) as err:
        text = str(err)
        if text.split(":", 1)[0] in {"k", "lam", *_PARTITION_KEYS}:
            raise InstanceError(text) from None
        key = "groups" if groups is not None else "k"
        raise InstanceError(f"{key}: {text}") from None


def _costs(data: dict[str, Any]) -> torch.Tensor:
    if "w" not in data:
        raise InstanceError("w: missing; the instance needs costs")
    try:
        w = np.asarray(data["w"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InstanceError("w: expected numbers of shape (n,) or (B, n)") from None
    if w.ndim not in (1, 2):
        raise InstanceError(f"w: expected costs of shape (n,) or (B, n), got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise InstanceError("w: must be finite, found NaN or infinity")
    return torch.as_tensor(w)


def _number_kind(value: Any) -> str | None:
    """``"bool"``, ``"int"``, ``"float"``, or None for anything else (JSON values)."""
    if isinstance(value, bool | np.bool_):
        return "bool"
    if isinstance(value, int | np.integer):
        return "int"
    if isinstance(value, float | np.floating):
        return "float"
    return None


def _json_rows(value: Any, key: str) -> tuple[list[list[Any]], set[str]]:
    """The rows of a JSON list of lists, and the kinds of number they hold."""
    if not isinstance(value, list):
        raise InstanceError(f"{key}: expected a list of rows (JSON) or a 2-D array (.npz), "
                            f"got {type(value).__name__}")
    if not value:
        raise InstanceError(f"{key}: no rows; the ground set needs at least one element")
    kinds: set[str] = set()
    for i, row in enumerate(value):
        if not isinstance(row, list):
            raise InstanceError(f"{key}: row {i} is a {type(row).__name__}; expected a list "
                                f"of numbers")
        for v in row:
            kind = _number_kind(v)
            if kind is None:
                raise InstanceError(f"{key}: row {i} holds {v!r}; expected numbers")
            kinds.add(kind)
    return value, kinds


def _rectangular(rows: list[list[Any]], key: str, why: str = "") -> np.ndarray:
    lengths = [len(r) for r in rows]
    if len(set(lengths)) > 1:
        other = next(i for i, length in enumerate(lengths) if length != lengths[0])
        raise InstanceError(f"{key}: a matrix{why} needs rows of one length, but row 0 has "
                            f"{lengths[0]} entries and row {other} {lengths[other]}")
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), lengths[0])


def _matrix(value: Any, key: str) -> np.ndarray:
    """A probability or similarity matrix: an ``.npz`` array, or JSON rows of numbers."""
    if isinstance(value, np.ndarray):
        return value
    return _rectangular(_json_rows(value, key)[0], key)


def _coverage(data: dict[str, Any]) -> WeightedCoverage:
    """The coverage function of ``incidence`` read the one way ``incidence_format`` says
    (or the only way it can be read), handed to WeightedCoverage in a form that it too
    reads that way: a float array for a matrix, index lists with ``num_targets``."""
    fmt = None
    if "incidence_format" in data:
        fmt = _scalar(data, "incidence_format", str)
        if fmt not in _FORMATS:
            raise InstanceError(f'incidence_format: expected "matrix" or "lists", got {fmt!r}')
    num_targets = None
    if "num_targets" in data:
        num_targets = _scalar(data, "num_targets", int)
        if num_targets < 0:
            raise InstanceError(f"num_targets: expected a count >= 0, got {num_targets}")
    value = data["incidence"]
    if isinstance(value, np.ndarray):
        if value.ndim != 2:
            raise InstanceError(f"incidence: expected a 2-D array (an n x m matrix, or n rows "
                                f"of target indices), got shape {value.shape}")
        if value.dtype == bool:
            kinds = {"bool"}
        elif np.issubdtype(value.dtype, np.integer):
            kinds = {"int"}
        elif np.issubdtype(value.dtype, np.floating):
            kinds = {"float"}
        else:
            raise InstanceError(f"incidence: expected a numeric array, got dtype {value.dtype}")
        rows: Any = value
        n, widths = value.shape[0], {value.shape[1]}
        if n == 0:
            raise InstanceError("incidence: no rows; the ground set needs at least one element")
    else:
        rows, kinds = _json_rows(value, "incidence")
        n, widths = len(rows), {len(r) for r in rows}
    given = fmt is not None
    if fmt is None:
        if kinds - {"int"}:
            fmt = "matrix"  # target indices are integers
        elif len(widths) > 1 or widths == {0}:
            fmt = "lists"  # a matrix has rows of one length
        else:
            width = widths.pop()
            raise InstanceError(
                f"incidence_format: missing, and incidence reads two ways: as a {n} x {width} "
                f"matrix or as {n} lists of {width} target indices; give "
                f'incidence_format = "matrix" '
                f'(element i covers target u where incidence[i][u] = 1) or "lists" '
                f"(incidence[i] = the targets of element i)")
    if fmt == "matrix":
        if num_targets is not None:
            raise InstanceError('num_targets: only with incidence_format = "lists"; a matrix '
                                "has one column per target")
        matrix = (rows.astype(np.float64) if isinstance(rows, np.ndarray)
                  else _rectangular(rows, "incidence", ' (incidence_format = "matrix")' if given
                                    else " (non-integer entries: not index lists)"))
        other = matrix[(matrix != 0) & (matrix != 1)]
        if other.size:
            raise InstanceError(f'incidence: incidence_format = "matrix" needs 0/1 entries '
                                f"(1: element i covers target u), found {other[0]:g}")
        m = matrix.shape[1]
        f_input: Any = matrix
    else:
        lists = _index_lists(rows, kinds)
        top = max((int(r.max()) + 1 for r in lists if r.size), default=0)
        if num_targets is not None and num_targets < top:
            raise InstanceError(f"num_targets: {num_targets} targets, but incidence names "
                                f"target {top - 1} (indices run from 0 to num_targets - 1)")
        m = top if num_targets is None else num_targets
        f_input = lists
    weights = data.get("weights")
    if weights is not None:
        try:
            count = np.shape(weights)
        except ValueError:  # ragged nested lists
            raise InstanceError(f"weights: expected a list of m = {m} numbers") from None
        if len(count) != 1 or count[0] != m:
            hint = ""
            if fmt == "lists" and num_targets is None and len(count) == 1 and count[0] > m:
                hint = (f"; the largest target index is {m - 1}: give num_targets = "
                        f"{count[0]} if the last targets are covered by nobody")
            where = ("columns" if fmt == "matrix" else
                     "num_targets" if num_targets is not None else "largest target index + 1")
            raise InstanceError(f"weights: expected one weight per target, m = {m} ({where}), "
                                f"got shape {count}{hint}")
    if fmt == "lists":
        return WeightedCoverage(f_input, weights, num_targets=m)
    return WeightedCoverage(f_input, weights)


def _index_lists(rows: Any, kinds: set[str]) -> list[np.ndarray]:
    """``incidence_format = "lists"``: one 1-D int64 array of target indices per element."""
    if kinds - {"int"}:
        bad = "bool" if "bool" in kinds else "float"
        raise InstanceError(f'incidence: incidence_format = "lists" needs integer target '
                            f"indices, found {bad} entries")
    try:
        lists = [np.asarray(r, dtype=np.int64).reshape(-1) for r in rows]
    except OverflowError:
        raise InstanceError("incidence: a target index does not fit in 64 bits") from None
    for i, r in enumerate(lists):
        if r.size and r.min() < 0:
            raise InstanceError(f"incidence: row {i} holds target index {int(r.min())}; "
                                f'index lists (incidence_format = "lists") hold target '
                                f"indices 0 or more")
    return lists


def instance_dict(problem: Problem, w: torch.Tensor | np.ndarray) -> dict[str, Any]:
    """The instance-file keys of ``(problem, w)`` as JSON-ready values (the inverse of
    :func:`load_instance`, for weighted and probabilistic coverage and facility location),
    with ``groups`` and ``capacity`` where the problem has them."""
    f = problem.f
    out: dict[str, Any]
    if isinstance(f, WeightedCoverage):
        csr = f.matrix()
        # Index lists with num_targets: compact, and every target keeps its weight.
        out = {"function": "coverage", "incidence_format": "lists",
               "incidence": [csr.indices[csr.indptr[i]:csr.indptr[i + 1]].tolist()
                             for i in range(f.n)],
               "num_targets": int(f.m), "weights": f.weights.tolist()}
    elif isinstance(f, ProbabilisticCoverage):
        out = {"function": "probabilistic", "probs": f.matrix().toarray().tolist(),
               "weights": f.weights.tolist()}
    elif isinstance(f, FacilityLocation):
        out = {"function": "facility", "similarity": f.matrix().toarray().tolist()}
    else:
        raise TypeError(f"problem: no instance format for {type(f).__name__}")
    out.update(k=int(problem.k), lam=float(problem.lam),
               w=np.asarray(torch.as_tensor(w, dtype=torch.float64)).tolist())
    if problem.groups is not None and problem.capacity is not None:
        out.update(groups=problem.groups.tolist(), capacity=problem.capacity.tolist())
    return out
