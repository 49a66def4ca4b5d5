"""The fit's shared set-up (a :class:`Problem`): workspace, constraint region, grids and
the nearest demonstration points of the objectives (eqs. 11 and 16), built once per fit.

Both stages read it; nothing in it changes while they run.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..check.grid import feasible_hops, resolve_search
from ..check.workspace import Grid, Workspace
from ..datasets import Demonstrations
from ..exceptions import ConfigError, DataError, QPSolveError, ShapeError
from ..obstacles import Obstacles
from ..obstacles.reachability import goal_reachable, segments_cross
from .config import FitConfig, centers_per_axis

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

__all__ = ["Problem", "budget_spacing", "obstacle_infeasibility", "unit"]


@dataclass
class Problem:
    """Everything both stages share, goal-relative unless noted (see the module docstring)."""

    demos: Demonstrations
    config: FitConfig
    workspace: Workspace  # data coordinates
    region: Workspace  # where constraints hold (data coordinates)
    eps: float
    search: str  # "grid" or "adaptive"
    grid: (
        Grid | None
    )  # the full constraint grid over the region, goal-relative (grid search or obstacles only)
    objective_points: torch.Tensor  # grid nodes inside the workspace, (N_o, n)
    near_points: torch.Tensor  # nearest demo point of each objective point, (N_o, n)
    near_speed: torch.Tensor  # speed at it, (N_o,)
    xi: torch.Tensor  # all demo points, (N_d, n)
    xi_dot: torch.Tensor  # their velocities, (N_d, n)
    length: float  # longest workspace side
    obstacles: Obstacles | None = None  # goal-relative
    feasible: torch.Tensor | None = None  # constraint-grid nodes outside the obstacles, (N_g,) bool
    to_go: torch.Tensor | None = None  # arc length from each demo point to the goal, (N_d,)
    tree: cKDTree | None = None  # of xi, for nearest()
    rank: torch.Tensor | None = None  # the partner order of the constraint grid, (N_g,) (rank_of)

    @classmethod
    def build(
        cls,
        demos: Demonstrations,
        config: FitConfig,
        workspace: Workspace | None,
        obstacles: Obstacles | None = None,
        unit: float = 1.0,
    ) -> Problem:
        """The set-up of a fit on (canonical) ``demos``; ``unit`` is the data length of one
        of their length units (``config``'s lengths are in data units, as the user gave them)."""
        if not isinstance(demos, Demonstrations):
            raise ConfigError(
                f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}"
            )
        xi, xi_dot = demos.stacked()
        goal = demos.goal
        if workspace is None:
            workspace = Workspace.around(torch.cat([xi + goal, goal[None]]), config.grid.padding)
        elif workspace.n != demos.n:
            raise ConfigError(
                f"workspace: expected dimension {demos.n} like the demonstrations, got {workspace.n}"
            )
        length = float(workspace.size.max())
        eps = config.grid.eps / unit if config.grid.eps is not None else length / 30
        if eps > length / 4:
            raise ConfigError(
                f"grid.eps: expected at most a quarter of the workspace's longest side "
                f"({length / 4 * unit:.4g}), got {eps * unit:.4g}"
            )
        # the objectives use every k-th demonstration point (median step about eps / 16):
        # denser samples add rows the RBFs cannot resolve (LASA records every ~0.15 mm)
        keep = [torch.from_numpy(_thinned(p, eps / 16)) for p in demos.positions]
        pairs = list(zip(demos.positions, demos.velocities, keep, strict=True))
        xi = torch.cat([p[k] for p, _, k in pairs])
        xi_dot = torch.cat([v[k] for _, v, k in pairs])
        to_go = torch.cat([_arc_length_to_go(p)[k] for p, _, k in pairs])
        region = workspace.padded(config.grid.guard)
        search = resolve_search(config.grid.search, demos.n, obstacles is not None)
        grid = (
            region.grid(goal, eps, unit=unit) if search == "grid" or obstacles is not None else None
        )
        obs_rel, feasible = _obstacle_setup(obstacles, demos, region, grid, eps)
        spacing = budget_spacing(workspace, eps, config.grid.point_budget)
        data = config.bases.resolved(demos.n) == "data" and obstacles is None
        if data:  # along and around the demonstrations (lsdtorch.learn.data_bases)
            from .data_bases import data_objective_points

            obj = data_objective_points(
                xi,
                config.bases.spacing_for(demos.n) * length,
                workspace.lower - goal,
                workspace.upper - goal,
                config.grid.point_budget,
            )
        elif grid is not None and spacing == eps:
            inside = workspace.contains(grid.points + goal)
            if feasible is not None:
                inside &= feasible  # objectives only over feasible points
            obj = grid.points[inside]
        else:
            obj = workspace.grid(goal, spacing).points
            if obs_rel is not None:
                obj = obj[obs_rel.feasible_mask(obj)]
        if not data:
            _check_features(demos.n, len(obj), config)
        from scipy.spatial import cKDTree  # at the fit, not at import (0.3 s with scipy)

        tree = cKDTree(xi.numpy())
        idx = _nearest(obj, tree)
        if (
            obs_rel is not None
        ):  # the nearest demonstration point in sight (not through an obstacle)
            obj, idx = _nearest_visible(obj, xi, idx, obs_rel)
        problem = cls(
            demos,
            config,
            workspace,
            region,
            eps,
            search,
            grid,
            obj,
            xi[idx],
            xi_dot[idx].norm(dim=-1),
            xi,
            xi_dot,
            length,
            obs_rel,
            feasible,
            to_go,
            tree,
        )
        if grid is not None:
            problem.rank = problem.rank_of(grid, feasible)
        return problem

    def centers(self, requested: int | None, stage: str) -> int:
        return centers_per_axis(self.demos.n, requested, stage)

    def nearest(self, points: torch.Tensor) -> torch.Tensor:
        """Index into ``xi`` of the nearest demonstration point: ``(P, n) -> (P,)`` (eq. 11)."""
        return _nearest(points, self.tree)

    def potential(self, points: torch.Tensor) -> torch.Tensor:
        """The demonstration potential ``U`` (``EnergyConfig.partners``): ``(P, n) -> (P,)``."""
        idx = self.nearest(points)
        assert self.to_go is not None  # set by Problem.build
        return self.to_go[idx] + _OFF_DEMO_SLOPE * (points - self.xi[idx]).norm(dim=-1)

    def rank_of(self, grid: Grid, feasible: torch.Tensor | None) -> torch.Tensor | None:
        """The order a cut's partner must descend on ``grid`` (``None``: towards the goal by axis).

        With obstacles the hop count round them; with ``partners="demos"`` the
        demonstration potential; a partner is always a neighbour of lower rank.
        """
        if feasible is not None:
            return feasible_hops(grid, feasible)
        return self.potential(grid.points) if self.demo_partners else None

    @property
    def data_centers(self) -> bool:
        """The RBF centres follow the demonstrations (``BasesConfig.placement``, :mod:`lsdtorch.learn.data_bases`)."""
        return self.config.bases.resolved(self.demos.n) == "data" and self.obstacles is None

    @property
    def certificate(self) -> str:
        """``"cells"`` or ``"near"`` (``GridConfig.certificate``; obstacles: always ``"cells"``)."""
        if self.obstacles is not None:
            return "cells"
        return self.config.resolved_certificate(self.demos.n)

    @property
    def demo_partners(self) -> bool:
        """Cuts descend the demonstration potential (``EnergyConfig.partners``)."""
        p = self.config.energy.partners
        return p == "demos" or (p == "auto" and self.search == "grid")


def budget_spacing(box: Workspace, eps: float, budget: int) -> float:
    """``eps``, or the coarser spacing at which a grid over ``box`` has about ``budget`` nodes."""
    cells = float(torch.prod(box.size)) / eps**box.n
    return eps if cells <= budget else eps * (cells / budget) ** (1.0 / box.n)


def _obstacle_setup(
    obstacles, demos: Demonstrations, region: Workspace, grid: Grid | None, eps: float
) -> tuple[Obstacles | None, torch.Tensor | None]:
    """Validate ``obstacles`` (data coordinates) against the fit; goal-relative copy and grid mask.

    Refuses a goal inside or on an obstacle, demonstration points inside one, and
    obstacles that cut part of the constraint region off from the goal (no flow can
    bring those states to the goal, so no policy is returned).
    """
    if obstacles is None:
        return None, None
    if not isinstance(obstacles, Obstacles):
        raise ConfigError(
            f"obstacles: expected lsdtorch.obstacles.Obstacles or None, got {type(obstacles).__name__}"
        )
    if demos.n != 2:
        raise ShapeError(f"obstacles: polygonal obstacles need 2-D demonstrations, got n={demos.n}")
    obstacles = _within(obstacles, region)
    if obstacles is None:
        return None, None
    goal = demos.goal.to(torch.float64)
    reach = goal_reachable(
        obstacles, goal, region.lower, region.upper, eps
    )  # raises on a goal inside/on one
    xi = demos.stacked()[0] + goal
    hit = obstacles.contains(xi)
    if hit.any():
        raise DataError(
            f"demos: expected every demonstration point outside the obstacles, got {int(hit.sum())} of {len(xi)} "
            f"inside or on one, e.g. at {[round(float(c), 6) for c in xi[hit.nonzero()[0, 0]]]}"
        )
    try:
        reach.check()
    except ValueError as e:
        raise type(e)(
            f"{e}; over the constraint region {region.as_tensor().tolist()} (the workspace padded by guard) -- "
            "no flow can bring those states to the goal, so lsdtorch.fit refuses these obstacles"
        ) from e
    obs_rel = obstacles.relative_to(goal)
    assert grid is not None  # built whenever there are obstacles
    return obs_rel, obs_rel.feasible_mask(grid.points)


_OFF_DEMO_SLOPE = 0.5
"""``U`` grows by this much per unit distance from the demonstrations: below 1/sqrt(2), so
one of the 2n axis steps from a demonstration point always lowers ``U`` (along its flow)."""


def _arc_length_to_go(positions: torch.Tensor) -> torch.Tensor:
    """Arc length from each point of one demonstration ``(T, n)`` to its end ``(T,)``."""
    seg = (positions[1:] - positions[:-1]).norm(dim=-1)
    return torch.cat([seg.flip(0).cumsum(0).flip(0), seg.new_zeros(1)])


def _thinned(positions: torch.Tensor, spacing: float) -> np.ndarray:
    """Indices of every ``k``-th point of one demonstration ``(T, n)`` (and its last).

    ``k`` makes the median step between kept points about ``spacing``; keeping a fixed
    stride in time leaves the objectives' weighting along the motion as it was.
    """
    step = float((positions[1:] - positions[:-1]).norm(dim=-1).median())
    k = max(1, int(spacing / step)) if step > 0 else 1
    return np.unique(np.r_[np.arange(0, len(positions), k), len(positions) - 1])


def _nearest(points: torch.Tensor, tree: cKDTree) -> torch.Tensor:
    """Index of the nearest point of ``tree`` for every row of ``points`` (eq. 11)."""
    return torch.from_numpy(tree.query(points.numpy())[1]).long()


def _nearest_visible(
    points: torch.Tensor,
    reference: torch.Tensor,
    idx: torch.Tensor,
    obstacles: Obstacles,
    budget: int = 256,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (11) with obstacles: the nearest reference point whose segment to the point crosses no obstacle.

    Where the plain nearest point ``reference[idx]`` is hidden, the nearest visible one of
    (at most ``budget``, evenly strided) reference points is used; points that see none
    are dropped from the objectives.  Returns the kept ``points`` ``(N', n)`` and indices ``(N',)``.
    """
    hidden = segments_cross(
        obstacles, points, reference[idx], torch.ones(len(points), dtype=torch.bool)
    )
    if not hidden.any():
        return points, idx
    cand = torch.arange(0, len(reference), max(1, len(reference) // budget))
    h = hidden.nonzero()[:, 0]
    P = points[h][:, None, :].expand(-1, len(cand), -1)  # (H, C, n)
    Q = reference[cand][None].expand(len(h), -1, -1)  # (H, C, n)
    blocked = segments_cross(obstacles, P, Q, torch.ones(P.shape[:2], dtype=torch.bool))  # (H, C)
    dist = torch.where(blocked, torch.inf, (P - Q).norm(dim=-1))
    best, arg = dist.min(-1)
    idx = idx.clone()
    idx[h] = cand[arg]
    keep = torch.ones(len(points), dtype=torch.bool)
    keep[h] = torch.isfinite(best)
    return points[keep], idx[keep]


def unit(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = v.norm(dim=-1, keepdim=True)
    ok = norm.squeeze(-1) > 1e-12 * max(1.0, float(norm.max()))
    return v / norm.clamp_min(1e-300), ok


@contextmanager
def obstacle_infeasibility(problem: Problem, stage: str, equation: str):
    """Re-raise a failed QP of a fit with obstacles as an error that says so."""
    try:
        yield
    except QPSolveError as e:
        if problem.obstacles is None:
            raise
        raise QPSolveError(
            f"{stage} stage with obstacles: the QP has no solution once the boundary rows of {equation} are added "
            f"(the obstacles make it infeasible for these bases) -- try more or narrower RBFs, a smaller "
            f"obstacle_margin, or a smaller eps; solver: {e}",
            status=e.status,
        ) from e


def _within(obstacles: Obstacles, region: Workspace) -> Obstacles | None:
    """The polygons that reach into ``region``; the others are dropped with an ObstacleWarning.

    An obstacle wholly outside the constraint region constrains nothing the fit or the
    certificate sees (``None`` when none is left)."""
    polys = obstacles.polygons
    lo, hi = region.lower, region.upper
    keep = [
        i
        for i, p in enumerate(polys)
        if bool((p.vertices.min(0).values < hi).all() and (p.vertices.max(0).values > lo).all())
    ]
    if len(keep) < len(polys):
        import warnings

        from ..obstacles import ObstacleWarning

        dropped = sorted(set(range(len(polys))) - set(keep))
        warnings.warn(
            f"obstacles: polygons {dropped} (of {len(polys)}) lie wholly outside the constraint "
            f"region (the workspace padded by guard) and are ignored; pass a workspace that "
            f"contains them to have them avoided",
            ObstacleWarning,
            stacklevel=4,
        )
    if not keep:
        return None
    if len(keep) == len(polys):
        return obstacles
    return Obstacles(
        [polys[i].vertices for i in keep], units=obstacles.units, description=obstacles.description
    )


def _check_features(n: int, points: int, config: FitConfig) -> None:
    """Refuse feature matrices (objective points x basis gradients) over the memory budget."""
    from .._validation import check_memory

    m_e = centers_per_axis(n, config.energy.centers, "energy") ** n
    m_c = centers_per_axis(n, config.controller.centers, "controller") ** n
    vars_c = m_c * n * (n if config.controller.structure == "full" else 1)
    for stage, m in (("energy", m_e), ("controller", vars_c)):
        # features (points, n, vars) twice (the matrix and its products) and P (vars, vars)
        check_memory(
            8.0 * (2 * points * n * m + m * m),
            f"the {stage} stage's features ({points} points x {n} x {m} variables)",
            "expected fewer RBF centres (energy.centers/controller.centers), a smaller "
            "grid.point_budget or a coarser grid.eps",
        )
