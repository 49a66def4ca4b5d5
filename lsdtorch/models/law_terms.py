"""The descent law's formulas, written once: for the modules and for the compiled kernels.

:class:`~lsdtorch.models.DescentLaw` (torch, batched) and the numba kernels of
:mod:`lsdtorch.models.fused` (state by state: the refinement's rollouts, the
verification's, a control loop's small batches) run the same law.  What decides its
numbers -- the speed asked along ``-grad V`` (``rho``), the discrete-time step's speed
limit ``q`` and when the global bound already settles it, and the speed bounds' ``a'`` and
shrink factor -- is written here, once, over named hyperparameters (:class:`LawValues`)
and an array namespace ``xp``: :data:`xp` is :class:`TorchOps` for the modules (every
operation torch's own, so autograd differentiates the law as written), and
:mod:`lsdtorch.models._scalar_ops` for the kernels, which compile these very functions
with numba (:func:`lsdtorch.models.fused.compiled`).  Only the vector skeleton around
them (norms, dot products, the projection's and the bounds' vector updates) is written
per backend.

Every function takes plain floats or broadcastable tensors (``(..., 1)`` in the module)
and branches only on hyperparameters (:meth:`TorchOps.active`: never under tracing, where
the hyperparameters are tensors).

Examples
--------
>>> import torch
>>> from lsdtorch.models import DescentLaw
>>> p = LawValues(**DescentLaw(sigma=0.1, min_descent_radius=0.1, rate=1.0).values())
>>> zn, gn = torch.tensor([[0.5], [0.5]]), torch.tensor([[2.0], [0.01]])
>>> speed_asked(p, zn, gn, value=torch.tensor([[0.5], [0.5]]))  # max(sigma |g|, rate V / |g|)
tensor([[ 0.2500],
        [50.0000]])
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = [
    "LawValues",
    "TorchOps",
    "curvature",
    "settled",
    "speed_asked",
    "speed_bounds",
    "step_scale",
    "step_speed",
]

#: ``V(z + dt v) <= V(z) - delta dt |g . v|`` is what the step bound keeps (a slack below 1).
STEP_SLACK = 0.1

_TINY = torch.finfo(torch.float64).tiny ** 0.5


class LawValues(NamedTuple):
    """The law's hyperparameters for one evaluation, by name: plain floats in eager mode
    and in the kernels, the module's buffers under tracing (``inf`` / ``0``: off;
    ``rate_speed`` already defaulted to ``max_speed``).  The order is
    :data:`DescentLaw.PARAMETERS <lsdtorch.models.DescentLaw.PARAMETERS>`."""

    sigma: float
    descent_cap: float
    min_descent_speed: float
    min_descent_radius: float
    rate: float
    rate_speed: float
    max_speed: float
    dt: float
    stationary_tol: float
    goal_radius: float
    escape_speed: float


class TorchOps:
    """The array namespace of the modules: torch's operations (the autograd of each is
    torch's: a clamp passes its bound, a maximum splits a tie)."""

    @staticmethod
    def active(x) -> bool:
        """Whether a term with hyperparameter ``x`` runs: ``x > 0``, or always when ``x`` is
        a tensor (tracing: no branch on a value)."""
        return isinstance(x, torch.Tensor) or x > 0

    @staticmethod
    def clamp_max(x, bound):
        return x.clamp_max(bound)

    @staticmethod
    def minimum(x, y):
        return torch.minimum(x, y)

    @staticmethod
    def maximum(x, y):
        return torch.maximum(x, y)

    @staticmethod
    def where(condition, x, y):
        return torch.where(condition, x, y)

    @staticmethod
    def floor_tiny(x):
        """``max(x, sqrt(tiny))`` of ``x``'s dtype (a divisor kept off 0; a plain number:
        float64's)."""
        if not isinstance(x, torch.Tensor):
            return max(x, _TINY)
        return x.clamp_min(torch.finfo(x.dtype).tiny ** 0.5)

    @staticmethod
    def cap_huge(x):
        """``min(x, max ** 0.25)`` of ``x``'s dtype ("no bound" as a huge finite number)."""
        return x.clamp_max(torch.finfo(x.dtype).max ** 0.25)

    @staticmethod
    def finite_positive(x):
        """``x`` clamped to ``[0, max]``: finite where ``x`` overflowed."""
        return x.clamp(0, torch.finfo(x.dtype).max)

    @staticmethod
    def sqrt_positive(x):
        """``sqrt(x)`` where ``x > 0``, else 0 (no NaN in the value or its gradient)."""
        positive = x > 0
        return torch.where(positive, torch.sqrt(torch.where(positive, x, 1.0)), 0.0)


#: The namespace these functions read (the kernels compile copies bound to theirs).
xp = TorchOps


def speed_asked(p: LawValues, zn, gn, value):
    """``rho``, the speed asked along ``-g / |g|`` from ``|z|``, ``|g|`` and ``V`` (step 1 of
    :class:`~lsdtorch.models.DescentLaw`): the fit's margin, the descent floor, the rate."""
    rho = p.sigma * xp.clamp_max(gn, p.descent_cap)
    if xp.active(p.min_descent_speed):  # 0: the floor is 0 <= rho
        rho = xp.maximum(rho, p.min_descent_speed * xp.clamp_max(zn / p.min_descent_radius, 1.0))
    if xp.active(p.rate):
        want = p.rate * xp.finite_positive(value) / xp.floor_tiny(gn)
        rho = xp.maximum(rho, xp.clamp_max(want, p.rate_speed))
    return rho


def step_scale(gn, dt):
    """``2 (1 - delta) |g| / dt``: the step bound's ``q`` is this over ``K``."""
    return 2 * (1 - STEP_SLACK) * gn / xp.floor_tiny(dt)


def curvature(hessian_norm, third, reach):
    """``K = ||Hess V||_F + M_3 |h|_max / 3``: ``V(z + h) <= V(z) + g . h + K |h|^2 / 2``."""
    return hessian_norm + third * reach / 3


def step_speed(scale, K):
    """``q``: the most speed along ``-g`` at which a step of ``dt`` still descends."""
    return xp.cap_huge(scale / xp.floor_tiny(K))


def settled(q, a, wn, S):
    """Whether every ``q' >= q`` gives the same velocity (so a lower bound ``q`` decides):
    ``q >= a'`` and ``a' (q - a') >= |w|^2``, ``a' = min(a, S)``."""
    a0 = xp.clamp_max(a, S)
    return (q >= a0) & (a0 * (q - a0) >= wn * wn)


def speed_bounds(a, wn, q, S):
    """Steps 3-4's speeds: ``a' = min(a, q, S)`` along ``-g``, and the factor the part across
    ``g`` (``|w| = wn``) is shortened by so that ``|v| <= S`` and ``a' (q - a') >= |w|^2``."""
    a_new = xp.clamp_max(xp.minimum(a, q), S)
    w_max = xp.sqrt_positive(xp.minimum(S * S - a_new * a_new, a_new * (q - a_new)))
    shrink = xp.where(wn > w_max, w_max / xp.floor_tiny(wn), 1.0)
    return a_new, shrink
