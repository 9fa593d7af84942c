"""Two-stage (MSE) and decision-oriented (DOL) training of a cost predictor.

Two-stage: minimize ``||h_theta(z) - w||^2``. DOL: minimize the decision loss
(:class:`~comparisons.learning.losses.DecisionLoss`)

    L(theta) = -( F(x_hat) - lam * w.x_hat ),   x_hat = solver(h_theta(z)),

optionally plus ``mse_weight * MSE``; or one of the oracle losses (``spo+``, ``pfyl``,
``nce``, ``ltr-listwise``, ``ltr-pairwise``: :func:`~comparisons.learning.losses.make_loss`),
which need only a discrete oracle (``oracle_solver``). Model selection, for every loss:
before training (epoch 0) and after every epoch, the validation split's mean realized
decision value ``g(S(w_hat), w_val)`` is measured (``S`` the deciding rule, CSG by
default; observed validation costs, an unbiased estimate since ``g`` is linear in ``w``)
and the weights of the best epoch are kept. Epoch 0 is a candidate: a model that
training only makes worse is returned untrained.

Reference: the seed, Section "Problem Formulation" and Fig. 2; Wilder, Dilkina, Tambe,
"Melding the data-decisions pipeline", AAAI 2019.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from comparisons.learning.data import Dataset
from comparisons.learning.losses import (
    ORACLE_LOSSES,
    CachedOracleLoss,
    DecisionLoss,
    OracleLoss,
    make_loss,
    mse_loss,
)
from comparisons.learning.losses import loss_options as loss_options_of
from comparisons.learning.metrics import check_decide, decide
from relax.validation import check_positive_int, check_real
from solvers import Problem, Solver, make, options_of

__all__ = ["History", "TrainingDivergedError", "predict", "train", "validation_value"]

LOSSES = ("mse", "dol", *ORACLE_LOSSES)


class TrainingDivergedError(RuntimeError):
    """The training loss or the predictions became NaN or infinite."""


@dataclass
class History:
    """What happened during training (one entry per epoch where a list)."""

    train_loss: list[float] = field(default_factory=list)
    val_value: list[float] = field(default_factory=list)  # epoch 0 (untrained) first
    best_epoch: int = 0
    best_val_value: float = -math.inf
    train_seconds: float = 0.0
    forward_ms: float = 0.0  # mean solver (or oracle) time per batch; 0 for MSE
    backward_ms: float = 0.0  # mean backward time per batch
    steps: int = 0

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return asdict(self)


@torch.no_grad()
def predict(model: nn.Module, z: torch.Tensor) -> torch.Tensor:
    """Predicted costs for contexts ``z`` in eval mode."""
    was = model.training
    model.eval()
    out = model(z)
    model.train(was)
    return out


@torch.no_grad()
def validation_value(problem: Problem, w: torch.Tensor, w_hat: torch.Tensor,
                     decide_rule: str = "csg") -> float:
    """Mean realized decision value ``g(S(w_hat), w)`` (the model-selection score)."""
    return float(problem.value(decide(problem, w_hat, decide_rule), w.double()).mean())


def _check_finite(t: torch.Tensor, what: str, epoch: int) -> None:
    if not bool(torch.isfinite(t).all()):
        raise TrainingDivergedError(
            f"training diverged: {what} is NaN or infinite at epoch {epoch}; "
            "lower the learning rate or raise tau")


def train(model: nn.Module, data: Dataset, problem: Problem, loss: str = "mse",
          solver: str | Solver | None = None, *, epochs: int = 30, batch_size: int = 32,
          lr: float = 1e-2, seed: int = 0, mse_weight: float = 0.0,
          solver_options: dict[str, Any] | None = None, decide_rule: str = "csg",
          oracle_solver: str = "csg", loss_options: dict[str, Any] | None = None,
          on_epoch: Callable[[int, History], None] | None = None) -> History:
    """Fit ``model`` on ``data.train``; keep the epoch with the best validation decisions.

    Args:
        model: maps contexts ``(B, d)`` to non-negative costs ``(B, n)``.
        data: train/validation splits (see :func:`comparisons.learning.data.make_dataset`).
        problem: the decision problem costs are fed to.
        loss: ``"mse"`` (two-stage), ``"dol"`` (decision-oriented, through ``solver``)
            or an oracle loss (``"spo+"``, ``"pfyl"``, ``"nce"``, ``"ltr-listwise"``,
            ``"ltr-pairwise"``, through the discrete ``oracle_solver``).
        solver: for DOL, a registered differentiable solver name or a built solver.
        epochs, batch_size, lr: Adam schedule; ``seed`` fixes the batch order, and the
            noise of a solver given by name unless ``solver_options`` sets its ``seed``.
        mse_weight: weight of an MSE term added to the DOL loss.
        solver_options: options for ``make(solver, problem, ...)`` when ``solver`` is a name.
        decide_rule: the discrete rule whose validation decisions select the epoch
            (``"csg"``, ``"greedy"`` or ``"exact"``).
        oracle_solver: the discrete solver of an oracle loss (``csg``, ``greedy`` or
            ``exact``).
        loss_options: options of an oracle loss (``cache_size``, ``sigma``...; its
            ``seed`` defaults to ``seed``). The cached losses start from the oracle's
            sets on the training costs.
        on_epoch: called after every epoch with ``(epoch, history)`` (progress bars).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    epochs = check_positive_int(epochs, "epochs")
    batch_size = check_positive_int(batch_size, "batch_size")
    lr = check_real(lr, "lr", minimum=0.0, strict=True)
    mse_weight = check_real(mse_weight, "mse_weight", minimum=0.0)
    check_decide(decide_rule, problem)
    layer: Solver | None = None
    if loss == "dol":
        if solver is None:
            raise ValueError("solver: DOL training needs a differentiable solver, e.g. 'dcsg'")
        if isinstance(solver, str):
            opts = dict(solver_options or {})
            if "seed" not in opts and any(name == "seed" for name, _, _ in options_of(solver)):
                opts["seed"] = seed  # the solver's noise follows the run's seed: reproducible
            layer = make(solver, problem, **opts)
        else:
            layer = solver
        if not isinstance(layer, Solver):
            raise TypeError(f"solver: expected a solver name or Solver, "
                            f"got {type(solver).__name__}")
        if not layer.differentiable:
            raise ValueError(f"solver: {layer.name!r} is not differentiable; DOL needs one of "
                             "the differentiable solvers (dcsg, lp, concave, perturbed, ...)")
    elif loss in ORACLE_LOSSES and solver is not None:
        raise ValueError(f"solver: loss {loss!r} trains through the discrete oracle_solver "
                         f"({oracle_solver!r}), not a differentiable solver; drop solver")
    elif solver is not None and solver_options:
        raise ValueError(f"solver_options: given but loss={loss!r} uses no solver")
    if loss_options and loss not in ORACLE_LOSSES:
        raise ValueError(f"loss_options: given but loss={loss!r} is not an oracle loss")

    loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    if loss in ORACLE_LOSSES:
        opts = dict(loss_options or {})
        if "seed" not in opts and any(name == "seed" for name, _, _ in loss_options_of(loss)):
            opts["seed"] = seed  # the loss's draws follow the run's seed: reproducible
        loss_fn = make_loss(loss, problem, oracle_solver, **opts)
        if isinstance(loss_fn, CachedOracleLoss):
            loss_fn.init_cache(data.train.w)
    elif layer is not None:
        loss_fn = DecisionLoss(problem, layer, mse_weight)
    else:
        loss_fn = mse_loss
    z, w = data.train.z, data.train.w
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(int(seed))
    history = History()
    best_state = copy.deepcopy(model.state_dict())
    backward_s = 0.0
    start = time.perf_counter()

    def validate(epoch: int) -> None:
        pred = predict(model, data.val.z)
        _check_finite(pred, "the validation prediction", epoch)
        val = validation_value(problem, data.val.w, pred, decide_rule)
        history.val_value.append(val)
        if val > history.best_val_value:  # ties keep the earlier epoch
            history.best_val_value, history.best_epoch = val, epoch
            best_state.update(copy.deepcopy(model.state_dict()))

    validate(0)
    for epoch in range(1, epochs + 1):
        model.train()
        if layer is not None:
            layer.train()
        order = torch.randperm(len(data.train), generator=gen)
        total = 0.0
        for idx in order.split(batch_size):
            zb, wb = z[idx], w[idx]
            objective = loss_fn(model(zb), wb)
            _check_finite(objective.detach(), "the training loss", epoch)
            optimizer.zero_grad()
            t0 = time.perf_counter()
            objective.backward()
            backward_s += time.perf_counter() - t0
            optimizer.step()
            total += float(objective.detach()) * len(idx)
            history.steps += 1
        history.train_loss.append(total / len(data.train))
        validate(epoch)
        if on_epoch is not None:
            on_epoch(epoch, history)
    model.load_state_dict(best_state)
    model.eval()
    history.train_seconds = time.perf_counter() - start
    if history.steps:
        forward_s = (loss_fn.forward_seconds
                     if isinstance(loss_fn, DecisionLoss | OracleLoss) else 0.0)
        history.forward_ms = 1e3 * forward_s / history.steps
        history.backward_ms = 1e3 * backward_s / history.steps
    return history
