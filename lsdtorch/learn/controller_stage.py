"""Stage 2, the controller (paper §III-C): eqs. 16-19 under eq. 5 (and 7), by Algorithms 1 and 3.

:func:`fit_controller_stage` is the driver; it reads as the algorithm:

1. **bases** -- a grid of Gaussian RBFs over the workspace and ``grad V`` itself (eq. 15);
2. **descent margin** -- eq. (5) is asked with a margin,
   ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)`` (:func:`descent_margin`);
3. **objective** -- towards the nearest demonstration (``J^cp``, eqs. 16-17) and along
   the demonstrated velocities (``J^cd``, eq. 18), mixed by ``controller.alpha`` (eq. 19);
4. **constraints from the start** -- ``f(0) = 0``;
5. **search and cut** -- :class:`ControllerSearch` checks eq. (5) (and (7)) at the
   training nodes, then at a finer grid or at random states (Algorithm 3, all violations
   at once, the most violated ``max_cuts`` of them per iteration).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..models.basis import GaussianRBF, grid_centers
from ..models.controller import Controller
from ..models.energy import Energy
from .cuts import DENSE_BYTES, BoundaryRows
from .data_bases import data_bases, near_data_samples
from .problem import Problem, budget_spacing, obstacle_infeasibility, unit
from .qp import Cuts, StageReport, constraint_generation, evaluation_count, least_squares

__all__ = [
    "ControllerSearch",
    "DescentRows",
    "controller_objective",
    "descent_margin",
    "fit_controller_stage",
]


def fit_controller_stage(
    problem: Problem, energy: Energy
) -> tuple[Controller, float, float, StageReport]:
    """Learn ``f`` for a fixed ``V``; returns the controller, ``sigma``, ``cap`` and the report."""
    c = problem.config
    t_start = time.perf_counter()
    report = StageReport("controller")
    ctrl = Controller(controller_bases(problem), energy, c.controller.structure)
    xi_grad = energy.grad(problem.xi)  # grad V on the demonstrations, shared by the three below
    sigma, cap = descent_margin(problem, energy, xi_grad)
    P, q = controller_objective(problem, ctrl, xi_grad)
    A = ctrl.features(torch.zeros(1, problem.demos.n, dtype=torch.float64))[0].numpy()  # f(0) = 0
    search = ControllerSearch(problem, ctrl, sigma, cap, xi_grad)
    report.feature_seconds = time.perf_counter() - t_start
    with obstacle_infeasibility(problem, "controller", "eq. (7)"):
        theta = constraint_generation(
            P, q, search, report, A=A, b=np.zeros(len(A)), max_iter=c.max_iter, verbose=c.verbose
        )
    ctrl.weights.copy_(torch.from_numpy(theta.copy()))
    report.evaluations = evaluation_count(search.stats)
    report.total_seconds = time.perf_counter() - t_start
    return ctrl, sigma, cap, report


def controller_bases(problem: Problem) -> GaussianRBF:
    """A grid of ``controller.centers`` per axis over the workspace, widths in units of the spacing."""
    c = problem.config.controller
    if problem.data_centers:
        return data_bases(problem, c.width)
    lo = problem.workspace.lower - problem.demos.goal
    hi = problem.workspace.upper - problem.demos.goal
    count = problem.centers(c.centers, "controller")
    spacing = float((hi - lo).max()) / max(count - 1, 1)
    return GaussianRBF(grid_centers(lo, hi, count), c.width * spacing)


def descent_margin(
    problem: Problem, energy: Energy, xi_grad: torch.Tensor | None = None
) -> tuple[float, float]:
    """``sigma`` and ``cap`` of ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)``.

    ``cap`` is the median ``||grad V||`` on the moving demonstration points and
    ``sigma = descent_margin * (median demo speed) / cap`` (``ControllerConfig.descent_margin``).
    ``xi_grad``: ``grad V(problem.xi)`` when known.
    """
    gd = energy.grad(problem.xi) if xi_grad is None else xi_grad
    speed = problem.xi_dot.norm(dim=-1)
    moving = speed > 1e-9 * float(speed.max())
    cap = float(gd[moving].norm(dim=-1).median().clamp_min(1e-12))
    sigma = problem.config.controller.descent_margin * float(speed[moving].median()) / cap
    return sigma, cap


def controller_objective(
    problem: Problem, ctrl: Controller, xi_grad: torch.Tensor | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``alpha J^cp + (1 - alpha) J^cd`` (``controller.alpha``) (eqs. 16-19) as the QP's ``(P, q)``, per point.

    ``g(x)`` (eq. 16) points to the nearest demonstration point at its speed -- but never
    slower than covering the distance in ``approach_time`` times the demonstrations'
    median duration (demonstrations end at rest, so eq. 16 alone leaves a crawl around
    the goal).  ``xi_grad``: ``grad V(problem.xi)`` when known.
    """
    c, n = problem.config.controller, problem.demos.n
    offset = problem.near_points - problem.objective_points
    u, ok = unit(offset)
    dist = offset.norm(dim=-1)[ok]
    duration = float(torch.tensor([float(t[-1]) for t in problem.demos.times]).median())
    speed = problem.xi_dot.norm(dim=-1)
    floor = torch.minimum(dist / (c.approach_time * duration), speed.max())
    target_p = torch.maximum(problem.near_speed[ok], floor)[:, None] * u[ok]
    terms = [
        (problem.objective_points[ok], None, target_p, c.alpha),
        (problem.xi, xi_grad, problem.xi_dot, 1 - c.alpha),
    ]
    rows: list[tuple] = []
    for x, grad, target, weight in terms:
        grad = ctrl.energy.grad(x) if grad is None else grad
        if ctrl.structure == "diagonal":  # f_j reads only the columns (i, j) and w_v
            rows += _diagonal_rows(ctrl, x, grad, target, weight)
        else:
            F = ctrl.features(x, grad)  # (N, n, n_vars)
            rows.append((F.reshape(-1, ctrl.n_vars), target.reshape(-1), weight))
    P, q = least_squares(rows, c.ridge, ctrl.n_vars)
    return P * n, q * n  # per point, not per coordinate


def _diagonal_rows(
    ctrl: Controller, x: torch.Tensor, eg: torch.Tensor, target: torch.Tensor, weight: float
) -> list[tuple]:
    """The rows ``f_j(x) = target_j`` of a diagonal controller, one block per coordinate ``j``
    (:func:`~lsdtorch.learn.qp.least_squares`): columns ``(i, j)`` of every RBF and ``w_v``
    (``eg = grad V(x)``)."""
    n, k = ctrl.n, len(ctrl.rbf)
    a = ctrl.rbf.values(x) * ctrl.rbf.inv_var  # (N, K); d phi_i / d x_j = a_i (c_ij - x_j)
    c = ctrl.rbf.centers
    out = []
    for j in range(n):
        cols = [i * n + j for i in range(k)] + [ctrl.n_vars - 1]
        R = torch.cat([a * (c[:, j] - x[:, j : j + 1]), eg[:, j : j + 1]], dim=-1)
        out.append((R, target[:, j], weight, cols, len(x) * n))
    return out


class ControllerSearch:
    """``theta -> Cuts``: violations of eq. (5) (and (7)) for the current controller weights.

    Level 0 first (the training nodes; with obstacles also eq. (7) on the boundary); only
    when it is clean, level 1 (a finer grid, or random states in the adaptive search).
    ``xi_grad``: ``grad V(problem.xi)`` when known.  With ``all_levels``, both levels at
    every call, each with its rows kept (a matrix-vector product per check, memory
    permitting): for a caller that searches many nearby weights (the refinement's SQP),
    one round of a constraint generation then finds what two did.
    """

    def __init__(
        self,
        problem: Problem,
        ctrl: Controller,
        sigma: float,
        cap: float,
        xi_grad: torch.Tensor | None = None,
        all_levels: bool = False,
    ):
        self.problem, self.ctrl, self.sigma, self.cap = problem, ctrl, sigma, cap
        self.all_levels = all_levels
        self.stats: dict[str, int] = {}
        gd = ctrl.energy.grad(problem.xi) if xi_grad is None else xi_grad
        self.grad_tol = 1e-6 * float(gd.norm(dim=-1).median())
        self.coarse = self._rows(0)
        self.fine: DescentRows | None = None
        self.boundary = None
        if problem.obstacles is not None:
            energy = ctrl.energy
            self.boundary = BoundaryRows(
                problem,
                lambda pts, nrm: ctrl.features_along(pts, nrm, energy.grad(pts)),
                sign=-1.0,
            )
            speed = problem.xi_dot.norm(dim=-1)
            moving = speed > 1e-9 * float(speed.max())
            self.delta_b = problem.config.obstacle_margin * float(speed[moving].median())

    def _rows(self, level: int) -> DescentRows:
        return DescentRows(
            self.ctrl,
            descent_points(self.problem, level),
            self.sigma,
            self.cap,
            self.grad_tol,
            self.problem.config.controller.max_cuts,
            self.stats,
            # level 1 is searched a few times only: f there, rows only for its violators
            dense=level == 0 or self.all_levels,
        )

    def __call__(self, theta: np.ndarray) -> Cuts:
        th = torch.from_numpy(theta.copy())
        if not self.problem.config.stability:
            return Cuts.none(self.ctrl.n_vars)
        cuts = self.coarse.cuts(th, "grid")
        if self.boundary is not None:
            cuts = cuts.merge(self.boundary.cuts(th, 0, self.delta_b, "boundary (eq. 7)"))
        if len(cuts) and not self.all_levels:
            return cuts
        if self.fine is None:
            self.fine = self._rows(1)
        kind = "fine grid" if self.problem.search == "grid" else "sampled states"
        fine = self.fine.cuts(th, kind)
        if self.boundary is not None:
            fine = fine.merge(self.boundary.cuts(th, 1, self.delta_b, "fine boundary (eq. 7)"))
        return cuts.merge(fine)


def descent_points(problem: Problem, level: int) -> torch.Tensor:
    """Where eq. (5) is checked (goal-relative, feasible only), ``level`` 0 first, then 1.

    Grid search: the ``eps``-grid, then the ``grid.subdivision``-times finer grid.  Adaptive:
    a grid over the region at :func:`~lsdtorch.learn.problem.budget_spacing`, then
    ``grid.point_budget / 2`` uniform random states (seeded by ``config.seed``; with data
    centres half of them round the demonstrations, :func:`~lsdtorch.learn.data_bases.near_data_samples`).
    """
    c, region, goal = problem.config.grid, problem.region, problem.demos.goal
    if problem.search == "grid":
        assert problem.grid is not None  # built for search="grid"
        pts = (
            problem.grid.points
            if level == 0
            else region.grid(goal, problem.eps / c.subdivision).points
        )
    elif level == 0:
        pts = region.grid(goal, budget_spacing(region, problem.eps, c.point_budget)).points
    else:
        gen = torch.Generator().manual_seed(problem.config.seed)
        pts = region.sample(c.point_budget // 2, gen) - goal
        if problem.data_centers:  # half of them round the demonstrations
            half = len(pts) // 2
            pts = torch.cat([pts[:half], near_data_samples(problem, len(pts) - half, gen)])
    if problem.obstacles is not None:
        pts = pts[problem.obstacles.feasible_mask(pts)]
    return pts


class DescentRows:
    """Eq. (5) ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)`` at fixed points, for any controller weights.

    With ``dense``, ``grad V(x)^T F(x)`` rows are kept when they fit in ``DENSE_BYTES``
    (each check is then one matrix-vector product); otherwise ``f`` is evaluated in
    chunks and rows are formed only for the violators.  At most ``max_cuts`` rows are returned per
    check, the most violated relative to their margin.
    """

    def __init__(
        self,
        ctrl: Controller,
        points: torch.Tensor,
        sigma: float,
        cap: float,
        grad_tol: float,
        max_cuts: int,
        stats: dict,
        dense: bool = True,
    ):
        g = torch.cat([ctrl.energy.grad(p) for p in points.split(65536)])
        keep = g.norm(dim=-1) > grad_tol
        self.ctrl, self.points, self.g = ctrl, points[keep], g[keep]
        gn = self.g.norm(dim=-1)
        self.margin = sigma * gn * gn.clamp_max(cap)
        self.max_cuts, self.stats = max_cuts, stats
        self.rows = (
            self._rows(torch.arange(len(self.points)))
            if dense and len(self.points) * ctrl.n_vars * 8 <= DENSE_BYTES
            else None
        )

    def _rows(self, index: torch.Tensor) -> torch.Tensor:
        if not len(index):
            return self.g.new_zeros(0, self.ctrl.n_vars)
        return torch.cat(
            [
                self.ctrl.features_along(self.points[k], self.g[k], self.g[k])
                for k in index.split(4096)
            ]
        )

    def cuts(self, theta: torch.Tensor, kind: str) -> Cuts:
        self.stats["nodes"] = self.stats.get("nodes", 0) + len(self.points)
        if self.rows is not None:
            value = self.rows @ theta
        else:
            value = torch.cat(
                [
                    (g * self.ctrl(p, g, weights=theta)).sum(-1)
                    for p, g in zip(self.points.split(65536), self.g.split(65536), strict=True)
                ]
            )
        excess = (value + self.margin) / self.margin
        bad = (excess > 0).nonzero()[:, 0]
        if len(bad) == 0:
            return Cuts.none(len(theta))
        n_bad = len(bad)
        if n_bad > self.max_cuts:
            bad = bad[excess[bad].topk(self.max_cuts).indices]
        rows = self.rows[bad] if self.rows is not None else self._rows(bad)
        return Cuts(rows.numpy(), (-self.margin[bad]).numpy(), kind, n_bad)
