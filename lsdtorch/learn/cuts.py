"""Cuts: the rows a violation search hands back to the QP (Algorithm 1, line 5).

* energy cuts on a grid (Algorithm 2): a spurious discrete minimum ``x`` gets
  ``V(partner) - V(x) <= -delta`` with a partner chosen by :func:`descent_partners`;
* the same between the nodes, with partners a step away (:func:`step_down`);
* obstacle boundary rows, eqs. (6)-(7) (:class:`BoundaryRows`).

Which neighbour a cut asks to be lower matters: it decides what the accumulated QP can
still satisfy (``energy.partners``, ``docs/method.md``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..check.grid import grid_local_minima, neighbours, unravel
from ..check.workspace import Grid
from ..models.energy import Energy
from ..obstacles.boundary import sample_boundary
from .problem import Problem, unit
from .qp import Cuts

__all__ = [
    "DENSE_BYTES",
    "BoundaryRows",
    "GridValues",
    "descent_partners",
    "grid_cuts",
    "step_down",
]

DENSE_BYTES = 2**28
"""Feature matrices up to this size are kept; larger grids are evaluated in chunks."""


def descent_partners(
    values: torch.Tensor,
    grid: Grid,
    nodes: torch.Tensor,
    feasible: torch.Tensor | None = None,
    rank: torch.Tensor | None = None,
) -> torch.Tensor:
    """For each violating node, the neighbour that must end up lower than it.

    The partner is the lowest of the feasible neighbours one step *towards the goal*
    (``|k_j|`` decreasing along some axis): the bowl ``||x||^2`` satisfies every such
    cut, so the accumulated QP always stays feasible.  Where none of them is feasible
    (an obstacle in the way) the lowest feasible neighbour is used.  With ``rank``
    ``(N,)``, a node order that falls towards the goal, "towards the goal" means a
    neighbour of lower rank instead: the cuts then never form a cycle (the rank itself
    orders them).  Ranks in use are the hop count round obstacles
    (:func:`feasible_hops`, where the ``|k_j|`` rule could cycle round a non-convex
    obstacle; ``-1`` marks unreachable nodes) and the demonstration potential of
    ``FitConfig(energy={"partners": "demos"})``.

    Returns
    -------
    torch.Tensor, shape (len(nodes),), long
        Partner indices; ``-1`` where a node has no feasible neighbour at all.
    """
    nb, valid = neighbours(grid)
    nb, valid = nb[nodes], valid[nodes]  # (k, 2n)
    origin = unravel(torch.tensor([grid.origin_index]), grid.shape)[0]
    multi = unravel(nodes, grid.shape) - origin  # (k, n), goal-relative integer coordinates
    toward = torch.stack(
        [torch.stack([multi[:, j] > 0, multi[:, j] < 0], -1) for j in range(grid.n)], 1
    )
    toward = toward.reshape(len(nodes), -1)  # column 2j: step -1 (towards goal if k_j > 0)
    if rank is not None:
        toward = (rank[nb] >= 0) & (rank[nb] < rank[nodes][:, None])
    ok = valid if feasible is None else valid & feasible[nb]
    score = values[nb] + torch.where(toward, 0.0, 1e30)
    score = torch.where(ok, score, torch.full_like(score, float("inf")))
    best = score.argmin(-1)
    partner = nb.gather(1, best[:, None])[:, 0]
    return torch.where(ok.any(-1), partner, torch.full_like(partner, -1))


class GridValues:
    """``V`` at the nodes of a fixed grid, for the current weights.

    The value features ``(N, n_vars)`` are computed once and kept when they fit in
    ``DENSE_BYTES`` (then each search is one matrix-vector product); a larger grid
    (3-D and beyond) is evaluated in chunks, and features are formed only at the
    nodes a cut needs.
    """

    def __init__(
        self,
        energy: Energy,
        grid: Grid,
        feasible: torch.Tensor | None = None,
        rank: torch.Tensor | None = None,
    ):
        self.energy, self.grid, self.feasible, self.rank = energy, grid, feasible, rank
        self.dense = len(grid) * energy.n_vars * 8 <= DENSE_BYTES
        # (N, n_vars) value features of every node, when they fit in DENSE_BYTES
        self._phi: Any = energy.value_features(grid.points) if self.dense else None

    @classmethod
    def finer(cls, energy: Energy, problem: Problem, spacing: float):
        """A thunk for the grid of ``spacing`` over the region, built on first call."""
        built: list[GridValues] = []

        def get() -> GridValues:
            if not built:
                grid = problem.region.grid(problem.demos.goal, spacing)
                feasible = (
                    None
                    if problem.obstacles is None
                    else problem.obstacles.feasible_mask(grid.points)
                )
                built.append(cls(energy, grid, feasible, problem.rank_of(grid, feasible)))
            return built[0]

        return get

    def values(self, theta: torch.Tensor) -> torch.Tensor:
        """``(N,)``; ``theta`` must be the energy's current weights."""
        if self.dense:
            return self._phi @ theta
        return torch.cat([self.energy(c) for c in self.grid.points.split(65536)])

    def features(self, index: torch.Tensor) -> torch.Tensor:
        """Value features of the nodes ``index`` ``(m,)`` -> ``(m, n_vars)``."""
        return (
            self._phi[index] if self.dense else self.energy.value_features(self.grid.points[index])
        )


def grid_cuts(gv: GridValues, theta: torch.Tensor, delta: float, kind: str, stats: dict) -> Cuts:
    """Cuts ``V(partner) - V(node) <= -delta`` for every spurious discrete minimum (feasible nodes only)."""
    values = gv.values(theta)
    stats["nodes"] = stats.get("nodes", 0) + len(values)
    bad = grid_local_minima(values, gv.grid, gv.feasible).nonzero()[:, 0]
    if len(bad) == 0:
        return Cuts.none(len(theta))

    def cuts(rank: torch.Tensor | None, kind: str, fallback: Cuts | None = None) -> Cuts:
        partner = descent_partners(values, gv.grid, bad, gv.feasible, rank)
        keep = partner >= 0
        G = gv.features(partner[keep]) - gv.features(bad[keep])
        return Cuts(G.numpy(), np.full(len(G), -delta), kind, len(bad), fallback)

    if gv.rank is None or gv.feasible is not None:  # towards the goal, or round obstacles
        return cuts(gv.rank, kind)
    return cuts(gv.rank, kind, fallback=cuts(None, f"{kind} (towards the goal)"))


def step_down(
    problem: Problem, points: torch.Tensor, step: float
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """For each of ``points`` ``(P, n)``, a point ``step`` away that a cut asks to be lower.

    Down the partner order of ``energy.partners``: one axis step down the
    demonstration potential, or towards the goal along the dominant axis (which the
    bowl satisfies); with obstacles, towards the grid neighbour one hop closer round them.
    Returns the partners ``(P, n)`` and, for the demonstration potential, the
    goalward partners as the fallback (else ``None``).
    """
    rows = torch.arange(len(points))
    j = points.abs().argmax(-1)
    partner = points.clone()
    partner[rows, j] -= torch.sign(points[rows, j]) * step
    if problem.feasible is not None:
        # the dominant axis may point into an obstacle, where eq. (6) wants V higher
        assert problem.grid is not None and problem.rank is not None  # set with feasible
        nodes = problem.feasible.nonzero()[:, 0]
        near = nodes[torch.cdist(points, problem.grid.points[nodes]).argmin(-1)]
        to = descent_partners(
            problem.rank.double(), problem.grid, near, problem.feasible, problem.rank
        )
        u, _ = unit(problem.grid.points[to.clamp_min(0)] - problem.grid.points[near])
        return torch.where((to >= 0)[:, None], points + step * u, partner), None
    if problem.demo_partners:
        n = points.shape[1]
        axes = torch.cat([-torch.eye(n, dtype=points.dtype), torch.eye(n, dtype=points.dtype)])
        steps = points[:, None, :] + step * axes  # (P, 2n, n)
        u = problem.potential(steps.reshape(-1, n)).reshape(len(points), 2 * n)
        low, best = u.min(-1)
        down = low < problem.potential(points)
        return torch.where(down[:, None], steps[rows, best], partner), partner
    return partner, None


class BoundaryRows:
    """Eq. (6)/(7) at obstacle boundary samples ``O`` with outward normals ``N``.

    ``row(points, normals) -> (M, n_vars)`` gives ``R`` with ``R theta = grad V . N``
    (energy, ``sign=+1``: cut ``R theta <= -delta``) or ``f . N`` (controller,
    ``sign=-1``: cut ``-R theta <= -delta``).  Level 0 samples the boundary every
    ``eps / 2``, level 1 every ``eps / (4 grid_subdivision)`` (rows are cheap; the verification
    checks every ``eps / (2 verify_subdivision)``); only samples in the constraint region count.
    """

    def __init__(self, problem: Problem, row, sign: float = 1.0):
        self.problem, self.row, self.sign = problem, row, float(sign)
        self._levels: dict[int, torch.Tensor] = {}

    def rows(self, level: int) -> torch.Tensor:
        if level not in self._levels:
            s = self.problem
            assert s.obstacles is not None  # boundary rows exist only with obstacles
            pts, nrm = sample_boundary(
                s.obstacles, s.eps / (2 if level == 0 else 4 * s.config.grid.subdivision)
            )
            keep = s.region.contains(pts + s.demos.goal.to(pts))  # the constraint region only
            pts, nrm = pts[keep], nrm[keep]
            self._levels[level] = self.sign * self.row(pts, nrm)  # (M, n_vars)
        return self._levels[level]

    def cuts(self, theta: torch.Tensor, level: int, delta: float, kind: str) -> Cuts:
        R = self.rows(level)
        bad = (R @ theta > -delta * (1 - 1e-6)).nonzero()[:, 0]
        if len(bad) == 0:
            return Cuts.none(R.shape[1])
        return Cuts(R[bad].numpy(), np.full(len(bad), -delta), kind, len(bad))
