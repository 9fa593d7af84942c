"""Confidence intervals over replicates, and paired differences between solvers.

A replicate is one (data seed, instance seed) pair: the same training, validation and
test data for every solver of a (model, n_train) group, so two solvers' regrets on a
replicate are paired and their difference cancels the data's share of the variance.

    mean +- t_{0.975, r-1} s / sqrt(r)       (Student's t interval, r replicates)

Reference: any statistics text; e.g. Wasserman, "All of Statistics", 2004, Section 7.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

__all__ = ["Interval", "group_rows", "mean_interval", "paired_difference", "replicate_of"]


@dataclass(frozen=True)
class Interval:
    """A mean with its 95% confidence interval over ``count`` replicates."""

    mean: float
    low: float
    high: float
    count: int

    @property
    def excludes_zero(self) -> bool:
        """Whether the interval lies strictly on one side of 0."""
        return self.count >= 2 and (self.low > 0 or self.high < 0)

    def format(self, digits: int = 3, mark: bool = False) -> str:
        """``mean [low, high]`` (``n/a`` when empty), ``*`` appended if marked and 0 is out."""
        if self.count == 0 or math.isnan(self.mean):
            return "n/a"
        if self.count < 2:
            return f"{self.mean:.{digits}f}"
        star = " *" if mark and self.excludes_zero else ""
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]{star}"


def mean_interval(values: Iterable[float], level: float = 0.95) -> Interval:
    """Mean and Student's-t confidence interval of ``values`` (NaNs and Nones dropped)."""
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if arr.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(arr.mean())
    if arr.size < 2:
        return Interval(mean, math.nan, math.nan, 1)
    half = float(stats.t.ppf(0.5 + level / 2, arr.size - 1) * arr.std(ddof=1)
                 / math.sqrt(arr.size))
    return Interval(mean, mean - half, mean + half, int(arr.size))


def replicate_of(row: dict[str, Any]) -> tuple[int, int]:
    """A row's replicate: ``(seed, instance_seed)``."""
    return int(row["seed"]), int(row.get("instance_seed") or 0)


def group_rows(rows: Iterable[dict[str, Any]], *keys: str
               ) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
    """Rows grouped by the values of ``keys`` (in first-seen order)."""
    out: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def paired_difference(rows: list[dict[str, Any]], solver: str, baseline: str = "mse",
                      metric: str = "regret") -> Interval:
    """Mean and 95% CI of ``metric(solver) - metric(baseline)`` over shared replicates.

    ``rows`` are one group's rows (same model and n_train); replicates where either
    solver has no row are left out.
    """
    by = {s: {replicate_of(r): r[metric] for r in rows if r["solver"] == s}
          for s in (solver, baseline)}
    shared = sorted(set(by[solver]) & set(by[baseline]))
    return mean_interval(by[solver][k] - by[baseline][k] for k in shared)
