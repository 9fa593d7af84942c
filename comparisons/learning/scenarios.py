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

A fourth kind, ``multi-robot``, is the partition-matroid version: ``robots`` robots, each
with its own start cell (distinct, random) and its own ``routes_per_robot`` candidate
routes (random walks from that start), and each robot flies at most one of its own routes
(capacity 1). So ``n = robots x routes_per_robot``, the scenario's ``groups`` name each
route's robot, and the task value is ``coverage`` or ``probabilistic`` (``task_value``).

Reference: the seed's case study (energy-aware multi-robot coverage); Zhou et al.,
"Resilient active target tracking with multiple robots", 2018 (the coverage task value).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from relax import FacilityLocation, ProbabilisticCoverage, SetFunction, WeightedCoverage
from relax.validation import check_positive_int, check_real
from solvers import Problem

__all__ = ["KINDS", "MULTI_ROBOT", "TASK_VALUES", "Scenario", "make_scenario"]

Kind = Literal["coverage", "probabilistic", "facility", "multi-robot"]
MULTI_ROBOT = "multi-robot"
KINDS: tuple[str, ...] = ("coverage", "probabilistic", "facility", MULTI_ROBOT)
# The task values of the multi-robot kind (the other kinds are their own task value).
TASK_VALUES: tuple[str, ...] = ("coverage", "probabilistic")
DEFAULT_ROBOTS, DEFAULT_ROUTES_PER_ROBOT = 4, 5

_MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])


@dataclass(frozen=True)
class Scenario:
    """A generated task area: the set function, the geometry behind it and, for the
    ``multi-robot`` kind, the partition matroid (``groups``: each route's robot,
    ``capacity``: routes per robot, ``starts``: each robot's start cell)."""

    kind: str
    f: SetFunction
    cells: np.ndarray  # (m, 2) integer cell coordinates
    cell_weights: np.ndarray  # (m,)
    routes: tuple[np.ndarray, ...]  # n paths, each (route_length + 1, 2)
    grid: int
    groups: np.ndarray | None = None  # (n,) robot of each route, multi-robot only
    capacity: int | None = None  # routes each robot may fly, multi-robot only
    starts: np.ndarray | None = None  # (robots, 2) start cells, multi-robot only
    task_value: str | None = None  # multi-robot only: "coverage" or "probabilistic"

    @property
    def n(self) -> int:
        """Number of candidate routes."""
        return self.f.n

    @property
    def has_groups(self) -> bool:
        """Whether the scenario constrains the decision by a partition matroid."""
        return self.groups is not None

    @property
    def robots(self) -> int:
        """Number of robots (groups); 0 for the kinds without groups."""
        return 0 if self.groups is None else int(self.groups.max()) + 1

    def problem(self, k: int | None = None, lam: float = 1.0) -> Problem:
        """The decision problem on this scenario, its constraint included: at most ``k``
        routes, and with groups at most ``capacity`` per robot (``k = None``: the sum of
        the capacities, i.e. the robots, for ``multi-robot``)."""
        if self.groups is None:
            if k is None:
                raise ValueError(f"k: kind {self.kind!r} has no groups; give k")
            return Problem(self.f, k=k, lam=lam)
        return Problem(self.f, k=k, lam=lam, groups=self.groups, capacity=self.capacity)


def _random_walk(rng: np.random.Generator, grid: int, length: int,
                 start: np.ndarray | None = None) -> np.ndarray:
    pos = rng.integers(0, grid, size=2) if start is None else np.array(start)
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


def _task_function(value: str, dist: np.ndarray, weights: np.ndarray, radius: int,
                   p_max: float) -> SetFunction:
    """The task value over routes at Chebyshev distances ``dist`` ``(n, m)`` from cells."""
    if value == "coverage":
        return WeightedCoverage(dist <= radius, weights)
    if value == "probabilistic":
        sigma = radius + 0.5
        probs = p_max * np.exp(-(dist**2) / (2 * sigma**2)) * (dist <= 2 * radius + 1)
        return ProbabilisticCoverage(probs, weights)
    sigma = radius + 1.0
    sim = weights[None, :] * np.exp(-dist / sigma) * (dist <= 2 * radius + 1)
    return FacilityLocation(sim)


def make_scenario(kind: str = "coverage", n: int | None = None, grid: int = 12,
                  route_length: int = 10, radius: int = 1, p_max: float = 0.9, seed: int = 0,
                  *, robots: int | None = None, routes_per_robot: int | None = None,
                  task_value: str | None = None) -> Scenario:
    """Generate a reproducible scenario (same arguments and ``seed`` -> same scenario).

    Args:
        kind: ``"coverage"``, ``"probabilistic"``, ``"facility"`` or ``"multi-robot"``.
        n: number of candidate routes (default 15, the seed's). For ``multi-robot`` it is
            ``robots x routes_per_robot``: leave it out (or give that product).
        grid: side of the square task area in cells (``m = grid^2`` targets).
        route_length: steps per route.
        radius: sensing radius in cells (Chebyshev distance) for ``coverage``.
        p_max: detection probability on the path itself for ``probabilistic``.
        seed: random seed.
        robots: ``multi-robot`` only: the number of robots (default 4), each with its
            own start cell.
        routes_per_robot: ``multi-robot`` only: candidate routes per robot (default 5),
            random walks from its start; each robot flies at most one.
        task_value: ``multi-robot`` only: ``"coverage"`` (default) or ``"probabilistic"``.
    """
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    multi = kind == MULTI_ROBOT
    if not multi:
        for name, given in (("robots", robots), ("routes_per_robot", routes_per_robot),
                            ("task_value", task_value)):
            if given is not None:
                raise ValueError(f"{name}: applies to kind {MULTI_ROBOT!r} only, not "
                                 f"{kind!r}")
        n = check_positive_int(15 if n is None else n, "n")
    else:
        robots = check_positive_int(DEFAULT_ROBOTS if robots is None else robots, "robots")
        routes_per_robot = check_positive_int(
            DEFAULT_ROUTES_PER_ROBOT if routes_per_robot is None else routes_per_robot,
            "routes_per_robot")
        task_value = "coverage" if task_value is None else task_value
        if task_value not in TASK_VALUES:
            raise ValueError(f"task_value: expected one of {', '.join(TASK_VALUES)}, got "
                             f"{task_value!r}")
        if n is not None and n != robots * routes_per_robot:
            raise ValueError(f"n: kind {MULTI_ROBOT!r} has n = robots x routes_per_robot = "
                             f"{robots * routes_per_robot}, got n = {n}; leave n out")
        n = robots * routes_per_robot
    grid = check_positive_int(grid, "grid", minimum=2)
    route_length = check_positive_int(route_length, "route_length")
    radius = check_positive_int(radius, "radius", minimum=0)
    p_max = check_real(p_max, "p_max", minimum=0.0)
    if p_max > 1:
        raise ValueError(f"p_max: must be a probability in [0, 1], got {p_max}")
    if multi and robots > grid * grid:
        raise ValueError(f"robots: at most one robot per cell, {grid * grid} on a "
                         f"{grid} x {grid} grid, got {robots}")
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    cells = np.stack([xs.ravel(), ys.ravel()], -1)
    weights = _importance(rng, cells, grid)
    starts = groups = None
    if multi:
        starts = cells[rng.choice(len(cells), size=robots, replace=False)]
        routes = tuple(_random_walk(rng, grid, route_length, start) for start in starts
                       for _ in range(routes_per_robot))
        groups = np.repeat(np.arange(robots), routes_per_robot)
    else:
        routes = tuple(_random_walk(rng, grid, route_length) for _ in range(n))
    # Chebyshev distance from every cell to every route's path: (n, m)
    dist = np.stack([np.abs(cells[:, None, :] - r[None, :, :]).max(-1).min(-1) for r in routes])
    f = _task_function(task_value if multi else kind, dist, weights, radius, p_max)
    return Scenario(kind=kind, f=f, cells=cells, cell_weights=weights, routes=routes, grid=grid,
                    groups=groups, capacity=1 if multi else None, starts=starts,
                    task_value=task_value)
