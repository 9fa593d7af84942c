"""Multi-robot coverage scenarios: a task area of weighted cells and candidate routes.

The task area is a ``grid x grid`` field of cells with a smooth importance map (a few
Gaussian hot spots over a floor). Each of the ``n`` candidate routes is a robot's
self-avoiding-ish random walk of ``route_length`` steps from a random start; a route
*covers* the cells within Chebyshev distance ``radius`` of its path. Three task values:

* ``coverage``: :class:`~relax.WeightedCoverage` of the covered cells;
* ``probabilistic``: :class:`~relax.ProbabilisticCoverage`, detection probability
  ``p_max * exp(-d^2 / (2 sigma^2))`` at distance ``d`` from the path, 0 beyond
  ``2 * radius + 1``;
* ``facility``: :class:`~relax.FacilityLocation` with similarity ``a_u * exp(-d / sigma)``
  (service quality of the closest chosen route), 0 beyond ``2 * radius + 1``.

Reference: the seed's case study (energy-aware multi-robot coverage); Zhou et al.,
"Resilient active target tracking with multiple robots", 2018 (the coverage task value).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from relax import FacilityLocation, ProbabilisticCoverage, SetFunction, WeightedCoverage
from relax.validation import check_positive_int, check_real

__all__ = ["KINDS", "Scenario", "make_scenario"]

Kind = Literal["coverage", "probabilistic", "facility"]
KINDS: tuple[str, ...] = ("coverage", "probabilistic", "facility")

_MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])


@dataclass(frozen=True)
class Scenario:
    """A generated task area: the set function and the geometry behind it."""

    kind: str
    f: SetFunction
    cells: np.ndarray  # (m, 2) integer cell coordinates
    cell_weights: np.ndarray  # (m,)
    routes: tuple[np.ndarray, ...]  # n paths, each (route_length + 1, 2)
    grid: int

    @property
    def n(self) -> int:
        """Number of candidate routes."""
        return self.f.n


def _random_walk(rng: np.random.Generator, grid: int, length: int) -> np.ndarray:
    pos = rng.integers(0, grid, size=2)
    path = [pos.copy()]
    heading = rng.integers(0, 4)
    for _ in range(length):
        # Keep heading with probability 0.6 so routes sweep rather than dither.
        if rng.random() > 0.6:
            heading = rng.integers(0, 4)
        nxt = pos + _MOVES[heading]
        if not ((nxt >= 0) & (nxt < grid)).all():
            options = [h for h in range(4) if ((pos + _MOVES[h] >= 0) & (pos + _MOVES[h] < grid))
                       .all()]
            heading = options[rng.integers(0, len(options))]
            nxt = pos + _MOVES[heading]
        pos = nxt
        path.append(pos.copy())
    return np.asarray(path)


def _importance(rng: np.random.Generator, cells: np.ndarray, grid: int) -> np.ndarray:
    spots = rng.uniform(0, grid, size=(3, 2))
    width = grid / 4
    d2 = ((cells[:, None, :] - spots[None, :, :]) ** 2).sum(-1)
    field = 0.2 + np.exp(-d2 / (2 * width**2)).sum(-1)
    return field * (len(cells) / field.sum())  # mean weight 1


def make_scenario(kind: str = "coverage", n: int = 15, grid: int = 12, route_length: int = 10,
                  radius: int = 1, p_max: float = 0.9, seed: int = 0) -> Scenario:
    """Generate a reproducible scenario (same ``seed`` -> same scenario).

    Args:
        kind: ``"coverage"``, ``"probabilistic"`` or ``"facility"``.
        n: number of candidate routes (the seed uses 15).
        grid: side of the square task area in cells (``m = grid^2`` targets).
        route_length: steps per route.
        radius: sensing radius in cells (Chebyshev distance) for ``coverage``.
        p_max: detection probability on the path itself for ``probabilistic``.
        seed: random seed.
    """
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    n = check_positive_int(n, "n")
    grid = check_positive_int(grid, "grid", minimum=2)
    route_length = check_positive_int(route_length, "route_length")
    radius = check_positive_int(radius, "radius", minimum=0)
    p_max = check_real(p_max, "p_max", minimum=0.0)
    if p_max > 1:
        raise ValueError(f"p_max: must be a probability in [0, 1], got {p_max}")
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    cells = np.stack([xs.ravel(), ys.ravel()], -1)
    weights = _importance(rng, cells, grid)
    routes = tuple(_random_walk(rng, grid, route_length) for _ in range(n))
    # Chebyshev distance from every cell to every route's path: (n, m)
    dist = np.stack([np.abs(cells[:, None, :] - r[None, :, :]).max(-1).min(-1) for r in routes])
    if kind == "coverage":
        f: SetFunction = WeightedCoverage(dist <= radius, weights)
    elif kind == "probabilistic":
        sigma = radius + 0.5
        probs = p_max * np.exp(-(dist**2) / (2 * sigma**2)) * (dist <= 2 * radius + 1)
        f = ProbabilisticCoverage(probs, weights)
    else:
        sigma = radius + 1.0
        sim = weights[None, :] * np.exp(-dist / sigma) * (dist <= 2 * radius + 1)
        f = FacilityLocation(sim)
    return Scenario(kind=kind, f=f, cells=cells, cell_weights=weights, routes=routes, grid=grid)
