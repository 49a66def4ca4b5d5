"""The stability certificate of a trained policy, checked independently of the fit.

Everything is checked in the policy's canonical frame (``policy.frame``), so the verdict
does not depend on the units of the data.  :func:`verify_policy` looks for everything
that could stop a trajectory short of the goal, anywhere in ``R^n``:

1. spurious discrete minima of ``V`` on a grid finer than the training one over the
   constraint region (eq. 4), each followed by saddle-free Newton descent: a node with no
   lower neighbour fails the check when the descent from it settles in a strict minimum
   of ``V`` other than the goal (a valley narrower than the grid, running diagonally to
   its axes, leaves nodes with no lower neighbour and no minimum; those are counted, not
   failed);
2. local minima of ``V`` anywhere: beyond the radius of
   :meth:`~lsdtorch.models.Energy.bowl_radius` the bowl dominates (``z . grad V > 0``,
   proven from bounds on the RBF gradients), and inside it every cell that a Lipschitz
   bound of ``grad V`` cannot clear of critical points is refined, and saddle-free Newton
   descent from what remains finds the minima (:func:`~lsdtorch.check.cells.spurious_minima`
   on :func:`~lsdtorch.check.cells.covering_cells`): a minimum just outside the
   workspace is found like one inside;
3. the goal is a strict minimum (``Hess V(0)`` positive definite);
4. the descent condition ``grad V . f < 0`` of the base controller alone and of the
   policy's law, at the check states; and, with a control period ``dt``, one Euler step
   ``V(x + dt xdot) < V(x)``;
5. rollouts reach the goal: from random starts in the constraint region, in the
   training box padded by 50% and from up to ten times its size (the worst arrival time
   is reported against the longest demonstration).

With obstacles (``policy.obstacles`` and ``policy.barrier``, canonical) every check runs
over the feasible states only (nodes and minima inside an obstacle do not count; starts
are drawn outside the obstacles, in the region), and three more are made:

6. eq. (6) ``grad V . N < 0`` and eq. (7) ``f . N > 0`` (base controller) at boundary
   samples every ``eps / (2 subdivision)``;
7. no rollout state (nor RK4 stage point) lies inside an obstacle, with steps no
   longer than the barrier's ``max_step``;
8. the descent of ``V`` by the full policy, runtime barrier included, at the feasible
   nodes (reported: where the barrier is active it may slow the descent, see
   ``docs/obstacles.md``).

``search="adaptive"`` (the default beyond 2-D) makes 1 and 4 scale past full grids:
no fine grid is enumerated; 2 starts on cells ``2**coarse`` times wider than ``eps``
(refined that many more times, to the same finest cells), which brackets every
critical point of ``V`` and so also covers 1; 4 is checked at ``samples`` uniform random
states of the region.

The policy is *verified* when 1-3, 5-7 pass and the policy's law satisfies 4.  Where the
base controller alone breaks 4 between the training nodes, the runtime law
(:class:`~lsdtorch.models.DescentLaw`) already restores it; the count is reported so you
can see how often that happens.  Together: ``V`` has no minimum but the goal in ``R^n``,
is radially unbounded (``w_0 > 0``) and decreases along every trajectory, so every
trajectory from a non-stationary start -- any start, in any units -- converges to the goal.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import torch
from torch import nn

from .._progress import progress
from .._validation import check_choice
from ..exceptions import ConfigError
from ..models import fast
from ..models.policy import StablePolicy, fit_record
from ..obstacles import ObstacleBarrier, Obstacles
from ..obstacles.boundary import sample_boundary
from .cells import covering_cells, first_of_each, local_minima, spurious_minima
from .grid import grid_local_minima, resolve_search
from .near import near_defects
from .rollout import converge
from .workspace import Workspace

__all__ = ["VerificationReport", "verify_policy"]


@dataclass
class VerificationReport:
    """Findings of :func:`verify_policy`.

    Attributes
    ----------
    search : str
        ``"grid"`` or ``"adaptive"``.
    grid_eps : float
        Spacing of the check grid (grid search; 0 for the adaptive one).
    grid_nodes : int
        States at which descent was checked: the grid's nodes, or the random samples.
    cells_tested : int
        Cells the Lipschitz certificate evaluated (all levels).
    grid_minima : int
        Nodes (not the goal) with no lower neighbour.
    grid_minima_confirmed : int
        Strict local minima of ``V`` other than the goal in which saddle-free Newton
        descent from those nodes settles (each is also listed in ``spurious_minima``).
    spurious_minima : list of list of float
        Local minima of ``V`` between nodes (data coordinates).
    goal_min_eigenvalue : float
        Smallest eigenvalue of ``Hess V`` at the goal.
    base_descent_violations : int
        Check-grid nodes where the base controller alone has ``grad V . f >= 0``.
    policy_descent_violations : int
        The same for the stabilised policy (must be 0).
    rollouts, converged : int
        Random starts and how many reached the goal within ``tol``.
    non_finite : int
        Rollouts that produced NaN/inf.
    max_final_distance : float
        Largest distance to the goal at the end of the rollouts.
    tol : float
        The convergence radius used.
    seconds : float
    boundary_samples : int
        Obstacle boundary samples checked (0 without obstacles).
    energy_boundary_violations, controller_boundary_violations : int
        Samples where eq. (6) ``grad V . N < 0`` / eq. (7) ``f . N > 0`` fails.
    rollouts_entered : int
        Rollouts with a state (or RK4 stage point) inside an obstacle.
    barrier_active_nodes, barrier_descent_violations : int
        Feasible check-grid nodes where the runtime barrier changes the velocity, and
        where the full policy (barrier included) does not descend ``V``.
    certified_radius : float
        Beyond this distance from the goal (data units) ``V`` provably has no critical
        point (:meth:`~lsdtorch.models.Energy.bowl_radius`); the cell certificate covered
        the ball of this radius, so its verdict holds on all of ``R^n``.
    dt : float or None
        The policy's control period (data time), when it states one.
    discrete_descent_violations : int
        Checked states where one step of ``dt`` does not lower ``V``:
        ``V(x + dt xdot) >= V(x)``.
    padded_rollouts, padded_converged, far_rollouts, far_converged : int
        Rollouts from the training box grown by half its size on every side, and from up
        to ten times its size, and how many reached the goal.
    horizon : float
        The duration the rollout budget is measured in (the longest demonstration).
    worst_arrival : float
        The latest arrival within ``tol`` over all converged rollouts (data time).
    certificate : str
        ``"cells"`` or ``"near"``: how check 2 bracketed the critical points.
    bowl_cleared : int
        ``"near"``: boxes the bowl bound cleared (far from the centres).
    certified_volume : float
        ``"near"``: the volume of the box the certificate covered (the region and the
        cube of ``certified_radius``), in canonical units (the data's scale is 1).
    bowl_volume_fraction : float or None
        ``"near"``: the share of that volume the bowl bound cleared in one go.
    certificate_error : str
        ``"near"``: why the certificate could not finish within the work or memory
        budget (empty when it did); a policy with one is not verified.
    compiled_rollouts : bool
        The rollouts' batches of up to :data:`~lsdtorch.models.fast.ROLLOUT_STATES`
        states ran through the compiled map (:func:`~lsdtorch.models.fast.rollout_map`:
        the same velocities to rounding, taken where the kernel is already compiled on
        the machine), the others through the policy's modules.
    arrival_times : torch.Tensor or None
        ``(rollouts,)``: each region start's arrival time (data time, ``inf``: never).
    """

    search: str = "grid"
    grid_eps: float = 0.0
    grid_nodes: int = 0
    cells_tested: int = 0
    grid_minima: int = 0
    grid_minima_confirmed: int = 0
    spurious_minima: list = field(default_factory=list)
    goal_min_eigenvalue: float = 0.0
    base_descent_violations: int = 0
    policy_descent_violations: int = 0
    rollouts: int = 0
    converged: int = 0
    non_finite: int = 0
    max_final_distance: float = 0.0
    tol: float = 0.0
    seconds: float = 0.0
    boundary_samples: int = 0
    energy_boundary_violations: int = 0
    controller_boundary_violations: int = 0
    rollouts_entered: int = 0
    barrier_active_nodes: int = 0
    barrier_descent_violations: int = 0
    certified_radius: float = float("inf")
    dt: float | None = None
    discrete_descent_violations: int = 0
    padded_rollouts: int = 0
    padded_converged: int = 0
    far_rollouts: int = 0
    far_converged: int = 0
    horizon: float = 0.0
    worst_arrival: float = 0.0
    certificate: str = "cells"
    bowl_cleared: int = 0
    certificate_error: str = ""
    certified_volume: float = 0.0
    bowl_volume_fraction: float | None = None
    compiled_rollouts: bool = False
    arrival_times: torch.Tensor | None = field(default=None, repr=False)

    @property
    def verified(self) -> bool:
        """Every check passed."""
        return (
            self.energy_boundary_violations == 0
            and self.controller_boundary_violations == 0
            and self.rollouts_entered == 0
            and self.grid_minima_confirmed == 0
            and not self.spurious_minima
            and self.goal_min_eigenvalue > 0
            and self.policy_descent_violations == 0
            and self.converged == self.rollouts
            and self.padded_converged == self.padded_rollouts
            and self.far_converged == self.far_rollouts
            and self.non_finite == 0
            and self.discrete_descent_violations == 0
            and math.isfinite(self.certified_radius)
            and not self.certificate_error
        )

    def failures(self) -> list[str]:
        """What failed, in words (empty when verified)."""
        out = []
        if self.grid_minima_confirmed:
            out.append(
                f"{self.grid_minima_confirmed} spurious minima of V reached from nodes of the {self.grid_eps:.3g}-grid"
            )
        if self.spurious_minima:
            out.append(
                f"{len(self.spurious_minima)} local minima of V between nodes, first at {self.spurious_minima[0]}"
            )
        if not self.goal_min_eigenvalue > 0:
            out.append(
                f"the goal is not a strict minimum (smallest Hessian eigenvalue {self.goal_min_eigenvalue:.3g})"
            )
        if self.policy_descent_violations:
            out.append(
                f"{self.policy_descent_violations} nodes where the policy does not descend V"
            )
        if self.converged < self.rollouts:
            out.append(
                f"{self.rollouts - self.converged} of {self.rollouts} rollouts did not reach the goal (max distance {self.max_final_distance:.3g})"
            )
        if self.non_finite:
            out.append(f"{self.non_finite} rollouts became non-finite")
        if self.padded_converged < self.padded_rollouts:
            out.append(
                f"{self.padded_rollouts - self.padded_converged} of {self.padded_rollouts} rollouts from the padded box did not reach the goal"
            )
        if self.far_converged < self.far_rollouts:
            out.append(
                f"{self.far_rollouts - self.far_converged} of {self.far_rollouts} rollouts from far starts did not reach the goal"
            )
        if self.discrete_descent_violations:
            out.append(
                f"{self.discrete_descent_violations} states where a step of dt={self.dt:.3g} does not lower V"
            )
        if self.certificate_error:
            out.append(f"the certificate did not finish: {self.certificate_error}")
        if not math.isfinite(self.certified_radius):
            out.append("no radius bounds the critical points of V (bowl weight <= 0)")
        if self.energy_boundary_violations:
            out.append(
                f"eq. (6) grad V . N < 0 fails at {self.energy_boundary_violations} of {self.boundary_samples} boundary samples"
            )
        if self.controller_boundary_violations:
            out.append(
                f"eq. (7) f . N > 0 fails at {self.controller_boundary_violations} of {self.boundary_samples} boundary samples"
            )
        if self.rollouts_entered:
            out.append(f"{self.rollouts_entered} of {self.rollouts} rollouts entered an obstacle")
        return out

    def summary(self) -> str:
        """One paragraph for logs."""
        where = (
            f"{self.grid_nodes} nodes at eps={self.grid_eps:.3g}, {self.grid_minima} grid minima "
            f"({self.grid_minima_confirmed} minima reached from them)"
            if self.search == "grid"
            else f"adaptive: {self.grid_nodes} sampled states"
        )
        head = (
            f"verification ({self.seconds:.2f} s): {where}, {self.cells_tested} cells certified, "
            f"{len(self.spurious_minima)} minima between nodes, "
            f"goal Hessian min eig {self.goal_min_eigenvalue:.3g}, base controller breaks descent at "
            f"{self.base_descent_violations} nodes (corrected at run time), policy at {self.policy_descent_violations}; "
            f"rollouts {self.converged}/{self.rollouts} reached the goal (tol {self.tol:.3g})"
        )
        if self.far_rollouts:
            head += (
                f", {self.padded_converged}/{self.padded_rollouts} from the box padded 50%, "
                f"{self.far_converged}/{self.far_rollouts} from up to 10x its size; worst arrival "
                f"{self.worst_arrival:.3g} ({self.worst_arrival / max(self.horizon, 1e-300):.2f} x the longest demonstration)"
            )
        head += f"; no critical point of V beyond {self.certified_radius:.3g} from the goal (certificate on all of R^n)"
        if self.dt is not None:
            head += f"; one step of dt={self.dt:.3g} lowers V at all but {self.discrete_descent_violations} checked states"
        if self.boundary_samples:
            head += (
                f"; obstacles: {self.boundary_samples} boundary samples, eq. (6) fails at {self.energy_boundary_violations}, "
                f"eq. (7) at {self.controller_boundary_violations}, {self.rollouts_entered} rollouts entered an obstacle, "
                f"barrier active at {self.barrier_active_nodes} nodes (no descent at {self.barrier_descent_violations})"
            )
        fails = self.failures()
        return head + ("" if not fails else "\n  FAILED: " + "; ".join(fails))


@torch.no_grad()
def verify_policy(
    policy: StablePolicy,
    *,
    eps: float | None = None,
    subdivision: int = 4,
    n_starts: int = 256,
    seed: int = 0,
    horizon: float | None = None,
    tol: float | None = None,
    region: torch.Tensor | None = None,
    search: str = "auto",
    coarse: int = 2,
    samples: int = 100_000,
    certificate: str = "auto",
    rollouts: str = "dopri5",
    verbose: bool = False,
    refine: int | None = None,
) -> VerificationReport:
    """Check a policy's certificate (see the module docstring).

    Everything is checked in the policy's canonical frame (``policy.frame``); lengths and
    times given or reported here are in data units.

    Parameters
    ----------
    policy : StablePolicy
    eps : float, optional
        The training grid spacing (data units); the check grid is ``eps / subdivision``.
        Default: the policy's (``policy.fit_record.grid_eps``).  A check grid with fewer than
        :data:`MIN_NODES_PER_AXIS` nodes along the region's longest side is refused
        (:class:`~lsdtorch.exceptions.ConfigError`): it could not mean anything.
    subdivision : int
        Positive: how many times finer than ``eps`` the check grid is (``refine=`` until
        24 Dec 2026, still accepted with a ``DeprecationWarning``).
    n_starts : int
        Random rollout starts in ``region``; a quarter as many again in the training box
        grown by half its size on every side, and a quarter at up to ten times its size.
    seed : int
    horizon : float, optional
        The longest demonstration's duration (data time); rollouts run up to
        ``20 * horizon``.  Default ``1000 * policy.dt`` (or ``1000`` canonical time steps).
    tol : float, optional
        Convergence radius (data units); default ``1e-3`` times the longest side of the workspace.
    region : torch.Tensor, shape (2, n), optional
        Box (data coordinates) of the grid checks and of the rollout starts; default the
        policy's constraint region.  The cell certificate covers it and the ball beyond
        which ``V`` provably has no critical point.
    search : {"auto", "grid", "adaptive"}
        ``"auto"``: ``"grid"`` in 2-D (or with obstacles), ``"adaptive"`` beyond.
    coarse : int
        Adaptive: the certificate's first cells are ``2**coarse * eps`` wide.
    samples : int
        Adaptive: random states (seeded by ``seed``) where descent is checked; at least
        :data:`MIN_SAMPLES`.  With the near-centre certificate half of them are uniform
        in ``region`` and half round the RBF centres (``c_i + s_i N(0, I)``).
    certificate : {"auto", "cells", "near"}
        How check 2 brackets the critical points of ``V``: ``"cells"``, cubes covering
        the region and the ball of :meth:`~lsdtorch.models.Energy.bowl_radius`;
        ``"near"``, the bisection of :func:`~lsdtorch.check.near.near_defects`, whose
        boxes far from the centres the bowl bound clears (to the same finest side).
        ``"auto"``: the policy's (``policy.fit_record.certificate``, set by :func:`~lsdtorch.fit`),
        else ``"cells"``.  With obstacles always ``"cells"``.
    rollouts : {"dopri5", "rk4"}
        How the rollouts integrate (:func:`~lsdtorch.check.rollout.converge`): the
        error-controlled Dormand-Prince pair (default; a third of the RK4 run's policy
        calls on LASA, the same verdicts) or RK4 at a two-hundredth of the horizon.  With
        obstacles always RK4 (the runtime barrier's guarantee is for its steps).
    verbose : bool
        A progress bar on stderr (on a terminal): the minima, the descent, then each
        rollout as it arrives.

    Returns
    -------
    VerificationReport
    """
    if refine is not None:  # the old name of subdivision
        warnings.warn(
            "verify_policy: 'refine' is now 'subdivision' ('refine' names only the trajectory "
            "refinement); the old name goes in the next release",
            DeprecationWarning,
            stacklevel=3,
        )
        subdivision = refine
    _check_verify_args(
        policy, eps, subdivision, n_starts, seed, horizon, tol, region, search, coarse, samples
    )
    check_choice(certificate, "certificate", ("auto", "cells", "near"))
    check_choice(rollouts, "rollouts", ("dopri5", "rk4"))
    if certificate == "auto":
        record = fit_record(policy)
        certificate = record.certificate if record else "cells"
    t0 = time.perf_counter()
    bar = progress(2 + n_starts, "verification", verbose, "check")  # + rollouts, once drawn
    with bar:
        setting = _setting(
            policy, eps, subdivision, region, search, certificate, seed, coarse, samples
        )
        value, grad = _energy_at(setting)  # one pass over the centres for both checks
        minima = _minima_check(setting, value)
        bar.update(1)
        descent, fld = _descent_check(setting, value, grad)
        bar.update(1)
        parts: list[Any] = [minima, descent]
        if setting.obstacles is not None:
            parts.append(_obstacle_check(setting, fld))
        if n_starts:
            parts.append(_rollout_check(setting, n_starts, seed, horizon, tol, rollouts, bar))
    checks = {k: v for part in parts for k, v in vars(part).items()}
    return VerificationReport(**checks, seconds=time.perf_counter() - t0)


def _chunked(fn: Callable[..., torch.Tensor], *tensors: torch.Tensor) -> torch.Tensor:
    """``fn`` over the rows of ``tensors`` in chunks of :data:`CHUNK` (one pass's memory)."""
    return torch.cat([fn(*chunk) for chunk in zip(*(t.split(CHUNK) for t in tensors), strict=True)])


#: Rows per chunk of the checks' batched passes.
CHUNK = 16384


@dataclass(frozen=True)
class _Setting:
    """What the checks share: the policy, its canonical frame's units, the checked box and
    states (grid nodes or random samples), the obstacles."""

    policy: StablePolicy
    L: float  # the frame's length and time units
    T: float
    eps_c: float  # the training grid spacing, canonical
    subdivision: int
    ws: Workspace  # the checked region, canonical
    obstacles: Obstacles | None
    barrier: Any
    search: str
    certificate: str
    z: torch.Tensor  # the check states, canonical
    feasible: torch.Tensor | None  # outside every obstacle
    grid: Any  # the check grid (search "grid"), else None
    size: float  # the certificate's first cells
    depth: int  # and how often they are halved


def _setting(
    policy, eps, subdivision, region, search, certificate, seed, coarse, samples
) -> _Setting:
    frame = policy.frame
    L, T = float(frame.length), float(frame.time)
    if eps is None:
        record = fit_record(policy)
        eps = record.grid_eps if record else L * float((policy._box[1] - policy._box[0]).max()) / 30
    eps_c = eps / L
    box = policy._region if region is None else frame.box_to_canonical(region.to(torch.float64))
    ws = Workspace(box[0].to(torch.float64), box[1].to(torch.float64))
    barrier: Any = getattr(policy, "barrier", None)
    obstacles = None if barrier is None else barrier.obstacles
    if not isinstance(obstacles, Obstacles) or obstacles.n_polygons == 0:
        obstacles = None
    search = resolve_search(search, policy.n, obstacles is not None)
    certificate = certificate if obstacles is None else "cells"
    depth = 4 + max(subdivision - 1, 0).bit_length()
    grid = None
    if search == "grid":
        grid = ws.grid(torch.zeros(policy.n, dtype=torch.float64), eps_c / subdivision, unit=L)
        z, size = grid.points, eps_c
    else:  # the certificate covers the discrete check; descent at random states
        gen = torch.Generator().manual_seed(seed + 1)
        z = ws.sample(samples, gen)
        if certificate == "near" and obstacles is None:  # half of them round the centres
            z = torch.cat(
                [z[: samples - samples // 2], _near_samples(policy.energy_model, samples // 2, gen)]
            )
        size, depth = eps_c * 2**coarse, depth + coarse
    feasible = None if obstacles is None else obstacles.feasible_mask(z.to(obstacles.vertices))
    return _Setting(
        policy, L, T, eps_c, subdivision, ws, obstacles, barrier, search, certificate, z, feasible,
        grid, size, depth,
    )  # fmt: skip


@dataclass(frozen=True)
class _Minima:
    """Checks 1-3: the critical points of ``V`` (:class:`VerificationReport`'s fields)."""

    search: str
    certificate: str
    grid_eps: float
    grid_nodes: int
    grid_minima: int
    grid_minima_confirmed: int
    cells_tested: int
    spurious_minima: list
    goal_min_eigenvalue: float
    certified_radius: float
    bowl_cleared: int
    certified_volume: float
    bowl_volume_fraction: float | None
    certificate_error: str


def _energy_at(s: _Setting) -> tuple[torch.Tensor, torch.Tensor]:
    """``V`` ``(N,)`` and ``grad V`` ``(N, n)`` at the check states, from one pass."""
    energy = s.policy.energy_model

    def value_and_grad(zc: torch.Tensor) -> torch.Tensor:
        value, grad, _ = energy.derivatives(zc)
        return torch.cat([value[..., None], grad], -1)

    vg = _chunked(value_and_grad, s.z)
    return vg[:, 0], vg[:, 1:]


def _minima_check(s: _Setting, value: torch.Tensor) -> _Minima:
    energy, ws, obstacles, frame = s.policy.energy_model, s.ws, s.obstacles, s.policy.frame
    grid_minima = confirmed = 0
    nodes = None
    if s.grid is not None:
        nodes = grid_local_minima(value, s.grid, s.feasible)
        grid_minima = int(nodes.sum())
    radius = energy.bowl_radius()
    stats: dict[str, int] = {}
    error, volume, fraction = "", 0.0, None
    if s.certificate == "near" and obstacles is None:  # bisection near the centres
        lo = torch.minimum(ws.lower, torch.full_like(ws.lower, -radius))
        hi = torch.maximum(ws.upper, torch.full_like(ws.upper, radius))
        try:
            spurious = near_defects(
                energy, lo, hi, s.size / 2**s.depth, goal_radius=s.eps_c / 4, stats=stats
            )[0]
        except ConfigError as e:  # over the work or memory budget: reported, not verified
            error = str(e)
            spurious = torch.zeros(0, s.policy.n, dtype=torch.float64)
        volume = float((hi - lo).prod())
        fraction = stats.get("bowl_volume", 0.0) / volume
    else:
        cells, size, extra = covering_cells(ws.lower, ws.upper, radius, s.size)
        if obstacles is not None:  # cells wholly inside an obstacle cannot hold a feasible minimum
            cells = cells[obstacles.signed_distance(cells) > -0.75 * size]
        spurious = spurious_minima(
            energy, cells, size, depth=s.depth + extra, goal_radius=s.eps_c / 4, stats=stats
        )
    if grid_minima:
        step = s.grid.eps / 2
        pts, lam = local_minima(energy, s.z[nodes], step=step, grad_tol=1e-9)
        pts = pts[(pts.norm(dim=-1) > s.eps_c / 4) & (lam > 0)]
        if obstacles is not None and len(pts):
            pts = pts[obstacles.feasible_mask(pts)]
        confirmed = len(pts)
        if len(pts):
            spurious = torch.cat([spurious, pts])
            spurious = spurious[first_of_each(torch.round(spurious / (s.grid.eps / 10)))]
    if obstacles is not None and len(spurious):
        spurious = spurious[obstacles.feasible_mask(spurious)]
    zero = torch.zeros(s.policy.n, dtype=torch.float64)
    return _Minima(
        search=s.search,
        certificate=s.certificate,
        grid_eps=s.grid.eps * s.L if s.grid is not None else 0.0,
        grid_nodes=len(s.z),
        grid_minima=grid_minima,
        grid_minima_confirmed=confirmed,
        cells_tested=stats.get("cells", 0),
        spurious_minima=frame.to_data(spurious).tolist(),
        goal_min_eigenvalue=float(torch.linalg.eigvalsh(energy.hessian(zero))[0]),
        certified_radius=radius * s.L,
        bowl_cleared=stats.get("bowl_cleared", 0),
        certified_volume=volume,
        bowl_volume_fraction=fraction,
        certificate_error=error,
    )


@dataclass(frozen=True)
class _Descent:
    """Check 4: ``grad V . f < 0`` at the check states, and one step of ``dt``."""

    base_descent_violations: int
    policy_descent_violations: int
    dt: float | None
    discrete_descent_violations: int


class _Field(NamedTuple):
    """The energy's gradient and the policy's velocity at the check states that move."""

    z: torch.Tensor
    g: torch.Tensor
    v: torch.Tensor


def _descent_check(s: _Setting, value: torch.Tensor, g: torch.Tensor) -> tuple[_Descent, _Field]:
    policy, z, energy = s.policy, s.z, s.policy.energy_model
    gn = g.norm(dim=-1)
    moving = gn > 1e-6 * float(gn.median())
    if s.feasible is not None:
        moving &= s.feasible
    u = _chunked(policy.base_velocity, policy.frame.to_data(z), z, g)
    v = _chunked(policy.stabilize, z, u, g, value)
    discrete = 0
    if policy.dt is not None:
        step = float(policy.law.dt)
        drop = _chunked(lambda zc, vc, value_c: energy(zc + step * vc) - value_c, z, v, value)
        discrete = int(((drop >= 0) & moving).sum())
    report = _Descent(
        base_descent_violations=int((((g * u).sum(-1) >= 0) & moving).sum()),
        policy_descent_violations=int((((g * v).sum(-1) >= 0) & moving).sum()),
        dt=policy.dt,
        discrete_descent_violations=discrete,
    )
    return report, _Field(z[moving], g[moving], v[moving])


@dataclass(frozen=True)
class _ObstacleChecks:
    """Checks 6 and 8: eqs. (6)-(7) at boundary samples, the barrier's effect on descent."""

    boundary_samples: int
    energy_boundary_violations: int
    controller_boundary_violations: int
    barrier_active_nodes: int
    barrier_descent_violations: int


def _obstacle_check(s: _Setting, fld: _Field) -> _ObstacleChecks:
    policy, barrier, ws = s.policy, s.barrier, s.ws
    pts, nrm = sample_boundary(barrier.obstacles, s.eps_c / (2 * s.subdivision))
    keep = ws.contains(pts.to(ws.lower))
    pts, nrm = pts[keep].to(ws.lower), nrm[keep].to(ws.lower)
    grad = policy.energy_model.grad(pts)
    u = policy.base_velocity(policy.frame.to_data(pts), pts, grad)
    w = _chunked(barrier.filter, fld.z, fld.v)
    return _ObstacleChecks(
        boundary_samples=len(pts),
        energy_boundary_violations=int(((grad * nrm).sum(-1) >= 0).sum()),
        controller_boundary_violations=int(((u * nrm).sum(-1) <= 0).sum()),
        barrier_active_nodes=int(
            ((w - fld.v).norm(dim=-1) > 1e-12 * fld.v.norm(dim=-1).clamp_min(1e-300)).sum()
        ),
        barrier_descent_violations=int(((fld.g * w).sum(-1) >= 0).sum()),
    )


@dataclass(frozen=True)
class _Rollouts:
    """Checks 5 and 7: rollouts from random starts in three boxes."""

    tol: float
    horizon: float
    rollouts: int
    converged: int
    non_finite: int
    max_final_distance: float
    padded_rollouts: int
    padded_converged: int
    far_rollouts: int
    far_converged: int
    worst_arrival: float
    rollouts_entered: int
    compiled_rollouts: bool
    arrival_times: torch.Tensor


def _rollout_check(s: _Setting, n_starts, seed, horizon, tol, rollouts, bar) -> _Rollouts:
    policy, frame, obstacles, barrier = s.policy, s.policy.frame, s.obstacles, s.barrier
    gen = torch.Generator().manual_seed(seed)
    training = Workspace(policy._box[0].double(), policy._box[1].double())
    side = float((policy._box[1] - policy._box[0]).max())
    sets = {"region": s.ws, "padded": training.padded(0.5), "far": training.padded(4.5)}
    counts = {"region": n_starts, "padded": max(n_starts // 4, 1), "far": max(n_starts // 4, 1)}
    if obstacles is not None:
        sets = {"region": s.ws}
    starts = {
        k: (
            b.sample(counts[k], gen)
            if obstacles is None
            else _feasible_starts(b, barrier, counts[k], gen)
        )
        for k, b in sets.items()
    }
    tol = tol if tol is not None else 1e-3 * side * s.L
    h = (horizon / s.T) if horizon is not None else 1000 * (float(policy.law.dt) or 1e-3)
    dt = h / 200 if obstacles is None else min(h / 200, barrier.max_step)
    # the rollouts' many small batches through the compiled map where it is compiled (the
    # same velocities to rounding; models.fast.rollout_map), else the modules; with
    # obstacles a watch of every evaluated state
    watch: nn.Module = (
        _NoEntryWatch(policy, obstacles)
        if obstacles is not None
        else fast.rollout_map(policy) or policy
    )
    z0 = torch.cat(list(starts.values()))  # one batch: the sets share every step
    bar.total = 2 + len(z0)
    bar.refresh()
    final, arrival, finite = converge(
        watch,
        frame.to_data(z0),
        policy.goal,
        dt=dt * s.T,
        max_time=20 * h * s.T,
        tol=tol,
        # error-controlled steps, long on the smooth approach to the goal; with
        # obstacles the barrier's guarantee is for RK4 steps of at most max_step
        method=rollouts if obstacles is None else "rk4",
        shrink=obstacles is None,  # the no-entry watch follows the rows of the batch
        on_done=bar.update,
    )
    ok = torch.isfinite(arrival) & finite
    entered = 0
    if obstacles is not None:
        watch(final)  # the last states too
        entered = int(cast(torch.Tensor, cast(_NoEntryWatch, watch).entered).sum())
    parts, at = {}, 0
    for kind, zk in starts.items():
        parts[kind] = slice(at, at + len(zk))
        at += len(zk)
    region = parts["region"]
    fin = finite[region]
    d = (final[region] - policy.goal).norm(dim=-1)

    def count(kind: str) -> tuple[int, int]:
        if kind not in parts:
            return 0, 0
        return len(starts[kind]), int(ok[parts[kind]].sum())

    (padded, padded_ok), (far, far_ok) = count("padded"), count("far")
    return _Rollouts(
        tol=tol,
        horizon=h * s.T,
        rollouts=len(starts["region"]),
        converged=int(ok[region].sum()),
        non_finite=int((~fin).sum()),
        max_final_distance=float(d[fin].max()) if fin.any() else float("inf"),
        padded_rollouts=padded,
        padded_converged=padded_ok,
        far_rollouts=far,
        far_converged=far_ok,
        worst_arrival=float(arrival[ok].max()) if ok.any() else 0.0,
        rollouts_entered=entered,
        compiled_rollouts=watch is not policy and obstacles is None,
        arrival_times=arrival[region],
    )


def _near_samples(energy, count: int, gen: torch.Generator) -> torch.Tensor:
    """``count`` canonical states round the energy's RBF centres: ``c_i + s_i N(0, I)``
    for centres drawn uniformly, ``(count, n)`` (where the bases shape ``V`` and ``f``)."""
    c, s = energy.rbf.centers.double(), energy.rbf.widths.double()
    pick = torch.randint(len(c), (count,), generator=gen)
    noise = torch.randn(count, c.shape[1], generator=gen, dtype=torch.float64)
    return c[pick] + s[pick, None] * noise


def _feasible_starts(
    ws: Workspace, barrier: ObstacleBarrier, n: int, gen: torch.Generator
) -> torch.Tensor:
    """``n`` uniform random canonical starts in the box, outside every obstacle (rejection sampling)."""
    out, have = [], 0
    for _ in range(1000):
        x = ws.sample(2 * n, gen)
        x = x[barrier.obstacles.feasible_mask(x, barrier.clearance)]
        out.append(x)
        have += len(x)
        if have >= n:
            break
    return torch.cat(out)[:n]


class _NoEntryWatch(nn.Module):
    """Wraps a policy; records, per batch row, whether any evaluated state lay inside an obstacle."""

    policy: StablePolicy
    obstacles: Obstacles

    def __init__(self, policy: StablePolicy, obstacles: Obstacles):
        super().__init__()
        self.policy, self.obstacles = policy, obstacles
        self.entered: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        hit = self.obstacles.contains(self.policy.frame.to_canonical(x).to(self.obstacles.vertices))
        self.entered = hit if self.entered is None else self.entered | hit
        return self.policy(x)


MIN_NODES_PER_AXIS = 8  # a check grid (eps / subdivision) coarser than this cannot mean anything
MIN_SAMPLES = 1000  # adaptive search: random states where descent is checked


def _check_verify_args(
    policy, eps, subdivision, n_starts, seed, horizon, tol, region, search, coarse, samples
):
    """:func:`verify_policy`'s arguments, validated (types, ranges, meaningful resolution)."""
    from .._validation import check_integer, check_positive
    from ..exceptions import ConfigError, ShapeError

    if not isinstance(policy, StablePolicy):
        raise ConfigError(
            f"policy: expected an lsdtorch StablePolicy (e.g. fit(...).policy), "
            f"got {type(policy).__name__}"
        )
    check_integer(subdivision, "subdivision", minimum=1)
    check_integer(n_starts, "n_starts", minimum=0)
    check_integer(seed, "seed", minimum=-(2**63))
    check_integer(coarse, "coarse", minimum=0)
    check_integer(samples, "samples", minimum=1)
    for name, value in (("eps", eps), ("horizon", horizon), ("tol", tol)):
        if value is not None:
            check_positive(value, name)
    if region is not None:
        if not isinstance(region, torch.Tensor) or region.shape != (2, policy.n):
            got = tuple(region.shape) if isinstance(region, torch.Tensor) else type(region)
            raise ShapeError(f"region: expected a tensor of shape (2, {policy.n}), got {got}")
        Workspace(region[0], region[1])  # finite, lower < upper
    side = float((policy.workspace[1] - policy.workspace[0]).max())
    if eps is not None and eps / subdivision > side / MIN_NODES_PER_AXIS:
        raise ConfigError(
            f"eps: the check grid eps / subdivision = {eps / subdivision:.4g} gives fewer than "
            f"{MIN_NODES_PER_AXIS} nodes along the workspace's longest side {side:.4g}; "
            f"expected eps <= {side * subdivision / MIN_NODES_PER_AXIS:.4g} (or a larger subdivision)"
        )
    has_obstacles = getattr(policy, "barrier", None) is not None
    if samples < MIN_SAMPLES and resolve_search(search, policy.n, has_obstacles) != "grid":
        raise ConfigError(
            f"samples: expected at least {MIN_SAMPLES} random states for the adaptive "
            f"search to mean anything, got {samples}"
        )
