"""Bases and objective points that follow the demonstrations (``bases.placement="data"``).

Both stages take their RBF centres from :func:`~lsdtorch.models.centers.data_centers`
on the problem's (thinned, goal-relative) demonstration points at
``bases.spacing`` times the workspace's longest side, and the objectives
(eqs. 12 and 16) look at :func:`~lsdtorch.models.centers.tube_points` around them, so
a fit's size follows the length of the demonstrations, not ``K^n``.
"""

from __future__ import annotations

import numpy as np
import torch

from .._validation import check_memory
from ..check.near import near_defects
from ..models.basis import GaussianRBF
from ..models.centers import data_centers, tube_points
from .qp import Cuts

__all__ = [
    "check_data_features",
    "data_bases",
    "data_objective_points",
    "near_data_samples",
    "near_search",
    "weight_cap_cuts",
]


def data_spacing(problem) -> float:
    """The centre spacing in the problem's (canonical) length units."""
    return problem.config.bases.spacing_for(problem.demos.n) * problem.length


def data_bases(problem, width: float) -> GaussianRBF:
    """RBFs along and around the demonstrations, ``width`` times the local spacing wide.

    Parameters
    ----------
    problem : lsdtorch.learn.problem.Problem
    width : float
        ``energy.width`` or ``controller.width``.
    """
    goal = problem.demos.goal
    lo, hi = problem.region.lower - goal, problem.region.upper - goal
    centers, widths = data_centers(
        problem.xi,
        data_spacing(problem),
        shell=problem.config.bases.shell,
        width=width,
        lower=lo,
        upper=hi,
    )
    c = problem.config
    check_data_features(
        problem.demos.n, len(problem.objective_points), len(centers), c.controller.structure
    )
    return GaussianRBF(centers, widths)


def data_objective_points(xi: torch.Tensor, spacing: float, lower, upper, budget: int):
    """Objective points along and around the demonstration points ``xi`` ``(N, n)``.

    :func:`~lsdtorch.models.centers.tube_points` at half the centre spacing (offsets of
    one, two and four half spacings) inside ``[lower, upper]``; at most ``budget`` of
    them (evenly strided).  Returns ``(P, n)``.
    """
    pts = tube_points(xi, spacing / 2, radii=(1.0, 2.0, 4.0), lower=lower, upper=upper)
    if len(pts) > budget:
        pts = pts[torch.linspace(0, len(pts) - 1, budget).round().long().unique()]
    return pts


def check_data_features(n: int, points: int, centers: int, structure: str) -> None:
    """Refuse the feature matrices of ``points`` objective points and ``centers`` data
    RBFs over the memory budget (before they are built)."""
    vars_c = centers * n * (n if structure == "full" else 1)
    for stage, m in (("energy", centers + 1), ("controller", vars_c)):
        check_memory(
            8.0 * (2 * points * n * m + m * m),
            f"the {stage} stage's features ({points} points x {n} x {m} variables, "
            f"{centers} data centres)",
            "expected a larger bases.spacing (fewer centres), bases.shell=0 or a smaller "
            "grid.point_budget",
        )


def near_search(problem, energy, finest: float, floor: float, stats: dict):
    """Stage 1's search between the nodes with the near-centre certificate.

    :func:`~lsdtorch.check.near.near_defects` over the region and the ball of
    :meth:`~lsdtorch.models.Energy.bowl_radius` (goal-relative), finest boxes of side
    ``finest``, minima within ``eps / 4`` of the goal being the goal, the slope
    ``floor`` outside ``eps``.  Returns ``(minima, flat)``, each ``(m, n)``.
    """
    goal = problem.demos.goal
    R = energy.bowl_radius()
    lo = torch.minimum(problem.region.lower - goal, torch.full_like(goal, -R))
    hi = torch.maximum(problem.region.upper - goal, torch.full_like(goal, R))
    return near_defects(
        energy,
        lo,
        hi,
        finest,
        goal_radius=problem.eps / 4,
        floor=floor,
        floor_radius=problem.eps,
        dedupe_size=problem.eps / 2**problem.config.grid.coarse,
        stats=stats,
        stop_at_flat=True,  # the slope-floor cuts first; the next search checks it all again
    )


def weight_cap_cuts(problem, energy) -> list[Cuts]:
    """``|w_i| <= cap * s_i * w_0`` as rows ``G theta <= 0`` (``energy.cap``).

    Then ``|sum_i w_i grad phi_i(z)| <= cap * w_0 * sum_i H(rho_i)``: the bowl's
    ``2 w_0 |z|`` dominates wherever few RBFs reach, so the near-centre certificate
    (:func:`~lsdtorch.check.near.bowl_slope`) clears all but a thin neighbourhood of the
    demonstrations and the goal.  Empty without data centres, without stability or with
    the cap off.
    """
    c = problem.config
    cap = c.energy.resolved_cap(problem.demos.n)
    if not (problem.data_centers and c.stability and cap is not None):
        return []
    K = len(energy.rbf)
    s = energy.rbf.widths.numpy()
    G = np.zeros((2 * K, K + 1))
    G[:K, 1:] = np.eye(K)
    G[K:, 1:] = -np.eye(K)
    G[:, 0] = -cap * np.concatenate([s, s])
    return [Cuts(G, np.zeros(2 * K), "RBF weight cap", 2 * K)]


def near_data_samples(problem, count: int, gen: torch.Generator) -> torch.Tensor:
    """``count`` goal-relative states round the demonstrations: a demonstration point drawn
    uniformly plus ``spacing * N(0, I)`` (the centre spacing), ``(count, n)``; where the
    bases shape the controller, so where eq. (5) is worth checking densely."""
    pick = torch.randint(len(problem.xi), (count,), generator=gen)
    noise = torch.randn(count, problem.demos.n, generator=gen, dtype=torch.float64)
    return problem.xi[pick] + data_spacing(problem) * noise
