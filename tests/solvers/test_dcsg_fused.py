"""The compiled D-CSG kernels (solvers.dcsg_fused) against the torch path and the recorded
unroll: values, gradients, exact ones, noise, hard mode, batches, elements and targets
without entries, the lazy bound, groups (a partition matroid). Which engine a call takes
is tested in test_dcsg.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dcsg_checks import (
    _check_fused_against_unroll,
    _grouped_problem,
    _instance,
    _random_groups,
)

import relax
from solvers import Problem, dcsg_fused, make

# numba is a required dependency; these skips only fire where it fails to import
# (an unsupported platform), where D-CSG runs its torch path and there is nothing to test.
NO_NUMBA = "numba is not importable here, so the compiled kernels cannot run"

F64 = torch.float64
pytestmark = pytest.mark.skipif(not dcsg_fused.available(), reason=NO_NUMBA)


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_fused_kernels_equal_the_recorded_unroll(hard, noise):
    # tau = 0.05 makes most probabilities underflow (the lazy bound skips coordinates),
    # 0.7 keeps every coordinate in the support.
    rng = np.random.default_rng(50)
    problem, W = _instance(rng, 9, 25, 0.3, 4)
    for tau in (0.05, 0.7):
        _check_fused_against_unroll(problem, W, tau, hard, noise, rng, compiled=True)


def _on_both_engines(problem, W, probe, **options):
    """``(x, grad)`` of the kernels and of the torch path (noise on, seed 9), the gradient
    along ``probe``."""
    results = []
    for fused in (True, False):
        solver = make("dcsg", problem, noise=True, seed=9, fused=fused, **options)
        w = W.clone().requires_grad_()
        x = solver(w)
        (g,) = torch.autograd.grad((x * probe).sum(), w)
        results.append((x, g))
    return results


@pytest.mark.parametrize("hard", [False, True])
@pytest.mark.parametrize("tau", [0.002, 0.05])
def test_fused_kernels_match_the_torch_path_at_scale(hard, tau):
    # Many steps on a few hundred elements: the lazy re-evaluation, the undo log and the
    # restricted backward all engage. float64, so rounding stays far below the tolerance;
    # at tau = 0.002 logits spread over more than float64's exponent range, so most
    # probabilities underflow and the lazy bound skips coordinates. The backward clears
    # dP entry by entry at tau = 0.002 (23 of 24 steps) and by sweeps at 0.05 (all).
    rng = np.random.default_rng(51)
    problem, W = _instance(rng, 300, 900, 0.02, 12, batch=(2,))
    probe = torch.from_numpy(rng.standard_normal(W.shape))
    (x, g), (x_ref, g_ref) = _on_both_engines(problem, W, probe, tau=tau, hard=hard)
    torch.testing.assert_close(x, x_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g, g_ref, rtol=1e-7, atol=1e-7 * g_ref.abs().max().item())
    # The same supports: no coordinate with a normal probability is skipped (their
    # values, down to 1e-300, are far below the tolerance above).
    assert torch.equal(x > 0, x_ref > 0)
    assert torch.equal(g != 0, g_ref != 0)
    assert ((x > 0) & (x < 1e-3)).any() or hard  # a wide support, not a one-hot path
    assert tau > 0.01 or (x == 0).any()  # and at the small tau, skipped coordinates


def test_fused_kernels_gradcheck():
    rng = np.random.default_rng(52)
    problem, W = _instance(rng, 8, 20, 0.35, 3, batch=(2,))
    solver = make("dcsg", problem, tau=0.4, noise=False, fused=True)
    w = W.clone().requires_grad_()
    assert torch.autograd.gradcheck(solver, (w,), eps=1e-6, atol=1e-6)


def test_fused_kernels_exact_ones():
    # A tiny temperature rounds the chosen probability to 1: s_i = 1 exactly, so the
    # backward needs the leave-one-out products at those coordinates.
    rng = np.random.default_rng(53)
    problem, W = _instance(rng, 10, 30, 0.3, 5)
    x = make("dcsg", problem, tau=1e-3, noise=False, fused=True)(W)
    assert (x == 1).sum() >= 3
    for tau in (1e-3, 0.02):
        _check_fused_against_unroll(problem, W, tau, False, False, rng, compiled=True)


def test_fused_float32_agrees_with_float64():
    rng = np.random.default_rng(54)
    problem, W = _instance(rng, 200, 600, 0.03, 8, batch=(1,))
    solver = make("dcsg", problem, tau=0.5, noise=False, fused=True)
    probe = torch.from_numpy(rng.standard_normal(W.shape))
    out = {}
    for dtype in (torch.float32, F64):
        w = W.to(dtype).requires_grad_()
        x = solver(w)
        assert x.dtype == dtype
        (g,) = torch.autograd.grad((x * probe.to(dtype)).sum(), w)
        out[dtype] = (x.double(), g.double())
    torch.testing.assert_close(out[torch.float32][0], out[F64][0], rtol=1e-4, atol=1e-4)
    scale = out[F64][1].abs().max().item()
    torch.testing.assert_close(out[torch.float32][1], out[F64][1], rtol=1e-3, atol=1e-3 * scale)


def test_fused_batches_and_edge_shapes():
    rng = np.random.default_rng(55)
    problem, W = _instance(rng, 7, 15, 0.3, 3, batch=(2, 3))
    solver = make("dcsg", problem, tau=0.3, noise=False, fused=True)
    x = solver(W)
    assert x.shape == W.shape
    rows = torch.stack([solver(W.reshape(-1, 7)[r]) for r in range(6)]).reshape(W.shape)
    torch.testing.assert_close(x, rows, rtol=0, atol=0)
    empty = W[:0].clone().requires_grad_()
    y = solver(empty)
    assert y.shape == (0, 3, 7)
    y.sum().backward()
    assert empty.grad.shape == empty.shape


def test_fused_elements_and_targets_without_entries():
    # Element 0 covers nothing, target 4 is covered by nobody; and a function with no
    # incidence at all.
    inc = np.zeros((5, 6), dtype=bool)
    inc[1, [0, 1]] = inc[2, [1, 2]] = inc[3, [2, 3, 5]] = inc[4, [5]] = True
    f = relax.WeightedCoverage(inc, np.arange(1.0, 7.0))
    W = torch.tensor([[0.1, 0.4, 0.3, 0.9, 0.2]], dtype=F64)
    problem = Problem(f, k=3, lam=0.5)
    rng = np.random.default_rng(56)
    _check_fused_against_unroll(problem, W, 0.3, False, False, rng, compiled=True)
    blank = Problem(relax.WeightedCoverage(np.zeros((4, 3), dtype=bool)), k=2, lam=0.5)
    _check_fused_against_unroll(blank, W[:, :4], 0.3, True, False, rng, compiled=True)


def test_fused_double_backward_replays_the_unroll():
    rng = np.random.default_rng(57)
    problem, W = _instance(rng, 6, 14, 0.35, 3, batch=(1,))
    solver = make("dcsg", problem, tau=0.8, noise=False, fused=True)
    w = W.clone().requires_grad_()
    assert torch.autograd.gradgradcheck(solver, (w,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_lazy_bound_keeps_every_normal_probability(dtype):
    # Each step's softmax support from the kernel against a plain evaluation at the same
    # point: every gain exact, every probability under the dtype's smallest normal
    # flushed. A looser skip (or a stale gain) changes the support or the values.
    rng = np.random.default_rng(60)
    problem, W = _instance(rng, 300, 900, 0.02, 15, batch=(1,))
    f, w = problem.f, W[0].to(dtype)
    tau = 0.002 if dtype == F64 else 0.02
    _, tape = dcsg_fused.fused_forward(f.coverage_layout(), w[None], problem.lam,
                                       problem.budget, tau, False, None)
    tiny = torch.finfo(dtype).tiny
    skipped = 0
    for t in range(problem.budget):
        rest = torch.from_numpy(tape.rests(0)[t]).double()
        gains = f.gains(1 - rest)
        logits = torch.cat([gains - 2 * problem.lam * w.double() * rest,
                            torch.zeros(1, dtype=F64)]) / tau
        expo = torch.exp(logits - logits.max())
        expo = torch.where(expo < tiny, 0.0, expo)
        p = expo / expo.sum()
        p = torch.where(p < tiny, 0.0, p)
        got = torch.from_numpy(tape.probs(0)[t]).double()
        assert torch.equal(got > 0, p > 0), t
        # float32: a P is kept in float32, so logits carry ~1e-6 x gains / tau of error
        rtol = 1e-9 if dtype == F64 else 1e-3
        torch.testing.assert_close(got, p.to(dtype).double(), rtol=rtol, atol=0)
        skipped += int((p == 0).sum())
    assert skipped > problem.budget * 100  # most coordinates were skipped


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_grouped_kernels_equal_the_recorded_unroll(hard, noise):
    # Groups of 1-5 elements with capacities 1 or 2 fill up within k steps, so rho falls
    # below 1 and to 0 (full groups score 0, like the stop branch); tau = 0.05 also puts
    # rooms exactly at 0 and 1, the clip's kinks.
    rng = np.random.default_rng(63)
    for n, k in ((9, 4), (14, 6)):
        problem, W = _grouped_problem(rng, "coverage", n=n, k=k)
        for tau in (0.05, 0.7):
            _check_fused_against_unroll(problem, W, tau, hard, noise, rng, compiled=True)


def test_grouped_kernels_match_the_torch_path_at_scale():
    # A few hundred elements in groups of up to 5, capacity 1: the lazy bound, the undo
    # log and the restricted backward engage while rho moves.
    rng = np.random.default_rng(64)
    base, W = _instance(rng, 300, 900, 0.02, 12, batch=(2,))
    groups = _random_groups(rng, 300)
    problem = Problem(base.f, k=12, lam=base.lam, groups=groups, capacity=1)
    probe = torch.from_numpy(rng.standard_normal(W.shape))
    (x, g), (x_ref, g_ref) = _on_both_engines(problem, W, probe, tau=0.05)
    torch.testing.assert_close(x, x_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g, g_ref, rtol=1e-7, atol=1e-7 * g_ref.abs().max().item())
    assert problem.is_feasible(x.detach(), atol=1e-12).all()
    assert (problem.room(x.detach()) < 0.5).any()  # the constraint binds


def test_grouped_kernels_float32_batches_and_feasibility():
    rng = np.random.default_rng(65)
    problem, W = _grouped_problem(rng, "coverage", n=12, k=5, batch=(2, 3))
    solver = make("dcsg", problem, tau=0.3, noise=False, fused=True)
    x = solver(W)
    rows = torch.stack([solver(W.reshape(-1, 12)[r]) for r in range(6)]).reshape(W.shape)
    torch.testing.assert_close(x, rows, rtol=0, atol=0)
    low = solver(W.float())
    assert low.dtype == torch.float32 and problem.is_feasible(low).all()
    torch.testing.assert_close(low.double(), x, rtol=1e-4, atol=1e-4)
    w = W.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: make("dcsg", problem, tau=0.5, noise=False,
                                                   fused=True)(v), (w[:1, :1],))


def test_prefetch_row_reads_nothing_and_changes_nothing():
    # A prefetch is a hint: rows of any width (empty, one line, several lines, the last
    # row of the array) compile and run, and the arrays keep their values.
    import numba

    from solvers._prefetch import prefetch_row

    @numba.njit
    def walk(ptr, index):
        total = 0
        for j in range(ptr.shape[0] - 1):
            prefetch_row(ptr, index, j)
            for q in range(ptr[j], ptr[j + 1]):
                total += index[q]
        return total

    ptr = np.array([0, 0, 1, 17, 40, 40], np.uint64)
    for dtype in (np.uint32, np.uint64):
        index = np.arange(40, dtype=dtype)
        assert walk(ptr, index) == sum(range(40))
        np.testing.assert_array_equal(index, np.arange(40))


@pytest.mark.parametrize("grouped", [False, True])
def test_the_row_prefetch_changes_no_value(grouped):
    # tuning.prefetch_min_entries only moves where the kernels ask for rows ahead: the
    # outputs and gradients with and without it are bitwise equal (float32, noise on),
    # and the default plan follows the cut-off.
    import dataclasses

    from solvers.dcsg import _prefetched

    rng = np.random.default_rng(52)
    problem, W = _instance(rng, 200, 600, 0.05, 8, batch=(3,))
    if grouped:
        groups = torch.from_numpy(rng.integers(0, 4, 200))
        problem = Problem(problem.f, k=8, lam=problem.lam, groups=groups,
                          capacity=torch.tensor([1, 2, 2, 3]))
    W = W.float()
    probe = torch.from_numpy(rng.standard_normal(W.shape)).float()
    f = problem.f
    results = []
    for cutoff in (0, 10**12):
        f.tuning = dataclasses.replace(f.tuning, prefetch_min_entries=cutoff)
        assert _prefetched(problem) is (cutoff == 0)
        solver = make("dcsg", problem, noise=True, seed=4, fused=True)
        w = W.clone().requires_grad_()
        x = solver(w)
        (g,) = torch.autograd.grad((x * probe).sum(), w)
        results.append((x, g))
    (x_on, g_on), (x_off, g_off) = results
    assert torch.equal(x_on, x_off) and torch.equal(g_on, g_off)


def _lent_instance(monkeypatch, seed, n, m, density, k, rows):
    """A small float32 instance, its probe and layout, with the lent path on at its size
    (workspace.LENT_MIN_BYTES at 0)."""
    from relax._kernels import workspace

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)
    rng = np.random.default_rng(seed)
    problem, W = _instance(rng, n, m, density, k, batch=(rows,))
    probe = torch.from_numpy(rng.standard_normal(W.shape)).float()
    return problem, W.float(), probe, problem.f.coverage_layout()


def test_the_tape_lives_in_recycled_buffers_whose_old_contents_change_nothing(monkeypatch):
    # The tape's lists, local ids and a P are lent (relax._kernels.workspace): a freed
    # tape's memory is the next forward's, whatever it holds. Filled with NaN and huge
    # indices, the pool gives bitwise the values of fresh memory, forward and backward.
    import gc

    from relax._kernels import workspace

    problem, W, probe, layout = _lent_instance(monkeypatch, 57, 120, 400, 0.05, 9, 3)

    def run():
        solver = make("dcsg", problem, noise=True, seed=5, fused=True)
        w = W.clone().requires_grad_()
        x = solver(w)
        (g,) = torch.autograd.grad((x * probe).sum(), w)
        return x.detach(), g  # the graph (and the tape in it) freed with x

    workspace.clear()
    x_fresh, g_fresh = run()
    gc.collect()
    pooled = [b for free in workspace._pool.values() for b in free]
    assert len(pooled) == len(dcsg_fused._LENT)  # every lent buffer came back
    for buffer in pooled:
        buffer.fill(np.nan if buffer.dtype.kind == "f" else np.iinfo(buffer.dtype).max)
    x_stale, g_stale = run()
    assert torch.equal(x_stale, x_fresh) and torch.equal(g_stale, g_fresh)
    # The next forward writes into a freed tape's memory, not into a live tape's.
    _, tape = dcsg_fused.fused_forward(layout, W, problem.lam, 9, 0.1, False, None)
    log = tape.log_value.base if tape.log_value.base is not None else tape.log_value
    _, live = dcsg_fused.fused_forward(layout, W, problem.lam, 9, 0.1, False, None)
    assert not np.shares_memory(live.log_value, log)
    del tape, live
    gc.collect()
    _, again = dcsg_fused.fused_forward(layout, W, problem.lam, 9, 0.1, False, None)
    assert np.shares_memory(again.log_value, log)
    workspace.clear()


def test_the_kept_numbering_changes_no_value_and_keeps_live_tapes_valid(monkeypatch):
    # Local target ids persist per layout and dtype (dcsg_fused._numbered): a call maps
    # only rows no call read before. Values are bitwise those of a fresh numbering, a tape
    # stays valid while later calls extend the numbering, and a call that finds the
    # numbering busy (another thread) takes another.
    from solvers._dcsg_forward import new_local

    problem, W, probe, layout = _lent_instance(monkeypatch, 58, 150, 500, 0.04, 7, 2)
    other = W.flip(-1).contiguous()  # other costs: other rows evaluated, new ids

    def both(w, tau=0.1):
        s, tape = dcsg_fused.fused_forward(layout, w, problem.lam, 7, tau, False, None)
        return s, tape

    s_first, tape_first = both(W)
    (numbering,) = dcsg_fused._NUMBERINGS[(id(layout), np.dtype(np.float32).str)]
    first_ids = numbering.assigned
    assert 0 < first_ids <= layout.weights.shape[0]
    s_other, _ = both(other, tau=0.5)  # extends the numbering
    assert numbering.assigned > first_ids
    g_first = dcsg_fused.fused_backward(layout, W, problem.lam, 0.1, False, tape_first, probe)
    # The same calls on a fresh numbering (a new layout object: its own numbering).
    fresh = type(layout)(**{name: getattr(layout, name).copy()
                            for name in layout.__dataclass_fields__})
    s_ref, tape_ref = dcsg_fused.fused_forward(fresh, W, problem.lam, 7, 0.1, False, None)
    g_ref = dcsg_fused.fused_backward(fresh, W, problem.lam, 0.1, False, tape_ref, probe)
    assert torch.equal(s_first, s_ref) and torch.equal(g_first, g_ref)
    s_ref2, _ = dcsg_fused.fused_forward(fresh, other, problem.lam, 7, 0.5, False, None)
    assert torch.equal(s_other, s_ref2)
    # Busy: the call takes a second numbering and leaves the first as it was.
    before = numbering.assigned
    with numbering.lock:
        s_busy, tape_busy = both(W)
    assert numbering.assigned == before
    assert len(dcsg_fused._NUMBERINGS[(id(layout), np.dtype(np.float32).str)]) == 2
    assert not np.shares_memory(tape_busy.local_tgt, numbering.local.e_tgt)
    g_busy = dcsg_fused.fused_backward(layout, W, problem.lam, 0.1, False, tape_busy, probe)
    assert torch.equal(s_busy, s_ref) and torch.equal(g_busy, g_ref)
    assert new_local(layout.e_ptr, layout.e_tgt, 5, np.float64).weights.dtype == np.float64


def test_past_the_kept_numberings_a_call_numbers_its_own(monkeypatch):
    from relax._kernels import workspace

    monkeypatch.setattr(workspace, "LENT_MIN_BYTES", 0)
    rng = np.random.default_rng(60)
    problem, W = _instance(rng, 60, 200, 0.08, 5, batch=(2,))
    layout = problem.f.coverage_layout()
    monkeypatch.setattr(dcsg_fused, "KEPT_NUMBERINGS", 1)
    s_ref, _ = dcsg_fused.fused_forward(layout, W, problem.lam, 5, 0.2, False, None)
    (kept,) = dcsg_fused._NUMBERINGS[(id(layout), np.dtype(np.float64).str)]
    with kept.lock:  # held by "another call"
        s, tape = dcsg_fused.fused_forward(layout, W, problem.lam, 5, 0.2, False, None)
    assert len(dcsg_fused._NUMBERINGS[(id(layout), np.dtype(np.float64).str)]) == 1
    assert not np.shares_memory(tape.local_tgt, kept.local.e_tgt)
    assert torch.equal(s, s_ref)


def test_small_and_lent_calls_give_bitwise_the_same_values(monkeypatch):
    # Under workspace.LENT_MIN_BYTES a call makes its lists and numbering in the kernel
    # (_forward_rows_fresh); above it they are lent and kept. Same values either way.
    from relax._kernels import workspace

    rng = np.random.default_rng(61)
    problem, W = _instance(rng, 80, 250, 0.07, 6, batch=(3,))
    W = W.float()
    probe = torch.from_numpy(rng.standard_normal(W.shape)).float()
    out = []
    for threshold in (1 << 40, 0):
        monkeypatch.setattr(workspace, "LENT_MIN_BYTES", threshold)
        solver = make("dcsg", problem, seed=2, fused=True)
        w = W.clone().requires_grad_()
        x = solver(w)
        (g,) = torch.autograd.grad((x * probe).sum(), w)
        out.append((x, g))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])


def _sparse_instance(rng):
    # Few targets per element, about one element per target: a step's moves reach few
    # rows, so the kernels keep the other gains from earlier steps instead of summing them.
    return _instance(rng, 400, 4000, 0.0025, 12, batch=(1,))


@pytest.mark.parametrize("hard", [False, True])
def test_reused_gains_are_the_gains_at_each_step(hard):
    # Each step's softmax from the tape against a plain evaluation of every gain at that
    # step's point: a reused gain that a move made stale would change a probability. The
    # check also finds rows of a step's support that the previous step's moves did not
    # reach, which the kernel took from the earlier sum (the mechanism engages).
    rng = np.random.default_rng(71)
    problem, W = _sparse_instance(rng)
    f, w, tau = problem.f, W[0], 0.05
    layout = f.coverage_layout()
    _, tape = dcsg_fused.fused_forward(layout, w[None], problem.lam, problem.budget, tau,
                                       hard, None)
    incidence = np.zeros((f.n, layout.weights.shape[0]), bool)
    for j in range(f.n):
        incidence[j, layout.e_tgt[layout.e_ptr[j]:layout.e_ptr[j + 1]]] = True
    shares = incidence.astype(np.int64) @ incidence.T.astype(np.int64) > 0
    tiny = torch.finfo(F64).tiny
    probs, rests = tape.probs(0), tape.rests(0)
    reused = 0
    for t in range(problem.budget):
        rest = torch.from_numpy(rests[t])
        logits = torch.cat([f.gains(1 - rest) - 2 * problem.lam * w * rest,
                            torch.zeros(1, dtype=F64)]) / tau
        expo = torch.exp(logits - logits.max())
        p = torch.where(expo < tiny, 0.0, expo)
        p = p / p.sum()
        p = torch.where(p < tiny, 0.0, p)
        got = torch.from_numpy(probs[t])
        assert torch.equal(got > 0, p > 0), t
        torch.testing.assert_close(got, p, rtol=1e-12, atol=0)
        if t:  # supported now and in the last step, and no move since reached its targets
            moved = np.flatnonzero(rests[t] != rests[t - 1])
            untouched = ~shares[moved].any(axis=0) if moved.size else np.ones(f.n, bool)
            reused += int(np.sum(untouched & (probs[t][:-1] > 0) & (probs[t - 1][:-1] > 0)))
    assert reused > problem.budget  # many supported rows kept their earlier gains


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_reused_gains_equal_the_recorded_unroll(hard, noise):
    # tau = 0.1: at 0.05 this instance's late steps amplify rounding (near ties): the
    # torch path and the unroll already differ by 4e-12 there, the kernels (with or
    # without reuse) by 1e-10.
    rng = np.random.default_rng(72)
    problem, W = _sparse_instance(rng)
    _check_fused_against_unroll(problem, W, 0.1, hard, noise, rng, compiled=True)
