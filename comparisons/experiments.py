"""The seed's three experiments, as functions that return tidy records (lists of dicts).

* E1 (algorithms): on random coverage instances, the ratios relaxed(D-CSG)/value(CSG)
  and value(NG)/value(CSG), and the D-CSG/CSG runtime ratio.
* E2 (qualitative): the seed's Table I function, k = 2, w3 = 1; linear cost models fit
  by MSE and by DOL; their decision boundaries against the optimal ones.
* E3 (quantitative): normalized test regret of a trained predictor, one grid cell at a
  time (:func:`e3_cell`), for the sweep runner to repeat over solvers x models x
  sample sizes x seeds.

Reference: the seed, Section "Experiments".
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import numpy as np
import torch

from comparisons.data import CostMap, make_cost_map, make_dataset
from comparisons.metrics import regret
from comparisons.models import make_model
from comparisons.scenarios import make_scenario
from comparisons.training import predict, train
from relax import TabularFunction
from solvers import Problem, make

__all__ = ["E2_BOUNDARY", "e1_algorithms", "e2_ground_truth", "e2_qualitative", "e3_cell",
           "setting"]

Record = dict[str, Any]


def _median_seconds(fn: Any, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def e1_algorithms(instances: int = 200, n: int = 15, k: int = 5, lam: float = 1.0,
                  tau: float | None = None, kind: str = "coverage", seed: int = 0,
                  timing_repeats: int = 5) -> list[Record]:
    """E1: one record per random instance (a fresh scenario and one cost draw).

    Records: ``ratio_dcsg`` = relaxed(D-CSG in eval mode)/value(CSG), ``ratio_ng`` =
    value(NG)/value(CSG), and median single-instance times of CSG, D-CSG forward and
    D-CSG forward + backward (ms). Instances where CSG's value is <= 0 get NaN ratios.
    """
    records = []
    opts = {} if tau is None else {"tau": tau}
    for i in range(instances):
        scenario = make_scenario(kind, n=n, seed=seed * 100_003 + i)
        problem = Problem(scenario.f, k=k, lam=lam)
        rng = np.random.default_rng(seed * 100_003 + i)
        value = scenario.f.gains(torch.zeros(n, dtype=torch.float64))
        w = torch.from_numpy(rng.uniform(0.2, 0.8, n)) * value + 0.05
        csg, ng = make("csg", problem), make("greedy", problem)
        dcsg = make("dcsg", problem, **opts).eval()
        best = float(problem.value(csg(w), w))
        relaxed = float(problem.relaxed(dcsg(w), w))
        greedy = float(problem.value(ng(w), w))
        wr = w.clone().requires_grad_()

        def forward_backward(wr: torch.Tensor = wr, dcsg: Any = dcsg,
                             problem: Problem = problem) -> None:
            (-problem.relaxed(dcsg(wr), wr.detach())).backward()

        t_csg = _median_seconds(lambda csg=csg, w=w: csg(w), timing_repeats)
        t_fwd = _median_seconds(lambda dcsg=dcsg, w=w: dcsg(w), timing_repeats)
        t_fb = _median_seconds(forward_backward, timing_repeats)
        ok = best > 0
        records.append({
            "experiment": "E1", "instance": i, "kind": kind, "n": n, "k": k, "lam": lam,
            "tau": dcsg.options.tau, "csg_value": best,
            "ratio_dcsg": relaxed / best if ok else math.nan,
            "ratio_ng": greedy / best if ok else math.nan,
            "csg_ms": 1e3 * t_csg, "dcsg_forward_ms": 1e3 * t_fwd,
            "dcsg_forward_backward_ms": 1e3 * t_fb,
        })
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
            instance_seed: int) -> tuple[Problem, CostMap]:
    """The scenario's problem and calibrated cost map (cached: calibration takes seconds)."""
    scenario = make_scenario(kind, n=n, seed=instance_seed)
    problem = Problem(scenario.f, k=k, lam=lam)
    return problem, make_cost_map(problem, d=d, degree=degree, noise=noise, seed=instance_seed)


def e3_cell(*, n_train: int, model: str = "nn1", loss: str = "mse", solver: str | None = None,
            solver_options: dict[str, Any] | None = None, seed: int = 0, kind: str = "coverage",
            n: int = 15, k: int = 5, lam: float = 1.0, d: int = 6, degree: int = 4,
            noise: float = 0.5, n_val: int = 200, n_test: int = 1000, epochs: int = 30,
            batch_size: int = 32, lr: float = 1e-2, mse_weight: float = 0.0,
            instance_seed: int = 0, scale_output: bool = True) -> Record:
    """E3: train one predictor and score its test decisions; one flat record.

    The scenario and cost map depend on ``instance_seed`` only; ``seed`` draws the data
    and initializes the model, so seeds differ in data, not in the task. With
    ``scale_output`` the predictor's softplus output is multiplied by the training costs'
    per-route mean (computed from the training split only), for MSE and DOL alike.
    """
    problem, cost_map = setting(kind, n, k, float(lam), d, degree, float(noise), instance_seed)
    data = make_dataset(cost_map, n_train, n_val=n_val, n_test=n_test, seed=seed)
    net = make_model(model, d, n, seed=seed,
                     output_scale=data.train.w.mean(0) if scale_output else None)
    # train() seeds the solver's noise from the cell's seed: reproducible rows.
    history = train(net, data, problem, loss=loss, solver=solver if loss == "dol" else None,
                    solver_options=solver_options if loss == "dol" else None, epochs=epochs,
                    batch_size=batch_size, lr=lr, seed=seed, mse_weight=mse_weight)
    report = regret(problem, data.test.w, predict(net, data.test.z))
    return {
        "experiment": "E3", "kind": kind, "model": model, "loss": loss,
        "solver": solver if loss == "dol" else "mse", "n_train": n_train, "seed": seed,
        **report.as_dict(),
        "train_seconds": history.train_seconds, "forward_ms": history.forward_ms,
        "backward_ms": history.backward_ms, "best_epoch": history.best_epoch,
        "best_val_regret": history.best_val_regret,
    }
