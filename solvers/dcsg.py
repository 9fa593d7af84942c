"""D-CSG: the Cost-Scaled Greedy unrolled into k differentiable steps.

Start from ``s_0 = 0``. At step ``i`` the gain of raising coordinate ``j`` to 1 in the
relaxed scaled objective ``G(s) = F(s) - 2 lam w.s`` is

    d_j(s) = f.gains(s)_j - 2 lam w_j (1 - s_j);

a dummy gain 0 is appended (the "stop" branch of CSG, lines 4-6 of the seed's
Algorithm 1), and the argmax is relaxed by Gumbel-softmax with temperature ``tau``:

    p = softmax((d ++ [0] + G) / tau),   G_j = -log(-log U_j),  U_j ~ U(0, 1),
    s_{i+1} = s_i + p[:n] * (1 - s_i),

which keeps ``s`` in ``[0, 1]^n`` and ``sum(s) <= k``. Without noise, as ``tau -> 0``
each step is CSG's argmax and ``s_k`` is CSG's 0/1 selection. With ``f.gains`` in closed
form a step costs one gains evaluation, O(nnz), instead of the seed's 2^n enumeration.

**Partition matroids** (``Problem(groups=, capacity=)``): each coordinate's move is
scaled by what its group ``r(j)`` may still take, ``rho_j = clip(c_r - sum_{i in r} s_i,
0, 1)``. ``F`` is affine in each coordinate, so moving ``s_j`` by ``rho_j (1 - s_j)``
changes ``G`` by exactly ``rho_j d_j``; the step is

    p = softmax((rho * d ++ [0] + G) / tau),   s_{i+1} = s_i + p[:n] * rho * (1 - s_i),

and a group's sum grows by ``rho_r sum_{j in r} p_j (1 - s_j) <= rho_r <= room_r``: every
group stays within its capacity (and ``s`` in ``[0, 1]^n``, ``sum(s) <= k``). At 0/1
points ``rho`` is 1 in groups with room and 0 in full ones, whose elements then score 0
and do not move, like the stop branch: the noiseless ``tau -> 0`` limit (and ``hard``
without noise) is CSG on the matroid. ``hard`` moves the one-hot choice times ``rho``.
The clip's derivative is torch's: 1 on the closed interval ``[0, 1]``, 0 outside (the
clip at 0 only absorbs rounding). The recorded :func:`unroll`, the torch engine and
the compiled kernels support groups (their backwards carry the terms through ``rho``;
``docs/concepts.md``, "Partition matroids").

The forward runs without an autograd graph and the backward goes through the ``k``
steps by hand (one autograd Function over two engines: the batched torch path and, for
weighted coverage on CPU, compiled kernels), with ``f.gains_vjp`` for the gains' derivative
(closed form for coverage): recording every step's few dozen small ops costs more than
the steps themselves on small problems. :func:`unroll` is the recorded reference, used
for Monte Carlo gains (fresh samples per call) and for double backward. Rows are
independent, so a large batch runs in blocks of ``f.block_rows`` rows (the function's
plan, :mod:`relax.tuning`), and subnormal floats are flushed to zero while D-CSG runs
(:mod:`relax.denormals`): tiny softmax probabilities otherwise slow every operation on
them by tens of times (bench B2).

Reference: the seed, Section "Differentiable-Cost-Scaled Greedy (D-CSG) Algorithm";
Jang, Gu, Poole, "Categorical reparameterization with Gumbel-softmax", ICLR 2017.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from relax.denormals import flush_denormals
from relax.threads import planned_threads
from relax.tuning import Tuning
from relax.validation import all_finite, check_real
from solvers import dcsg_fused
from solvers.base import Solver
from solvers.problem import Problem
from solvers.registry import register

__all__ = ["DifferentiableCSG", "Trajectory", "gumbel_noise", "unroll"]


def gumbel_noise(uniform: torch.Tensor) -> torch.Tensor:
    """``-log(-log U)`` with ``U`` clamped into ``[eps, 1 - eps]``: never ``log(0)``."""
    eps = torch.finfo(uniform.dtype).eps
    u = uniform.clamp(eps, 1 - eps)
    return -torch.log(-torch.log(u))


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """The relaxed iterates of one D-CSG call (:meth:`DifferentiableCSG.trajectory`).

    ``iterates[i]`` is ``s_i`` (``iterates[0] = 0``, ``iterates[-1]`` the output), shape
    ``(..., n)``; ``probabilities[i]`` is step ``i``'s softmax ``p`` over the ``n``
    elements and the stop branch, shape ``(..., n + 1)``.
    """

    iterates: list[torch.Tensor]
    probabilities: list[torch.Tensor]


@register
class DifferentiableCSG(Solver):
    """Differentiable Cost-Scaled Greedy (the seed's D-CSG), on the cardinality
    constraint and, with a problem's groups, the partition matroid (module docstring).

    Options:
        tau: Gumbel-softmax temperature (> 0), in the units of the objective's gains:
            small ``tau`` follows CSG closely, large ``tau`` smooths (and biases) it.
        noise: add Gumbel noise to the gains. ``None`` (default) follows the module's
            mode: noise on in ``train()``, off in ``eval()``.
        hard: straight-through estimator: each step's choice is one-hot (0/1 output)
            in the forward pass, the softmax's gradient in the backward pass.
        seed: an int seed or a ``torch.Generator`` for the noise.
        fused: the compiled kernels of :mod:`solvers.dcsg_fused` (weighted coverage on
            CPU: only what each step changes is touched). ``None``
            (default) uses them where they apply and their modelled cost is no higher
            than the torch path's (:func:`fused_planned`),
            ``False`` never (the torch path), ``True`` requires them (``ValueError`` where
            they do not apply).
    """

    name = "dcsg"
    description = "D-CSG: CSG unrolled with Gumbel-softmax over the multilinear extension (seed)"
    differentiable = True
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        tau: float = 0.1
        noise: bool | None = None
        hard: bool = False
        seed: int | torch.Generator | None = None
        fused: bool | None = None

        def validate(self) -> None:
            """``tau`` must be a finite positive number."""
            check_real(self.tau, "tau", minimum=0.0, strict=True)
            if self.fused is not None and not isinstance(self.fused, bool):
                raise TypeError(f"fused: expected True, False or None, got {self.fused!r}")

    def _use_noise(self) -> bool:
        return self.training if self.options.noise is None else self.options.noise

    def plan(self, w: torch.Tensor) -> str:
        """The engine a call on ``w`` runs: ``"fused"`` (the compiled kernels, see the
        ``fused`` option), ``"torch"`` (the batched torch path) or ``"recorded"``
        (:func:`unroll` under autograd, for sampled gains, which differ from call to call
        so that a hand-written backward would have to re-draw them)."""
        if not self.problem.f.exact_multilinear:
            return "recorded"
        return "fused" if self._fused(w) else "torch"

    def trajectory(self, w: torch.Tensor) -> Trajectory:
        """Every step of one call on ``w`` (noise as the mode says), without a graph.

        It runs the recorded reference's steps (:func:`unroll`), so ``iterates[-1]``
        equals this solver's output to rounding; for inspecting a decision or measuring
        how much each step moves, not for training."""
        w = self.problem.check_costs(w)
        w = w.float() if torch.finfo(w.dtype).bits < 32 else w
        noise = self._noise(w) if self._use_noise() else None
        f, tau, hard = self.problem.f, self.options.tau, self.options.hard
        penalty = 2 * self.problem.lam * w
        s = torch.zeros_like(w)
        stop = torch.zeros(w.shape[:-1] + (1,), dtype=w.dtype, device=w.device)
        iterates, probabilities = [s], []
        grouped = self.problem.has_groups
        with torch.no_grad(), flush_denormals():
            for i in range(self.problem.budget):
                rho = _room_factor(self.problem, s) if grouped else None
                s, p, _ = _step(f.gains(s, check=False), s, penalty, stop, tau, hard,
                                None if noise is None else noise[i], rho)
                iterates.append(s)
                probabilities.append(p)
        return Trajectory(iterates, probabilities)

    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        plan = self.plan(w)
        noise = self._noise(w) if self._use_noise() else None
        if plan == "recorded":
            return unroll(self.problem, w, self.options.tau, self.options.hard, noise)
        engine = FUSED if plan == "fused" else TORCH
        if not (w.requires_grad and torch.is_grad_enabled()):
            with torch.no_grad():
                return engine.forward(self.problem, w, self.options.tau, self.options.hard,
                                      noise)[0]
        return _DCSGFunction.apply(w, engine, self.problem, self.options.tau,
                                   self.options.hard, noise)

    def _fused(self, w: torch.Tensor) -> bool:
        """Whether this call runs the compiled kernels (see the ``fused`` option)."""
        wanted = self.options.fused
        if wanted is False:
            return False
        why = fused_obstacle(self.problem, w)
        if why is not None and wanted:
            raise ValueError(f"fused: the compiled D-CSG kernels do not apply here: {why}")
        if why is None and wanted is None:
            return fused_planned(self.problem.f, w.numel() // w.shape[-1],
                                 self.problem.budget)
        return why is None

    def _noise(self, w: torch.Tensor) -> list[torch.Tensor]:
        """Gumbel noise for each step's logits ``(..., n + 1)``, drawn up front."""
        shape = w.shape[:-1] + (w.shape[-1] + 1,)
        return [gumbel_noise(self.random(shape, w)) for _ in range(self.problem.budget)]


def _room_factor(problem: Problem, s: torch.Tensor) -> torch.Tensor:
    """``rho_j = clip(c_r - sum_{i in r} s_i, 0, 1)`` for each element's group ``r``:
    the fraction of ``1 - s_j`` a step may add without overfilling the group."""
    return problem.room(s).clamp(0, 1)


def _step(gains: torch.Tensor, s: torch.Tensor, penalty: torch.Tensor, stop: torch.Tensor,
          tau: float, hard: bool, noise: torch.Tensor | None, rho: torch.Tensor | None = None
          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One D-CSG step from the gains at ``s``: ``(s_next, p, q)``, ``q`` the choice used.

    ``rho`` (groups, :func:`_room_factor`): each move and gain scaled by its group's room.
    """
    rest = torch.rsub(s, 1)  # 1 - s, without the Python operator wrapper (hot loop)
    if rho is None:
        logits = torch.cat([gains - penalty * rest, stop], dim=-1)
    else:
        logits = torch.cat([rho * (gains - penalty * rest), stop], dim=-1)
        rest = rho * rest  # the move's scale: s' = s + q rho (1 - s)
    if noise is not None:
        logits = logits + noise
    p = torch.softmax(logits / tau, dim=-1)
    q = p
    if hard:
        one_hot = torch.zeros_like(p).scatter(-1, p.argmax(-1, keepdim=True), 1.0)
        q = one_hot - p.detach() + p  # straight-through: one-hot forward, softmax backward
    return s + q[..., :-1] * rest, p, q


def _step_in_place(gains: torch.Tensor, s: torch.Tensor, penalty: torch.Tensor, tau: float,
                   hard: bool, noise: torch.Tensor | None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_step` without a graph, in fewer passes: ``(s_next, rest, p, q)``.

    The logits are written into one buffer (stop column 0) and scaled in place; ``rest``
    (``1 - s``) is returned for the backward, which needs it rather than ``s``.
    """
    rest = torch.rsub(s, 1)
    logits = torch.empty(s.shape[:-1] + (s.shape[-1] + 1,), dtype=s.dtype, device=s.device)
    torch.addcmul(gains, penalty, rest, value=-1, out=logits[..., :-1])
    p, q = _choose_in_place(logits, tau, hard, noise)
    return torch.addcmul(s, q[..., :-1], rest), rest, p, q


def _choose_in_place(logits: torch.Tensor, tau: float, hard: bool,
                     noise: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(p, q)`` from logits whose last (stop) column is still to be set: stop logit 0,
    noise added, ``p = softmax(logits / tau)`` (``logits`` overwritten), ``q`` the choice
    (``p``, or its one-hot argmax with ``hard``)."""
    logits[..., -1:].zero_()
    if noise is not None:
        logits.add_(noise)
    p = torch.softmax(logits.div_(tau), dim=-1)
    q = p
    if hard:
        q = torch.zeros_like(p).scatter_(-1, p.argmax(-1, keepdim=True), 1.0)
    return p, q


def _grouped_step_in_place(gains: torch.Tensor, s: torch.Tensor, penalty: torch.Tensor,
                           rho: torch.Tensor, tau: float, hard: bool,
                           noise: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """:func:`_step` with groups, without a graph: ``(s_next, rest, p, q, d)``, ``d`` the
    unscaled gains ``gains - 2 lam w (1 - s)`` (the backward's derivative in ``rho``)."""
    rest = torch.rsub(s, 1)
    d = torch.addcmul(gains, penalty, rest, value=-1)
    logits = torch.empty(s.shape[:-1] + (s.shape[-1] + 1,), dtype=s.dtype, device=s.device)
    torch.mul(rho, d, out=logits[..., :-1])
    p, q = _choose_in_place(logits, tau, hard, noise)
    return s + q[..., :-1] * (rho * rest), rest, p, q, d


def unroll(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
           noise: list[torch.Tensor] | None = None) -> torch.Tensor:
    """D-CSG recorded by autograd (differentiable to any order): the reference path.

    With groups each step is scaled by :func:`_room_factor`, differentiated through (the
    clip's derivative: 1 on ``[0, 1]``, 0 outside)."""
    f = problem.f
    penalty = 2 * problem.lam * w
    s = torch.zeros_like(w)
    stop = torch.zeros(w.shape[:-1] + (1,), dtype=w.dtype, device=w.device)
    grouped = problem.has_groups
    for i in range(problem.budget):
        gains = f.gains(s, check=False)
        rho = _room_factor(problem, s) if grouped else None
        s, _, _ = _step(gains, s, penalty, stop, tau, hard, None if noise is None else noise[i],
                        rho)
    return s


def _forward(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
             noise: list[torch.Tensor] | None) -> tuple[torch.Tensor, list[Any]]:
    """D-CSG without a graph; returns ``s_k`` and, per block of rows, what the backward
    needs: ``[(rows, tape)]``, ``rows`` a slice of the flattened batch (``None``: all).

    Rows are independent, so the batch runs in blocks of ``f.block_rows`` rows when the
    function asks for it (on CPU: smaller temporaries for very large batches); the noise
    was drawn for the whole batch beforehand, so the result does not depend on the
    blocking.
    """
    n = w.shape[-1]
    flat = w.reshape(-1, n)
    rows = flat.shape[0]
    block = problem.f.block_rows(w) or rows
    if rows <= block:
        s, tape = _forward_block(problem, w, tau, hard, noise)
        return s, [(None, tape)]
    parts, tapes = [], []
    for start in range(0, rows, block):
        part = slice(start, start + block)
        part_noise = None if noise is None else [z.reshape(-1, n + 1)[part] for z in noise]
        s, tape = _forward_block(problem, flat[part], tau, hard, part_noise)
        parts.append(s)
        tapes.append((part, tape))
    return torch.cat(parts).reshape(w.shape), tapes


def _forward_block(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                   noise: list[torch.Tensor] | None) -> tuple[torch.Tensor, list[Any]]:
    """D-CSG on one block of rows without a graph: ``s_k`` and the per-step tape."""
    f = problem.f
    penalty = 2 * problem.lam * w
    s = torch.zeros_like(w)
    tape = []
    grouped = problem.has_groups
    for i in range(problem.budget):
        gains, vjp = f.gains_vjp(s, check=False)
        z = None if noise is None else noise[i]
        if grouped:
            room = problem.room(s)
            rho = room.clamp(0, 1)
            s, rest, p, q, d = _grouped_step_in_place(gains, s, penalty, rho, tau, hard, z)
            tape.append((rest, p, q, vjp, rho, d, (room >= 0) & (room <= 1)))
        else:
            s, rest, p, q = _step_in_place(gains, s, penalty, tau, hard, z)
            tape.append((rest, p, q, vjp))
    return s, tape


def _backward_block(problem: Problem, w: torch.Tensor, grad: torch.Tensor,
                    tape: list[Any], tau: float) -> torch.Tensor:
    """The gradient with respect to ``w`` of one block, through its ``k`` steps."""
    if problem.has_groups:
        return _grouped_backward_block(problem, w, grad, tape, tau)
    lam2 = 2 * problem.lam
    penalty = lam2 * w
    gs = grad.to(w.dtype)
    gw = torch.zeros_like(w)
    for rest, p, q, vjp in reversed(tape):
        pn = p[..., :-1]
        dq = gs * rest
        # dz = p (dq - <p, dq>) / tau, the softmax's backward (the stop logit is constant)
        dz = torch.sub(dq, torch.linalg.vecdot(pn, dq).unsqueeze(-1)).mul_(pn).div_(tau)
        # gs' = gs (1 - q) + vjp_gains(dz) + 2 lam w dz
        gs_next = vjp(dz).addcmul_(penalty, dz).add_(gs).addcmul_(gs, q[..., :-1], value=-1)
        gw.addcmul_(dz, rest, value=-lam2)
        gs = gs_next
    return gw


def _grouped_backward_block(problem: Problem, w: torch.Tensor, grad: torch.Tensor,
                            tape: list[Any], tau: float) -> torch.Tensor:
    """:func:`_backward_block` with groups. Step ``s' = s + q rho (1 - s)``, logits
    ``rho d``, ``rho = clip(room, 0, 1)``, ``room_r = c_r - sum_{i in r} s_i``:

        dq = g' rho (1 - s),  dz = p (dq - <p, dq>) / tau,  dd = rho dz,
        g_rho = dz d + g' q (1 - s)  (kept where 0 <= room <= 1, the clip's derivative),
        g_s = g' (1 - q rho) + vjp_gains(dd) + 2 lam w dd - sum_{j in r(.)} g_rho_j,
        g_w += -2 lam dd (1 - s).
    """
    lam2 = 2 * problem.lam
    penalty = lam2 * w
    gs = grad.to(w.dtype)
    gw = torch.zeros_like(w)
    groups, _ = problem.partition_on(w.device)
    for rest, p, q, vjp, rho, d, inside in reversed(tape):
        pn, qn = p[..., :-1], q[..., :-1]
        dq = gs * rho * rest
        dz = torch.sub(dq, torch.linalg.vecdot(pn, dq).unsqueeze(-1)).mul_(pn).div_(tau)
        dd = dz * rho
        g_rho = torch.addcmul(dz * d, gs * qn, rest).mul_(inside)
        g_room = problem.group_sums(g_rho).index_select(-1, groups)
        gs_next = vjp(dd).addcmul_(penalty, dd).add_(gs).sub_(gs * qn * rho).sub_(g_room)
        gw.addcmul_(dd, rest, value=-lam2)
        gs = gs_next
    return gw


def _replayed_backward(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                       noise: list[torch.Tensor] | None, grad: torch.Tensor) -> torch.Tensor:
    """A backward with ``create_graph=True``: the recorded path :func:`unroll` with the
    same noise, differentiated by autograd, so higher derivatives stay exact."""
    with torch.enable_grad():
        x = unroll(problem, w, tau, hard, noise)
        (gw,) = torch.autograd.grad(x, w, grad, create_graph=True)
    return gw


class _TorchEngine:
    """The batched torch path: blocks of rows, the backward through the ``k`` steps by hand.

    Recording every step costs a graph of a few dozen small ops per step; the backward of
    ``s' = s + q (1 - s)``, ``q = softmax(([d, 0] + G) / tau)``, ``d = gains(s) - 2 lam w (1 - s)``
    is short in closed form:

        dq = g' (1 - s),   dz = p (dq - <p, dq>) / tau   (the stop logit is constant),
        g_s = g' (1 - q) + vjp_gains(s)(dz) + 2 lam w dz,   g_w += -2 lam dz (1 - s),

    with ``vjp_gains`` from ``f.gains_vjp`` (closed form for coverage). ``hard=True``
    uses the one-hot ``q`` in ``g' (1 - q)`` and the softmax ``p`` in ``dz`` (straight-
    through).
    """

    @staticmethod
    def forward(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                noise: list[torch.Tensor] | None) -> tuple[torch.Tensor, Any]:
        with flush_denormals():
            return _forward(problem, w, tau, hard, noise)

    @staticmethod
    def backward(problem: Problem, w: torch.Tensor, grad: torch.Tensor, tapes: Any,
                 tau: float, hard: bool) -> torch.Tensor:
        with flush_denormals():
            if tapes[0][0] is None:
                return _backward_block(problem, w, grad, tapes[0][1], tau)
            n = w.shape[-1]
            flat_w, flat_grad = w.reshape(-1, n), grad.reshape(-1, n)
            return torch.cat([_backward_block(problem, flat_w[part], flat_grad[part], tape,
                                              tau) for part, tape in tapes]).reshape(w.shape)


class _FusedEngine:
    """The compiled kernels of :mod:`solvers.dcsg_fused` (weighted coverage on CPU), every
    row in one call: each step touches only what it changes."""

    @staticmethod
    def forward(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                noise: list[torch.Tensor] | None) -> tuple[torch.Tensor, Any]:
        return _fused_rows(problem, w, tau, hard, noise)

    @staticmethod
    def backward(problem: Problem, w: torch.Tensor, grad: torch.Tensor, tapes: Any,
                 tau: float, hard: bool) -> torch.Tensor:
        if tapes is None:
            return torch.zeros_like(w)
        n = w.shape[-1]
        gw = dcsg_fused.fused_backward(problem.f.coverage_layout(), w.reshape(-1, n),
                                       problem.lam, tau, hard, tapes, grad.reshape(-1, n),
                                       _prefetched(problem))
        return gw.reshape(w.shape)


TORCH, FUSED = _TorchEngine(), _FusedEngine()


class _DCSGFunction(torch.autograd.Function):
    """D-CSG over one of its engines: the engine's forward records a tape, its backward
    reads it. A double backward (``create_graph=True``) replays the recorded path
    :func:`unroll` with the same noise, whatever the engine, so higher derivatives stay
    exact; the engines are tested against :func:`unroll` and against each other."""

    # forward takes ctx (no setup_context): torch binds a setup_context forward's
    # arguments through inspect.signature on every call, a measurable share of B1.
    @staticmethod
    def forward(ctx: Any, w: torch.Tensor, engine: Any, problem: Problem, tau: float,
                hard: bool, noise: list[torch.Tensor] | None) -> torch.Tensor:
        s, ctx.tape = engine.forward(problem, w, tau, hard, noise)
        ctx.engine, ctx.problem, ctx.tau, ctx.hard, ctx.noise = engine, problem, tau, hard, noise
        ctx.save_for_backward(w)
        return s

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (w,) = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: replay the recorded path
            gw = _replayed_backward(ctx.problem, w, ctx.tau, ctx.hard, ctx.noise, grad)
        else:
            f = ctx.problem.f  # grad mode is off here (a backward without create_graph)
            with planned_threads(w.numel() // w.shape[-1] * f.entries, w.device, f.tuning):
                gw = ctx.engine.backward(ctx.problem, w, grad, ctx.tape, ctx.tau, ctx.hard)
        _check_finite_gradient(gw, grad, ctx.problem.budget, ctx.tau, ctx.hard)
        return gw, None, None, None, None, None


def _check_finite_gradient(gw: torch.Tensor, grad: torch.Tensor, k: int, tau: float,
                           hard: bool) -> None:
    """Raise where the vector-Jacobian product left the dtype's range although the
    incoming cotangent is finite: its chain of ``k`` steps multiplies by up to about
    ``gains / tau`` per step (B3's instance in float64, ``hard=True``: 1e25 at ``k = 20``,
    1e70 at ``k = 50``), and in float32 that overflows to inf, then NaN, silently."""
    if all_finite(gw) or not all_finite(grad):
        return
    limit = torch.finfo(gw.dtype).max
    raise FloatingPointError(
        f"dcsg: the gradient with respect to w overflowed {gw.dtype} (entries past "
        f"{limit:.1e}) over k = {k} steps at tau = {tau}{' with hard=True' if hard else ''}: "
        f"use float64 costs, a larger tau, fewer steps"
        f"{' or hard=False (the straight-through chain grows fastest)' if hard else ''}")


def fused_planned(f: Any, rows: int, steps: int) -> bool:
    """Whether ``fused=None`` sends a batch of ``rows`` rows (``steps`` steps) to the
    compiled kernels: where :func:`engine_costs` finds them no costlier than the torch
    path."""
    fused, torch_path = engine_costs(f, rows, steps)
    return fused <= torch_path


# The cost model: per engine, (relax.tuning field, its multiplier from rows, steps, n and
# nnz). engine_costs sums them; bench B5 fits the fields to its times with the same terms.
COST_TERMS: dict[str, tuple[tuple[str, Callable[[int, int, int, int], int]], ...]] = {
    "fused": (("fused_call_ps", lambda r, k, n, z: 1),
              ("fused_row_step_ps", lambda r, k, n, z: r * k),
              ("fused_element_step_ps", lambda r, k, n, z: r * k * n),
              ("fused_incidence_step_ps", lambda r, k, n, z: r * k * z)),
    "torch": (("torch_step_ps", lambda r, k, n, z: k),
              ("torch_shared_incidence_step_ps", lambda r, k, n, z: k * z),
              ("torch_element_step_ps", lambda r, k, n, z: r * k * n),
              ("torch_incidence_step_ps", lambda r, k, n, z: r * k * z)),
}


def engine_costs(f: Any, rows: int, steps: int) -> tuple[float, float]:
    """The modelled times (picoseconds) of the compiled kernels and the torch path on a
    batch of ``rows`` rows: the kernels run row by row at a cost per step that grows with
    ``n`` (each step's softmax), the torch path shares a cost per step over the
    incidences among its rows (:data:`COST_TERMS`, the ``fused_*`` and ``torch_*`` fields
    of :mod:`relax.tuning`; bench case B5 fused-rows)."""
    return _modelled(f.tuning, rows, steps, f.n, f.entries - f.n)


@functools.lru_cache(maxsize=256)
def _modelled(tuning: Tuning, rows: int, steps: int, n: int, nnz: int) -> tuple[float, float]:
    """:func:`engine_costs` of one size under one (frozen, hashable) table: a call's plan
    is looked up, not summed again (a few us of a small call's Python)."""
    fused, torch_path = (
        float(sum(getattr(tuning, name) * term(rows, steps, n, nnz)
                  for name, term in COST_TERMS[engine])) for engine in ("fused", "torch"))
    return fused, torch_path


def fused_obstacle(problem: Problem, w: torch.Tensor) -> str | None:
    """Why the compiled kernels cannot run D-CSG on ``w`` (``None``: they can)."""
    if not dcsg_fused.available():
        return "numba is not installed"
    if not problem.f.has_coverage_layout:
        return f"{type(problem.f).__name__} has no coverage layout (weighted coverage has)"
    if w.device.type != "cpu":
        return f"w is on {w.device} (the kernels run on CPU)"
    if w.dtype not in dcsg_fused.DTYPES:
        return f"w has dtype {w.dtype} (float32 or float64 expected)"
    return None


def _fused_rows(problem: Problem, w: torch.Tensor, tau: float, hard: bool,
                noise: list[torch.Tensor] | None) -> tuple[torch.Tensor, Any]:
    """D-CSG through the compiled kernels (all rows in one call): ``s_k`` and the tape
    (``None`` for an empty batch)."""
    n, k = w.shape[-1], problem.budget
    flat = w.detach().reshape(-1, n)
    if flat.shape[0] == 0:
        return torch.zeros_like(w), None
    steps = None if noise is None else torch.stack(noise, dim=-2).reshape(-1, k, n + 1)
    s, tape = dcsg_fused.fused_forward(problem.f.coverage_layout(), flat, problem.lam, k,
                                       tau, hard, steps, _partition(problem),
                                       _prefetched(problem))
    return s.reshape(w.shape), tape


def _prefetched(problem: Problem) -> bool:
    """Whether the compiled kernels prefetch rows on ``problem``'s function: from
    ``tuning.prefetch_min_entries`` incidences (bench B5 prefetch)."""
    f = problem.f
    return f.entries - f.n >= f.tuning.prefetch_min_entries


def _partition(problem: Problem) -> dcsg_fused.Partition | None:
    """The problem's groups as the compiled kernels take them (``None`` without)."""
    if not problem.has_groups:
        return None
    groups, capacity = problem.partition_on("cpu")
    return dcsg_fused.Partition(groups.numpy(), capacity.numpy().astype(np.float64))
