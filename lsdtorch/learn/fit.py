"""``fit``: both stages, then the independent verification, in one call.

Everything trains in float64.  The stages are :mod:`lsdtorch.learn.energy_stage` (paper
§III-B) and :mod:`lsdtorch.learn.controller_stage` (§III-C); the verification is
:func:`lsdtorch.check.verify_policy`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import torch

from ..check.verify import VerificationReport, verify_policy
from ..check.workspace import Workspace
from ..datasets import Demonstrations
from ..exceptions import ConfigError, NotVerifiedWarning
from ..models.controller import Controller
from ..models.energy import Energy
from ..models.policy import StablePolicy
from ..obstacles import ObstacleBarrier, Obstacles
from .config import FitConfig
from .controller_stage import fit_controller_stage
from .energy_stage import fit_energy_stage
from .problem import Problem
from .qp import StageReport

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
        return fit_energy_stage(Problem.build(demos, config, workspace, obstacles))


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
        return fit_controller_stage(Problem.build(demos, config, workspace, obstacles), energy)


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
        problem = Problem.build(demos, config, workspace, obstacles)
        energy, e_report = fit_energy_stage(problem)
        ctrl, sigma, cap, c_report = fit_controller_stage(problem, energy)
    seconds = time.perf_counter() - t0
    speeds = problem.xi_dot.norm(dim=-1)
    dts = torch.cat(demos.dts())
    barrier = None
    if problem.obstacles is not None:
        barrier = ObstacleBarrier(problem.obstacles, config.barrier_step or 2 * float(dts.median()))
    escape_speed = float(speeds.median()) or 1.0
    policy = StablePolicy(
        energy,
        ctrl,
        demos.goal,
        problem.workspace.as_tensor(),
        sigma=sigma,
        descent_cap=cap,
        escape_speed=escape_speed,
        min_descent_speed=config.descent_floor * escape_speed
        if config.descent_floor > 0 and config.stability
        else None,
        dt=float(dts.median()),
        region=problem.region.as_tensor(),
        barrier=barrier,
        project=config.stability,
    )
    verification = verify_policy(
        policy,
        refine=config.verify_refine,
        eps=problem.eps,
        n_starts=config.verify_starts,
        seed=config.seed,
        horizon=float(max(t[-1] for t in demos.times)),
        search=problem.search if config.verify_search == "auto" else config.verify_search,
        coarse=config.coarse,
    )
    result = FitResult(policy, e_report, c_report, verification, config, seconds)
    policy.grid_eps = problem.eps  # lets `lsdtorch verify` re-check at the training resolution
    policy.search = problem.search  # ... with the same kind of search
    if not result.verified and config.stability:
        msg = "lsdtorch.fit: the policy is NOT verified:\n" + result.summary()
        warnings.warn(msg, NotVerifiedWarning, stacklevel=2)
    return result
