"""Fitting: the energy (paper §III-B) and the controller (§III-C), each by constraint generation.

``fit`` runs both stages and the independent verification and returns a
:class:`FitResult`.  Everything trains in float64.
"""

from __future__ import annotations

import time
import warnings
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from ._validation import check_choice, check_fraction, check_positive
from .basis import GaussianRBF, grid_centers
from .controller import STRUCTURES, Controller
from .datasets import Demonstrations
from .energy import Energy
from .exceptions import ConfigError, DataError, NotVerifiedWarning, QPSolveError, ShapeError
from .obstacles import Obstacles
from .policy import StablePolicy
from .qp import Cuts, StageReport, constraint_generation
from .verify import VerificationReport, verify_policy
from .violations import (
    SEARCHES,
    descent_partners,
    energy_defects,
    feasible_hops,
    grid_local_minima,
    resolve_search,
)
from .workspace import Grid, Workspace

PARTNERS = ("auto", "demos", "goal")

__all__ = ["FitConfig", "FitResult", "centers_per_axis", "fit", "fit_controller", "fit_energy"]

_DENSE_BYTES = (
    2**28
)  # feature matrices up to this size are kept; larger grids are evaluated in chunks


def centers_per_axis(n: int, requested: int | None = None, stage: str = "controller") -> int:
    """RBF centres per axis: ``requested``, or by the dimension and stage when ``None`` (see :class:`FitConfig`)."""
    if requested is not None:
        return requested
    if stage == "energy" and n <= 2:
        return 12
    return {1: 10, 2: 10, 3: 6, 4: 4}.get(n, 3)


@dataclass
class FitConfig:
    """All the choices of a fit, with defaults that serve the LASA benchmark.

    Lengths are in data units unless they are fractions.

    Attributes
    ----------
    eps : float or None
        Grid spacing of the violation searches (Algorithms 2 and 3).  ``None``: the
        longest side of the workspace / 30.
    padding : float
        The workspace is the demonstrations' bounding box grown by this fraction of its
        size on every side.
    guard : float
        The constraints hold on the workspace grown by a further ``guard`` fraction
        per side, so the guarantee reaches past where the objective looks.
    energy_centers, controller_centers : int or None
        RBF centres per axis (a regular grid over the workspace).  ``None``: by the
        dimension ``n``, 10 for ``n <= 2`` (12 for the energy), 6 for ``n = 3``, 4 for
        ``n = 4``, 3 beyond (about 100-250 centres in all).
    energy_band : float
        The energy also gets RBFs on the twice finer grid (half the width) at the nodes
        within ``energy_band`` coarse spacings of a demonstration point; ``0``: none.
    energy_width, controller_width : float
        RBF standard deviation in units of the centre spacing.
    controller_structure : {"diagonal", "full"}
        How the controller weights act on the basis gradients (see :class:`Controller`).
    alpha, beta : float
        Energy objective: ``alpha J^lp + (1 - alpha) J^ld`` (eq. 14) with the position
        term's target slope ``beta`` (eq. 12).
    alpha_c : float
        Controller objective: ``alpha_c J^cp + (1 - alpha_c) J^cd`` (eq. 19).
    energy_margin : float
        A cut asks ``V(node) - V(partner) >= energy_margin * step`` (a minimum slope).
    hessian_margin : float
        The Hessian of ``V`` at the goal is kept ``>= hessian_margin / L`` (L: the
        longest side of the workspace), so the goal is a strict minimum.
    descent_margin : float
        Eq. (5) with a margin: the controller must satisfy
        ``grad V . f <= -sigma ||grad V|| min(||grad V||, g_cap)`` with ``g_cap`` the
        median ``||grad V||`` on the demonstrations and ``sigma = descent_margin *
        (median demo speed) / g_cap``.  The speed it asks along ``-grad V / ||grad V||``
        is ``sigma ||grad V||``, capped at ``descent_margin * (median demo speed)``: where
        ``V`` is steep (a motion that starts at rest on a hill of ``V``) the margin does not
        push the flow off the demonstration.
    descent_floor : float
        The fitted policy's ``min_descent_speed`` (:class:`StablePolicy`) as a fraction
        of the median demonstration speed: its runtime projection keeps at least that
        speed along ``-grad V / ||grad V||`` (ramping to 0 at the goal), so no flow crawls
        where ``V`` is nearly flat.  ``0``: off (only the ``descent_margin`` descent).
    approach_time : float
        Off the demonstrations the controller's target (eq. 16) moves towards the
        nearest demonstration point no slower than covering the distance in
        ``approach_time`` times the demonstrations' duration (eq. 16 alone uses that
        point's speed, which vanishes near the goal).
    ridge : float
        Tikhonov weight on the QP variables, relative to the mean diagonal of ``P``.
    refine : int
        After the grid is clean, the loop also checks a grid ``refine`` times finer and
        the local minima of ``V`` found by Newton descent between the nodes.
    max_iter : int
        Cap on the QP solves per stage.
    partners : {"auto", "demos", "goal"}
        Which neighbour an energy cut asks to be lower than a spurious minimum.
        ``"demos"``: the neighbour down the *demonstration potential*
        ``U(x) = s(p) + 0.5 ||x - p||`` (``p``: the nearest demonstration point, ``s``:
        its arc length still to go), so the cuts agree with the demonstrated flow (a
        motion that starts near the goal and loops away keeps its loop).  ``"goal"``:
        one step towards the goal along an axis, which the bowl ``||x||^2`` satisfies,
        so the accumulated QP is feasible whatever the data; a QP that the
        ``"demos"`` cuts make infeasible falls back to these (:attr:`Cuts.fallback`).
        ``"auto"``: ``"demos"`` with the grid search, ``"goal"`` with the adaptive one
        (whose slope floor settles more reliably with them).  Obstacles always use hop
        counts round them (``docs/obstacles.md``).
    search : {"auto", "grid", "adaptive"}
        How violations are searched (``docs/method.md``, "Searching without the full
        grid").  ``"grid"``: the paper's full ``eps``-grid (Algorithms 2 and 3), then
        the ``refine``-times finer grid, then the cell certificate between the nodes.
        ``"adaptive"``: no full grid -- the energy's critical points are bracketed by
        the Lipschitz cell certificate started on cells ``2**coarse`` times coarser
        than ``eps`` and refined only where ``grad V`` is small, and the controller's
        descent is checked at a budget of grid nodes, the demonstrations and random
        states.  ``"auto"``: ``"grid"`` for ``n <= 2`` (or with obstacles),
        ``"adaptive"`` beyond.
    coarse : int
        Adaptive search: the first cells are ``2**coarse * eps`` wide (and refined
        ``coarse`` more times, down to the grid search's finest cells).
    point_budget : int
        The most objective points (eqs. 11 and 16: grid nodes in the workspace) and,
        in the adaptive search, controller check points per set; a grid whose nodes
        would exceed it is made coarser.  In 2-D at the default ``eps`` it never binds.
    max_cuts : int
        Descent rows (eq. 5) added per controller iteration: the most violated ones
        (relative to their margin) when more break it.  Keeps the QP to the rows that bind.
    verify_refine : int
        The independent verification grid is ``verify_refine`` times finer than ``eps``.
    verify_starts : int
        Rollouts from random starts in the constraint region for the verification.
    verify_search : {"auto", "grid", "adaptive"}
        The verification's search (:func:`~lsdtorch.verify_policy`); ``"auto"``: the
        one the fit used.
    seed : int
        Seeds the verification's random starts.
    verbose : bool
        Progress bars and the loud warning on a failed verification.
    stability : bool
        ``False`` drops every stability constraint and the runtime projection: the
        same bases and objectives fitted by one unconstrained QP.  This is the
        *unconstrained baseline* (accuracy and time reference), never a policy to run
        on a robot; its verification is still run and reported.
    obstacle_margin : float
        With obstacles: eq. (6) is asked as ``grad V . N <= -obstacle_margin`` and
        eq. (7) as ``f . N >= obstacle_margin * (median demo speed)`` at every boundary
        sample (``N``: outward normal, into the feasible states; see
        ``docs/obstacles.md`` for the sign of eq. 6).
    barrier_step : float or None
        With obstacles: the largest RK4 step (Euler: twice it) for which the policy's
        runtime barrier guarantees that no rollout enters an obstacle
        (:meth:`~lsdtorch.obstacles.Obstacles.configure_barrier`).  ``None``: twice
        the median demonstration time step.
    """

    eps: float | None = None
    padding: float = 0.2
    guard: float = 0.25
    energy_centers: int | None = None
    energy_width: float = 1.0
    energy_band: float = 0.0
    controller_centers: int | None = None
    controller_width: float = 1.0
    controller_structure: str = "diagonal"
    alpha: float = 0.1
    beta: float = 1.0
    alpha_c: float = 0.1
    energy_margin: float = 0.05
    hessian_margin: float = 0.05
    descent_margin: float = 0.05
    descent_floor: float = 0.1
    approach_time: float = 0.1
    ridge: float = 1e-6
    refine: int = 2
    max_iter: int = 50
    partners: str = "auto"
    search: str = "auto"
    coarse: int = 2
    point_budget: int = 20000
    max_cuts: int = 1000
    verify_refine: int = 4
    verify_starts: int = 256
    verify_search: str = "auto"
    seed: int = 0
    verbose: bool = True
    stability: bool = True
    obstacle_margin: float = 0.05
    barrier_step: float | None = None

    def __post_init__(self) -> None:
        if self.eps is not None:
            check_positive(self.eps, "eps")
        for name in ("padding", "guard", "ridge", "descent_floor", "energy_band"):
            check_positive(getattr(self, name), name, allow_zero=True)
        for name in (
            "energy_width",
            "controller_width",
            "beta",
            "approach_time",
            "energy_margin",
            "hessian_margin",
            "descent_margin",
            "obstacle_margin",
        ):
            check_positive(getattr(self, name), name)
        if self.barrier_step is not None:
            check_positive(self.barrier_step, "barrier_step")
        for name in ("energy_centers", "controller_centers"):
            if getattr(self, name) is not None:
                check_positive(getattr(self, name), name, integer=True)
        for name in ("refine", "max_iter", "verify_refine", "point_budget", "max_cuts"):
            check_positive(getattr(self, name), name, integer=True)
        check_positive(self.coarse, "coarse", integer=True, allow_zero=True)
        check_choice(self.search, "search", SEARCHES)
        check_choice(self.partners, "partners", PARTNERS)
        check_choice(self.verify_search, "verify_search", SEARCHES)
        check_positive(self.verify_starts, "verify_starts", integer=True, allow_zero=True)
        check_fraction(self.alpha, "alpha")
        check_fraction(self.alpha_c, "alpha_c")
        check_choice(self.controller_structure, "controller_structure", STRUCTURES)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ConfigError(f"seed: expected an integer, got {self.seed!r}")

    def to_dict(self) -> dict:
        """Plain dict (for reports and saved files)."""
        return asdict(self)


@dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes
    ----------
    policy : StablePolicy
        The trained policy (data coordinates in and out).
    energy : StageReport
    controller : StageReport
    verification : VerificationReport
    config : FitConfig
    seconds : float
        Wall time of both stages (without the verification).
    """

    policy: StablePolicy
    energy: StageReport
    controller: StageReport
    verification: VerificationReport
    config: FitConfig
    seconds: float = 0.0
    stages_converged: bool = field(init=False)

    def __post_init__(self) -> None:
        self.stages_converged = self.energy.converged and self.controller.converged

    @property
    def verified(self) -> bool:
        """Both stages converged and the independent verification passed."""
        return self.stages_converged and self.verification.verified

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            self.energy.summary(),
            self.controller.summary(),
            f"training: {self.seconds:.2f} s",
            self.verification.summary(),
            f"VERIFIED: {'yes' if self.verified else 'NO'}",
        ]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# the shared set-up: workspace, grids, nearest demonstration points
# --------------------------------------------------------------------------------------------
@dataclass
class _Setup:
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
    ) -> _Setup:
        if not isinstance(demos, Demonstrations):
            raise ConfigError(
                f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}"
            )
        xi, xi_dot = demos.stacked()
        goal = demos.goal
        if workspace is None:
            workspace = Workspace.around(torch.cat([xi + goal, goal[None]]), config.padding)
        elif workspace.n != demos.n:
            raise ConfigError(
                f"workspace: expected dimension {demos.n} like the demonstrations, got {workspace.n}"
            )
        length = float(workspace.size.max())
        eps = config.eps if config.eps is not None else length / 30
        if eps > length / 4:
            raise ConfigError(
                f"eps: expected at most a quarter of the workspace's longest side ({length / 4:.4g}), got {eps:.4g}"
            )
        # the objectives use every k-th demonstration point (median step about eps / 16):
        # denser samples add rows the RBFs cannot resolve (LASA records every ~0.15 mm)
        keep = [torch.from_numpy(_thinned(p, eps / 16)) for p in demos.positions]
        pairs = list(zip(demos.positions, demos.velocities, keep, strict=True))
        xi = torch.cat([p[k] for p, _, k in pairs])
        xi_dot = torch.cat([v[k] for _, v, k in pairs])
        to_go = torch.cat([_arc_length_to_go(p)[k] for p, _, k in pairs])
        region = workspace.padded(config.guard)
        search = resolve_search(config.search, demos.n, obstacles is not None)
        grid = region.grid(goal, eps) if search == "grid" or obstacles is not None else None
        obs_rel, feasible = _obstacle_setup(obstacles, demos, region, grid, eps)
        spacing = budget_spacing(workspace, eps, config.point_budget)
        if grid is not None and spacing == eps:
            inside = workspace.contains(grid.points + goal)
            if feasible is not None:
                inside &= feasible  # objectives only over feasible points
            obj = grid.points[inside]
        else:
            obj = workspace.grid(goal, spacing).points
            if obs_rel is not None:
                obj = obj[obs_rel.feasible_mask(obj)]
        tree = cKDTree(xi.numpy())
        idx = _nearest(obj, tree)
        if (
            obs_rel is not None
        ):  # the nearest demonstration point in sight (not through an obstacle)
            obj, idx = _nearest_visible(obj, xi, idx, obs_rel)
        setup = cls(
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
            setup.rank = setup.rank_of(grid, feasible)
        return setup

    def centers(self, requested: int | None, stage: str) -> int:
        return centers_per_axis(self.demos.n, requested, stage)

    def nearest(self, points: torch.Tensor) -> torch.Tensor:
        """Index into ``xi`` of the nearest demonstration point: ``(P, n) -> (P,)`` (eq. 11)."""
        return _nearest(points, self.tree)

    def potential(self, points: torch.Tensor) -> torch.Tensor:
        """The demonstration potential ``U`` (``FitConfig.partners``): ``(P, n) -> (P,)``."""
        idx = self.nearest(points)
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
    def demo_partners(self) -> bool:
        """Cuts descend the demonstration potential (``FitConfig.partners``)."""
        p = self.config.partners
        return p == "demos" or (p == "auto" and self.search == "grid")


def budget_spacing(box: Workspace, eps: float, budget: int) -> float:
    """``eps``, or the coarser spacing at which a grid over ``box`` has about ``budget`` nodes."""
    cells = float(torch.prod(box.size)) / eps**box.n
    return eps if cells <= budget else eps * (cells / budget) ** (1.0 / box.n)


def _obstacle_setup(
    obstacles, demos: Demonstrations, region: Workspace, grid: Grid, eps: float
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
    if obstacles.n_polygons == 0:
        return None, None
    goal = demos.goal.to(torch.float64)
    reach = obstacles.goal_reachable(
        goal, region.lower, region.upper, eps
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
    hidden = obstacles._crosses(points, reference[idx], torch.ones(len(points), dtype=torch.bool))
    if not hidden.any():
        return points, idx
    cand = torch.arange(0, len(reference), max(1, len(reference) // budget))
    h = hidden.nonzero()[:, 0]
    P = points[h][:, None, :].expand(-1, len(cand), -1)  # (H, C, n)
    Q = reference[cand][None].expand(len(h), -1, -1)  # (H, C, n)
    blocked = obstacles._crosses(P, Q, torch.ones(P.shape[:2], dtype=torch.bool))  # (H, C)
    dist = torch.where(blocked, torch.inf, (P - Q).norm(dim=-1))
    best, arg = dist.min(-1)
    idx = idx.clone()
    idx[h] = cand[arg]
    keep = torch.ones(len(points), dtype=torch.bool)
    keep[h] = torch.isfinite(best)
    return points[keep], idx[keep]


def _unit(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = v.norm(dim=-1, keepdim=True)
    ok = norm.squeeze(-1) > 1e-12 * max(1.0, float(norm.max()))
    return v / norm.clamp_min(1e-300), ok


def _quadratic(
    rows: list[tuple[torch.Tensor, torch.Tensor, float]], ridge: float
) -> tuple[np.ndarray, np.ndarray]:
    """``sum_k w_k / N_k ||R_k theta - t_k||^2 + ridge`` as ``(P, q)`` of ``1/2 th'P th + q'th``."""
    P = 0.0
    q = 0.0
    for R, t, w in rows:
        if len(R) == 0 or w == 0:
            continue
        P = P + (2 * w / len(R)) * R.T @ R
        q = q - (2 * w / len(R)) * R.T @ t
    P = P.numpy()
    P = 0.5 * (P + P.T)
    P[np.diag_indices_from(P)] += ridge * float(np.mean(np.diag(P)))
    return P, q.numpy()


# --------------------------------------------------------------------------------------------
# stage 1: the energy
# --------------------------------------------------------------------------------------------
def _energy_rbf(setup: _Setup) -> GaussianRBF:
    """The energy's RBFs: a grid over the workspace, plus a twice finer band along the demonstrations.

    The band (``FitConfig.energy_band``) gives ``V`` the resolution to rise where a
    motion starts close to the goal and loops away before it comes back.
    """
    c = setup.config
    lo, hi = setup.workspace.lower - setup.demos.goal, setup.workspace.upper - setup.demos.goal
    count = setup.centers(c.energy_centers, "energy")
    centers = grid_centers(lo, hi, count)
    spacing = float((hi - lo).max()) / max(count - 1, 1)
    widths = torch.full((len(centers),), c.energy_width * spacing, dtype=torch.float64)
    if c.energy_band > 0 and count > 1:
        fine = grid_centers(lo, hi, 2 * count - 1)
        idx = setup.nearest(fine)
        near = (fine - setup.xi[idx]).norm(dim=-1) < c.energy_band * spacing
        new = torch.cdist(fine, centers).min(-1).values > 1e-9 * spacing
        band = fine[near & new]
        centers = torch.cat([centers, band])
        widths = torch.cat([widths, widths.new_full((len(band),), c.energy_width * spacing / 2)])
    return GaussianRBF(centers, widths)


def _energy_stage(setup: _Setup) -> tuple[Energy, StageReport]:
    c = setup.config
    t_start = time.perf_counter()
    report = StageReport("energy")
    energy = Energy(_energy_rbf(setup))
    n, n_vars = setup.demos.n, energy.n_vars
    zero = torch.zeros(1, n, dtype=torch.float64)

    # objective (eqs. 11-14), with the sign convention: -grad V points to the nearest
    # demonstration point and along the demonstrated velocity.
    u, ok = _unit(setup.near_points - setup.objective_points)
    D_o = energy.grad_features(setup.objective_points[ok])  # (N_o, n, n_vars)
    R_lp = -torch.einsum("pj,pjk->pk", u[ok], D_o)
    vhat, okd = _unit(setup.xi_dot)
    D_d = energy.grad_features(setup.xi[okd])  # (N_d, n, n_vars)
    R_ld = -torch.einsum("pj,pjk->pk", vhat[okd], D_d)
    P, q = _quadratic(
        [
            (R_lp, torch.full((len(R_lp),), c.beta, dtype=torch.float64), c.alpha),
            (R_ld, torch.ones(len(R_ld), dtype=torch.float64), 1 - c.alpha),
        ],
        c.ridge,
    )
    # V(0) = 0 (eq. 2) and grad V(0) = 0; the bowl weight stays positive.
    A = torch.cat([energy.value_features(zero), energy.grad_features(zero)[0]]).numpy()
    b = np.zeros(A.shape[0])
    lb = np.full(n_vars, -np.inf)
    lb[0] = 1e-3 / setup.length
    H0 = energy.hessian_features(zero)[0]  # (n_vars, n, n)
    kappa = c.hessian_margin / setup.length
    delta = c.energy_margin * setup.eps
    grid_search = setup.search == "grid"
    if grid_search:
        coarse = _GridValues(energy, setup.grid, setup.feasible, setup.rank)
        fine = _GridValues.finer(energy, setup, setup.eps / c.refine)
        cells, cell_size, depth = setup.grid.points, setup.eps, 4
    else:  # a grid within the point budget; the certificate from cells 2**coarse times wider, refined that many more times
        coarse = _GridValues.finer(
            energy, setup, budget_spacing(setup.region, setup.eps, c.point_budget)
        )()
        cell_size = setup.eps * 2**c.coarse
        cells, depth = setup.region.grid(setup.demos.goal, cell_size).points, 4 + c.coarse
    stats: dict[str, int] = {}
    boundary = (
        None
        if setup.obstacles is None
        else _BoundaryRows(
            setup, lambda pts, nrm: torch.einsum("pj,pjk->pk", nrm, energy.grad_features(pts))
        )
    )
    report.feature_seconds = time.perf_counter() - t_start

    def find(theta: np.ndarray) -> Cuts:
        th = torch.from_numpy(theta.copy())
        energy.weights.copy_(th)
        if not c.stability:
            return Cuts.none(n_vars)
        # 1. the grid (Algorithm 2, vectorised; feasible nodes only) and eq. (6) on the boundary
        cuts = _grid_cuts(coarse, th, delta, "grid", stats)
        if boundary is not None:
            cuts = _merge(cuts, boundary.cuts(th, 0, c.obstacle_margin, "boundary (eq. 6)"))
        if len(cuts):
            return cuts
        # 2. the goal is a strict minimum: lambda_min(Hess V(0)) >= kappa
        lam, vec = torch.linalg.eigh(torch.einsum("kij,k->ij", H0, th))
        if lam[0] < kappa * (1 - 1e-6):
            d = vec[:, 0]
            row = -torch.einsum("i,kij,j->k", d, H0, d)
            return Cuts(row[None].numpy(), np.array([-kappa]), "goal Hessian", 1)
        # 3. a finer grid (grid search), then 4. minima anywhere in the cells
        if grid_search:
            cuts = _grid_cuts(fine(), th, delta / c.refine, "fine grid", stats)
            if boundary is not None:
                cuts = _merge(
                    cuts, boundary.cuts(th, 1, c.obstacle_margin, "fine boundary (eq. 6)")
                )
            if len(cuts):
                return cuts
        step = setup.eps / (2 * c.refine)
        floor = (
            0.0 if grid_search else c.energy_margin
        )  # the adaptive search has no fine grid: it asks for a slope instead
        return _minima_cuts(
            energy, setup, cells, cell_size, depth, step, delta / c.refine, stats, floor
        )

    with _obstacle_infeasibility(setup, "energy", "eq. (6)"):
        theta = constraint_generation(
            P, q, find, report, A=A, b=b, lb=lb, max_iter=c.max_iter, verbose=c.verbose
        )
    energy.weights.copy_(torch.from_numpy(theta.copy()))
    report.evaluations = sum(stats.values())
    report.total_seconds = time.perf_counter() - t_start
    return energy, report


class _GridValues:
    """``V`` at the nodes of a fixed grid, for the current weights.

    The value features ``(N, n_vars)`` are computed once and kept when they fit in
    ``_DENSE_BYTES`` (then each search is one matrix-vector product); a larger grid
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
        self.dense = len(grid) * energy.n_vars * 8 <= _DENSE_BYTES
        self._phi = energy.value_features(grid.points) if self.dense else None

    @classmethod
    def finer(cls, energy: Energy, setup: _Setup, spacing: float):
        """A thunk for the grid of ``spacing`` over the region, built on first call."""
        built: list[_GridValues] = []

        def get() -> _GridValues:
            if not built:
                grid = setup.region.grid(setup.demos.goal, spacing)
                feasible = (
                    None if setup.obstacles is None else setup.obstacles.feasible_mask(grid.points)
                )
                built.append(cls(energy, grid, feasible, setup.rank_of(grid, feasible)))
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


def _grid_cuts(gv: _GridValues, theta: torch.Tensor, delta: float, kind: str, stats: dict) -> Cuts:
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


def _minima_cuts(
    energy: Energy,
    setup: _Setup,
    cells: torch.Tensor,
    cell_size: float,
    depth: int,
    step: float,
    delta: float,
    stats: dict,
    floor: float = 0.0,
) -> Cuts:
    """Cuts at the local minima of ``V`` anywhere in ``cells`` (cell certificate + Newton).

    ``cells`` ``(C, n)`` are centres of cubes of side ``cell_size`` tiling the region;
    each cut asks ``V`` to fall by ``delta`` from a minimum to a point ``2 step`` towards the goal.
    With a slope ``floor``, states farther than ``eps`` from the goal where
    ``||grad V|| < floor`` get the cut ``d . grad V >= 2 floor`` (``d``: the current
    ascent direction, or away from the goal where ``grad V`` vanishes).
    """
    if setup.obstacles is not None:  # skip cells wholly inside an obstacle (V has its ridge there)
        cells = cells[setup.obstacles.signed_distance(cells) > -0.75 * cell_size]
    bad, flat = energy_defects(
        energy,
        cells,
        cell_size,
        depth=depth,
        goal_radius=setup.eps / 4,
        floor=floor,
        floor_radius=setup.eps,
        dedupe=setup.config.coarse,
        stats=stats,
    )
    if setup.obstacles is not None and len(flat):
        flat = flat[setup.obstacles.feasible_mask(flat)]
    slope = Cuts.none(energy.n_vars)
    if len(flat):
        g = energy.grad(flat)
        d, ok = _unit(g)
        d = torch.where(ok[:, None], d, _unit(flat)[0])
        rows = -torch.einsum("pj,pjk->pk", d, energy.grad_features(flat))
        slope = Cuts(
            rows.numpy(), np.full(len(flat), -2 * floor), "slope floor", len(flat)
        )  # twice: slack for the states nearby
    if setup.obstacles is not None and len(bad):
        bad = bad[setup.obstacles.feasible_mask(bad)]  # minima inside an obstacle do not matter
    if len(bad) == 0:
        return slope

    def cuts(partner: torch.Tensor, kind: str, fallback: Cuts | None = None) -> Cuts:
        G = energy.value_features(partner) - energy.value_features(bad)
        return _merge(Cuts(G.numpy(), np.full(len(G), -delta), kind, len(bad), fallback), slope)

    partner, goalward = _step_down(setup, bad, 2 * step)
    if goalward is None:
        return cuts(partner, "between nodes")
    return cuts(partner, "between nodes", cuts(goalward, "between nodes (towards the goal)"))


def _step_down(
    setup: _Setup, points: torch.Tensor, step: float
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """For each of ``points`` ``(P, n)``, a point ``step`` away that a cut asks to be lower.

    Down the partner order of :attr:`FitConfig.partners`: one axis step down the
    demonstration potential, or towards the goal along the dominant axis (which the
    bowl satisfies); with obstacles, towards the grid neighbour one hop closer round them.
    Returns the partners ``(P, n)`` and, for the demonstration potential, the
    goalward partners as the fallback (else ``None``).
    """
    rows = torch.arange(len(points))
    j = points.abs().argmax(-1)
    partner = points.clone()
    partner[rows, j] -= torch.sign(points[rows, j]) * step
    if setup.feasible is not None:
        # the dominant axis may point into an obstacle, where eq. (6) wants V higher
        nodes = setup.feasible.nonzero()[:, 0]
        near = nodes[torch.cdist(points, setup.grid.points[nodes]).argmin(-1)]
        to = descent_partners(setup.rank.double(), setup.grid, near, setup.feasible, setup.rank)
        u, _ = _unit(setup.grid.points[to.clamp_min(0)] - setup.grid.points[near])
        return torch.where((to >= 0)[:, None], points + step * u, partner), None
    if setup.demo_partners:
        n = points.shape[1]
        axes = torch.cat([-torch.eye(n, dtype=points.dtype), torch.eye(n, dtype=points.dtype)])
        steps = points[:, None, :] + step * axes  # (P, 2n, n)
        u = setup.potential(steps.reshape(-1, n)).reshape(len(points), 2 * n)
        low, best = u.min(-1)
        down = low < setup.potential(points)
        return torch.where(down[:, None], steps[rows, best], partner), partner
    return partner, None


class _BoundaryRows:
    """Eq. (6)/(7) at obstacle boundary samples ``O`` with outward normals ``N``.

    ``row(points, normals) -> (M, n_vars)`` gives ``R`` with ``R theta = grad V . N``
    (energy, ``sign=+1``: cut ``R theta <= -delta``) or ``f . N`` (controller,
    ``sign=-1``: cut ``-R theta <= -delta``).  Level 0 samples the boundary every
    ``eps / 2``, level 1 every ``eps / (4 refine)`` (rows are cheap; the verification
    checks every ``eps / (2 verify_refine)``); only samples in the constraint region count.
    """

    def __init__(self, setup: _Setup, row, sign: float = 1.0):
        self.setup, self.row, self.sign = setup, row, float(sign)
        self._levels: dict[int, torch.Tensor] = {}

    def rows(self, level: int) -> torch.Tensor:
        if level not in self._levels:
            s = self.setup
            pts, nrm = boundary_samples(
                s.obstacles,
                s.region,
                s.demos.goal,
                s.eps / (2 if level == 0 else 4 * s.config.refine),
            )
            self._levels[level] = self.sign * self.row(pts, nrm)  # (M, n_vars)
        return self._levels[level]

    def cuts(self, theta: torch.Tensor, level: int, delta: float, kind: str) -> Cuts:
        R = self.rows(level)
        bad = (R @ theta > -delta * (1 - 1e-6)).nonzero()[:, 0]
        if len(bad) == 0:
            return Cuts.none(R.shape[1])
        return Cuts(R[bad].numpy(), np.full(len(bad), -delta), kind, len(bad))


def boundary_samples(
    obstacles: Obstacles, region: Workspace, goal: torch.Tensor, spacing: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Goal-relative boundary samples ``O`` ``(M, 2)`` and normals ``N`` ``(M, 2)`` inside ``region``."""
    pts, nrm = obstacles.sample_boundary(spacing)
    keep = region.contains(pts + goal.to(pts))
    return pts[keep], nrm[keep]


def _merge(a: Cuts, b: Cuts) -> Cuts:
    """One batch of cuts from two searches (all violations per iteration)."""
    if len(b) == 0:
        return a
    if len(a) == 0:
        return b
    fallback = None
    if a.fallback is not None or b.fallback is not None:
        fallback = _merge(
            a if a.fallback is None else a.fallback, b if b.fallback is None else b.fallback
        )
    return Cuts(
        np.vstack([a.G, b.G]),
        np.concatenate([a.h, b.h]),
        f"{a.kind} + {b.kind}",
        a.n_violations + b.n_violations,
        fallback,
    )


@contextmanager
def _obstacle_infeasibility(setup: _Setup, stage: str, equation: str):
    """Re-raise a failed QP of a fit with obstacles as an error that says so."""
    try:
        yield
    except QPSolveError as e:
        if setup.obstacles is None:
            raise
        raise QPSolveError(
            f"{stage} stage with obstacles: the QP has no solution once the boundary rows of {equation} are added "
            f"(the obstacles make it infeasible for these bases) -- try more or narrower RBFs, a smaller "
            f"obstacle_margin, or a smaller eps; solver: {e}",
            status=e.status,
        ) from e


# --------------------------------------------------------------------------------------------
# stage 2: the controller
# --------------------------------------------------------------------------------------------
def _controller_stage(
    setup: _Setup, energy: Energy
) -> tuple[Controller, float, float, StageReport]:
    c = setup.config
    t_start = time.perf_counter()
    report = StageReport("controller")
    lo, hi = setup.workspace.lower - setup.demos.goal, setup.workspace.upper - setup.demos.goal
    count = setup.centers(c.controller_centers, "controller")
    spacing = float((hi - lo).max()) / max(count - 1, 1)
    rbf = GaussianRBF(grid_centers(lo, hi, count), c.controller_width * spacing)
    ctrl = Controller(rbf, energy, c.controller_structure)
    n = setup.demos.n

    with torch.no_grad():
        gd = energy.grad(setup.xi)
        speed = setup.xi_dot.norm(dim=-1)
        moving = speed > 1e-9 * float(speed.max())
        cap = float(gd[moving].norm(dim=-1).median().clamp_min(1e-12))
        sigma = c.descent_margin * float(speed[moving].median()) / cap
    # objective (eqs. 16-19)
    u, ok = _unit(setup.near_points - setup.objective_points)
    # g(x), eq. 16: towards the nearest demonstration point at its speed -- but never
    # slower than covering the distance in ``approach_time`` (demonstrations end at
    # rest, so eq. 16 alone leaves a crawl around the goal).
    dist = (setup.near_points - setup.objective_points).norm(dim=-1)[ok]
    duration = float(torch.tensor([float(t[-1]) for t in setup.demos.times]).median())
    floor = torch.minimum(dist / (c.approach_time * duration), speed.max())
    target_p = torch.maximum(setup.near_speed[ok], floor)[:, None] * u[ok]
    F_o = ctrl.features(setup.objective_points[ok])  # (N_o, n, n_vars)
    F_d = ctrl.features(setup.xi, gd)  # (N_d, n, n_vars)
    P, q = _quadratic(
        [
            (F_o.reshape(-1, ctrl.n_vars), target_p.reshape(-1), c.alpha_c),
            (F_d.reshape(-1, ctrl.n_vars), setup.xi_dot.reshape(-1), 1 - c.alpha_c),
        ],
        c.ridge,
    )
    P *= n  # per point, not per coordinate
    q *= n
    zero = torch.zeros(1, n, dtype=torch.float64)
    A = ctrl.features(zero)[0].numpy()  # f(0) = 0
    b = np.zeros(n)
    grad_tol = 1e-6 * float(gd.norm(dim=-1).median())
    stats: dict[str, int] = {}
    coarse = _DescentRows(
        ctrl, energy, _descent_points(setup, 0), sigma, cap, grad_tol, c.max_cuts, stats
    )
    fine = None
    boundary = None
    if setup.obstacles is not None:
        boundary = _BoundaryRows(
            setup,
            lambda pts, nrm: torch.einsum("pj,pjk->pk", nrm, ctrl.features(pts, energy.grad(pts))),
            sign=-1.0,
        )
        delta_b = c.obstacle_margin * float(speed[moving].median())
    report.feature_seconds = time.perf_counter() - t_start

    def find(theta: np.ndarray) -> Cuts:
        nonlocal fine
        th = torch.from_numpy(theta.copy())
        if not c.stability:
            return Cuts.none(ctrl.n_vars)
        cuts = coarse.cuts(th, "grid")
        if boundary is not None:
            cuts = _merge(cuts, boundary.cuts(th, 0, delta_b, "boundary (eq. 7)"))
        if len(cuts):
            return cuts
        if fine is None:
            fine = _DescentRows(
                ctrl, energy, _descent_points(setup, 1), sigma, cap, grad_tol, c.max_cuts, stats
            )
        cuts = fine.cuts(th, "fine grid" if setup.search == "grid" else "sampled states")
        if boundary is not None:
            cuts = _merge(cuts, boundary.cuts(th, 1, delta_b, "fine boundary (eq. 7)"))
        return cuts

    with _obstacle_infeasibility(setup, "controller", "eq. (7)"):
        theta = constraint_generation(
            P, q, find, report, A=A, b=b, max_iter=c.max_iter, verbose=c.verbose
        )
    ctrl.weights.copy_(torch.from_numpy(theta.copy()))
    report.evaluations = sum(stats.values())
    report.total_seconds = time.perf_counter() - t_start
    return ctrl, sigma, cap, report


def _descent_points(setup: _Setup, level: int) -> torch.Tensor:
    """Where eq. (5) is checked (goal-relative, feasible only), ``level`` 0 first, then 1.

    Grid search: the ``eps``-grid, then the ``refine``-times finer grid.  Adaptive:
    a grid over the region at :func:`budget_spacing`, then ``point_budget / 2``
    uniform random states (seeded by ``config.seed``).
    """
    c, region, goal = setup.config, setup.region, setup.demos.goal
    if setup.search == "grid":
        pts = setup.grid.points if level == 0 else region.grid(goal, setup.eps / c.refine).points
    elif level == 0:
        pts = region.grid(goal, budget_spacing(region, setup.eps, c.point_budget)).points
    else:
        pts = region.sample(c.point_budget // 2, torch.Generator().manual_seed(c.seed)) - goal
    if setup.obstacles is not None:
        pts = pts[setup.obstacles.feasible_mask(pts)]
    return pts


class _DescentRows:
    """Eq. (5) ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)`` at fixed points, for any controller weights.

    ``grad V(x)^T F(x)`` rows are kept when they fit in ``_DENSE_BYTES`` (each check is
    then one matrix-vector product); otherwise ``f`` is evaluated in chunks and rows
    are formed only for the violators.  At most ``max_cuts`` rows are returned per
    check, the most violated relative to their margin.
    """

    def __init__(
        self,
        ctrl: Controller,
        energy: Energy,
        points: torch.Tensor,
        sigma: float,
        cap: float,
        grad_tol: float,
        max_cuts: int,
        stats: dict,
    ):
        g = torch.cat([energy.grad(p) for p in points.split(65536)])
        keep = g.norm(dim=-1) > grad_tol
        self.ctrl, self.points, self.g = ctrl, points[keep], g[keep]
        gn = self.g.norm(dim=-1)
        self.margin = sigma * gn * gn.clamp_max(cap)
        self.max_cuts, self.stats = max_cuts, stats
        self.rows = (
            self._rows(torch.arange(len(self.points)))
            if len(self.points) * ctrl.n_vars * 8 <= _DENSE_BYTES
            else None
        )

    def _rows(self, index: torch.Tensor) -> torch.Tensor:
        return (
            torch.cat(
                [
                    torch.einsum(
                        "pj,pjk->pk", self.g[k], self.ctrl.features(self.points[k], self.g[k])
                    )
                    for k in index.split(4096)
                ]
            )
            if len(index)
            else self.g.new_zeros(0, self.ctrl.n_vars)
        )

    def cuts(self, theta: torch.Tensor, kind: str) -> Cuts:
        self.stats["nodes"] = self.stats.get("nodes", 0) + len(self.points)
        if self.rows is not None:
            value = self.rows @ theta
        else:
            self.ctrl.weights.copy_(theta)
            value = torch.cat(
                [
                    (g * self.ctrl(p, g)).sum(-1)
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


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
def fit_energy(
    demos: Demonstrations,
    config: FitConfig | None = None,
    workspace: Workspace | None = None,
    obstacles: Obstacles | None = None,
) -> tuple[Energy, StageReport]:
    """Learn ``V`` (paper §III-B): eqs. 11-14 under eqs. 2-4 (and 6) by Algorithms 1 and 2.

    Parameters
    ----------
    demos : Demonstrations
    config : FitConfig, optional
    workspace : Workspace, optional
        Default: the demonstrations' bounding box padded by ``config.padding``.
    obstacles : Obstacles, optional
        Polygons in data coordinates (see :func:`fit`).

    Returns
    -------
    energy : Energy
        Goal-relative.
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        return _energy_stage(_Setup.build(demos, config, workspace, obstacles))


def fit_controller(
    demos: Demonstrations,
    energy: Energy,
    config: FitConfig | None = None,
    workspace: Workspace | None = None,
    obstacles: Obstacles | None = None,
) -> tuple[Controller, float, float, StageReport]:
    """Learn ``f`` (paper §III-C): eqs. 16-19 under eq. 5 (and 7) by Algorithms 1 and 3.

    ``obstacles`` (data coordinates, optional) as in :func:`fit`.

    Returns
    -------
    controller : Controller
    sigma, cap : float
        The descent margin it was trained to:
        ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)`` (``FitConfig.descent_margin``).
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        return _controller_stage(_Setup.build(demos, config, workspace, obstacles), energy)


def fit(
    demos: Demonstrations,
    config: FitConfig | None = None,
    workspace: Workspace | None = None,
    obstacles: Obstacles | None = None,
    **overrides,
) -> FitResult:
    """Learn a stable policy from demonstrations: energy, controller, verification.

    Parameters
    ----------
    demos : Demonstrations
        E.g. from :func:`lsdtorch.datasets.load_lasa`.
    config : FitConfig, optional
        Defaults serve LASA; keyword ``overrides`` replace single fields
        (``fit(demos, eps=2.0)``).
    workspace : Workspace, optional
    obstacles : Obstacles, optional
        Polygons in data coordinates (2-D only).  The feasible set excludes their
        interiors; eq. (6) ``grad V . N < 0`` and eq. (7) ``f . N > 0`` are enforced on
        boundary samples by constraint generation; the policy carries them
        goal-relative (``policy.obstacles``, moving with the goal) with a runtime
        barrier (``docs/obstacles.md``).  Raises :class:`~lsdtorch.exceptions.DataError`
        for a goal inside or on an obstacle or obstacles that cut part of the region
        off from the goal, :class:`~lsdtorch.exceptions.QPSolveError` (saying so) when
        they make a QP infeasible.

    Returns
    -------
    FitResult
        ``result.policy`` is the trained :class:`StablePolicy`; ``result.verified``
        says whether every check passed.  A failed check also raises a
        :class:`~lsdtorch.exceptions.NotVerifiedWarning`.

    Examples
    --------
    >>> from lsdtorch.datasets import load_lasa
    >>> result = fit(load_lasa("Line"), verbose=False)  # doctest: +SKIP
    >>> result.verified  # doctest: +SKIP
    True
    """
    config = config or FitConfig()
    if overrides:
        unknown = set(overrides) - set(FitConfig.__dataclass_fields__)
        if unknown:
            raise ConfigError(
                f"overrides: unknown FitConfig fields {sorted(unknown)}; valid: {sorted(FitConfig.__dataclass_fields__)}"
            )
        config = FitConfig(**{**config.to_dict(), **overrides})
    t0 = time.perf_counter()
    with torch.no_grad():
        setup = _Setup.build(demos, config, workspace, obstacles)
        energy, e_report = _energy_stage(setup)
        ctrl, sigma, cap, c_report = _controller_stage(setup, energy)
    seconds = time.perf_counter() - t0
    speeds = setup.xi_dot.norm(dim=-1)
    dts = torch.cat(demos.dts())
    if setup.obstacles is not None:
        setup.obstacles.configure_barrier(config.barrier_step or 2 * float(dts.median()))
    escape_speed = float(speeds.median()) or 1.0
    policy = StablePolicy(
        energy,
        ctrl,
        demos.goal,
        setup.workspace.as_tensor(),
        sigma=sigma,
        descent_cap=cap,
        escape_speed=escape_speed,
        min_descent_speed=config.descent_floor * escape_speed
        if config.descent_floor > 0 and config.stability
        else None,
        dt=float(dts.median()),
        region=setup.region.as_tensor(),
        obstacles=setup.obstacles,
        project=config.stability,
    )
    verification = verify_policy(
        policy,
        refine=config.verify_refine,
        eps=setup.eps,
        n_starts=config.verify_starts,
        seed=config.seed,
        horizon=float(max(t[-1] for t in demos.times)),
        search=setup.search if config.verify_search == "auto" else config.verify_search,
        coarse=config.coarse,
    )
    result = FitResult(policy, e_report, c_report, verification, config, seconds)
    policy.grid_eps = setup.eps  # lets `lsdtorch verify` re-check at the training resolution
    policy.search = setup.search  # ... with the same kind of search
    if not result.verified and config.stability:
        msg = "lsdtorch.fit: the policy is NOT verified:\n" + result.summary()
        warnings.warn(msg, NotVerifiedWarning, stacklevel=2)
    return result
