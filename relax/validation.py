"""Argument checks shared by every set function and solver.

Each check raises a ``TypeError`` (wrong kind of object or dtype) or a ``ValueError``
(right kind, wrong value) whose message starts with the argument's name, so a user
who passes a bad tensor learns which one and what was expected, instead of meeting
a shape error deep inside torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

__all__ = [
    "all_finite",
    "as_mask",
    "as_point",
    "as_trusted_point",
    "check_finite",
    "check_positive_int",
    "check_real",
    "point_tolerance",
]


def point_tolerance(dtype: torch.dtype) -> float:
    """Slack allowed outside [0, 1] for points produced by floating-point updates."""
    return 1e-3 if torch.finfo(dtype).bits <= 16 else 1e-6


def _as_tensor(value: object, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray | Sequence) and not isinstance(value, str | bytes):
        try:
            return torch.as_tensor(np.asarray(value))
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name}: expected a tensor or array of numbers ({err})") from None
    raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")


def _check_last_dim(t: torch.Tensor, n: int, name: str) -> None:
    if t.dim() == 0 or t.shape[-1] != n:
        raise ValueError(
            f"{name}: expected shape (..., {n}) with the ground set on the last dimension, "
            f"got {tuple(t.shape)}"
        )


def all_finite(t: torch.Tensor) -> bool:
    """Whether every entry of the floating tensor ``t`` is finite. On CPU (in a dtype numpy
    holds) through numpy, on ``t``'s storage without autograd: a torch reduction and its
    read-back cost a small call about 10 us, numpy's about 4 (B3's 10^4 costs: 144 us
    through torch)."""
    if t.device.type == "cpu" and t.layout == torch.strided and t.dtype != torch.bfloat16:
        try:
            return bool(np.isfinite(t.detach().numpy()).all())
        except RuntimeError:  # a conjugate or negative view numpy cannot share
            pass
    return bool(torch.isfinite(t).all())


def check_finite(t: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``t`` holds NaN or infinity."""
    if t.is_floating_point() and not all_finite(t):
        raise ValueError(f"{name}: must be finite, found NaN or infinity")


def as_mask(mask: object, n: int, name: str = "mask") -> torch.Tensor:
    """Validate a batch of 0/1 subset indicators and return it as a floating tensor.

    Bool and integer masks become the default float dtype; floating masks keep theirs.
    """
    t = _as_tensor(mask, name)
    _check_last_dim(t, n, name)
    if t.dtype == torch.bool:
        return t.to(torch.get_default_dtype())
    if t.is_complex():
        raise TypeError(f"{name}: expected a real 0/1 tensor, got {t.dtype}")
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if not bool(((t == 0) | (t == 1)).all()):
        raise ValueError(f"{name}: expected a 0/1 mask; use multilinear() for fractional points")
    return t


def as_point(x: object, n: int, name: str = "x") -> torch.Tensor:
    """Validate a batch of points of the hypercube [0, 1]^n (floating dtype)."""
    t = _as_tensor(x, name)
    _check_last_dim(t, n, name)
    if t.dtype == torch.bool or not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    check_finite(t, name)
    tol = point_tolerance(t.dtype)
    if t.numel() and (bool((t < -tol).any()) or bool((t > 1 + tol).any())):
        raise ValueError(
            f"{name}: entries must lie in [0, 1], got min {float(t.min()):.6g} "
            f"and max {float(t.max()):.6g}"
        )
    return t


def as_trusted_point(x: object, n: int, name: str = "x") -> torch.Tensor:
    """A point the caller vouches for: type and shape are checked, values are not.

    For solvers evaluating points they generated from validated costs (``check=False`` on
    the set-function methods): the value checks of :func:`as_point` reduce the whole
    tensor and synchronize with the device, once per call, which dominates small
    problems. Nothing here reads the tensor's values.
    """
    if not isinstance(x, torch.Tensor):
        return as_point(x, n, name)
    _check_last_dim(x, n, name)
    if not x.is_floating_point():
        return as_point(x, n, name)
    return x


def check_real(value: object, name: str, *, minimum: float | None = None,
               strict: bool = False) -> float:
    """Return ``value`` as a finite float, checking an optional lower bound."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v}")
    if minimum is not None and (v < minimum or (strict and v == minimum)):
        relation = ">" if strict else ">="
        raise ValueError(f"{name}: must be {relation} {minimum}, got {v}")
    return v


def check_positive_int(value: object, name: str, *, minimum: int = 1) -> int:
    """Return ``value`` as an int, checking ``value >= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{name}: must be an int >= {minimum}, got {v}")
    return v
