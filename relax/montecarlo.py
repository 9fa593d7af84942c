"""Monte Carlo multilinear extension and gains of any set function.

For a set function ``f`` with no closed form, the multilinear extension

    F(x) = E_{q ~ x} f(q),     q_i ~ Bernoulli(x_i) independently,

is estimated on ``M`` samples ``q_1, ..., q_M`` as ``F_hat = (1/M) sum_m f(q_m)``. On the
same samples, the seed's derivative formula

    dF/dx_i = E[f([q]_{i=1})] - E[f([q]_{i=0})]

gives the unbiased estimate ``D_i`` of the gradient: for each sample only the coordinate
``i`` is flipped, ``D_i = s_i (f(q with q_i flipped) - f(q))`` with ``s_i = +1`` where
``q_i = 0`` and ``-1`` where ``q_i = 1`` (n + 1 value calls per sample). Because ``F`` is
multilinear, ``F(x with x_j = 1) - F(x) = (1 - x_j) dF/dx_j``, so

    gains_j(x) = (1 - x_j) D_j

is unbiased too. Differentiating ``D`` needs the second mixed differences

    d^2 F / dx_i dx_j = E[f(q_{i=1,j=1}) - f(q_{i=1,j=0}) - f(q_{i=0,j=1}) + f(q_{i=0,j=0})]

for ``i != j`` (0 on the diagonal: ``F`` is linear in each coordinate), estimated on the
same samples with both coordinates flipped: ``n (n - 1) / 2`` more value calls per
sample and an ``(..., M, n (n - 1) / 2, n)`` mask tensor, so backpropagating through
``gains`` is meant for small ``n`` (tens of elements).

Cost per batch row, in calls of ``f.value`` on one mask: ``multilinear`` forward ``M``;
its backward, and ``gains`` forward, ``M (n + 1)`` (an ``(..., M, n, n)`` mask tensor);
``gains`` backward ``M n (n - 1) / 2`` more. Each is one batched ``f.value`` call.

At a 0/1 point every sample equals ``x``, so the value, the gradient estimate and the
gains are exact (zero standard error).

References: the seed, Section "Multilinear Extension of Submodular Function" (the
definition and the derivative formula); Calinescu, Chekuri, Pal, Vondrak, "Maximizing a
monotone submodular function subject to a matroid constraint", SIAM J. Comput. 2011
(sampling the multilinear extension).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from relax.base import SetFunction
from relax.validation import as_point, check_positive_int

__all__ = ["MonteCarlo"]


def _flip_each(q: torch.Tensor) -> torch.Tensor:
    """``(..., n) -> (..., n, n)``: row ``i`` is ``q`` with coordinate ``i`` flipped."""
    n = q.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=q.device)
    rows = q.unsqueeze(-2)
    return torch.where(eye, 1 - rows, rows)


def _derivative_samples(f: SetFunction, q: torch.Tensor, fq: torch.Tensor) -> torch.Tensor:
    """Per-sample ``f([q]_{i=1}) - f([q]_{i=0})``: ``(..., M, n)``."""
    sign = 1 - 2 * q  # +1 where q_i = 0 (the flip raises it), -1 where q_i = 1
    return sign * (f.value(_flip_each(q)) - fq.unsqueeze(-1))


def _hessian_mean(f: SetFunction, q: torch.Tensor, fq: torch.Tensor) -> torch.Tensor:
    """Sample mean of the mixed second differences: ``(..., M, n) -> (..., n, n)``."""
    n = q.shape[-1]
    hess = torch.zeros(q.shape[:-2] + (n, n), dtype=q.dtype, device=q.device)
    if n < 2:
        return hess
    f_one = f.value(_flip_each(q))  # (..., M, n): f(q^i)
    i, j = torch.triu_indices(n, n, offset=1, device=q.device)  # the n (n - 1) / 2 pairs
    flip = torch.zeros(i.numel(), n, dtype=torch.bool, device=q.device)
    pair = torch.arange(i.numel(), device=q.device)
    flip[pair, i] = True
    flip[pair, j] = True
    rows = q.unsqueeze(-2)
    f_two = f.value(torch.where(flip, 1 - rows, rows))  # (..., M, P): f(q^{ij})
    sign = 1 - 2 * q
    # s_i s_j [f(q) - f(q^i) - f(q^j) + f(q^ij)] equals the four-corner difference whatever
    # the sampled values of q_i and q_j are.
    second = (sign[..., i] * sign[..., j]
              * (fq.unsqueeze(-1) - f_one[..., i] - f_one[..., j] + f_two)).mean(-2)
    hess[..., i, j] = second
    hess[..., j, i] = second
    return hess


class _SampledDerivative(torch.autograd.Function):
    """``D(x)``, the sampled gradient of ``F``, with the sampled Hessian as its backward.

    ``derivative`` is ``D`` already computed on the samples ``q`` (callers that also want
    its standard error need the per-sample values anyway); the forward passes it on.
    """

    @staticmethod
    def forward(x: torch.Tensor, q: torch.Tensor, fq: torch.Tensor, derivative: torch.Tensor,
                f: SetFunction) -> torch.Tensor:
        return derivative.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        _, q, fq, _, f = inputs
        ctx.save_for_backward(q, fq)
        ctx.f = f

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        q, fq = ctx.saved_tensors
        hess = _hessian_mean(ctx.f, q, fq)
        return (hess @ grad.unsqueeze(-1)).squeeze(-1), None, None, None, None


def _derivative(x: torch.Tensor, q: torch.Tensor, fq: torch.Tensor, f: SetFunction,
                per_sample: torch.Tensor | None = None) -> torch.Tensor:
    """Differentiable ``D(x)`` on the samples ``q`` (per-sample values computed if absent)."""
    if per_sample is None:
        with torch.no_grad():
            per_sample = _derivative_samples(f, q, fq)
    return _SampledDerivative.apply(x, q, fq, per_sample.mean(-2), f)


class _SampledExtension(torch.autograd.Function):
    """``F_hat(x) = mean_m f(q_m)`` with the seed's sampled derivative as its backward."""

    @staticmethod
    def forward(x: torch.Tensor, q: torch.Tensor, fq: torch.Tensor,
                f: SetFunction) -> torch.Tensor:
        return fq.mean(-1)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        x, q, fq, f = inputs
        ctx.save_for_backward(x, q, fq)
        ctx.f = f

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, q, fq = ctx.saved_tensors
        # Through another Function, so a double backward gets the sampled Hessian.
        derivative = _derivative(x, q, fq, ctx.f)
        return grad.unsqueeze(-1) * derivative, None, None, None


class MonteCarlo(SetFunction):
    """Sampled multilinear extension and gains of any set function ``f``.

    ``value`` is ``f.value`` exactly; ``multilinear`` and ``gains`` are unbiased
    ``samples``-sample estimates, differentiable (see the module docstring for the
    estimators and their cost). Fresh samples are drawn on every call, so two calls
    differ unless the generator is reseeded; within one call the value, its gradient
    and the gains' gradient all use the same samples.

    Args:
        f: the set function; only ``f.value`` is used.
        samples: number of Bernoulli samples ``M`` per evaluation (int >= 1).
        generator: a ``torch.Generator`` (used as is), an int seed (a private CPU
            generator seeded once) or ``None`` (torch's global generator).

    Sampling, fixed so runs are reproducible: each call draws float64 uniforms ``u`` of
    shape ``(..., samples, n)`` (float32 on mps) from the generator, on the generator's
    device (then moved to ``x``'s), and sets ``q = [u < x]``; float32 and float64 inputs
    thus see the same masks.

    Reference: the seed (derivative formula); Calinescu et al., SIAM J. Comput. 2011.
    """

    def __init__(self, f: SetFunction, samples: int = 1000,
                 generator: torch.Generator | int | None = None) -> None:
        if not isinstance(f, SetFunction):
            raise TypeError(f"f: expected a SetFunction, got {type(f).__name__}")
        self._samples = check_positive_int(samples, "samples", minimum=1)
        if isinstance(generator, bool):
            raise TypeError("generator: expected a torch.Generator, an int seed or None, "
                            "got bool")
        if isinstance(generator, int | np.integer):
            seed = int(generator)
            generator = torch.Generator()
            generator.manual_seed(seed)
        elif generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError("generator: expected a torch.Generator, an int seed or None, "
                            f"got {type(generator).__name__}")
        super().__init__(f.n)
        self._f = f
        self._generator = generator
        # An instance attribute: the estimate's exactness is a property of this wrapper.
        self.exact_multilinear = False

    @property
    def f(self) -> SetFunction:
        """The wrapped set function."""
        return self._f

    @property
    def samples(self) -> int:
        """Number of Monte Carlo samples per evaluation."""
        return self._samples

    @property
    def generator(self) -> torch.Generator | None:
        """The generator the samples are drawn from, or ``None`` for torch's global one."""
        return self._generator

    # ------------------------------------------------------------------ contract
    def value(self, mask: Any) -> torch.Tensor:
        """``f.value(mask)``, exactly."""
        return self._f.value(mask)

    def estimate(self, x: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F_hat(x), standard error)``, both ``(...)``; ``F_hat`` is differentiable.

        The standard error is the sample standard deviation of ``f(q_m)`` over
        ``sqrt(samples)`` (NaN when ``samples == 1``).
        """
        x = as_point(x, self._n, "x")
        q, fq = self._sample(x)
        return _SampledExtension.apply(x, q, fq, self._f), self._std_error(fq, -1)

    def gains_with_error(self, x: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gains(x), standard error)``, both ``(..., n)``; the gains are differentiable."""
        x = as_point(x, self._n, "x")
        q, fq = self._sample(x)
        with torch.no_grad():
            per_sample = _derivative_samples(self._f, q, fq)
        derivative = _derivative(x, q, fq, self._f, per_sample)
        error = (1 - x.detach()) * self._std_error(per_sample, -2)
        return (1 - x) * derivative, error

    def __repr__(self) -> str:
        return f"MonteCarlo({self._f!r}, samples={self._samples})"

    # ------------------------------------------------------------ implementation
    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        return self._f.value(mask)

    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        q, fq = self._sample(x)
        return _SampledExtension.apply(x, q, fq, self._f)

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        q, fq = self._sample(x)
        return (1 - x) * _derivative(x, q, fq, self._f)

    def _sample(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``M`` Bernoulli(x) masks per row, ``(..., M, n)``, and their values ``(..., M)``."""
        with torch.no_grad():
            xd = x.detach()
            shape = xd.shape[:-1] + (self._samples, self._n)
            # Uniforms in float64 where possible, so float32 and float64 inputs draw the same
            # masks from the same generator state (mps has no float64).
            dtype = torch.float32 if xd.device.type == "mps" else torch.float64
            gen = self._generator
            if gen is None:
                u = torch.rand(shape, dtype=dtype, device=xd.device)
            elif gen.device == xd.device:
                u = torch.rand(shape, generator=gen, dtype=dtype, device=xd.device)
            else:  # e.g. a CPU generator with a CUDA input: sample where it lives, then move
                u = torch.rand(shape, generator=gen, dtype=dtype, device=gen.device)
                u = u.to(xd.device)
            # u < x with u in [0, 1): x = 1 always gives 1 and x = 0 always gives 0, so 0/1
            # points are reproduced exactly.
            q = (u < xd.to(dtype).unsqueeze(-2)).to(xd.dtype)
            fq = self._f.value(q).to(xd.dtype)
        return q, fq

    def _std_error(self, samples: torch.Tensor, dim: int) -> torch.Tensor:
        if self._samples == 1:
            shape = list(samples.shape)
            del shape[dim]
            return torch.full(shape, float("nan"), dtype=samples.dtype, device=samples.device)
        return samples.std(dim=dim) / self._samples ** 0.5
