"""Fused no-grad rollouts of a stable policy: the refinement's batched runs in one compiled loop.

The refinement (:mod:`lsdtorch.learn.refine`) rolls the stabilised policy out thousands of
times per motion -- every line-search batch, every full-resolution score -- on a few dozen
states at a time.  In eager PyTorch each velocity evaluation is some 375 tensor operations
on tensors of 35 rows: overhead-bound, about 0.85 ms.  :func:`rollout` runs the same map
(:func:`lsdtorch.learn.refine.velocity`: the energy's value, gradient and Hessian,
the controller, the :class:`~lsdtorch.models.DescentLaw` -- projection, descent floor and
rate, speed bound, the discrete-time step bound with its local third-derivative bound, the
Lemma 3.2 escape) as one loop compiled by numba, state by state, for every step of every
candidate: the same numbers up to rounding (the tests hold it to ``1e-10`` against the
modules, branch by branch), some 50-100 times faster.

It serves only runs without a graph; every gradient still comes from the modules under
autograd.  :func:`supported` says when it applies: a :class:`~lsdtorch.models.Controller`
base, no obstacle barrier, float64, and numba importable (a core dependency; without it,
or for anything else, the refinement takes the modules' own path).
"""

from __future__ import annotations

import math
from typing import Any, cast

import numpy as np
import torch

from ..models.controller import Controller
from ..models.descent import STEP_SLACK
from ..models.energy import _G3_KNEE, _G3_PEAK
from ..models.policy import StablePolicy

numba: Any
try:  # a core dependency; the refinement falls back to the modules without it
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

__all__ = ["rollout", "supported"]

_TINY = float(np.finfo(np.float64).tiny) ** 0.5
_HUGE = float(np.finfo(np.float64).max) ** 0.25

#: The law's hyperparameters in :func:`_law_params`' order.
_LAW = (
    "sigma",
    "descent_cap",
    "min_descent_speed",
    "min_descent_radius",
    "rate",
    "rate_speed",
    "max_speed",
    "dt",
    "stationary_tol",
    "goal_radius",
    "escape_speed",
)


def supported(policy: StablePolicy, dtype: torch.dtype = torch.float64) -> bool:
    """Whether :func:`rollout` runs ``policy``'s map: numba present, a
    :class:`~lsdtorch.models.Controller` base, no barrier, float64 states."""
    return (
        numba is not None
        and dtype == torch.float64
        and isinstance(policy.base, Controller)
        and policy.barrier is None
    )


def rollout(
    policy: StablePolicy,
    start: torch.Tensor,
    dt: torch.Tensor,
    theta: torch.Tensor,
    weights: torch.Tensor,
    heun: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll ``policy`` out from ``start`` for every candidate, in its canonical frame, no graph.

    Parameters
    ----------
    policy : StablePolicy
        :func:`supported`.
    start : torch.Tensor, shape (D, n)
        The starts (one per demonstration).
    dt : torch.Tensor, shape (D, S)
        The time steps (0: the state stays put).
    theta : torch.Tensor, shape (C, n_vars)
        Controller weights, one per candidate.
    weights : torch.Tensor, shape (C, K + 1)
        Energy weights, one per candidate (the law's third-derivative bounds and the
        escape's Hessian read the module's own, as :func:`~lsdtorch.learn.refine.velocity`).
    heun : bool
        Heun steps ``z + h/2 (v(z) + v(z + h v(z)))``, else Euler ``z + h v(z)``.

    Returns
    -------
    trajectory : torch.Tensor, shape (C, D, S + 1, n)
    states : torch.Tensor, shape (C, S, stages, D, n)
        Where the velocity was evaluated (Heun: ``z`` and ``z + h v(z)``; Euler: ``z``).
    """
    energy = policy.energy_model
    ctrl = cast(Controller, policy.base)
    e_rbf, c_rbf = energy.rbf, ctrl.rbf
    traj, states = _run(
        _np(start),
        _np(dt),
        _np(theta),
        _np(weights),
        _np(energy.weights),
        _np(e_rbf.centers),
        _np(e_rbf.inv_var),
        _np(c_rbf.centers),
        _np(c_rbf.inv_var),
        ctrl.structure == "full",
        _law_params(policy),
        bool(policy.project),
        bool(heun),
    )
    return torch.from_numpy(traj), torch.from_numpy(states)


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float64).numpy())


def _law_params(policy: StablePolicy) -> np.ndarray:
    """The law's hyperparameters as plain numbers (``rate_speed`` defaulting to ``max_speed``,
    as :meth:`DescentLaw._params`)."""
    law = policy.law
    p = {k: float(getattr(law, k)) for k in _LAW}
    if not math.isfinite(p["rate_speed"]):
        p["rate_speed"] = p["max_speed"]
    return np.array([p[k] for k in _LAW], dtype=np.float64)


def _jit(fn):
    """``numba.njit`` with the on-disk cache; the plain function without numba (never called:
    :func:`supported` is then false)."""
    return fn if numba is None else numba.njit(cache=True, nogil=True)(fn)


@_jit
def _energy_at(z, w, ec, eiv, phi, g, H, hessian):
    """``V``, ``grad V`` into ``g`` and (``hessian``) ``Hess V`` into ``H``; ``phi`` scratch."""
    n, K = z.shape[0], ec.shape[0]
    zz = 0.0
    for j in range(n):
        zz += z[j] * z[j]
    value = w[0] * zz
    sa = 0.0
    for j in range(n):
        g[j] = 0.0
    if hessian:
        for j in range(n):
            for k in range(n):
                H[j, k] = 0.0
    for i in range(K):
        d2 = 0.0
        for j in range(n):
            d = z[j] - ec[i, j]
            d2 += d * d
        e = -0.5 * eiv[i] * d2
        p = math.exp(e if e < 0.0 else 0.0)
        phi[i] = p
        value += w[i + 1] * p
        a = p * eiv[i] * w[i + 1]
        sa += a
        for j in range(n):
            g[j] += a * (ec[i, j] - z[j])
        if hessian:
            b = a * eiv[i]
            for j in range(n):
                dj = z[j] - ec[i, j]
                for k in range(n):
                    H[j, k] += b * dj * (z[k] - ec[i, k])
    for j in range(n):
        g[j] += 2.0 * w[0] * z[j]
    if hessian:
        for j in range(n):
            H[j, j] += 2.0 * w[0] - sa
    return value


@_jit
def _controller_at(z, theta, g, cc, civ, full, u):
    """``f(z) = sum_i W_i grad phi_i + w_v g`` into ``u``."""
    n, K = z.shape[0], cc.shape[0]
    wv = theta[theta.shape[0] - 1]
    for j in range(n):
        u[j] = wv * g[j]
    for i in range(K):
        d2 = 0.0
        for j in range(n):
            d = z[j] - cc[i, j]
            d2 += d * d
        e = -0.5 * civ[i] * d2
        a = math.exp(e if e < 0.0 else 0.0) * civ[i]  # grad phi_i = a (c_i - z)
        if full:
            base = i * n * n
            for j in range(n):
                s = 0.0
                for k in range(n):
                    s += theta[base + j * n + k] * (cc[i, k] - z[k])
                u[j] += a * s
        else:
            for j in range(n):
                u[j] += a * theta[i * n + j] * (cc[i, j] - z[j])


@_jit
def _third_bound(z, reach, wm, ec, eiv):
    """:meth:`Energy.third_derivative_bound` over the ball ``|y - z| <= reach``."""
    n, K = z.shape[0], ec.shape[0]
    total = 0.0
    for i in range(K):
        d2 = 0.0
        for j in range(n):
            d = z[j] - ec[i, j]
            d2 += d * d
        s = 1.0 / math.sqrt(eiv[i])
        rho = math.sqrt(d2) - reach
        rho = (rho if rho > 0.0 else 0.0) / s
        if rho <= _G3_KNEE:
            G = _G3_PEAK
        else:
            G = (rho**3 + 3.0 * rho) * math.exp(-0.5 * rho * rho)
        total += G * abs(wm[i + 1]) / s**3
    return total


@_jit
def _law_at(z, u, value, g, H, p, M3sup, wm, ec, eiv, phi, Hm, v):
    """:class:`DescentLaw` at one state into ``v`` (steps 1-4 and the escape)."""
    n = z.shape[0]
    sigma, cap, s0, r0, rate, rate_speed, S, dt, tol, goal_r, esc = (
        p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10],
    )  # fmt: skip
    finite = True
    for j in range(n):
        if not math.isfinite(u[j]):
            finite = False
    g2 = 0.0
    zz = 0.0
    gu = 0.0
    for j in range(n):
        if not finite:
            u[j] = 0.0
        g2 += g[j] * g[j]
        zz += z[j] * z[j]
        gu += g[j] * u[j]
    gn = math.sqrt(g2)
    zn = math.sqrt(zz)
    rho = sigma * min(gn, cap)
    if s0 > 0.0:
        rho = max(rho, s0 * min(zn / r0, 1.0))
    if rate > 0.0:
        want = rate * max(value, 0.0) / max(gn, _TINY)
        rho = max(rho, min(want, rate_speed))
    excess = gu + gn * rho
    excess = excess if excess > 0.0 else 0.0
    c = excess / max(g2, _TINY)
    for j in range(n):
        v[j] = u[j] - c * g[j]
    # 3.-4. speed and step bounds
    inv = 1.0 / max(gn, _TINY)
    a = 0.0
    for j in range(n):
        a -= g[j] * inv * v[j]
    wn2 = 0.0
    for j in range(n):
        wj = v[j] + a * g[j] * inv
        v[j] = wj  # v holds the part across g from here
        wn2 += wj * wj
    wn = math.sqrt(wn2)
    S = min(S, _HUGE)
    if dt > 0.0:
        speed = math.hypot(a, wn)
        reach = dt * min(speed, S)
        scale = 2.0 * (1.0 - STEP_SLACK) * gn / max(dt, _TINY)
        Hn = 0.0
        for j in range(n):
            for k in range(n):
                Hn += H[j, k] * H[j, k]
        Hn = math.sqrt(Hn)
        q = min(scale / max(Hn + M3sup * reach / 3.0, _TINY), _HUGE)
        a0 = min(a, S)
        if not (q >= a0 and a0 * (q - a0) >= wn * wn):
            M3 = _third_bound(z, reach, wm, ec, eiv)
            q = min(scale / max(Hn + M3 * reach / 3.0, _TINY), _HUGE)
    else:
        q = _HUGE
    a_new = min(min(a, q), S)
    room = min(S * S - a_new * a_new, a_new * (q - a_new))
    w_max = math.sqrt(room) if room > 0.0 else 0.0
    shrink = w_max / max(wn, _TINY) if wn > w_max else 1.0
    for j in range(n):
        v[j] = v[j] * shrink - a_new * g[j] * inv
    # 2. escape at a stationary point away from the goal (module Hessian, as the law)
    if gn < tol and zn > goal_r:
        _energy_at(z, wm, ec, eiv, phi, u, Hm, True)
        _, vec = np.linalg.eigh(Hm)
        dz = 0.0
        for j in range(n):
            dz += vec[j, 0] * z[j]
        sign = -1.0 if dz > 0.0 else 1.0
        for j in range(n):
            v[j] = esc * sign * vec[j, 0]


@_jit
def _velocity_at(z, theta, w, wm, ec, eiv, cc, civ, full, p, M3sup, project, scratch, v):
    n = z.shape[0]
    phi, g, u, H, Hm = scratch
    hessian = project and p[7] > 0.0
    value = _energy_at(z, w, ec, eiv, phi, g, H, hessian)
    _controller_at(z, theta, g, cc, civ, full, u)
    if project:
        _law_at(z, u, value, g, H, p, M3sup, wm, ec, eiv, phi, Hm, v)
    else:
        for j in range(n):
            v[j] = u[j]


@_jit
def _run(z0, dts, thetas, ws, wm, ec, eiv, cc, civ, full, p, project, heun):
    C, (D, n), S = thetas.shape[0], z0.shape, dts.shape[1]
    per = 2 if heun else 1
    traj = np.empty((C, D, S + 1, n))
    states = np.empty((C, S, per, D, n))
    M3sup = 0.0
    for i in range(ec.shape[0]):
        M3sup += abs(wm[i + 1]) * eiv[i] ** 1.5
    M3sup *= _G3_PEAK
    K = ec.shape[0]
    scratch = (np.empty(K), np.empty(n), np.empty(n), np.empty((n, n)), np.empty((n, n)))
    va, vb, zh = np.empty(n), np.empty(n), np.empty(n)
    for c in range(C):
        theta, w = thetas[c], ws[c]
        for d in range(D):
            z = z0[d].copy()
            traj[c, d, 0] = z
            for s in range(S):
                h = dts[d, s]
                states[c, s, 0, d] = z
                _velocity_at(
                    z, theta, w, wm, ec, eiv, cc, civ, full, p, M3sup, project, scratch, va
                )
                if heun:
                    for j in range(n):
                        zh[j] = z[j] + h * va[j]
                    states[c, s, 1, d] = zh
                    _velocity_at(
                        zh, theta, w, wm, ec, eiv, cc, civ, full, p, M3sup, project, scratch, vb
                    )
                    for j in range(n):
                        z[j] = z[j] + 0.5 * h * (va[j] + vb[j])
                else:
                    for j in range(n):
                        z[j] = z[j] + h * va[j]
                traj[c, d, s + 1] = z
    return traj, states
