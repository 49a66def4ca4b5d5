"""Batched integration of a policy ``xdot = f(x)``.

Two fixed-step schemes: explicit Euler (``x_{t+1} = x_t + dt_t f(x_t)``, the one the SEA
metric uses) and classic fourth-order Runge-Kutta; and for :func:`converge`, the
Dormand-Prince 5(4) pair with a step per state under error control (``"dopri5"``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import numpy as np
import torch
from torch import nn

from .._steps import METHODS, step
from .._validation import as_tensor, check_choice, check_finite, check_last_dim, check_positive
from ..exceptions import ConfigError, ShapeError

__all__ = ["converge", "rollout"]


#: :func:`converge`'s methods: the fixed steps, and the adaptive Dormand-Prince pair.
CONVERGE_METHODS = (*METHODS, "dopri5")

# Dormand-Prince 5(4) tableau (the fifth-order solution is propagated; FSAL).
_DP_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_DP_E = (  # fifth- minus fourth-order weights: the local error estimate
    71 / 57600,
    0.0,
    -71 / 16695,
    71 / 1920,
    -17253 / 339200,
    22 / 525,
    -1 / 40,
)

#: ``"dopri5"``: the local error allowed per step, as a fraction of ``tol`` (absolute) and
#: of the state's distance to the goal (relative); steps between ``dt / 64`` and ``16 dt``.
#: A hundredth of ``tol`` where the state arrives and a ten-thousandth of the distance on
#: the way: the verdict (within ``tol`` or not) and the arrival time need no more, and
#: each tenfold tightening costs about 1.6 times the steps (fifth order).  Ten times
#: looser takes 0.6 to 0.8 times the calls but moves the arrival of a start that passes
#: near a saddle by up to a horizon (LASA CShape on S²: 2.74 against 2.31 horizons).
DOPRI_ATOL, DOPRI_RTOL, DOPRI_MIN, DOPRI_MAX = 1e-2, 1e-4, 1 / 64, 16.0

#: Points per step at which the cubic Hermite interpolant (the step's ends and slopes)
#: brackets the first entry into ``tol``; the distance is interpolated linearly in between.
ARRIVAL_POINTS = 64


@torch.no_grad()
def rollout(
    policy: nn.Module, x0, dt, n_steps: int | None = None, method: str = "euler"
) -> torch.Tensor:
    """Integrate ``policy`` from ``x0``.

    Parameters
    ----------
    policy : nn.Module
        ``(B, n) -> (B, n)`` velocities, e.g. a :class:`~lsdtorch.models.policy.StablePolicy`.
    x0 : torch.Tensor, shape (B, n) or (n,)
        Start states (data coordinates).
    dt : float or torch.Tensor, shape (n_steps,) or (B, n_steps)
        A constant step, one step per integration step (e.g. a demonstration's own), or
        one such sequence per start.
    n_steps : int, optional
        Number of steps; required with a scalar ``dt``.
    method : {"euler", "rk4"}

    Returns
    -------
    torch.Tensor, shape (B, n_steps + 1, n) (or (n_steps + 1, n) for unbatched ``x0``)
        The trajectory, starting with ``x0``.

    Examples
    --------
    >>> import torch
    >>> class Decay(torch.nn.Module):
    ...     def forward(self, x):
    ...         return -x
    >>> rollout(Decay(), torch.ones(4, 2), 0.1, 10).shape
    torch.Size([4, 11, 2])
    """
    check_choice(method, "method", METHODS)
    x = as_tensor(x0, "x0")
    unbatched = x.ndim == 1
    if unbatched:
        x = x[None]
    check_last_dim(x, "x0", x.shape[-1], ndim=2)
    check_finite(x, "x0")
    if isinstance(dt, torch.Tensor) and dt.ndim in (1, 2):
        steps = dt.to(x)
        if steps.ndim == 2:
            if steps.shape[0] != x.shape[0]:
                raise ShapeError(
                    f"dt: expected shape ({x.shape[0]}, n_steps), one row per start, "
                    f"got shape {tuple(steps.shape)}"
                )
            steps = steps.T[..., None]  # (n_steps, B, 1): a column of steps per step
        if n_steps is not None and n_steps != len(steps):
            raise ValueError(f"n_steps: expected {len(steps)} (the length of dt), got {n_steps}")
    else:
        check_positive(float(dt), "dt")
        check_positive(n_steps, "n_steps", integer=True)
        steps = torch.full((cast(int, n_steps),), float(dt), dtype=x.dtype, device=x.device)
    if (steps <= 0).any():
        raise ValueError("dt: expected positive time steps")
    out = [x]
    for h in steps:
        x = step(policy, x, h, method)
        out.append(x)
    traj = torch.stack(out, dim=1)
    return traj[0] if unbatched else traj


@torch.no_grad()
def converge(
    policy: nn.Module,
    x0: torch.Tensor,
    goal: torch.Tensor,
    *,
    dt: float,
    max_time: float,
    tol: float,
    method: str = "rk4",
    check_every: int = 25,
    shrink: bool = True,
    on_done: Callable[[int], object] | None = None,
    project: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integrate until every state is within ``tol`` of ``goal`` or ``max_time`` passes.

    Memory stays ``O(B n)``: no trajectory is stored.  With ``shrink`` (default) a state
    stops at the first check within ``tol`` and only the others are integrated on (the
    policy then sees batches of changing size); ``shrink=False`` integrates every row to
    the end.

    ``method="dopri5"``: the Dormand-Prince 5(4) pair, each state with its own step under
    error control (local error at most ``DOPRI_ATOL * tol + DOPRI_RTOL * |x - goal|``
    per coordinate, steps from ``dt / 64`` to ``16 dt``, started at ``dt``), checked for
    arrival after every accepted step (``check_every`` unused): the slow, smooth approach
    to the goal takes long steps, a kink of the flow short ones.  Arrival times are placed
    inside the step that first ends within ``tol``, by the step's cubic Hermite
    interpolant.

    Parameters
    ----------
    policy : nn.Module
    x0 : torch.Tensor, shape (B, n)
        Finite start states (a single state: ``x0[None]``).
    goal : torch.Tensor, shape (n,)
    dt, max_time, tol : float
        Positive, finite; at most ``MAX_STEPS`` steps (``max_time / dt``).
    on_done : callable, optional
        Called with the number of rows that finished (arrived, or stopped being finite)
        since its last call, as the integration goes (a progress bar's ``update``).
    project : callable, optional
        ``(R, n) -> (R, n)``, applied to every state after each step: a manifold's
        retraction (renormalisation onto a sphere), so that the drift of the steps off it
        does not accumulate.  The policy's velocity must not change under it
        (``policy(project(x)) == policy(x)``: the last stage of a ``"dopri5"`` step is
        reused as the next one's first).

    Returns
    -------
    final : torch.Tensor, shape (B, n)
        States at the end.
    arrival : torch.Tensor, shape (B,)
        Time at which each state first came within ``tol`` (``inf`` if never).
    finite : torch.Tensor, shape (B,), bool
        The trajectory stayed finite.
    """
    x, goal, dt, max_time, tol = _check_converge(x0, goal, dt, max_time, tol, check_every, method)
    done = _Done(on_done)
    if method == "dopri5":
        return _converge_dopri5(policy, x, goal, dt, max_time, tol, shrink, done, project)
    arrival = torch.full((x.shape[0],), float("inf"), dtype=x.dtype)
    finite = torch.ones(x.shape[0], dtype=torch.bool)
    n_steps = int(max_time / dt + 0.5)
    h = torch.tensor(dt, dtype=x.dtype)
    active = torch.arange(x.shape[0])  # rows still on their way (arrived ones stay put)
    xa = x
    for k in range(1, n_steps + 1):
        xa = step(policy, xa, h, method)
        if project is not None:
            xa = project(xa)
        if k % check_every == 0 or k == n_steps:
            ok = torch.isfinite(xa).all(-1)
            finite[active[~ok]] = False
            x[active] = torch.where(ok[:, None], xa, torch.full_like(xa, float("nan")))
            inside = ok & ((xa - goal).norm(dim=-1) < tol)
            arrival[active[inside & torch.isinf(arrival[active])]] = k * dt
            done.count(~torch.isinf(arrival) | ~finite)
            if shrink:
                keep = ok & ~inside
                active, xa = active[keep], xa[keep]
            elif (~torch.isinf(arrival) | ~finite).all():
                break
            if len(active) == 0:
                break
    if len(active):
        x[active] = xa
    return x, arrival, finite


def _converge_dopri5(policy, x, goal, dt, max_time, tol, shrink, done, project):
    """:func:`converge` with ``method="dopri5"`` (its docstring)."""
    compiled = getattr(policy, "dopri5", None)  # models.fast.rollout_map's kernel
    if compiled is not None and shrink:
        out = compiled(
            x, goal, dt=dt, max_time=max_time, tol=tol, tableau=_tableau(),
            control=np.array([DOPRI_ATOL, DOPRI_RTOL, DOPRI_MIN, DOPRI_MAX]),
            points=ARRIVAL_POINTS, done=done.count, project=project,
        )  # fmt: skip
        if out is not None:
            return out
    B = x.shape[0]
    arrival = torch.full((B,), float("inf"), dtype=x.dtype)
    finite = torch.ones(B, dtype=torch.bool)
    t = torch.zeros(B, dtype=x.dtype)
    h = torch.full((B,), float(dt), dtype=x.dtype)
    h_min, h_max = dt * DOPRI_MIN, dt * DOPRI_MAX
    active = torch.arange(B)
    xa, ka = x.clone(), policy(x)
    for _ in range(MAX_STEPS):
        if len(active) == 0:
            break
        hc = torch.minimum(h[active], max_time - t[active])[:, None]
        ks = [ka]
        for a in _DP_A[1:]:
            ks.append(policy(xa + hc * sum(c * k for c, k in zip(a, ks, strict=False) if c)))
        x5 = xa + hc * sum(c * k for c, k in zip(_DP_A[-1], ks, strict=False) if c)
        err = hc * sum(c * k for c, k in zip(_DP_E, ks, strict=True) if c)
        if project is not None:
            x5 = project(x5)
        scale = DOPRI_ATOL * tol + DOPRI_RTOL * (xa - goal).norm(dim=-1, keepdim=True)
        ratio = (err / scale).abs().amax(-1)  # <= 1: the step is kept
        ok = torch.isfinite(x5).all(-1) & torch.isfinite(ratio)
        accept = (ratio <= 1.0) | (hc[:, 0] <= h_min * (1 + 1e-12))
        blown = ~ok & (hc[:, 0] <= h_min * (1 + 1e-12))  # not finite even at the least step
        finite[active[blown]] = False
        accept = accept & ok
        factor = (0.9 * ratio.clamp_min(1e-10) ** -0.2).clamp(0.2, 5.0)
        factor = torch.where(ok, factor, torch.full_like(factor, 0.2))
        h[active] = (hc[:, 0] * factor).clamp(h_min, h_max)
        t[active] = t[active] + torch.where(accept, hc[:, 0], torch.zeros_like(hc[:, 0]))
        inside = accept & ((x5 - goal).norm(dim=-1) < tol)
        first = inside & torch.isinf(arrival[active])
        if bool(first.any()):
            k5, hf = ks[-1][first], hc[first]
            within = _first_entry(xa[first], ka[first], x5[first], k5, hf, goal, tol)
            arrival[active[first]] = t[active[first]] - hf[:, 0] + within
        xa = torch.where(accept[:, None], x5, xa)
        ka = torch.where(accept[:, None], ks[-1], ka)  # FSAL: the last stage is f(x5)
        x[active] = torch.where(blown[:, None], torch.full_like(xa, float("nan")), xa)
        done.count(~torch.isinf(arrival) | ~finite)
        over = blown | (t[active] >= max_time * (1 - 1e-12))
        over = over | (inside if shrink else torch.zeros_like(inside))
        if not shrink and (~torch.isinf(arrival) | ~finite).all():
            break
        keep = ~over
        active, xa, ka = active[keep], xa[keep], ka[keep]
    return x, arrival, finite


def _tableau() -> tuple[np.ndarray, np.ndarray]:
    """The Dormand-Prince stage weights as a ``(7, 7)`` array (row ``s``: stage ``s``'s; the
    last, the fifth-order solution's) and the error weights ``(7,)``: for compiled loops."""
    A = np.zeros((len(_DP_A), len(_DP_A)))
    for s, row in enumerate(_DP_A):
        A[s, : len(row)] = row
    return A, np.array(_DP_E, dtype=np.float64)


def _first_entry(x0, k0, x1, k1, h, goal, tol):
    """When, after the step's start, the step ``x0 -> x1`` (slopes ``k0``, ``k1``, lengths
    ``h`` ``(R, 1)``) first comes within ``tol`` of ``goal``: the cubic Hermite interpolant
    at :data:`ARRIVAL_POINTS` points, the first inside (``x1`` is), ``(R,)``."""
    s = torch.linspace(0, 1, ARRIVAL_POINTS + 1, dtype=x0.dtype)[:, None]  # (P + 1, 1)
    h00, h10 = (1 + 2 * s) * (1 - s) ** 2, s * (1 - s) ** 2
    h01, h11 = s * s * (3 - 2 * s), s * s * (s - 1)
    d0, d1 = x0 - goal, x1 - goal
    p = (
        h00 * d0[:, None] + h10 * (h * k0)[:, None] + h01 * d1[:, None] + h11 * (h * k1)[:, None]
    )  # (R, P + 1, n)
    dist = p.norm(dim=-1)
    inside = dist < tol
    inside[:, -1] = True  # the step ends inside
    k = inside.to(torch.int8).argmax(dim=-1, keepdim=True)  # the first point inside
    before, after = dist.gather(-1, (k - 1).clamp_min(0))[:, 0], dist.gather(-1, k)[:, 0]
    # linear between the last point outside and the first inside (0: a start inside)
    part = ((before - tol) / (before - after).clamp_min(torch.finfo(dist.dtype).tiny)).clamp(0, 1)
    return h[:, 0] * torch.where(
        k[:, 0] > 0, s[(k[:, 0] - 1).clamp_min(0), 0] + part / ARRIVAL_POINTS, 0.0
    )


MAX_STEPS = 10**7


class _Done:
    """:func:`converge`'s ``on_done``: called with how many more rows have finished."""

    def __init__(self, callback: Callable[[int], object] | None):
        self.callback, self.seen = callback, 0

    def count(self, finished: torch.Tensor) -> None:
        if self.callback is not None:
            now = int(finished.sum())
            if now > self.seen:
                self.callback(now - self.seen)
                self.seen = now


def _check_converge(x0, goal, dt, max_time, tol, check_every, method):
    """:func:`converge`'s arguments, validated: ``(x0 clone, goal)`` as tensors."""
    check_choice(method, "method", CONVERGE_METHODS)
    x = as_tensor(x0, "x0")
    check_last_dim(x, "x0", x.shape[-1] if x.ndim else 0, ndim=2)
    check_finite(x, "x0")
    g = as_tensor(goal, "goal", dtype=x.dtype).reshape(-1)
    if g.shape != (x.shape[1],):
        raise ShapeError(
            f"goal: expected shape ({x.shape[1]},) like the states x0, got {tuple(g.shape)}"
        )
    check_finite(g, "goal")
    dt, max_time, tol = (
        float(v) if isinstance(v, np.floating | np.integer) or _scalar_tensor(v) else v
        for v in (dt, max_time, tol)
    )
    for name, value in (("dt", dt), ("max_time", max_time), ("tol", tol)):
        check_positive(value, name)
    check_positive(check_every, "check_every", integer=True)
    if max_time / dt > MAX_STEPS:
        raise ConfigError(
            f"dt: max_time / dt = {max_time / dt:.3g} steps exceeds {MAX_STEPS:.0e}; "
            f"expected a larger dt (>= {max_time / MAX_STEPS:.3g}) or a shorter max_time"
        )
    return x.clone(), g.to(x), dt, max_time, tol


def _scalar_tensor(v) -> bool:
    return isinstance(v, torch.Tensor) and v.numel() == 1 and v.is_floating_point()
