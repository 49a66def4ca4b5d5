"""Accuracy metrics for a policy against demonstrations: SEA, DTWD, velocity RMSE.

Swept error area (SEA, the DESIGN.md contract)
    For each demonstration ``xi`` (``T`` points, time steps ``dt_t``) the policy is
    started at ``xi_0`` and integrated with explicit Euler,
    ``xhat_{t+1} = xhat_t + dt_t f(xhat_t)``, for ``T - 1`` steps.  SEA is
    ``sum_t area(xhat_t, xhat_{t+1}, xi_{t+1}, xi_t)``.  A simple quadrilateral is
    measured by the shoelace formula; a self-intersecting ("bow-tie") one by the sum
    of its two triangular lobes cut at the crossing point, so the two lobes never
    cancel.  In more than two dimensions the quadrilateral is split along the diagonal
    ``xhat_t - xi_{t+1}`` into two triangles whose areas are added.  A motion's SEA is
    the mean over its demonstrations (mm^2 for LASA).
DTWD
    The dynamic-time-warping distance between the same reproduction and the
    demonstration: the least sum of Euclidean point distances along a monotone
    alignment of the two sequences (mean over demonstrations; mm for LASA).
Velocity RMSE
    ``sqrt(mean_t ||f(xi_t) - xi_dot_t||^2)`` over every demonstration point
    (mm/s for LASA).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch
from torch import nn

from ..datasets import Demonstrations
from ..exceptions import ConfigError
from ..models import PolicyChain, StablePolicy, fast
from .rollout import rollout

__all__ = [
    "Scores",
    "dtw_distance",
    "energy_climb",
    "path_distance",
    "quad_areas",
    "reproduce",
    "score",
    "swept_error_area",
    "velocity_rmse",
]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _tri(a, b, c) -> torch.Tensor:
    return 0.5 * _cross(b - a, c - a).abs()


def _crossing(p, p2, q, q2) -> tuple[torch.Tensor, torch.Tensor]:
    """Do segments p-p2 and q-q2 cross (properly)?  And where."""
    r, s = p2 - p, q2 - q
    den = _cross(r, s)
    safe = torch.where(den.abs() > 1e-300, den, torch.ones_like(den))
    t = _cross(q - p, s) / safe
    u = _cross(q - p, r) / safe
    hit = (den.abs() > 1e-300) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    return hit, p + t.unsqueeze(-1) * r


def quad_areas(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Areas of the quadrilaterals ``a-b-c-d`` (``(..., n)`` corners -> ``(...)``).

    See the module docstring for self-intersecting and n-D quadrilaterals.
    """
    if a.shape[-1] != 2:

        def tri_nd(p, q, r):
            u, v = q - p, r - p
            g = (u * u).sum(-1) * (v * v).sum(-1) - (u * v).sum(-1) ** 2
            return 0.5 * g.clamp_min(0).sqrt()

        return tri_nd(a, b, c) + tri_nd(a, c, d)
    simple = 0.5 * (_cross(a, b) + _cross(b, c) + _cross(c, d) + _cross(d, a)).abs()
    hit1, p1 = _crossing(a, b, c, d)  # a-b crosses c-d: lobes (a, p, d) and (p, b, c)
    lobes1 = _tri(a, p1, d) + _tri(p1, b, c)
    hit2, p2 = _crossing(b, c, d, a)  # b-c crosses d-a: lobes (a, b, p) and (p, c, d)
    lobes2 = _tri(a, b, p2) + _tri(p2, c, d)
    return torch.where(hit1, lobes1, torch.where(hit2, lobes2, simple))


def reproduce(policy: nn.Module, demos: Demonstrations) -> list[torch.Tensor]:
    """The Euler reproductions of every demonstration (data coordinates, each ``(T, n)``).

    Demonstrations of the same length and goal are integrated as one batch, each with
    its own time steps.  Each demonstration is reproduced at its own goal
    (:attr:`~lsdtorch.datasets.Demonstrations.goals`): the policy is re-targeted
    (``policy.goal``, restored afterwards) wherever that is not its goal already.  A
    :class:`~lsdtorch.models.StablePolicy` steps through its compiled map where that is
    compiled (:func:`lsdtorch.models.fast.rollout_map`: the same velocities to rounding, a
    few states a step for a thousand steps, where each call of the modules costs some
    0.85 ms).  A :class:`~lsdtorch.models.PolicyChain` runs one episode per
    demonstration from its start (its via points from that start and goal).
    """
    out: list[torch.Tensor | None] = [None] * demos.n_demos
    dts = demos.dts()
    groups: dict[tuple[int, int], list[int]] = {}
    shared = demos.shared_goal
    for k, dt in enumerate(dts):
        groups.setdefault((len(dt), 0 if shared else k), []).append(k)
    dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), torch.float64)
    for ks in groups.values():
        x0 = torch.stack([demos.demonstration(k)[0] for k in ks]).to(dtype)
        steps = torch.stack([dts[k] for k in ks]).to(dtype)  # (B, T - 1)
        with _at_goal(policy, _goal_for(policy, demos.goals[ks[0]], shared)):
            if isinstance(policy, PolicyChain):  # episodes: each row's legs and via points
                traj = torch.stack([policy.rollout(x0[i], steps[i])[0] for i in range(len(ks))])
            else:
                stepper = fast.rollout_map(policy) if isinstance(policy, StablePolicy) else None
                traj = rollout(stepper or policy, x0, steps, method="euler")
        for i, k in enumerate(ks):
            out[k] = traj[i].to(torch.float64)
    return out  # type: ignore[return-value]


def _goal_for(policy: nn.Module, goal: torch.Tensor, shared: bool) -> torch.Tensor | None:
    """The goal to reproduce demonstrations ending at ``goal`` with (``None``: the policy's
    own).  Demonstrations with one goal that is not the policy's (a held-out recording at
    its own goal) move it too; a policy without a goal runs as it is then."""
    own = getattr(policy, "goal", None)
    if shared and (not isinstance(own, torch.Tensor) or torch.equal(own.to(goal), goal)):
        return None
    return goal


@contextlib.contextmanager
def _at_goal(policy: nn.Module, goal: torch.Tensor | None):
    """``policy`` re-targeted to ``goal`` for the block (``None``: as it is)."""
    if goal is None:
        yield
        return
    if not hasattr(policy, "goal"):
        raise ConfigError(
            f"policy: demonstrations with goals of their own are scored with the policy moved to "
            f"each goal; expected a policy with a settable goal, got {type(policy).__name__}"
        )
    before = cast(torch.Tensor, policy.goal).detach().clone()
    policy.goal = goal.to(before)
    try:
        yield
    finally:
        policy.goal = before


def energy_climb(policy: nn.Module, demos: Demonstrations) -> torch.Tensor:
    """How much the policy's energy *rises* along each demonstration, shape ``(n_demos,)``.

    The climbs of ``V`` between consecutive demonstration points over its total variation,
    ``sum_t max(0, V_{t+1} - V_t) / sum_t |V_{t+1} - V_t|`` (0 when ``V`` never rises along
    the demonstration, 1/2 when it climbs as much as it falls).  Where ``V`` rises the
    descent law must turn the flow off the demonstration, so a demonstration with a
    climb cannot be followed from its own start.  ``policy`` needs ``energy(x)`` (data
    coordinates, :meth:`~lsdtorch.models.StablePolicy.energy`); demonstrations with goals
    of their own are measured with the policy moved to each goal.
    """
    out = []
    shared = demos.shared_goal
    with torch.no_grad():
        for k in range(demos.n_demos):
            with _at_goal(policy, _goal_for(policy, demos.goals[k], shared)):
                x = demos.demonstration(k)
                dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), x.dtype)
                energy = cast(Callable[[torch.Tensor], torch.Tensor], policy.energy)
                dv = energy(x.to(dtype)).to(torch.float64).diff()
            total = dv.abs().sum()
            out.append(dv.clamp_min(0).sum() / total if total > 0 else total)
    return torch.stack(out)


def path_distance(reproductions: list[torch.Tensor], demos: Demonstrations) -> torch.Tensor:
    """The symmetric Hausdorff distance between each reproduction and its demonstration,
    shape ``(n_demos,)`` (data units): the farthest any point of either path is from the
    other path (points to points; the paths' own sampling, so at most half a step more
    than the distance between the curves)."""
    out = []
    for k, xh in enumerate(reproductions):
        d = torch.cdist(xh.to(torch.float64), demos.demonstration(k))
        out.append(torch.maximum(d.min(0).values.max(), d.min(1).values.max()))
    return torch.stack(out)


def swept_error_area(reproductions: list[torch.Tensor], demos: Demonstrations) -> torch.Tensor:
    """SEA of each demonstration, shape ``(n_demos,)`` (data units squared)."""
    areas = []
    for k, xh in enumerate(reproductions):
        xi = demos.demonstration(k)
        areas.append(quad_areas(xh[:-1], xh[1:], xi[1:], xi[:-1]).sum())
    return torch.stack(areas)


def dtw_distance(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor) -> float:
    """DTW distance between two sequences ``(T_a, n)`` and ``(T_b, n)``.

    The dynamic programme runs along anti-diagonals, vectorised, in ``O(T_a T_b)``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cost = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))  # (T_a, T_b)
    ta, tb = cost.shape
    acc = np.full((ta + 1, tb + 1), np.inf)
    acc[0, 0] = 0.0
    for s in range(2, ta + tb + 1):  # s = i + j with 1-based i, j
        i = np.arange(max(1, s - tb), min(ta, s - 1) + 1)
        j = s - i
        best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
        acc[i, j] = cost[i - 1, j - 1] + best
    return float(acc[ta, tb])


def velocity_rmse(policy: nn.Module, demos: Demonstrations) -> float:
    """``sqrt(mean ||f(xi) - xi_dot||^2)`` over all demonstration points (a
    :class:`~lsdtorch.models.PolicyChain`: each point on the leg the chain is on there,
    :meth:`~lsdtorch.models.PolicyChain.along`)."""
    dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), torch.float64)
    shared = demos.shared_goal
    errors = []
    with torch.no_grad():
        for ks in [range(demos.n_demos)] if shared else [[k] for k in range(demos.n_demos)]:
            xi = torch.cat([demos.demonstration(k) for k in ks]).to(dtype)
            xi_dot = torch.cat([demos.velocities[k] for k in ks])
            with _at_goal(policy, _goal_for(policy, demos.goals[ks[0]], shared)):
                if isinstance(policy, PolicyChain):  # each point on the leg it is reached on
                    f = torch.cat([policy.along(demos.demonstration(k).to(dtype)) for k in ks])
                else:
                    f = policy(xi)
                f = f.to(torch.float64)
            errors.append(((f - xi_dot) ** 2).sum(-1))
    return float(torch.cat(errors).mean().sqrt())


@dataclass
class Scores:
    """Accuracy of a policy on a set of demonstrations (see the module docstring).

    Attributes
    ----------
    sea : float
        Mean swept error area.
    dtwd : float
        Mean DTW distance.
    vrmse : float
        Velocity RMSE on the demonstration points.
    sea_per_demo : list of float
    """

    sea: float
    dtwd: float
    vrmse: float
    sea_per_demo: list[float]


def score(policy: nn.Module, demos: Demonstrations, *, dtw: bool = True) -> Scores:
    """SEA, DTWD and velocity RMSE of ``policy`` on ``demos``.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.datasets import Demonstrations
    >>> class Exact(torch.nn.Module):  # follows xi(t) = exp(-t) exactly in the limit
    ...     def forward(self, x):
    ...         return -x
    >>> t = torch.linspace(0, 5, 200, dtype=torch.float64)
    >>> xi = torch.stack([torch.exp(-t), 2 * torch.exp(-t)], -1) - torch.tensor([torch.exp(t[-1:] * -1).item()] * 2)
    >>> s = score(Exact(), Demonstrations([xi], dt=float(t[1]), goal=[0.0, 0.0], shift_to_goal=True))
    >>> s.sea < 0.1
    True
    """
    if not isinstance(demos, Demonstrations):
        raise ConfigError(
            f"demos: expected lsdtorch.Demonstrations, got {type(demos).__name__}; wrap "
            "positions first, e.g. score(policy, Demonstrations(positions, dt=...))"
        )
    if not isinstance(policy, nn.Module):
        raise ConfigError(f"policy: expected an nn.Module, got {type(policy).__name__}")
    reps = reproduce(policy, demos)
    sea = swept_error_area(reps, demos)
    dtwd = (
        float(np.mean([dtw_distance(r, demos.demonstration(k)) for k, r in enumerate(reps)]))
        if dtw
        else float("nan")
    )
    return Scores(float(sea.mean()), dtwd, velocity_rmse(policy, demos), sea.tolist())
