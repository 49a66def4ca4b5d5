"""Stage 1, the energy (paper §III-B): eqs. 11-14 under eqs. 2-4 (and 6), by Algorithms 1 and 2.

:func:`fit_energy_stage` is the driver; it reads as the algorithm:

1. **bases** -- one bowl and a grid of Gaussian RBFs over the workspace (eq. 10);
2. **objective** -- position tracking ``J^lp`` (eq. 12) and direction following ``J^ld``
   (eq. 13), mixed by ``alpha`` (eq. 14), and the flow term ``J^lf`` (not in the paper):
   ``V`` falls along the nearest demonstration's direction around it too
   (:func:`flow_rows`);
3. **constraints from the start** -- ``V(0) = 0`` (eq. 2), ``grad V(0) = 0`` and a positive
   bowl weight;
4. **search and cut** -- :class:`EnergySearch` finds every violation of eqs. (3)-(4) (and
   (6)) for the current weights; the cuts go back into the QP (Algorithm 1) until none is
   left.

Sign convention (``docs/method.md``): ``-grad V`` points to the nearest demonstration
point and along the demonstrated velocity.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..check.cells import covering_cells, energy_defects
from ..models.basis import GaussianRBF, grid_centers
from ..models.energy import Energy
from .cuts import BoundaryRows, GridValues, grid_cuts, step_down
from .data_bases import data_bases, near_search, weight_cap_cuts
from .problem import Problem, budget_spacing, obstacle_infeasibility, unit
from .qp import ConstraintGeneration, Cuts, StageReport, evaluation_count, least_squares

__all__ = [
    "EnergySearch",
    "EnergyStage",
    "energy_bases",
    "energy_objective",
    "fit_energy_stage",
    "flow_rows",
]


def fit_energy_stage(problem: Problem) -> tuple[Energy, StageReport]:
    """Learn ``V`` on a :class:`~lsdtorch.learn.problem.Problem` (see the module docstring)."""
    stage = EnergyStage(problem)
    with obstacle_infeasibility(problem, "energy", "eq. (6)"):
        stage.run.to_end()
    return stage.finish()


class EnergyStage:
    """Stage 1 set up on a problem, its constraint generation (``run``) not yet run
    (``label``: for its progress bar).

    :func:`fit_energy_stage` runs it to the end; :func:`~lsdtorch.learn.fit.fit` runs the
    stages of its candidate frames side by side (:func:`~lsdtorch.learn.qp.best_of`).
    """

    def __init__(self, problem: Problem, label: str = ""):
        c = problem.config
        self.t_start = time.perf_counter()
        self.report = StageReport("energy")
        self.energy = Energy(energy_bases(problem))
        P, q = energy_objective(problem, self.energy)
        A, b, lb = origin_constraints(problem, self.energy)
        self.search = EnergySearch(problem, self.energy)
        self.report.feature_seconds = time.perf_counter() - self.t_start
        self.run = ConstraintGeneration(
            P,
            q,
            self.search,
            self.report,
            A=A,
            b=b,
            lb=lb,
            max_iter=c.max_iter,
            verbose=c.verbose,
            cuts=weight_cap_cuts(problem, self.energy),
            label=label,
        )

    def finish(self) -> tuple[Energy, StageReport]:
        """The energy at the run's last solution, and the report (``total_seconds``: since set-up)."""
        theta = self.run.finish()
        self.energy.weights.copy_(torch.from_numpy(theta.copy()))
        self.report.evaluations = evaluation_count(self.search.stats)
        self.report.total_seconds = time.perf_counter() - self.t_start
        return self.energy, self.report


def energy_bases(problem: Problem) -> GaussianRBF:
    """The energy's RBFs: a grid over the workspace, plus a twice finer band along the demonstrations.

    The band (``energy.band``) gives ``V`` the resolution to rise where a
    motion starts close to the goal and loops away before it comes back.
    """
    c = problem.config
    if problem.data_centers:
        return data_bases(problem, c.energy.width)
    lo = problem.workspace.lower - problem.demos.goal
    hi = problem.workspace.upper - problem.demos.goal
    count = problem.centers(c.energy.centers, "energy")
    centers = grid_centers(lo, hi, count)
    spacing = float((hi - lo).max()) / max(count - 1, 1)
    widths = torch.full((len(centers),), c.energy.width * spacing, dtype=torch.float64)
    if c.energy.band > 0 and count > 1:
        fine = grid_centers(lo, hi, 2 * count - 1)
        idx = problem.nearest(fine)
        near = (fine - problem.xi[idx]).norm(dim=-1) < c.energy.band * spacing
        new = torch.cdist(fine, centers).min(-1).values > 1e-9 * spacing
        band = fine[near & new]
        centers = torch.cat([centers, band])
        widths = torch.cat([widths, widths.new_full((len(band),), c.energy.width * spacing / 2)])
    return GaussianRBF(centers, widths)


def energy_objective(problem: Problem, energy: Energy) -> tuple[np.ndarray, np.ndarray]:
    """``alpha J^lp + (1 - alpha) (J^ld + flow J^lf)`` (eqs. 12-14 and :func:`flow_rows`)
    as the QP's ``(P, q)``."""
    c = problem.config
    u, ok = unit(problem.near_points - problem.objective_points)
    R_lp = -energy.grad_features_along(
        problem.objective_points[ok], u[ok]
    )  # -grad V . (near(x) - x) / |...|
    vhat, okd = unit(problem.xi_dot)
    R_ld = -energy.grad_features_along(problem.xi[okd], vhat[okd])  # -grad V . xi_dot / |xi_dot|
    terms = [
        (R_lp, torch.full((len(R_lp),), c.energy.beta, dtype=torch.float64), c.energy.alpha),
        (R_ld, torch.ones(len(R_ld), dtype=torch.float64), 1 - c.energy.alpha),
    ]
    flow = c.energy.resolved_flow(problem.demos.n)
    if flow > 0:
        R_lf, t_lf = flow_rows(problem, energy)
        terms.append((R_lf, t_lf, flow * (1 - c.energy.alpha)))
    return least_squares(terms, c.energy.ridge)


def flow_rows(problem: Problem, energy: Energy) -> tuple[torch.Tensor, torch.Tensor]:
    """The flow term ``J^lf``: ``-grad V(x) . xi_dot(p) / |xi_dot(p)| = 1`` at the
    objective points ``x``, ``p`` the nearest demonstration point, each row weighted by
    ``exp(-d^2 / (2 r^2))`` in the squared residual (``d = |x - p|``, ``r`` =
    ``energy.flow_radius`` times the workspace's longest side).  Returns the rows
    ``(N, K + 1)`` and their targets ``(N,)``, both scaled by the weight's square root.

    ``J^ld`` (eq. 13) asks ``V`` to fall along the demonstrations only *on* them, and
    ``J^lp`` (eq. 12) asks it to fall *towards* them around them; between the two, ``V``
    off the demonstrations is mostly the bowl, and a start a few millimetres beside them
    (where the demonstrations move away from the goal) has no descending path along them:
    its flow cuts across to the goal.  ``J^lf`` carries the demonstrated direction into
    the band around them, so a new start follows the demonstrated approach (LASA-30,
    one demonstration held out: ``docs/benchmarks.md``, "The flow term").
    """
    c = problem.config
    x = problem.objective_points
    idx = problem.nearest(x)
    direction, ok = unit(problem.xi_dot[idx])
    d = (x[ok] - problem.xi[idx[ok]]).norm(dim=-1) / (c.energy.flow_radius * problem.length)
    root = torch.exp(-0.25 * d**2)
    R = -energy.grad_features_along(x[ok], direction[ok]) * root[:, None]
    return R, root


def origin_constraints(
    problem: Problem, energy: Energy
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``V(0) = 0`` (eq. 2) and ``grad V(0) = 0`` as ``A theta = b``; the bowl weight ``>= lb``."""
    zero = torch.zeros(1, problem.demos.n, dtype=torch.float64)
    A = torch.cat([energy.value_features(zero), energy.grad_features(zero)[0]]).numpy()
    lb = np.full(energy.n_vars, -np.inf)
    lb[0] = 1e-3 / problem.length
    return A, np.zeros(A.shape[0]), lb


class EnergySearch:
    """``theta -> Cuts``: every violation of the energy's conditions, cheapest check first.

    1. the grid (Algorithm 2, vectorised; feasible nodes only) and eq. (6) on the
       obstacle boundaries;
    2. the goal is a strict minimum: ``lambda_min(Hess V(0)) >= hessian_margin / L``;
    3. grid search only: a grid ``grid_subdivision`` times finer (and finer boundary samples);
    4. minima anywhere in ``R^n`` (the Lipschitz cell certificate over the region and the
       ball beyond which the bowl dominates, :meth:`~lsdtorch.models.Energy.bowl_radius`,
       and Newton descent), with a slope floor in the adaptive search (which has no fine
       grid).

    ``stats`` counts the evaluated points (``StageReport.evaluations``).
    """

    def __init__(self, problem: Problem, energy: Energy):
        c = problem.config
        self.problem, self.energy = problem, energy
        self.stats: dict[str, int] = {}
        self.delta = c.energy.margin * problem.eps  # a cut's least drop of V
        self.kappa = c.energy.hessian_margin / problem.length
        self.H0 = energy.hessian_features(torch.zeros(1, problem.demos.n, dtype=torch.float64))[0]
        self.grid_search = problem.search == "grid"
        if self.grid_search:
            assert problem.grid is not None  # built for search="grid"
            self.coarse = GridValues(energy, problem.grid, problem.feasible, problem.rank)
            self.fine = GridValues.finer(energy, problem, problem.eps / c.grid.subdivision)
            self.cell_size, self.depth = problem.eps, 4
        else:  # a grid within the point budget; cells 2**coarse times wider, refined that many more times
            spacing = budget_spacing(problem.region, problem.eps, c.grid.point_budget)
            self.coarse = GridValues.finer(energy, problem, spacing)()
            self.fine = None
            self.cell_size = problem.eps * 2**c.grid.coarse
            self.depth = 4 + c.grid.coarse
        self.boundary = None
        if problem.obstacles is not None:
            self.boundary = BoundaryRows(
                problem,
                lambda pts, nrm: energy.grad_features_along(pts, nrm),
            )

    def __call__(self, theta: np.ndarray) -> Cuts:
        c = self.problem.config
        th = torch.from_numpy(theta.copy())
        self.energy.weights.copy_(th)
        if not c.stability:
            return Cuts.none(self.energy.n_vars)
        cuts = grid_cuts(self.coarse, th, self.delta, "grid", self.stats)
        if self.boundary is not None:
            cuts = cuts.merge(self.boundary.cuts(th, 0, c.obstacle_margin, "boundary (eq. 6)"))
        if len(cuts):
            return cuts
        cuts = self.goal_hessian_cut(th)
        if len(cuts):
            return cuts
        if self.grid_search:
            cuts = grid_cuts(
                self.fine(), th, self.delta / c.grid.subdivision, "fine grid", self.stats
            )
            if self.boundary is not None:
                cuts = cuts.merge(
                    self.boundary.cuts(th, 1, c.obstacle_margin, "fine boundary (eq. 6)")
                )
            if len(cuts):
                return cuts
        return self.between_nodes_cuts()

    def goal_hessian_cut(self, theta: torch.Tensor) -> Cuts:
        """``d^T Hess V(0) d >= kappa`` along the eigenvector of the smallest eigenvalue, if it is smaller."""
        lam, vec = torch.linalg.eigh(torch.einsum("kij,k->ij", self.H0, theta))
        if lam[0] >= self.kappa * (1 - 1e-6):
            return Cuts.none(len(theta))
        d = vec[:, 0]
        row = -torch.einsum("i,kij,j->k", d, self.H0, d)
        return Cuts(row[None].numpy(), np.array([-self.kappa]), "goal Hessian", 1)

    def between_nodes_cuts(self) -> Cuts:
        """Cuts at the local minima of ``V`` anywhere in the cells (cell certificate + Newton).

        Each cut asks ``V`` to fall by ``delta / grid_subdivision`` from a minimum to a point
        ``eps / grid_subdivision`` away down the partner order (:func:`~lsdtorch.learn.cuts.step_down`).
        With the adaptive search's slope floor, states farther than ``eps`` from the
        goal where ``||grad V|| < energy_margin`` get the cut ``d . grad V >= 2 energy_margin``
        (``d``: the current ascent direction, or away from the goal where ``grad V`` vanishes).
        """
        problem, energy, c = self.problem, self.energy, self.problem.config
        floor = 0.0 if self.grid_search else c.energy.margin
        # the region and the ball beyond which the bowl dominates: no minimum anywhere else
        region = problem.region
        if problem.certificate == "near":  # bisection near the centres (lsdtorch.check.near)
            bad, flat = near_search(
                problem, energy, self.cell_size / 2**self.depth, floor, self.stats
            )
        else:
            cells, size, extra = covering_cells(
                region.lower - problem.demos.goal,
                region.upper - problem.demos.goal,
                energy.bowl_radius(),
                self.cell_size,
                ball_only=floor == 0,  # a slope floor is sought over the whole region
            )
            if (
                problem.obstacles is not None
            ):  # cells wholly inside an obstacle: V has its ridge there
                cells = cells[problem.obstacles.signed_distance(cells) > -0.75 * size]
            bad, flat = energy_defects(
                energy,
                cells,
                size,
                depth=self.depth + extra,
                goal_radius=problem.eps / 4,
                floor=floor,
                floor_radius=problem.eps,
                dedupe=c.grid.coarse,
                stats=self.stats,
            )
        if problem.obstacles is not None and len(flat):
            flat = flat[problem.obstacles.feasible_mask(flat)]
        slope = Cuts.none(energy.n_vars)
        if len(flat):
            d, ok = unit(energy.grad(flat))
            d = torch.where(ok[:, None], d, unit(flat)[0])
            rows = -energy.grad_features_along(flat, d)
            # twice the floor: slack for the states nearby
            slope = Cuts(rows.numpy(), np.full(len(flat), -2 * floor), "slope floor", len(flat))
        if problem.obstacles is not None and len(bad):
            bad = bad[
                problem.obstacles.feasible_mask(bad)
            ]  # minima inside an obstacle do not matter
        if len(bad) == 0:
            return slope
        delta = self.delta / c.grid.subdivision

        def cuts(partner: torch.Tensor, kind: str, fallback: Cuts | None = None) -> Cuts:
            G = energy.value_features(partner) - energy.value_features(bad)
            return Cuts(G.numpy(), np.full(len(G), -delta), kind, len(bad), fallback).merge(slope)

        partner, goalward = step_down(problem, bad, problem.eps / c.grid.subdivision)
        if goalward is None:
            return cuts(partner, "between nodes")
        return cuts(partner, "between nodes", cuts(goalward, "between nodes (towards the goal)"))
