"""The seed's three experiments, as functions that return tidy records (lists of dicts).

* E1 (algorithms): on random coverage instances, the ratios relaxed(D-CSG)/value(CSG)
  and value(NG)/value(CSG), each algorithm's ratio to the exact optimum, the D-CSG/CSG
  runtime ratio, and a sweep of the cost level (:func:`e1_cost_sweep`).
* E2 (qualitative): the seed's Table I function, k = 2, w3 = 1; linear cost models fit
  by MSE and by DOL; their decision boundaries against the optimal ones.
* E3 (quantitative): test regret of a trained predictor against the best decision on
  expected costs (:mod:`comparisons.learning.metrics`), one grid cell at a time (:func:`e3_cell`),
  for the sweep runner to repeat over solvers x models x sample sizes x seeds, with the
  references ``oracle``, ``constant`` and ``mse-scaled``.

Reference: the seed, Section "Experiments".
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import numpy as np
import torch

from comparisons.learning.data import CostMap, Dataset, make_cost_map, make_dataset
from comparisons.learning.losses import ORACLE_LOSSES
from comparisons.learning.metrics import check_decide, evaluate
from comparisons.learning.models import make_model
from comparisons.learning.scenarios import MULTI_ROBOT, make_scenario
from comparisons.learning.training import History, predict, train, validation_value
from relax import TabularFunction
from solvers import Problem, make

__all__ = ["E1_COST_LEVELS", "E2_BOUNDARY", "REFERENCES", "SCALES", "best_scale", "e1_algorithms",
           "e1_cost_sweep", "e2_ground_truth", "e2_qualitative", "e3_cell", "loss_of",
           "multi_robot_args", "setting"]

Record = dict[str, Any]


def _median_seconds(fn: Any, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _decision_values(problem: Problem, w: torch.Tensor, dcsg: Any) -> dict[str, float]:
    """g of each discrete rule's decision (and D-CSG's relaxed objective) on costs ``w``."""
    values = {name: float(problem.value(make(name, problem)(w), w))
              for name in ("exact", "csg", "greedy", "distorted-greedy")}
    values["dcsg"] = float(problem.relaxed(dcsg(w), w))
    return values


def _ratios(values: dict[str, float], prefix: str, base: str) -> Record:
    ok = values[base] > 0
    return {f"{prefix}_{name.replace('-', '_')}": values[name] / values[base] if ok else math.nan
            for name in ("dcsg", "csg", "greedy", "distorted-greedy") if name != base}


def e1_algorithms(instances: int = 200, n: int = 15, k: int = 5, lam: float = 1.0,
                  tau: float | None = None, kind: str = "coverage", seed: int = 0,
                  timing_repeats: int = 5) -> list[Record]:
    """E1: one record per random instance (a fresh scenario and one cost draw).

    Costs ``w_j = U(0.2, 0.8) v_j + 0.05`` with ``v_j = f({j})``. Records: ``ratio_dcsg``
    = relaxed(D-CSG in eval mode)/value(CSG), ``ratio_ng`` = value(NG)/value(CSG), each
    algorithm's ratio to the exact optimum (``opt_csg``, ``opt_greedy``,
    ``opt_distorted_greedy``, ``opt_dcsg``), and median single-instance times of CSG,
    D-CSG forward and D-CSG forward + backward (ms). Instances where CSG's value (or the
    optimum) is <= 0 get NaN ratios.
    """
    records = []
    opts = {} if tau is None else {"tau": tau}
    for i in range(instances):
        scenario = make_scenario(kind, n=n, seed=seed * 100_003 + i)
        problem = scenario.problem(k=k, lam=lam)
        rng = np.random.default_rng(seed * 100_003 + i)
        value = scenario.f.gains(torch.zeros(n, dtype=torch.float64))
        w = torch.from_numpy(rng.uniform(0.2, 0.8, n)) * value + 0.05
        csg = make("csg", problem)
        dcsg = make("dcsg", problem, **opts).eval()
        values = _decision_values(problem, w, dcsg)
        wr = w.clone().requires_grad_()

        def forward_backward(wr: torch.Tensor = wr, dcsg: Any = dcsg,
                             problem: Problem = problem) -> None:
            (-problem.relaxed(dcsg(wr), wr.detach())).backward()

        t_csg = _median_seconds(lambda csg=csg, w=w: csg(w), timing_repeats)
        t_fwd = _median_seconds(lambda dcsg=dcsg, w=w: dcsg(w), timing_repeats)
        t_fb = _median_seconds(forward_backward, timing_repeats)
        ok = values["csg"] > 0
        records.append({
            "experiment": "E1", "instance": i, "kind": kind, "n": n, "k": k, "lam": lam,
            "tau": dcsg.options.tau, "csg_value": values["csg"],
            "exact_value": values["exact"],
            "ratio_dcsg": values["dcsg"] / values["csg"] if ok else math.nan,
            "ratio_ng": values["greedy"] / values["csg"] if ok else math.nan,
            **_ratios(values, "opt", "exact"),
            "csg_ms": 1e3 * t_csg, "dcsg_forward_ms": 1e3 * t_fwd,
            "dcsg_forward_backward_ms": 1e3 * t_fb,
        })
    return records


E1_COST_LEVELS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def e1_cost_sweep(levels: tuple[float, ...] = E1_COST_LEVELS, instances: int = 100,
                  n: int = 15, k: int = 5, lam: float = 1.0, tau: float | None = None,
                  kind: str = "coverage", seed: int = 0) -> list[Record]:
    """E1's cost sweep: where naive greedy beats CSG and where it does not.

    For each cost level ``c`` and instance, costs ``w_j = c v_j u_j`` with ``v_j = f({j})``
    the element's own value and ``u_j ~ U(0.75, 1.25)``; the same scenarios and ``u`` at
    every level. Records each algorithm's value divided by the exact optimum
    (``opt_*``, NaN where the optimum is <= 0) and by CSG's (``csg_*``).
    """
    opts = {} if tau is None else {"tau": tau}
    records = []
    for i in range(instances):
        scenario = make_scenario(kind, n=n, seed=seed * 100_003 + i)
        problem = scenario.problem(k=k, lam=lam)
        value = scenario.f.gains(torch.zeros(n, dtype=torch.float64))
        jitter = torch.from_numpy(np.random.default_rng([seed, i]).uniform(0.75, 1.25, n))
        dcsg = make("dcsg", problem, **opts).eval()
        for level in levels:
            w = level * value * jitter
            values = _decision_values(problem, w, dcsg)
            records.append({"experiment": "E1-sweep", "instance": i, "level": level,
                            "kind": kind, "n": n, "k": k, "lam": lam,
                            "tau": dcsg.options.tau, **{f"value_{name.replace('-', '_')}": v
                                                        for name, v in values.items()},
                            **_ratios(values, "opt", "exact"), **_ratios(values, "csg", "csg")})
    return records


# ---------------------------------------------------------------------------- E2
E2_BOUNDARY = 4.45  # where the true w2 - w1 crosses 1: the exact optimum switches there


def e2_ground_truth(z: torch.Tensor) -> torch.Tensor:
    """The E2 costs ``(N, 3)``: ``w1 = 3 + sin(z)/2``, ``w2 = w1 + exp((z - 4.45)/2)``, ``w3 = 1``.

    ``w2 - w1 = exp((z - 4.45)/2)`` is increasing and convex: it equals 1 at z = 4.45
    (the exact optimum switches from {s2, s3} to {s1, s3}) and 0.5 at
    z = 4.45 + 2 log(0.5) (where CSG, which doubles costs, switches).
    """
    w1 = 3 + 0.5 * torch.sin(z)
    w2 = w1 + torch.exp((z - E2_BOUNDARY) / 2)
    return torch.stack([w1, w2, torch.ones_like(z)], -1)


def _boundary(weight: torch.Tensor, bias: torch.Tensor, difference: float) -> float:
    """The z where the linear model's w2 - w1 equals ``difference``."""
    slope = float(weight[1] - weight[0])
    if slope == 0:
        return math.nan
    return (difference - float(bias[1] - bias[0])) / slope


class _LinearCosts(torch.nn.Module):
    """``(w1, w2) = a z + b``; ``w3 = 1`` is known."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(weight.clone())
        self.bias = torch.nn.Parameter(bias.clone())

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        w12 = z * self.weight + self.bias
        return torch.cat([w12, torch.ones_like(z)], -1)


def e2_qualitative(n_train: int = 200, noise: float = 0.25, z_max: float = 8.0,
                   tau: float = 0.1, epochs: int = 300, lr: float = 0.01,
                   batch_size: int = 32, seed: int = 0) -> list[Record]:
    """E2: decision boundaries of linear cost models fit by MSE and by DOL (D-CSG).

    Training data: ``z ~ U[0, z_max]``, ``w1, w2`` from :func:`e2_ground_truth` plus
    Gaussian noise of std ``noise``. MSE is the least-squares fit; DOL starts from it and
    minimizes ``-relaxed(D-CSG(w_hat), w)``. Each model's boundary is reported under the
    exact rule (w2 - w1 = 1) and under CSG's rule (w2 - w1 = 0.5), with the test
    decision regret of each rule on a fine grid of z.
    """
    f = TabularFunction.seed_example()
    problem = Problem(f, k=2, lam=1.0)
    gen = torch.Generator().manual_seed(seed)
    z = torch.rand(n_train, 1, generator=gen, dtype=torch.float64) * z_max
    w = e2_ground_truth(z[:, 0])
    w[:, :2] += noise * torch.randn(n_train, 2, generator=gen, dtype=torch.float64)
    X = torch.cat([z, torch.ones_like(z)], -1)
    coef = torch.linalg.lstsq(X, w[:, :2]).solution
    mse_model = _LinearCosts(coef[0], coef[1])
    dol_model = _LinearCosts(coef[0], coef[1])
    solver = make("dcsg", problem, tau=tau, seed=seed).train()
    optimizer = torch.optim.Adam(dol_model.parameters(), lr=lr)
    for _ in range(epochs):
        for idx in torch.randperm(n_train, generator=gen).split(batch_size):
            loss = -problem.relaxed(solver(dol_model(z[idx])), w[idx]).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    grid = torch.linspace(0, z_max, 801, dtype=torch.float64)[:, None]
    truth = e2_ground_truth(grid[:, 0])
    exact, csg = make("exact", problem), make("csg", problem)
    records: list[Record] = [{
        "experiment": "E2", "model": "optimal", "seed": seed, "boundary_exact": E2_BOUNDARY,
        "boundary_csg": E2_BOUNDARY + 2 * math.log(0.5), "regret_exact": 0.0,
        "regret_csg": float(
            (problem.value(exact(truth), truth) - problem.value(csg(truth), truth)).mean()),
    }]
    best = problem.value(exact(truth), truth)
    for name, model in (("mse", mse_model), ("dol", dol_model)):
        with torch.no_grad():
            pred = model(grid)
        records.append({
            "experiment": "E2", "model": name, "seed": seed,
            "boundary_exact": _boundary(model.weight.detach(), model.bias.detach(), 1.0),
            "boundary_csg": _boundary(model.weight.detach(), model.bias.detach(), 0.5),
            "regret_exact": float((best - problem.value(exact(pred), truth)).mean()),
            "regret_csg": float((best - problem.value(csg(pred), truth)).mean()),
            **{f"{part}_w{i + 1}": float(t[i]) for part, t in
               (("slope", model.weight.detach()), ("bias", model.bias.detach())) for i in (0, 1)},
        })
    return records


# ---------------------------------------------------------------------------- E3
@functools.lru_cache(maxsize=16)
def setting(kind: str, n: int, k: int, lam: float, d: int, degree: int, noise: float,
            instance_seed: int, robots: int | None = None, routes_per_robot: int | None = None,
            task_value: str | None = None) -> tuple[Problem, CostMap]:
    """The scenario's problem (its constraint included: the partition matroid of
    ``multi-robot``) and calibrated cost map (cached: calibration takes seconds).

    ``robots``, ``routes_per_robot`` and ``task_value`` apply to ``multi-robot`` only
    (ignored for the other kinds); there ``n`` must be ``robots x routes_per_robot``.
    """
    if kind == MULTI_ROBOT:
        scenario = make_scenario(kind, n=n, seed=instance_seed, robots=robots,
                                 routes_per_robot=routes_per_robot, task_value=task_value)
    else:
        scenario = make_scenario(kind, n=n, seed=instance_seed)
    problem = scenario.problem(k=k, lam=lam)
    return problem, make_cost_map(problem, d=d, degree=degree, noise=noise, seed=instance_seed)


REFERENCES: tuple[str, ...] = ("oracle", "constant", "mse-scaled")
# mse-scaled's candidate scalars: 2^-3 .. 2^1 in 32 geometric steps (1 is among them).
SCALES = tuple(float(2.0 ** (-3 + 4 * i / 32)) for i in range(33))


def loss_of(solver: str) -> str:
    """The training loss behind a value of the ``solver`` axis (an oracle loss's cells
    carry the loss's name there: the method's label)."""
    if solver in ("mse", "mse-scaled"):
        return "mse"
    if solver in ORACLE_LOSSES:
        return solver
    return "none" if solver in ("oracle", "constant") else "dol"


def best_scale(problem: Problem, w_val: torch.Tensor, w_hat_val: torch.Tensor,
               decide_rule: str = "csg") -> float:
    """The scalar ``c`` of :data:`SCALES` maximizing ``mean g(S(c w_hat), w)`` on validation
    (ties to the ``c`` closest to 1: no scaling unless it decides better)."""
    values = {c: validation_value(problem, w_val, c * w_hat_val, decide_rule) for c in SCALES}
    return max(sorted(SCALES, key=lambda c: abs(math.log(c))), key=lambda c: values[c])


def multi_robot_args(params: dict[str, Any]) -> tuple[int | None, int | None, str | None]:
    """:func:`setting`'s multi-robot arguments ``(robots, routes_per_robot, task_value)``
    from a cell's parameters (``None`` for the other kinds: one cache entry per instance,
    whatever those parameters say; the defaults 4, 5, ``"coverage"`` where absent)."""
    if params.get("kind") != MULTI_ROBOT:
        return None, None, None
    return (int(params.get("robots", 4)), int(params.get("routes_per_robot", 5)),
            str(params.get("task_value", "coverage")))


def e3_cell(*, n_train: int, model: str = "nn1", solver: str = "mse",
            solver_options: dict[str, Any] | None = None, seed: int = 0, kind: str = "coverage",
            n: int = 15, k: int = 5, lam: float = 1.0, d: int = 6, degree: int = 4,
            noise: float | None = 0.5, n_val: int = 200, n_test: int = 1000, epochs: int = 30,
            batch_size: int = 32, lr: float = 1e-2, mse_weight: float = 0.0,
            instance_seed: int = 0, scale_output: bool = True, decide: str = "csg",
            loss: str = "auto", oracle_solver: str = "csg",
            problem: Problem | None = None, samples: dict[str, Any] | None = None,
            val_fraction: float = 0.2, test_fraction: float = 0.2,
            robots: int = 4, routes_per_robot: int = 5, task_value: str = "coverage",
            return_predictions: bool = False) -> Record:
    """E3: train one predictor (or build a reference) and score its test decisions.

    ``solver`` is a value of the comparison's solver axis: ``"mse"`` (two-stage), a
    differentiable solver (DOL through it), or a reference: ``"oracle"`` (``w_hat = mu(z)``),
    ``"constant"`` (the training costs' mean) or ``"mse-scaled"`` (the ``mse`` model times
    the scalar of :func:`best_scale`). The scenario and cost map depend on
    ``instance_seed`` only; ``seed`` draws the data and initializes the model. With
    ``scale_output`` the predictor's softplus output is multiplied by the training costs'
    per-route mean (computed from the training split only), for MSE and DOL alike.
    ``loss = "auto"`` trains with the loss the solver axis implies (:func:`loss_of`); an
    oracle loss (``"spo+"``, ``"pfyl"``, ``"nce"``, ``"ltr-listwise"``, ``"ltr-pairwise"``)
    trains through the discrete ``oracle_solver`` instead, with ``solver_options`` as the
    loss's options, and labels the record's ``solver`` with the loss's name.
    Your own problem and data: ``problem`` (a :class:`~solvers.Problem`) and ``samples``
    (the arrays of :meth:`~comparisons.learning.data.Dataset.from_arrays`: ``z``, ``w``,
    optional ``w_mean`` and ``split``) replace the scenario and cost map; the splits come
    from ``split`` or ``val_fraction``/``test_fraction``, and ``kind``, ``n``, ``k``,
    ``lam``, ``d``, ``degree``, ``noise``, ``n_val``, ``n_test`` do not apply.
    ``kind = "multi-robot"``: ``robots`` robots with ``routes_per_robot`` routes each and
    the task value ``task_value``; ``n`` must be their product, and the problem carries
    the partition matroid (one route per robot), so training, validation, the decisions
    and ``S*`` (exact over the feasible sets) are all under it.
    Decisions use the rule ``decide``; the record's metrics are those of
    :func:`comparisons.learning.metrics.evaluate` on the test split's expected costs. With
    ``return_predictions`` the record also holds ``predictions``: float64 arrays ``w_hat``,
    ``w`` and ``mu`` of the test split.
    """
    if loss in ORACLE_LOSSES:
        solver = loss
    elif loss != "auto" and loss != loss_of(solver):
        raise ValueError(f"loss: {loss!r} does not train solver {solver!r} (it implies "
                         f"{loss_of(solver)!r}); use loss = 'auto' or an oracle loss")
    loss = loss_of(solver)
    oracle = loss in ORACLE_LOSSES
    if (problem is None) != (samples is None):
        raise ValueError("problem, samples: give both (your own problem and its data) or "
                         "neither (a built-in scenario)")
    if problem is None:
        problem, cost_map = setting(kind, n, k, float(lam), d, degree, float(noise),
                                    instance_seed, *multi_robot_args(
                                        {"kind": kind, "robots": robots,
                                         "routes_per_robot": routes_per_robot,
                                         "task_value": task_value}))
        data = make_dataset(cost_map, n_train, n_val=n_val, n_test=n_test, seed=seed)
    else:
        data = Dataset.from_arrays(**samples, val_fraction=val_fraction,
                                   test_fraction=test_fraction, seed=seed, n_train=n_train)
        if data.train.w.shape[1] != problem.n:
            raise ValueError(f"samples: w has {data.train.w.shape[1]} columns, the problem "
                             f"{problem.n} elements")
        if solver == "oracle" and data.test.mu is None:
            raise ValueError("solver: 'oracle' needs expected costs (w_mean) in the data")
        kind, d, n = "instance", data.train.z.shape[1], problem.n
        noise = None  # your samples' noise is unknown: no noise level on the pages
    check_decide(decide, problem)
    history = History()
    scale = 1.0
    if solver == "oracle":
        w_hat = data.test.expected
    elif solver == "constant":
        w_hat = data.train.w.mean(0).expand_as(data.test.w)
    else:
        # A route whose observed costs are all 0 (a user's data) keeps a tiny positive
        # scale: the softplus output must be able to move.
        mean = data.train.w.mean(0)
        mean = mean.clamp(min=max(float(mean.max()), 1.0) * 1e-6)
        net = make_model(model, d, n, seed=seed, output_scale=mean if scale_output else None)
        # train() seeds the solver's noise from the cell's seed: reproducible rows.
        history = train(net, data, problem, loss=loss,
                        solver=solver if loss == "dol" else None,
                        solver_options=solver_options if loss == "dol" else None,
                        epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                        mse_weight=mse_weight, decide_rule=decide,
                        oracle_solver=oracle_solver,
                        loss_options=solver_options if oracle else None)
        if solver == "mse-scaled":
            scale = best_scale(problem, data.val.w, predict(net, data.val.z), decide)
        w_hat = scale * predict(net, data.test.z)
    report = evaluate(problem, w_hat, data.test.expected, data.test.w, decide_rule=decide)
    record: Record = {
        "experiment": "E3", "kind": kind, "model": model, "loss": loss, "solver": solver,
        **({"oracle_solver": oracle_solver} if oracle else {}),
        "n_train": n_train, "seed": seed, "instance_seed": instance_seed, "noise": noise,
        **({"robots": robots, "routes_per_robot": routes_per_robot, "task_value": task_value}
           if kind == MULTI_ROBOT else {}),
        **report.as_dict(), "scale": scale,
        "train_seconds": history.train_seconds, "forward_ms": history.forward_ms,
        "backward_ms": history.backward_ms, "best_epoch": history.best_epoch,
        "best_val_value": history.best_val_value if history.val_value else None,
    }
    if return_predictions:
        record["predictions"] = {
            "w_hat": w_hat.double().numpy(), "w": data.test.w.double().numpy(),
            "mu": data.test.expected.double().numpy()}
    return record
