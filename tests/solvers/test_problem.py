"""Problem: argument validation, g on masks, the relaxed objective, budget, cost checks.

References are numpy: ``g(S) = f(S) - lam w.S`` from the conftest evaluators, and the
multilinear extension ``F(x) = sum_S f(S) prod_{i in S} x_i prod_{i not in S} (1 - x_i)``
by enumerating all ``2^n`` subsets (the seed's definition), independent of the library's
closed forms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import relax
from solvers import Problem

KINDS = ("coverage", "probabilistic", "facility", "tabular")


def multilinear_reference(value, masks_all: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``F(x)`` for ``x`` of shape ``(..., n)`` by the 2^n-term definition."""
    fS = value(masks_all)  # (2^n,)
    probs = np.where(masks_all, x[..., None, :], 1.0 - x[..., None, :]).prod(-1)  # (..., 2^n)
    return probs @ fS


@pytest.fixture
def small_f() -> relax.WeightedCoverage:
    return relax.WeightedCoverage([[0, 1], [1, 2], [3]], weights=[1.0, 2.0, 3.0, 4.0])


# ------------------------------------------------------------------------- validation
class TestValidation:
    def test_valid_arguments_are_kept(self, small_f):
        p = Problem(small_f, k=2, lam=0.5)
        assert p.f is small_f and p.k == 2 and p.lam == 0.5 and p.n == 3
        assert isinstance(p.lam, float)
        assert Problem(small_f, k=0, lam=0).lam == 0.0
        assert Problem(small_f, k=2, lam=3).lam == 3.0  # an int lam is a real number
        assert Problem(small_f, k=2).lam == 1.0  # the documented default

    @pytest.mark.parametrize("k", [True, False, 1.0, 2.5, "2", None, [2]])
    def test_k_of_the_wrong_type(self, small_f, k):
        with pytest.raises(TypeError, match=r"^k\b"):
            Problem(small_f, k=k, lam=1.0)

    @pytest.mark.parametrize("k", [-1, -10])
    def test_negative_k(self, small_f, k):
        with pytest.raises(ValueError, match=r"^k\b"):
            Problem(small_f, k=k, lam=1.0)

    @pytest.mark.parametrize("lam", [-1e-9, -1.0, math.inf, -math.inf, math.nan])
    def test_lam_out_of_range(self, small_f, lam):
        with pytest.raises(ValueError, match=r"^lam\b"):
            Problem(small_f, k=1, lam=lam)

    @pytest.mark.parametrize("lam", [True, "1.0", None, [1.0]])
    def test_lam_of_the_wrong_type(self, small_f, lam):
        with pytest.raises(TypeError, match=r"^lam\b"):
            Problem(small_f, k=1, lam=lam)

    @pytest.mark.parametrize("f", [None, lambda s: 0.0, np.zeros(8), "coverage"])
    def test_f_must_be_a_set_function(self, f):
        with pytest.raises(TypeError, match=r"^f\b"):
            Problem(f, k=1, lam=1.0)

    def test_budget_is_min_k_n(self, small_f):
        assert [Problem(small_f, k=k).budget for k in range(6)] == [0, 1, 2, 3, 3, 3]

    def test_repr_names_k_and_lam(self, small_f):
        text = repr(Problem(small_f, k=2, lam=0.25))
        assert "k=2" in text and "lam=0.25" in text


# --------------------------------------------------------------------- cost checks
class TestCosts:
    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_costs(self, small_f, bad):
        p = Problem(small_f, k=2, lam=1.0)
        w = torch.tensor([[0.1, 0.2, 0.3], [0.1, bad, 0.3]], dtype=torch.float64)
        mask = torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
        with pytest.raises(ValueError, match=r"^w\b"):
            p.value(mask, w)
        with pytest.raises(ValueError, match=r"^w\b"):
            p.relaxed(mask, w)
        with pytest.raises(ValueError, match=r"^w\b"):
            p.check_costs(w)

    @pytest.mark.parametrize("shape", [(2,), (4,), (2, 4), (3, 1)])
    def test_wrong_last_dimension(self, small_f, shape):
        p = Problem(small_f, k=2, lam=1.0)
        w = torch.zeros(shape, dtype=torch.float64)
        with pytest.raises(ValueError, match=r"^w\b.*\(\.\.\., 3\)"):
            p.value(torch.zeros(3), w)
        with pytest.raises(ValueError, match=r"^w\b"):
            p.relaxed(torch.zeros(3), w)

    def test_scalar_costs(self, small_f):
        with pytest.raises(ValueError, match=r"^w\b"):
            Problem(small_f, k=2).check_costs(torch.tensor(1.0))

    @pytest.mark.parametrize("w", [[0.1, 0.2, 0.3], np.array([0.1, 0.2, 0.3]), 0.5, None])
    def test_non_tensor_costs(self, small_f, w):
        # The device check needs a tensor: anything else is refused before it.
        p = Problem(small_f, k=2, lam=1.0)
        with pytest.raises(TypeError, match=r"^w\b"):
            p.value(torch.zeros(3), w)
        with pytest.raises(TypeError, match=r"^w\b"):
            p.relaxed(torch.zeros(3), w)

    @pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool])
    def test_integer_costs(self, small_f, dtype):
        with pytest.raises(TypeError, match=r"^w\b"):
            Problem(small_f, k=2).check_costs(torch.zeros(3, dtype=dtype))

    def test_negative_costs_are_accepted(self, small_f):
        w = torch.tensor([-1.0, 0.0, 2.0], dtype=torch.float64)
        assert Problem(small_f, k=2).check_costs(w) is w

    def test_bad_masks_and_points_name_their_argument(self, small_f):
        p = Problem(small_f, k=2, lam=1.0)
        w = torch.zeros(3, dtype=torch.float64)
        with pytest.raises(ValueError, match=r"^mask\b"):
            p.value(torch.tensor([0.5, 0.0, 1.0]), w)
        with pytest.raises(ValueError, match=r"^mask\b"):
            p.value(torch.zeros(4), w)
        with pytest.raises(ValueError, match=r"^x\b"):
            p.relaxed(torch.tensor([1.5, 0.0, 1.0]), w)
        with pytest.raises(ValueError, match=r"^x\b"):
            p.relaxed(torch.tensor([math.nan, 0.0, 1.0]), w)


# ------------------------------------------------------------------ value and relaxed
@pytest.mark.parametrize("kind", KINDS)
def test_value_matches_numpy_batched(kind, random_instance, random_costs, all_masks):
    rng = np.random.default_rng(KINDS.index(kind))
    inst = random_instance(kind, 6, 7, rng)
    masks = all_masks(6)  # (64, 6)
    W = random_costs(inst, rng, (64,), negative=True)
    p = Problem(inst.f, k=3, lam=0.8)
    want = inst.value(masks) - 0.8 * (masks * W).sum(-1)
    got = p.value(torch.from_numpy(masks.astype(np.float64)), torch.from_numpy(W))
    assert got.shape == (64,) and got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    # bool masks are accepted and take the costs' dtype
    got_bool = p.value(torch.from_numpy(masks), torch.from_numpy(W))
    assert got_bool.dtype == torch.float64
    np.testing.assert_allclose(got_bool.numpy(), want, rtol=1e-12, atol=1e-12)


def test_value_broadcasts(random_instance, random_costs, all_masks):
    rng = np.random.default_rng(1)
    inst = random_instance("coverage", 5, 6, rng)
    masks = all_masks(5)[rng.choice(32, 4, replace=False)]  # (4, 5)
    W = random_costs(inst, rng, (3,))  # (3, 5)
    p = Problem(inst.f, k=5, lam=1.5)
    fm = inst.value(masks)
    # one mask, many cost rows
    got = p.value(torch.from_numpy(masks[0].astype(float)), torch.from_numpy(W))
    np.testing.assert_allclose(got.numpy(), fm[0] - 1.5 * W @ masks[0], rtol=1e-12)
    # many masks, one cost row
    got = p.value(torch.from_numpy(masks.astype(float)), torch.from_numpy(W[0]))
    np.testing.assert_allclose(got.numpy(), fm - 1.5 * masks @ W[0], rtol=1e-12)
    # outer product: (4, 1, n) x (3, n) -> (4, 3)
    got = p.value(torch.from_numpy(masks[:, None, :].astype(float)), torch.from_numpy(W))
    assert got.shape == (4, 3)
    np.testing.assert_allclose(got.numpy(), fm[:, None] - 1.5 * masks @ W.T, rtol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_relaxed_matches_the_multilinear_definition(kind, random_instance, random_costs,
                                                    all_masks):
    rng = np.random.default_rng(17 + len(kind))
    inst = random_instance(kind, 6, 5, rng)
    X = rng.random((2, 3, 6))
    X[0, 0] = np.round(X[0, 0])  # a vertex: F agrees with f there
    W = random_costs(inst, rng, (3,), negative=True)  # broadcasts against (2, 3, 6)
    p = Problem(inst.f, k=2, lam=0.6)
    want = multilinear_reference(inst.value, all_masks(6), X) - 0.6 * (X * W).sum(-1)
    got = p.relaxed(torch.from_numpy(X), torch.from_numpy(W))
    assert got.shape == (2, 3)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-10)
    vertex = torch.from_numpy(X[0, 0])
    assert float(p.relaxed(vertex, torch.from_numpy(W[0]))) == pytest.approx(
        float(p.value(vertex, torch.from_numpy(W[0]))), rel=1e-12, abs=1e-12)


def test_relaxed_broadcasts_points_against_costs(random_instance, random_costs, all_masks):
    rng = np.random.default_rng(23)
    inst = random_instance("probabilistic", 5, 6, rng)
    X = rng.random((4, 1, 5))
    W = random_costs(inst, rng, (3,))
    p = Problem(inst.f, k=2, lam=2.0)
    F = multilinear_reference(inst.value, all_masks(5), X[:, 0])  # (4,)
    got = p.relaxed(torch.from_numpy(X), torch.from_numpy(W))
    assert got.shape == (4, 3)
    np.testing.assert_allclose(got.numpy(), F[:, None] - 2.0 * X[:, 0] @ W.T, rtol=1e-10)
    got = p.relaxed(torch.from_numpy(X[0, 0]), torch.from_numpy(W))  # (n,) x (3, n)
    np.testing.assert_allclose(got.numpy(), F[0] - 2.0 * W @ X[0, 0], rtol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_relaxed_gradients_match_the_definition(kind, random_instance, random_costs,
                                                all_masks):
    # dF/dx_i = F(x, x_i = 1) - F(x, x_i = 0); d(relaxed)/dw = -lam x.
    rng = np.random.default_rng(31 + len(kind))
    inst = random_instance(kind, 5, 6, rng)
    x_np = rng.uniform(0.05, 0.95, 5)
    w_np = random_costs(inst, rng, ())
    lam = 0.7
    x = torch.from_numpy(x_np).requires_grad_(True)
    w = torch.from_numpy(w_np).requires_grad_(True)
    Problem(inst.f, k=2, lam=lam).relaxed(x, w).backward()
    masks = all_masks(5)
    hi, lo = np.tile(x_np, (5, 1)), np.tile(x_np, (5, 1))
    np.fill_diagonal(hi, 1.0)
    np.fill_diagonal(lo, 0.0)
    dF = multilinear_reference(inst.value, masks, hi) - multilinear_reference(inst.value,
                                                                              masks, lo)
    np.testing.assert_allclose(x.grad.numpy(), dF - lam * w_np, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(w.grad.numpy(), -lam * x_np, rtol=1e-12)


def test_relaxed_promotes_mixed_dtypes(small_f):
    p = Problem(small_f, k=2, lam=1.0)
    x = torch.tensor([0.5, 0.25, 1.0], dtype=torch.float32)
    w = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    out = p.relaxed(x, w)
    assert out.dtype == torch.float64
    # F(x) by hand: targets 0 (a=1, by 0), 1 (a=2, by 0, 1), 2 (a=3, by 1), 3 (a=4, by 2)
    F = 1 * 0.5 + 2 * (1 - 0.5 * 0.75) + 3 * 0.25 + 4 * 1.0
    assert float(out) == pytest.approx(F - (0.05 + 0.05 + 0.3), rel=1e-7)


def test_value_at_k_larger_than_n_and_lam_zero(small_f):
    p = Problem(small_f, k=10, lam=0.0)
    w = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)
    assert p.budget == 3
    assert float(p.value(torch.ones(3, dtype=torch.float64), w)) == 10.0


def test_is_feasible(small_f):
    p = Problem(small_f, k=2, lam=1.0)
    x = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [1.1, 0.0, 0.0],
                      [-0.1, 0.0, 0.0], [1.0, 1.0, 5e-7]])
    assert p.is_feasible(x).tolist() == [True, False, True, False, False, True]


# ------------------------------------------------------------------ partition matroid
class TestGroups:
    """``groups``/``capacity``: validation, feasibility against a plain loop, budget."""

    @pytest.fixture
    def f6(self) -> relax.WeightedCoverage:
        return relax.WeightedCoverage([[0], [1], [2], [0, 3], [4], [5]])

    def test_defaults_and_repr(self, f6):
        p = Problem(f6, groups=[0, 0, 1, 1, 2, 2])
        assert p.has_groups and p.num_groups == 3 and p.k == 3 and p.budget == 3
        assert p.capacity.tolist() == [1, 1, 1] and p.groups.dtype == torch.int64
        assert "groups=3" in repr(p) and "capacity=1" in repr(p)
        q = Problem(f6, k=2, groups=np.array([0, 0, 1, 1, 2, 2]), capacity=[2, 0, 1])
        assert q.k == 2 and q.budget == 2 and "capacity=[2, 0, 1]" in repr(q)
        assert Problem(f6, k=9, groups=[0, 0, 0, 0, 1, 1], capacity=[2, 5]).budget == 4
        assert not Problem(f6, k=2).has_groups and Problem(f6, k=2).num_groups == 0

    @pytest.mark.parametrize("groups, capacity, error, words", [
        ([0, 0, 1], 1, ValueError, "groups: expected one group id per element"),
        ([0, 0, 2, 2, 3, 3], 1, ValueError, "no element in group(s) [1]"),
        ([0, -1, 1, 1, 2, 2], 1, ValueError, "groups: expected ids 0..G-1"),
        ([0.0, 0, 1, 1, 2, 2], 1, TypeError, "groups: expected an int array"),
        ([True, False] * 3, 1, TypeError, "groups:"),
        ([[0, 1, 2], [0, 1, 2]], 1, ValueError, "groups:"),
        ([0, 0, 1, 1, 2, 2], -1, ValueError, "capacity: must be >= 0"),
        ([0, 0, 1, 1, 2, 2], [1, 1], ValueError, "capacity: expected one capacity per group"),
        ([0, 0, 1, 1, 2, 2], 1.5, TypeError, "capacity:"),
        ([0, 0, 1, 1, 2, 2], [1.0, 1.0, 1.0], TypeError, "capacity:"),
        ([0, 0, 1, 1, 2, 2], True, TypeError, "capacity:"),
    ])
    def test_bad_partition_names_the_argument(self, f6, groups, capacity, error, words):
        with pytest.raises(error, match=None) as info:
            Problem(f6, k=2, groups=groups, capacity=capacity)
        assert words in str(info.value)

    def test_k_none_needs_groups(self, f6):
        with pytest.raises(TypeError, match="k: expected an int"):
            Problem(f6)

    def test_feasibility_matches_a_plain_loop(self, f6, rng):
        groups = np.array([0, 0, 1, 1, 1, 2])
        caps = np.array([1, 2, 1])
        p = Problem(f6, k=3, groups=groups, capacity=caps)
        x = torch.from_numpy(rng.integers(0, 2, (64, 6)).astype(np.float64))
        x[:8] = x[:8] * 0.5  # fractional points too
        expected = []
        for row in x.numpy():
            ok = row.sum() <= 3 + 1e-6
            for r in range(3):
                ok &= row[groups == r].sum() <= caps[r] + 1e-6
            expected.append(bool(ok))
        assert p.is_feasible(x).tolist() == expected
        assert p.is_feasible(x.reshape(8, 8, 6)).shape == (8, 8)

    def test_room_and_group_sums(self, f6):
        p = Problem(f6, groups=[0, 0, 1, 1, 2, 2], capacity=[1, 2, 1])
        x = torch.tensor([[1.0, 0, 0.5, 0, 0, 0]])
        assert p.group_sums(x).tolist() == [[1.0, 0.5, 0.0]]
        assert p.room(x).tolist() == [[0.0, 0.0, 1.5, 1.5, 1.0, 1.0]]
        assert torch.isinf(Problem(f6, k=2).room(x)).all()

    def test_solvers_without_support_refuse_groups(self, f6):
        from relax.base import NotSupportedError
        from solvers.base import Solver

        class Plain(Solver):
            name = "plain"

        with pytest.raises(NotSupportedError, match="plain: does not support the partition"):
            Plain(Problem(f6, groups=[0, 0, 1, 1, 2, 2]))
        Plain(Problem(f6, k=2))  # no groups: fine


def test_round_gives_feasible_masks_against_a_plain_loop(rng):
    f = relax.WeightedCoverage([[0], [1], [2], [0, 3], [4], [5]])
    groups = np.array([0, 0, 1, 1, 1, 2])
    for capacity, k in (([1, 1, 1], 3), ([1, 2, 1], 2), ([2, 2, 1], None)):
        p = Problem(f, k=k, groups=groups, capacity=capacity)
        x = torch.from_numpy(rng.choice([0.0, 0.3, 0.5, 0.7, 1.0], (40, 6)))
        got = p.round(x)
        for row, mask in zip(x.numpy(), got.numpy(), strict=True):
            want = np.zeros(6)
            for j in sorted(range(6), key=lambda i: (-row[i], i)):
                room = capacity[groups[j]] - want[groups == groups[j]].sum()
                if row[j] >= 0.5 and want.sum() < p.k and room >= 1:
                    want[j] = 1
            assert mask.tolist() == want.tolist()
        assert bool(p.is_feasible(got).all())
    plain = Problem(f, k=2)
    mask = torch.tensor([[1.0, 0, 1, 0, 0, 0]])
    assert torch.equal(plain.round(mask), mask)  # feasible 0/1 decisions come back as is
    assert plain.round(torch.full((6,), 0.5)).tolist() == [1, 1, 0, 0, 0, 0]
