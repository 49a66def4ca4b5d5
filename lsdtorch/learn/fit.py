"""``fit``: both stages, then the independent verification, in one call.

Everything trains in float64.  The stages are :mod:`lsdtorch.learn.energy_stage` (paper
§III-B) and :mod:`lsdtorch.learn.controller_stage` (§III-C); the verification is
:func:`lsdtorch.check.verify_policy`.
"""

from __future__ import annotations

import functools
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .._validation import budget
from ..check.verify import VerificationReport, verify_policy
from ..check.workspace import Workspace
from ..datasets import Demonstrations, via_indices
from ..exceptions import ConfigError, DataError, NotVerifiedWarning, QPSolveError
from ..models.controller import Controller
from ..models.energy import Energy
from ..models.frame import Frame
from ..models.policy import FitRecord, StablePolicy
from ..obstacles import ObstacleBarrier, Obstacles
from .config import FitConfig
from .controller_stage import fit_controller_stage
from .energy_stage import EnergyStage, fit_energy_stage
from .frame import (
    candidate_frames,
    canonical_demonstrations,
    canonical_frame,
    canonical_obstacles,
)
from .problem import Problem, obstacle_infeasibility
from .qp import Cuts, StageReport, best_of
from .refine import RefineReport, refine_policy

__all__ = ["FitResult", "fit", "fit_controller", "fit_energy"]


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
        Learning: wall time of both stages and the refinement (without the verification).
    verify_seconds : float
        The independent verification's wall time (a user waits for both:
        :attr:`total_seconds`).
    refinement : RefineReport or None
        What the trajectory-level refinement did (``refinement.iterations`` /
        ``refine_energy``), or ``None`` when it was off.
    notes : list of str
        What the fit noticed about the data that the user may want to act on (e.g.
        demonstrations that leave their goal before reaching it: :func:`~lsdtorch.fit_chain`).
    """

    policy: StablePolicy
    energy: StageReport
    controller: StageReport
    verification: VerificationReport
    config: FitConfig
    seconds: float = 0.0
    refinement: RefineReport | None = None
    notes: list[str] = field(default_factory=list)
    stages_converged: bool = field(init=False)

    def __post_init__(self) -> None:
        self.stages_converged = self.energy.converged and self.controller.converged

    @property
    def verify_seconds(self) -> float:
        """Wall time of the verification (every check it ran, a fallback's included)."""
        return float(self.verification.seconds)

    @property
    def total_seconds(self) -> float:
        """Learning and verification: the time to a verified policy."""
        return self.seconds + self.verify_seconds

    @property
    def verified(self) -> bool:
        """Both stages converged and the independent verification passed."""
        return self.stages_converged and self.verification.verified

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            self.energy.summary(),
            self.controller.summary(),
            *([self.refinement.summary()] if self.refinement is not None else []),
            f"learning: {self.seconds:.2f} s, verification: {self.verify_seconds:.2f} s, "
            f"total {self.total_seconds:.2f} s",
            self.verification.summary(),
            *(f"note: {n}" for n in self.notes),
            f"VERIFIED: {'yes' if self.verified else 'NO'}",
        ]
        return "\n".join(lines)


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
        Data coordinates.  Default: the demonstrations' bounding box (in the canonical
        frame) padded by ``config.grid.padding``.
    obstacles : Obstacles, optional
        Polygons in data coordinates (see :func:`fit`).

    Returns
    -------
    energy : Energy
        On canonical states ``z = frame.to_canonical(x)``, ``frame = canonical_frame(demos, config.axes)``
        (:func:`lsdtorch.learn.frame.canonical_frame`).
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        problem, _ = _canonical_problem(demos, config, workspace, obstacles)
        return fit_energy_stage(problem)


def fit_controller(
    demos: Demonstrations,
    energy: Energy,
    config: FitConfig | None = None,
    workspace: Workspace | None = None,
    obstacles: Obstacles | None = None,
) -> tuple[Controller, float, float, StageReport]:
    """Learn ``f`` (paper §III-C): eqs. 16-19 under eq. 5 (and 7) by Algorithms 1 and 3.

    ``energy`` on canonical states as :func:`fit_energy` returns it; ``workspace`` and
    ``obstacles`` (data coordinates, optional) as in :func:`fit`.

    Returns
    -------
    controller : Controller
        On canonical states.
    sigma, cap : float
        The descent margin it was trained to:
        ``grad V . f <= -sigma ||grad V|| min(||grad V||, cap)`` (``controller.descent_margin``).
    report : StageReport
    """
    config = config or FitConfig()
    with torch.no_grad():
        problem, _ = _canonical_problem(demos, config, workspace, obstacles)
        return fit_controller_stage(problem, energy)


def _budgeted(fn):
    """Run ``fn(demos, config, ..., **overrides)`` under its config's ``memory_budget``."""

    @functools.wraps(fn)
    def wrapper(demos, config=None, *args, **overrides):
        gb = overrides.get("memory_budget", getattr(config, "memory_budget", None))
        with budget(gb if isinstance(gb, int | float) and not isinstance(gb, bool) else None):
            return fn(demos, config, *args, **overrides)

    return wrapper


@_budgeted
def fit(
    demos: Demonstrations,
    config: FitConfig | None = None,
    workspace: Workspace | None = None,
    obstacles: Obstacles | None = None,
    **overrides,
) -> FitResult:
    """Learn a stable policy from demonstrations: energy, controller, verification.

    The fit runs in the demonstrations' canonical frame (:mod:`lsdtorch.learn.frame`:
    goal at the origin, unit data scale and duration, principal axes), so data in any
    units, translated or rotated, give the same policy up to that transform; the policy
    takes and returns data coordinates.

    Parameters
    ----------
    demos : Demonstrations
        E.g. from :func:`lsdtorch.datasets.load_lasa`.
    config : FitConfig, optional
        Defaults serve LASA; keyword ``overrides`` replace settings
        (:meth:`FitConfig.with_overrides`): a section's fields as a dict
        (``fit(demos, grid={"eps": 2.0})``) or a top-level one (``fit(demos, seed=1)``).
    workspace : Workspace or tensor (2, n) or (lower, upper), optional
        Data coordinates; default: the demonstrations' bounding box (canonical axes)
        padded by ``config.grid.padding``.  It must contain every demonstration point and
        the goal (else :class:`~lsdtorch.exceptions.DataError`).
    obstacles : Obstacles, optional
        Polygons in data coordinates (2-D only).  The feasible set excludes their
        interiors; eq. (6) ``grad V . N < 0`` and eq. (7) ``f . N > 0`` are enforced on
        boundary samples by constraint generation; the policy carries them in its
        canonical frame (``policy.obstacles``, moving with the goal) with a runtime
        barrier (``policy.barrier``, ``docs/obstacles.md``).  Raises :class:`~lsdtorch.exceptions.DataError`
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
    config, workspace = _check_fit_args(demos, config, workspace, obstacles)
    if overrides:
        config = config.with_overrides(overrides)
    t0 = time.perf_counter()
    with torch.no_grad():
        problem, frame, energy, e_report = _best_energy(demos, config, workspace, obstacles)
        ctrl, sigma, cap, c_report = fit_controller_stage(problem, energy)
        policy = stable_policy(problem, frame, energy, ctrl, sigma, cap)
        refinement = None
        plain = (policy, e_report, c_report)  # refine_policy leaves it as it was
        if config.refinement.on(demos.n, obstacles is not None) and isinstance(
            policy.base, Controller
        ):
            policy, e_report, c_report, refinement = refine_policy(
                problem, frame, policy, e_report, c_report, stable_policy
            )
    seconds = time.perf_counter() - t0
    search = config.verification.search
    search = problem.search if search == "auto" else search  # "auto": the fit's own

    def verify(policy):
        return verify_policy(
            policy,
            subdivision=config.verification.subdivision,
            eps=problem.eps * float(frame.length),
            n_starts=config.verification.starts,
            seed=config.seed,
            horizon=float(max(t[-1] for t in demos.times)),
            search=search,
            coarse=config.grid.coarse,
            verbose=config.verbose,
        )

    verification = verify(policy)
    if refinement is not None and refinement.kept and not verification.verified:
        # the refinement keeps the certificate by construction, but not every check (a
        # slower arrival): a verified plain fit beats an unverified refined one
        fallback = verify(plain[0])
        fallback.seconds += verification.seconds  # the user waited for both
        if fallback.verified:
            failed = "; ".join(verification.failures())
            policy, e_report, c_report = plain
            verification = fallback
            refinement.kept = False
            refinement.message = (
                f"the refined policy failed the verification ({failed}); kept the plain fit, "
                "which passes it"
            )
    if demos.target_offset is not None:  # re-targeting: goal = target + offset
        policy.target_offset = demos.target_offset
    result = FitResult(
        policy, e_report, c_report, verification, config, seconds, refinement, _notes(demos)
    )
    if not result.verified and config.stability:
        msg = "lsdtorch.fit: the policy is NOT verified:\n" + result.summary()
        warnings.warn(msg, NotVerifiedWarning, stacklevel=2)
    return result


def _notes(demos: Demonstrations) -> list[str]:
    """What the data says about the fit: demonstrations that move away from their goal."""
    indices, _ = via_indices(demos)
    if not indices[0]:
        return []
    return [
        f"the demonstrations move away from their goal before approaching it ({len(indices[0]) + 1} "
        "legs, lsdtorch.datasets.via_indices): one policy's energy only falls towards the "
        "goal, so from their starts it reaches the goal by another path; lsdtorch.fit_chain "
        "fits one verified policy per leg and follows them"
    ]


def _best_energy(demos, config, workspace, obstacles):
    """Stage 1 in each of the :func:`~lsdtorch.learn.frame.candidate_frames`; the one whose
    certified energy has the lowest objective (eq. 14) wins.  Returns its problem, frame,
    energy and report (the report's seconds count every candidate).

    The candidates' constraint generations run side by side, best-first
    (:func:`~lsdtorch.learn.qp.best_of`): a candidate whose objective passes a certified
    one's stops there, since further cuts could only raise it -- most losers stop within
    a few cheap grid iterations, before the certificate's cell search.  The turned frame
    comes first (it wins on 22 of the 30 LASA motions; it also wins a tie).  With RBF
    centres along the data (``centers="data"``, the default beyond 2-D) there is no grid
    of centres whose orientation matters: the principal frame alone."""
    t0 = time.perf_counter()
    frames = list(reversed(candidate_frames(demos, config.axes)))
    if config.bases.resolved(demos.n) == "data":  # centres along the data: no grid to turn
        frames = frames[-1:]
    problems = [_canonical_problem(demos, config, workspace, obstacles, f)[0] for f in frames]
    labels = ["turned frame", "principal frame"] if len(frames) > 1 else [""]
    stages = [EnergyStage(p, label) for p, label in zip(problems, labels, strict=True)]
    try:
        with obstacle_infeasibility(problems[0], "energy", "eq. (6)"):
            k = best_of([s.run for s in stages])
    except QPSolveError as e:
        if e.conflicts is None or obstacles is not None:  # the bowl breaks eq. (6)
            raise
        k = 0
        energy, report = bowl_energy(stages[k], e)
    else:
        energy, report = stages[k].finish()
    report.total_seconds = time.perf_counter() - t0
    return problems[k], frames[k], energy, report


def bowl_energy(stage: EnergyStage, error: QPSolveError) -> tuple[Energy, StageReport]:
    """The recovery of an energy stage whose QP has no solution: the quadratic bowl
    ``V = w_0 |z|^2`` (every RBF weight 0), which has no critical point but the goal, with
    the bowl weight that minimises the stage's objective alone (at least its bound).
    The stage's search re-checks it; the report names the rows that conflicted."""
    run, energy = stage.run, stage.energy
    theta = np.zeros(len(run.q))
    bound = -np.inf if run.lb is None else float(run.lb[0])
    theta[0] = max(bound, -float(run.q[0]) / float(run.P[0, 0]))
    run.close()
    energy.weights.copy_(torch.from_numpy(theta))
    report = stage.report
    left = stage.search(theta)
    report.converged = len(left) == 0
    report.objective = float(0.5 * theta @ run.P @ theta + run.q @ theta)
    report.rows = Cuts.none(len(theta))
    report.evaluations = sum(stage.search.stats.values())
    conflicts = "; ".join(f"{n} {k} rows" for k, n, _ in error.conflicts or []) or "none found"
    report.recovery = (
        f"the QP had no solution (conflicting rows: {conflicts}); fell back to the quadratic "
        f"bowl V = {theta[0]:.4g} |z|^2"
    )
    report.message = (
        "recovered: quadratic bowl"
        if report.converged
        else (f"the quadratic bowl fails the energy search ({len(left)} {left.kind} rows)")
    )
    return energy, report


def _canonical_problem(
    demos: Demonstrations,
    config: FitConfig,
    workspace: Workspace | None,
    obstacles,
    frame: Frame | None = None,
) -> tuple[Problem, Frame]:
    """The fit's :class:`Problem` in ``frame`` (default: the canonical frame of ``demos``)."""
    if not isinstance(demos, Demonstrations):
        raise ConfigError(
            f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}"
        )
    frame = canonical_frame(demos, config.axes) if frame is None else frame
    if workspace is not None:
        if not isinstance(workspace, Workspace):
            raise ConfigError(
                f"workspace: expected lsdtorch.Workspace or None, got {type(workspace).__name__}"
            )
        if workspace.n != demos.n:
            raise ConfigError(
                f"workspace: expected dimension {demos.n} like the demonstrations, got {workspace.n}"
            )
        box = frame.box_to_canonical(workspace.as_tensor())
        workspace = Workspace(box[0], box[1])
    if obstacles is not None and isinstance(obstacles, Obstacles) and obstacles.n_polygons:
        if demos.n != 2:
            raise DataError(
                f"obstacles: polygonal obstacles live in the plane, expected 2-D "
                f"demonstrations, got n={demos.n}"
            )
        obstacles = canonical_obstacles(obstacles, frame)
    problem = Problem.build(
        canonical_demonstrations(demos, frame), config, workspace, obstacles, float(frame.length)
    )
    return problem, frame


def stable_policy(
    problem: Problem, frame: Frame, energy: Energy, ctrl: Controller, sigma: float, cap: float
) -> StablePolicy:
    """The fitted policy: the stages' energy and controller under the descent law of ``config.law``.

    In the canonical frame: the escape at the median demonstration speed, the descent
    floor, the rate ``gamma = config.law.rate`` (per median duration), the speed bound
    ``config.law.speed_bound`` times the fastest demonstration speed, and descent in discrete
    time at the median demonstration step (the law's local step bound).
    """
    config, law = problem.config, problem.config.law
    speeds = problem.xi_dot.norm(dim=-1)
    dt = float(torch.cat(problem.demos.dts()).median())  # canonical
    T = float(frame.time)
    escape_speed = float(speeds.median()) or 1.0
    barrier = None
    if problem.obstacles is not None:
        step = law.barrier_step / T if law.barrier_step else 2 * dt
        barrier = ObstacleBarrier(problem.obstacles, step)
    stable = config.stability
    policy = StablePolicy(
        energy,
        ctrl,
        workspace=problem.workspace.as_tensor(),
        region=problem.region.as_tensor(),
        frame=frame,
        sigma=sigma,
        descent_cap=cap,
        escape_speed=escape_speed,
        min_descent_speed=law.descent_floor * escape_speed
        if law.descent_floor > 0 and stable
        else None,
        rate=law.rate if stable else 0.0,
        max_speed=law.speed_bound * float(speeds.max()) if stable else None,
        dt=dt * T if stable else None,
        barrier=barrier,
        project=stable,
        # `lsdtorch verify` re-checks at the fit's spacing, search and certificate
        fit_record=FitRecord(
            problem.eps * float(frame.length), problem.search, problem.certificate
        ),
    )
    return policy


def _check_fit_args(demos, config, workspace, obstacles) -> tuple[FitConfig, Workspace | None]:
    """:func:`fit`'s arguments, validated: ``(config, workspace)`` with the defaults filled in."""
    if not isinstance(demos, Demonstrations):
        raise ConfigError(
            f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}"
        )
    if config is None:
        config = FitConfig()
    elif not isinstance(config, FitConfig):
        raise ConfigError(
            f"config: expected a FitConfig (FitConfig(**fields)) or None, got {type(config).__name__}"
            + (
                " (pass its fields as keywords: fit(demos, **config))"
                if isinstance(config, dict)
                else ""
            )
        )
    if obstacles is not None and not isinstance(obstacles, Obstacles):
        raise ConfigError(
            f"obstacles: expected lsdtorch Obstacles (e.g. load_obstacles(path)) or None, "
            f"got {type(obstacles).__name__}"
        )
    if workspace is None:
        return config, None
    if not isinstance(workspace, Workspace):
        if isinstance(workspace, torch.Tensor | tuple | list) and len(workspace) == 2:
            workspace = Workspace(workspace[0], workspace[1])
        else:
            raise ConfigError(
                f"workspace: expected lsdtorch.Workspace, a (2, n) tensor or (lower, upper), "
                f"got {type(workspace).__name__}"
            )
    if workspace.n != demos.n:
        raise ConfigError(
            f"workspace: expected dimension {demos.n} like the demonstrations, got {workspace.n}"
        )
    points = torch.cat([torch.cat(demos.positions), torch.zeros(1, demos.n)]) + demos.goal
    slack = 1e-9 * float(workspace.size.max())
    inside = ((points >= workspace.lower - slack) & (points <= workspace.upper + slack)).all(-1)
    if not inside.all():
        lo, hi = points.min(0).values.tolist(), points.max(0).values.tolist()
        raise DataError(
            f"workspace: expected a box that contains every demonstration point and the goal "
            f"(their bounding box: lower={[round(v, 6) for v in lo]}, upper={[round(v, 6) for v in hi]}), "
            f"got {workspace!r}, which excludes {int((~inside).sum())} of {len(points)} points"
        )
    return config, workspace
