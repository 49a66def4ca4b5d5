"""Fitting: the energy (paper §III-B) and the controller (§III-C), each by constraint generation.

``fit`` runs both stages and the independent verification and returns a
:class:`FitResult`.  Everything trains in float64.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ._validation import check_choice, check_fraction, check_positive
from .basis import GaussianRBF, grid_centers
from .controller import STRUCTURES, Controller
from .datasets import Demonstrations
from .energy import Energy
from .exceptions import ConfigError, NotVerifiedWarning
from .policy import StablePolicy
from .qp import Cuts, StageReport, constraint_generation
from .verify import VerificationReport, verify_policy
from .violations import descent_partners, grid_local_minima, spurious_minima
from .workspace import Grid, Workspace

__all__ = ["FitConfig", "FitResult", "fit", "fit_controller", "fit_energy"]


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
    energy_centers, controller_centers : int
        RBF centres per axis (a regular grid over the workspace).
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
        ``sigma = descent_margin * (median demo speed) / (median ||grad V|| on the demos)``;
        the controller must satisfy ``grad V . f <= -sigma ||grad V||^2``.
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
    verify_refine : int
        The independent verification grid is ``verify_refine`` times finer than ``eps``.
    verify_starts : int
        Rollouts from random starts in the constraint region for the verification.
    seed : int
        Seeds the verification's random starts.
    verbose : bool
        Progress bars and the loud warning on a failed verification.
    stability : bool
        ``False`` drops every stability constraint and the runtime projection: the
        same bases and objectives fitted by one unconstrained QP.  This is the
        *unconstrained baseline* (accuracy and time reference), never a policy to run
        on a robot; its verification is still run and reported.
    """

    eps: float | None = None
    padding: float = 0.2
    guard: float = 0.25
    energy_centers: int = 10
    energy_width: float = 1.0
    controller_centers: int = 10
    controller_width: float = 1.0
    controller_structure: str = "diagonal"
    alpha: float = 0.1
    beta: float = 1.0
    alpha_c: float = 0.1
    energy_margin: float = 0.05
    hessian_margin: float = 0.05
    descent_margin: float = 0.05
    approach_time: float = 0.1
    ridge: float = 1e-6
    refine: int = 2
    max_iter: int = 50
    verify_refine: int = 4
    verify_starts: int = 256
    seed: int = 0
    verbose: bool = True
    stability: bool = True

    def __post_init__(self) -> None:
        if self.eps is not None:
            check_positive(self.eps, "eps")
        for name in ("padding", "guard", "ridge"):
            check_positive(getattr(self, name), name, allow_zero=True)
        for name in ("energy_width", "controller_width", "beta", "approach_time", "energy_margin", "hessian_margin", "descent_margin"):
            check_positive(getattr(self, name), name)
        for name in ("energy_centers", "controller_centers", "refine", "max_iter", "verify_refine"):
            check_positive(getattr(self, name), name, integer=True)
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
    grid: Grid  # constraint grid over the region, goal-relative
    objective_points: torch.Tensor  # grid nodes inside the workspace, (N_o, n)
    near_points: torch.Tensor  # nearest demo point of each objective point, (N_o, n)
    near_speed: torch.Tensor  # speed at it, (N_o,)
    xi: torch.Tensor  # all demo points, (N_d, n)
    xi_dot: torch.Tensor  # their velocities, (N_d, n)
    length: float  # longest workspace side

    @classmethod
    def build(cls, demos: Demonstrations, config: FitConfig, workspace: Workspace | None) -> _Setup:
        if not isinstance(demos, Demonstrations):
            raise ConfigError(f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}")
        xi, xi_dot = demos.stacked()
        goal = demos.goal
        if workspace is None:
            workspace = Workspace.around(torch.cat([xi + goal, goal[None]]), config.padding)
        elif workspace.n != demos.n:
            raise ConfigError(f"workspace: expected dimension {demos.n} like the demonstrations, got {workspace.n}")
        length = float(workspace.size.max())
        eps = config.eps if config.eps is not None else length / 30
        if eps > length / 4:
            raise ConfigError(f"eps: expected at most a quarter of the workspace's longest side ({length / 4:.4g}), got {eps:.4g}")
        region = workspace.padded(config.guard)
        grid = region.grid(goal, eps)
        inside = workspace.contains(grid.points + goal)
        obj = grid.points[inside]
        idx = _nearest(obj, xi)
        return cls(demos, config, workspace, region, eps, grid, obj, xi[idx], xi_dot[idx].norm(dim=-1), xi, xi_dot, length)


def _nearest(points: torch.Tensor, reference: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """Index of the nearest row of ``reference`` for every row of ``points`` (eq. 11)."""
    return torch.cat([torch.cdist(p, reference).argmin(-1) for p in points.split(chunk)])


def _unit(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = v.norm(dim=-1, keepdim=True)
    ok = norm.squeeze(-1) > 1e-12 * max(1.0, float(norm.max()))
    return v / norm.clamp_min(1e-300), ok


def _quadratic(rows: list[tuple[torch.Tensor, torch.Tensor, float]], ridge: float) -> tuple[np.ndarray, np.ndarray]:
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
    c = setup.config
    lo, hi = setup.workspace.lower - setup.demos.goal, setup.workspace.upper - setup.demos.goal
    centers = grid_centers(lo, hi, c.energy_centers)
    spacing = float((hi - lo).max()) / max(c.energy_centers - 1, 1)
    return GaussianRBF(centers, c.energy_width * spacing)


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
        [(R_lp, torch.full((len(R_lp),), c.beta, dtype=torch.float64), c.alpha), (R_ld, torch.ones(len(R_ld), dtype=torch.float64), 1 - c.alpha)],
        c.ridge,
    )
    # V(0) = 0 (eq. 2) and grad V(0) = 0; the bowl weight stays positive.
    A = torch.cat([energy.value_features(zero), energy.grad_features(zero)[0]]).numpy()
    b = np.zeros(A.shape[0])
    lb = np.full(n_vars, -np.inf)
    lb[0] = 1e-3 / setup.length
    Phi = energy.value_features(setup.grid.points)  # (N_g, n_vars)
    H0 = energy.hessian_features(zero)[0]  # (n_vars, n, n)
    kappa = c.hessian_margin / setup.length
    delta = c.energy_margin * setup.eps
    fine = _LazyFine(setup, energy)
    report.feature_seconds = time.perf_counter() - t_start

    def find(theta: np.ndarray) -> Cuts:
        th = torch.from_numpy(theta.copy())
        energy.weights.copy_(th)
        if not c.stability:
            return Cuts.none(n_vars)
        # 1. the grid (Algorithm 2, vectorised)
        cuts = _grid_cuts(Phi, th, setup.grid, delta, "grid")
        if len(cuts):
            return cuts
        # 2. the goal is a strict minimum: lambda_min(Hess V(0)) >= kappa
        lam, vec = torch.linalg.eigh(torch.einsum("kij,k->ij", H0, th))
        if lam[0] < kappa * (1 - 1e-6):
            d = vec[:, 0]
            row = -torch.einsum("i,kij,j->k", d, H0, d)
            return Cuts(row[None].numpy(), np.array([-kappa]), "goal Hessian", 1)
        # 3. a finer grid, then 4. minima between the nodes
        cuts = _grid_cuts(fine.Phi(), th, fine.grid, delta / c.refine, "fine grid")
        if len(cuts):
            return cuts
        return _minima_cuts(energy, setup, fine.grid.eps / 2, delta / c.refine)

    theta = constraint_generation(P, q, find, report, A=A, b=b, lb=lb, max_iter=c.max_iter, verbose=c.verbose)
    energy.weights.copy_(torch.from_numpy(theta.copy()))
    report.total_seconds = time.perf_counter() - t_start
    return energy, report


class _LazyFine:
    """The ``refine``-times finer grid and its features, built on first use only."""

    def __init__(self, setup: _Setup, energy: Energy):
        self.setup, self.energy = setup, energy
        self.grid = setup.region.grid(setup.demos.goal, setup.eps / setup.config.refine)
        self._phi = None

    def Phi(self) -> torch.Tensor:
        if self._phi is None:
            self._phi = self.energy.value_features(self.grid.points)
        return self._phi


def _grid_cuts(Phi: torch.Tensor, theta: torch.Tensor, grid: Grid, delta: float, kind: str) -> Cuts:
    """Cuts ``V(partner) - V(node) <= -delta`` for every spurious discrete minimum."""
    values = Phi @ theta
    bad = grid_local_minima(values, grid).nonzero()[:, 0]
    if len(bad) == 0:
        return Cuts.none(Phi.shape[1])
    partner = descent_partners(values, grid, bad)
    keep = partner >= 0
    G = Phi[partner[keep]] - Phi[bad[keep]]
    return Cuts(G.numpy(), np.full(len(G), -delta), kind, len(bad))


def _minima_cuts(energy: Energy, setup: _Setup, step: float, delta: float) -> Cuts:
    """Cuts at the local minima of ``V`` between the nodes (cell certificate + Newton)."""
    bad = spurious_minima(energy, setup.grid.points, setup.eps)
    if len(bad) == 0:
        return Cuts.none(energy.n_vars)
    # partner: one step towards the goal along the dominant axis (the bowl satisfies it)
    j = bad.abs().argmax(-1)
    partner = bad.clone()
    partner[torch.arange(len(bad)), j] -= torch.sign(bad[torch.arange(len(bad)), j]) * 2 * step
    G = energy.value_features(partner) - energy.value_features(bad)
    return Cuts(G.numpy(), np.full(len(G), -delta), "between nodes", len(bad))


# --------------------------------------------------------------------------------------------
# stage 2: the controller
# --------------------------------------------------------------------------------------------
def _controller_stage(setup: _Setup, energy: Energy) -> tuple[Controller, float, StageReport]:
    c = setup.config
    t_start = time.perf_counter()
    report = StageReport("controller")
    lo, hi = setup.workspace.lower - setup.demos.goal, setup.workspace.upper - setup.demos.goal
    spacing = float((hi - lo).max()) / max(c.controller_centers - 1, 1)
    rbf = GaussianRBF(grid_centers(lo, hi, c.controller_centers), c.controller_width * spacing)
    ctrl = Controller(rbf, energy, c.controller_structure)
    n = setup.demos.n

    with torch.no_grad():
        gd = energy.grad(setup.xi)
        speed = setup.xi_dot.norm(dim=-1)
        moving = speed > 1e-9 * float(speed.max())
        sigma = c.descent_margin * float(speed[moving].median()) / float(gd[moving].norm(dim=-1).median().clamp_min(1e-12))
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
        [(F_o.reshape(-1, ctrl.n_vars), target_p.reshape(-1), c.alpha_c), (F_d.reshape(-1, ctrl.n_vars), setup.xi_dot.reshape(-1), 1 - c.alpha_c)],
        c.ridge,
    )
    P *= n  # per point, not per coordinate
    q *= n
    zero = torch.zeros(1, n, dtype=torch.float64)
    A = ctrl.features(zero)[0].numpy()  # f(0) = 0
    b = np.zeros(n)
    grad_tol = 1e-6 * float(gd.norm(dim=-1).median())
    coarse = _DescentRows(ctrl, energy, setup.grid.points, sigma, grad_tol)
    fine = None
    report.feature_seconds = time.perf_counter() - t_start

    def find(theta: np.ndarray) -> Cuts:
        nonlocal fine
        th = torch.from_numpy(theta.copy())
        if not c.stability:
            return Cuts.none(ctrl.n_vars)
        cuts = coarse.cuts(th, "grid")
        if len(cuts):
            return cuts
        if fine is None:
            fine = _DescentRows(ctrl, energy, setup.region.grid(setup.demos.goal, setup.eps / c.refine).points, sigma, grad_tol)
        return fine.cuts(th, "fine grid")

    theta = constraint_generation(P, q, find, report, A=A, b=b, max_iter=c.max_iter, verbose=c.verbose)
    ctrl.weights.copy_(torch.from_numpy(theta.copy()))
    report.total_seconds = time.perf_counter() - t_start
    return ctrl, sigma, report


class _DescentRows:
    """``grad V(x)^T F(x)`` at fixed points: ``grad V . f`` is then one matrix-vector product."""

    def __init__(self, ctrl: Controller, energy: Energy, points: torch.Tensor, sigma: float, grad_tol: float):
        g = energy.grad(points)
        self.margin = sigma * (g * g).sum(-1)
        keep = g.norm(dim=-1) > grad_tol
        self.rows = torch.cat([torch.einsum("pj,pjk->pk", g[k], ctrl.features(points[k], g[k])) for k in keep.nonzero()[:, 0].split(4096)])
        self.margin = self.margin[keep]

    def cuts(self, theta: torch.Tensor, kind: str) -> Cuts:
        bad = (self.rows @ theta + self.margin > 0).nonzero()[:, 0]
        if len(bad) == 0:
            return Cuts.none(self.rows.shape[1])
        return Cuts(self.rows[bad].numpy(), (-self.margin[bad]).numpy(), kind, len(bad))


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
def fit_energy(demos: Demonstrations, config: FitConfig | None = None, workspace: Workspace | None = None) -> tuple[Energy, StageReport]:
    """Learn ``V`` (paper §III-B): eqs. 11-14 under eqs. 2-4 by Algorithms 1 and 2.

    Parameters
    ----------
    demos : Demonstrations
    config : FitConfig, optional
    workspace : Workspace, optional
        Default: the demonstrations' bounding box padded by ``config.padding``.

    Returns
    -------
    energy : Energy
        Goal-relative.
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        return _energy_stage(_Setup.build(demos, config, workspace))


def fit_controller(
    demos: Demonstrations, energy: Energy, config: FitConfig | None = None, workspace: Workspace | None = None
) -> tuple[Controller, float, StageReport]:
    """Learn ``f`` (paper §III-C): eqs. 16-19 under eq. 5 by Algorithms 1 and 3.

    Returns
    -------
    controller : Controller
    sigma : float
        The descent rate it was trained to (``grad V . f <= -sigma ||grad V||^2``).
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        return _controller_stage(_Setup.build(demos, config, workspace), energy)


def fit(demos: Demonstrations, config: FitConfig | None = None, workspace: Workspace | None = None, **overrides) -> FitResult:
    """Learn a stable policy from demonstrations: energy, controller, verification.

    Parameters
    ----------
    demos : Demonstrations
        E.g. from :func:`lsdtorch.datasets.load_lasa`.
    config : FitConfig, optional
        Defaults serve LASA; keyword ``overrides`` replace single fields
        (``fit(demos, eps=2.0)``).
    workspace : Workspace, optional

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
            raise ConfigError(f"overrides: unknown FitConfig fields {sorted(unknown)}; valid: {sorted(FitConfig.__dataclass_fields__)}")
        config = FitConfig(**{**config.to_dict(), **overrides})
    t0 = time.perf_counter()
    with torch.no_grad():
        setup = _Setup.build(demos, config, workspace)
        energy, e_report = _energy_stage(setup)
        ctrl, sigma, c_report = _controller_stage(setup, energy)
    seconds = time.perf_counter() - t0
    speeds = setup.xi_dot.norm(dim=-1)
    dts = torch.cat(demos.dts())
    policy = StablePolicy(
        energy,
        ctrl,
        demos.goal,
        setup.workspace.as_tensor(),
        sigma=sigma,
        escape_speed=float(speeds.median()) or 1.0,
        dt=float(dts.median()),
        region=setup.region.as_tensor(),
        project=config.stability,
    )
    verification = verify_policy(
        policy,
        refine=config.verify_refine,
        eps=setup.eps,
        n_starts=config.verify_starts,
        seed=config.seed,
        horizon=float(max(t[-1] for t in demos.times)),
    )
    result = FitResult(policy, e_report, c_report, verification, config, seconds)
    if not result.verified and config.stability:
        msg = "lsdtorch.fit: the policy is NOT verified:\n" + result.summary()
        warnings.warn(msg, NotVerifiedWarning, stacklevel=2)
    return result

