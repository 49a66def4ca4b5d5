"""The array namespace of the compiled kernels: :class:`lsdtorch.models.law_terms.TorchOps`'
operations on plain float64 numbers, compiled by numba (imported by
:mod:`lsdtorch.models.fused` only, so ``import lsdtorch`` never imports numba).

Each gives torch's value for the same finite operands (a tie of :func:`maximum` /
:func:`minimum` returns either: they are equal; a NaN is not propagated as torch's
``maximum`` would, the same as the kernels before these were shared)."""

from __future__ import annotations

import math

import numba
import numpy as np

_TINY = float(np.finfo(np.float64).tiny) ** 0.5
_HUGE = float(np.finfo(np.float64).max) ** 0.25
_MAX = float(np.finfo(np.float64).max)

_inline = numba.njit(inline="always", cache=False)


@_inline
def active(x):
    return x > 0.0


@_inline
def clamp_max(x, bound):
    return bound if x > bound else x


@_inline
def minimum(x, y):
    return x if x < y else y


@_inline
def maximum(x, y):
    return x if x > y else y


@_inline
def where(condition, x, y):
    return x if condition else y


@_inline
def floor_tiny(x):
    return _TINY if x < _TINY else x


@_inline
def cap_huge(x):
    return _HUGE if x > _HUGE else x


@_inline
def finite_positive(x):
    return 0.0 if x < 0.0 else (_MAX if x > _MAX else x)


@_inline
def sqrt_positive(x):
    return math.sqrt(x) if x > 0.0 else 0.0
