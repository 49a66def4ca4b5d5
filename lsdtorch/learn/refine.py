"""Trajectory-level refinement: the swept error area through differentiable rollouts, the certificate kept.

The two stages fit *velocities* (eqs. 14 and 19); what the benchmark scores is the
*trajectory* (the SEA, :mod:`lsdtorch.check.metrics`).  This stage optimises the SEA
itself, on a coarser time grid, through batched differentiable rollouts of the stabilised
policy -- the real :class:`~lsdtorch.models.Energy`, :class:`~lsdtorch.models.Controller`
and :class:`~lsdtorch.models.DescentLaw` modules under autograd, the runtime projection
applied at every step -- and keeps every guarantee of the fit:

* **controller** (``refinement.iterations`` SQP iterations): the weights move only in the
  null space of ``d f(0) / d theta`` (so ``f(0) = 0`` exactly), each step is a QP
  (a damped BFGS model of the trajectory loss, started from the stage-2 objective's
  Hessian) under every stage-2 row, with the stage's violation search re-run by
  constraint generation (:func:`~lsdtorch.learn.qp.constraint_generation`, PIQP), and a
  batched line search between the last iterate and the QP's solution (a segment between
  two points that meet every linear row);
* **energy** (``refinement.energy_steps`` steps, before the controller): ``V`` is linear
  in its weights, so the stage-1 cuts are linear rows; each step is a QP on the
  trajectory loss's gradient (with the controller weights held) under the stage-1 cut
  set, the origin equalities and the bowl bound, with the stage-1 violation search
  re-run by constraint generation after the step -- so no spurious minimum appears --
  and then the controller re-solved by stage 2 on the new energy;
* the best iterate so far at each third of the controller SQP (:data:`SEA_CHECKS`) is
  scored on the benchmark's own metric, the swept error area of full-resolution Euler
  reproductions (:func:`~lsdtorch.check.metrics.score`), and the lowest is compared
  with the plain fit's: the loss lives on a coarser time grid, and where it misleads
  (late in the SQP, or at all) an earlier iterate or the plain fit is kept;
  :func:`~lsdtorch.fit` verifies the result like any fit.

The loss (:class:`TrajectoryLoss`): the demonstrations in the fit's canonical frame,
every ``refinement.stride``-th point (the time grid coarsened), all of them in one batch;
from each start, Heun steps (explicit trapezoid, two velocity evaluations) over the
coarse grid, ``z' = z + h/2 (v(z) + v(z + h v(z)))``; and the SEA of those points
against the kept demonstration points, with the benchmark's own quadrilateral areas
(:func:`~lsdtorch.check.metrics.quad_areas`: shoelace, bow-ties as two lobes); mean over
the demonstrations.  With ``refinement.start_offset`` (default 0.5) each demonstration
is also rolled out from two starts beside its own (that fraction of the way towards and
away from the nearest other start), against its own points: the field is refined to
bring new starts onto the demonstrated path, not to retrace the demonstrations.  The benchmark integrates with Euler at every demonstration point;
Heun on the coarse grid follows that trajectory far more closely than Euler on the same
grid (LASA GShape, stride 16 vs Euler at stride 8: largest position error 0.9 vs 6.6 mm
at about the same cost), so the loss tracks the score (GShape plain fit: loss 266.6,
SEA 271.9 mm²; the earlier triangle-split surrogate read 403 there).

The gradients (:meth:`Rollouts.gradient`): the rollout runs with no graph and keeps the
states it evaluated the velocity at; the adjoint of the Heun steps then needs the
velocity's Jacobians there, and one vector-Jacobian product for the weights -- the gradient
of backpropagating through every step, without a backward pass through hundreds of small
steps, and only for the candidate the line search takes.  The runs come from the compiled
map of :mod:`lsdtorch.models.fused` (the same numbers up to rounding, an order of
magnitude faster; any policy it does not support runs the modules); every derivative --
the Jacobians, the weights' product -- from the modules under autograd, one batched
evaluation at all the states, so no derivative of the map is written by hand.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch

from .._progress import progress
from .._validation import check_choice, check_positive
from ..check.metrics import quad_areas
from ..datasets import Demonstrations
from ..exceptions import ConfigError, QPSolveError, ShapeError
from ..models.controller import Controller
from ..models.energy import Energy
from ..models.frame import Frame
from ..models.policy import StablePolicy
from .controller_stage import ControllerSearch, controller_objective, fit_controller_stage
from .energy_stage import EnergySearch, energy_objective, origin_constraints
from .problem import Problem
from .qp import Cuts, StageReport, constraint_generation

__all__ = [
    "RefineReport",
    "Rollouts",
    "TrajectoryLoss",
    "choose_length",
    "energy_qp_step",
    "held_out_schedule",
    "refine_policy",
    "swept_areas",
    "velocity",
]

#: Integration schemes of :class:`TrajectoryLoss`.
SCHEMES = ("heun", "euler")

#: Line-search steps tried together (one batched rollout) along the QP's step.
LINE_STEPS = (1.0, 0.5, 0.25, 0.1, 0.03)

#: Factors on the energy model's curvature tried in turn (shorter steps) until a step
#: lowers the loss.  The model's own step (factor 1) is too long: on 16 LASA motions 1 and
#: 4 lowered the loss on 3, 16 on 9 more; 16 then 64 lower it on 14 (each try is a
#: constraint generation with the energy certificate, a sixth of the refinement's time).
ENERGY_DAMPING = (16.0, 64.0)

#: Growth of the model's curvature when no step lowers the loss.
DAMPING_GROWTH = 4.0

#: The controller SQP's best iterate so far at each of this many equal parts of its
#: iterations is scored on the benchmark's metric (full-resolution SEA), and the lowest
#: kept: the coarse-grid loss and the SEA can part ways late in the SQP.
SEA_CHECKS = 3

#: The controller SQP's QPs keep the stage rows nearest to active, at most this many
#: times the number of variables (PIQP's time grows with the rows; the rest are slack,
#: and the stage search finds any the step would break): LASA, 20 iterations, 0.5 against
#: 1: 51.0 against 56.3 s in all, 76.7 against 77.5 mm² (another rounding path).
KEPT_ROWS = 0.5

#: The model's curvature is halved after a full step that was the best of the line
#: search (longer steps next time), doubled after the shortest (a trust-region rule).
STEP_ADAPT = 2.0


@dataclass
class RefineReport:
    """What :func:`refine_policy` did.

    Attributes
    ----------
    loss_before, loss_after : float
        The trajectory loss (data units squared, mean over its rollouts: the
        demonstrations' starts and the offset starts, ``refinement.start_offset``) of the
        plain fit and of the kept iterate.
    sea_before, sea_refined : float
        The swept error area (data units squared, mean over demonstrations, the
        benchmark's metric) of the plain fit and of the refined iterate.
    kept : bool
        Whether the refined iterate was kept (its SEA below the plain fit's); else the
        plain fit is the result.
    iterations : int
        Controller SQP iterations.
    accepted : int
        Controller steps that lowered the loss.
    energy_steps, energy_accepted : int
        Energy QP steps tried and kept.
    rollouts : int
        Batched rollouts and their gradients (one per loss, line-search batch, gradient or
        full-resolution score).
    rollout_seconds, qp_seconds, search_seconds, stage_seconds, total_seconds : float
        Time in rollouts (and their gradients), in PIQP, in the violation searches, in
        stage-2 re-solves (after an energy step) and in all.
    history : list of float
        The loss after each iteration (data units squared).
    sea_checked : list of float
        The swept error area of each iterate scored at full resolution (the controller
        SQP's best so far at each of :data:`SEA_CHECKS` parts of its iterations; data
        units squared): ``sea_refined`` is the lowest.
    held_out : list of dict
        The held-out selection (:func:`held_out_schedule`), one entry per fold: the
        demonstrations held out (``held_out``), the plain fit's SEA on them
        (``sea_plain``, data units squared) and ``ratio``, their SEA over the plain fit's
        for the plain fit, after the energy steps and after each controller iteration
        (``demonstrations``: the same, one curve per held-out demonstration).
    held_out_ratio : float
        The mean held-out ratio of the length chosen (``nan`` without the selection).
    held_out_message : str
        What the selection chose, in words.
    message : str
    """

    loss_before: float = math.nan
    loss_after: float = math.nan
    sea_before: float = math.nan
    sea_refined: float = math.nan
    kept: bool = False
    iterations: int = 0
    accepted: int = 0
    energy_steps: int = 0
    energy_accepted: int = 0
    rollouts: int = 0
    rollout_seconds: float = 0.0
    qp_seconds: float = 0.0
    search_seconds: float = 0.0
    stage_seconds: float = 0.0
    total_seconds: float = 0.0
    history: list[float] = field(default_factory=list)
    sea_checked: list[float] = field(default_factory=list)
    held_out: list[dict] = field(default_factory=list)
    held_out_ratio: float = math.nan
    held_out_message: str = ""
    message: str = ""

    def summary(self) -> str:
        """One line for logs."""
        if self.held_out_message and not self.kept and self.iterations == 0:
            return (
                f"refine: SEA {self.sea_before:.4g} (plain fit kept: {self.held_out_message}); "
                f"{self.rollouts} rollouts, total {self.total_seconds:.2f} s"
            )
        return (
            f"refine: loss {self.loss_before:.4g} -> {self.loss_after:.4g}, "
            f"SEA {self.sea_before:.4g} -> {self.sea_refined:.4g} "
            f"({'refined kept' if self.kept else 'plain fit kept'}), "
            f"{self.iterations} controller iterations ({self.accepted} kept), "
            f"{self.energy_steps} energy steps ({self.energy_accepted} kept), {self.rollouts} rollouts; "
            f"rollouts {self.rollout_seconds:.2f} s, QP {self.qp_seconds:.2f} s, "
            f"search {self.search_seconds:.2f} s, stage 2 {self.stage_seconds:.2f} s, "
            f"total {self.total_seconds:.2f} s"
            + (f"; held-out selection: {self.held_out_message}" if self.held_out_message else "")
        )

    def _absorb(self, other: RefineReport) -> None:
        """Count another refinement's rollouts and time as this one's (a held-out fold's)."""
        self.rollouts += other.rollouts
        self.rollout_seconds += other.rollout_seconds
        self.qp_seconds += other.qp_seconds
        self.search_seconds += other.search_seconds
        self.stage_seconds += other.stage_seconds

    def _add(self, rep: StageReport) -> None:
        self.qp_seconds += rep.qp_seconds
        self.search_seconds += rep.search_seconds


class TrajectoryLoss:
    """The swept error area of coarse-grid reproductions, on canonical demonstrations (module docstring).

    Parameters
    ----------
    demos : Demonstrations
        In the policy's canonical frame (``Problem.demos``; goal at the origin).
    stride : int
        Keep every ``stride``-th point of each demonstration (and its last).
    scheme : {"heun", "euler"}
        The integration steps: Heun (the loss, module docstring) or explicit Euler
        (with ``stride=1``, the benchmark's own reproduction: :func:`swept_areas`).
    start_offset : float
        ``0``: one rollout per demonstration, from its start.  Else two more per
        demonstration (rows ``n_demos`` to ``3 n_demos``), from its start moved this
        fraction of the way towards and away from the nearest other demonstration's
        start, scored against its own points (``refinement.start_offset``; nothing to add
        with one demonstration).

    Attributes
    ----------
    xi : torch.Tensor, shape (rows, n_steps, n)
        The kept points, padded by repeating the last (demonstrations of unequal length);
        ``xi[:, 0]`` the starts.  ``rows``: ``n_demos``, or ``3 n_demos`` with offset starts.
    dt : torch.Tensor, shape (rows, n_steps - 1)
        Their time steps, 0 on the padding (the state stays put there).
    mask : torch.Tensor, shape (rows, n_steps - 1)
        1 on real steps, 0 on the padding.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.datasets import Demonstrations
    >>> t = torch.linspace(0, 1, 41, dtype=torch.float64)
    >>> demos = Demonstrations([torch.stack([1 - t, (1 - t) ** 2], -1)], dt=0.025)
    >>> loss = TrajectoryLoss(demos, stride=4)
    >>> tuple(loss.xi.shape), float(loss.areas(loss.xi).sum())
    ((1, 11, 2), 0.0)
    """

    def __init__(
        self,
        demos: Demonstrations,
        stride: int = 16,
        scheme: str = "heun",
        start_offset: float = 0.0,
    ):
        if not isinstance(demos, Demonstrations):
            raise ConfigError(
                f"demos: expected lsdtorch.datasets.Demonstrations, got {type(demos).__name__}"
            )
        check_positive(stride, "stride", integer=True)
        check_choice(scheme, "scheme", SCHEMES)
        check_positive(start_offset, "start_offset", allow_zero=True)
        self.scheme = scheme
        pts, steps = [], []
        for p, t in zip(demos.positions, demos.times, strict=True):
            idx = torch.arange(0, len(p), stride)
            if int(idx[-1]) != len(p) - 1:
                idx = torch.cat([idx, torch.tensor([len(p) - 1])])
            pts.append(p[idx])
            steps.append(t[idx].diff())
        T = max(len(p) for p in pts)
        self.xi = torch.stack([torch.cat([p, p[-1:].expand(T - len(p), -1)]) for p in pts])
        self.dt = torch.stack([torch.cat([s, s.new_zeros(T - 1 - len(s))]) for s in steps])
        self.mask = (self.dt > 0).to(self.xi.dtype)
        if start_offset:
            self._add_offset_starts(start_offset)

    def _add_offset_starts(self, offset: float) -> None:
        """Two more rows per demonstration: its points, from its start moved ``+offset``
        and ``-offset`` of the way to the nearest other demonstration's start."""
        if len(self.xi) < 2:
            return  # one demonstration: no neighbour to measure the offset by
        start = self.xi[:, 0]
        gap = torch.cdist(start, start)
        gap.fill_diagonal_(math.inf)
        toward = start[gap.argmin(1)] - start  # (n_demos, n)
        rows = [self.xi]
        for sign in (1.0, -1.0):
            moved = self.xi.clone()
            moved[:, 0] = start + sign * offset * toward
            rows.append(moved)
        self.xi = torch.cat(rows)
        self.dt, self.mask = self.dt.repeat(3, 1), self.mask.repeat(3, 1)

    def areas(self, zhat: torch.Tensor) -> torch.Tensor:
        """SEA of reproductions ``zhat`` ``(..., n_demos, n_steps, n)`` -> ``(..., n_demos)``:
        :func:`~lsdtorch.check.metrics.quad_areas`, the benchmark's own quadrilaterals."""
        xi = self.xi.to(zhat)
        a, b, c, d = zhat[..., :-1, :], zhat[..., 1:, :], xi[..., 1:, :], xi[..., :-1, :]
        area = quad_areas(a, b, c, d)  # (..., n_demos, n_steps - 1)
        return (area * self.mask.to(zhat)).sum(-1)

    def rollout(
        self,
        policy: StablePolicy,
        theta: torch.Tensor | None = None,
        energy_weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Canonical reproductions from every demonstration's start (:attr:`scheme` steps),
        differentiable in the weights.

        Parameters
        ----------
        policy : StablePolicy
            With a :class:`~lsdtorch.models.Controller` base.
        theta : torch.Tensor, shape (n_vars,) or (C, n_vars), optional
            Controller weights (default: the policy's); ``C`` candidates run in one batch.
        energy_weights : torch.Tensor, shape (K + 1,) or (C, K + 1), optional
            Energy weights (default: the policy's).

        Returns
        -------
        torch.Tensor, shape (C, n_demos, n_steps, n) (no ``C`` when neither weight has it)
        """
        batched = (theta is not None and theta.ndim == 2) or (
            energy_weights is not None and energy_weights.ndim == 2
        )
        traj, _ = self._integrate(policy, *self._candidates(policy, theta, energy_weights))
        return traj if batched else traj[0]

    @staticmethod
    def _candidates(policy, theta, energy_weights):
        """The weights with their candidate axis ``C``: ``(C, n_vars)`` and ``(C, K + 1)`` or ``None``."""
        theta = cast(Controller, policy.base).weights if theta is None else theta
        theta = theta if theta.ndim == 2 else theta[None]
        w = None
        if energy_weights is not None:
            w = energy_weights if energy_weights.ndim == 2 else energy_weights[None]
        count = max(len(theta), 1 if w is None else len(w))
        if w is not None and 1 < len(theta) != len(w) > 1:
            raise ShapeError(
                f"energy_weights: expected 1 or {len(theta)} candidates like theta, got {len(w)}"
            )
        return theta.expand(count, -1), None if w is None else w.expand(count, -1)

    def _integrate(self, policy, theta, w) -> tuple[torch.Tensor, torch.Tensor]:
        """The steps from every start: the trajectory ``(C, n_demos, n_steps, n)`` and the
        states the velocity was evaluated at ``(C, n_steps - 1, stages, n_demos, n)`` (Heun:
        ``z_k`` and ``z_k + h v(z_k)``; Euler: ``z_k``)."""
        z = self.xi[:, 0].to(theta).expand(len(theta), -1, -1)  # (C, n_demos, n)
        dt = self.dt.to(theta)
        traj, stages = [z], []
        for k in range(dt.shape[1]):  # Heun: tracks the fine Euler reproduction (module docstring)
            h = dt[:, k, None]
            v = velocity(policy, z, theta, w)
            if self.scheme == "euler":
                stages.append(z[:, None])
                z = z + h * v
            else:
                zh = z + h * v
                stages.append(torch.stack([z, zh], 1))
                z = z + 0.5 * h * (v + velocity(policy, zh, theta, w))
            traj.append(z)
        return torch.stack(traj, dim=-2), torch.stack(stages, 1)

    def __call__(
        self,
        policy: StablePolicy,
        theta: torch.Tensor | None = None,
        energy_weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The loss (canonical area units): ``()`` or ``(C,)`` as :meth:`rollout`."""
        return self.areas(self.rollout(policy, theta, energy_weights)).mean(-1)

    @torch.inference_mode()  # no graph, no version counters: 16% less per step than no_grad
    def run(
        self,
        policy: StablePolicy,
        theta: torch.Tensor | None = None,
        energy_weights: torch.Tensor | None = None,
    ) -> Rollouts:
        """The loss of ``C`` candidates from one batched rollout, no graph kept, with what
        :meth:`Rollouts.gradient` needs for any one of them (the states the velocity was
        evaluated at).  Arguments as :meth:`rollout`; the weights always get the ``C`` axis."""
        theta, w = self._candidates(policy, theta, energy_weights)
        theta, w = theta.detach(), None if w is None else w.detach()
        from ..models import fused  # numba, imported at the first refined fit

        if fused.supported(policy, theta.dtype):  # the same map, compiled (lsdtorch.models.fused)
            weights = policy.energy_model.weights.expand(len(theta), -1) if w is None else w
            start = self.xi[:, 0].to(theta)
            dt = self.dt.to(theta)
            trajectory, states = fused.rollout(
                policy, start, dt, theta, weights, self.scheme == "heun"
            )
        else:
            trajectory, states = self._integrate(policy, theta, w)
        return Rollouts(self, policy, theta, w, trajectory, states)


class Rollouts:
    """Candidates' rollouts of :meth:`TrajectoryLoss.run`: their losses, and the gradient of
    any one of them by the adjoint of the Heun steps.

    With ``a = v(z_k)``, ``zh = z_k + h a``, ``b = v(zh)`` and
    ``z_{k+1} = z_k + h/2 (a + b)``, the adjoint ``mu_k = dL / dz_k`` runs back from
    ``mu_{T-1} = dL / dz_{T-1}``: ``t = (I + h J_b)^T mu_{k+1}``,
    ``mu_k = dL / dz_k + mu_{k+1} + h/2 (J_b^T mu_{k+1} + J_a^T t)``, where ``J_a``, ``J_b``
    are the velocity's Jacobians in the state at ``z_k`` and ``zh``; the weights' gradient is
    one vector-Jacobian product of the velocity at every evaluated state, with
    ``h/2 t`` at ``z_k`` and ``h/2 mu_{k+1}`` at ``zh`` (Euler steps, ``z_{k+1} = z_k + h a``:
    ``mu_k = dL / dz_k + mu_{k+1} + h J_a^T mu_{k+1}``, and ``h mu_{k+1}`` at ``z_k``).  The
    Jacobians and that product come from one batched evaluation of the map
    (:func:`velocity`, the modules) at all the states under autograd -- a backward pass
    per dimension, then one for the weights -- instead of a backward pass through the
    rollout's hundreds of small steps: the same gradient, up to rounding, and no
    derivative written by hand (the recursion itself runs compiled,
    :func:`lsdtorch.models.fused.adjoint`).

    Attributes
    ----------
    values : torch.Tensor, shape (C,)
        The loss of each candidate (canonical area units).
    trajectory : torch.Tensor, shape (C, n_demos, n_steps, n)
    """

    def __init__(self, loss, policy, theta, w, trajectory, states):
        self.loss, self.policy, self.theta, self.w = loss, policy, theta, w
        self.trajectory, self.states = trajectory, states
        self.values = loss.areas(trajectory).mean(-1)

    def gradient(self, k: int = 0, wrt: str = "controller") -> torch.Tensor:
        """The gradient of ``values[k]`` in candidate ``k``'s controller weights
        (``wrt="controller"``, shape ``(n_vars,)``) or energy weights (``"energy"``,
        ``(K + 1,)``; the run must have been given them)."""
        check_choice(wrt, "wrt", ("controller", "energy"))
        if not 0 <= k < len(self.values):
            raise ConfigError(f"k: expected a candidate 0 <= k < {len(self.values)}, got {k}")
        if wrt == "energy" and self.w is None:
            raise ConfigError("wrt: 'energy' needs a run given energy_weights")
        theta = self.theta[k : k + 1]
        w = None if self.w is None else self.w[k : k + 1]
        states = self.states[k].clone()  # (n_steps - 1, stages, n_demos, n); a normal tensor
        steps, per, demos, n = states.shape
        P = steps * per * demos
        with torch.enable_grad():
            traj = self.trajectory[k].clone().requires_grad_(True)
            (r,) = torch.autograd.grad(self.loss.areas(traj).mean(), traj)  # dL / dz_k direct
        dt = self.loss.dt.to(r)
        from ..models import fused  # numba, imported at the first refined fit

        with torch.enable_grad():
            # one evaluation for every Jacobian row and the weights' product
            x = states.reshape(1, P, n).clone().requires_grad_(True)
            if wrt == "controller":
                param = theta.clone().requires_grad_(True)
                v = velocity(self.policy, x, param, w)
            else:
                assert w is not None  # checked above
                param = w.clone().requires_grad_(True)
                v = velocity(self.policy, x, theta, param)
            rows = [torch.autograd.grad(v[..., i].sum(), x, retain_graph=True)[0] for i in range(n)]
        J = torch.stack(rows, -2).reshape(steps, per, demos, n, n)  # [..., i, j] = dv_i / dz_j
        adjoint = fused.adjoint(J.numpy(), r.numpy(), dt.numpy())
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(
                (v[0] * torch.from_numpy(adjoint).reshape(P, n)).sum(), param
            )
        return grad[0]


def velocity(
    policy: StablePolicy, z: torch.Tensor, theta: torch.Tensor, w: torch.Tensor | None = None
) -> torch.Tensor:
    """The policy's canonical velocity at ``z`` ``(C, B, n)`` for controller weights ``theta`` ``(C, n_vars)``.

    The same map as :meth:`StablePolicy.forward` (base, law, barrier), with the weights
    as inputs: :meth:`Controller.forward` and, with energy weights ``w`` ``(C, K + 1)``,
    :meth:`Energy.derivatives` take them in place of the modules' own (both are linear
    in their weights), one weight vector per batch ``z[c]``.
    """
    return policy.canonical_velocity(z, weights=theta, energy_weights=w, exact_hessian=True)


def refine_policy(
    problem: Problem,
    frame: Frame,
    policy: StablePolicy,
    energy_report: StageReport,
    controller_report: StageReport,
    build,
) -> tuple[StablePolicy, StageReport, StageReport, RefineReport]:
    """Refine a fitted policy (module docstring); returns it with the stages' reports and the refinement's.

    With ``refinement.folds`` (default 2) the refinement's length is chosen on
    demonstrations it did not see first (:func:`held_out_schedule`), then the refinement
    runs on all of them for that long.

    Parameters
    ----------
    problem : Problem
        The fit's set-up (canonical).
    frame : Frame
    policy : StablePolicy
        The plain fit (its controller a :class:`~lsdtorch.models.Controller`); left as it
        was (the refinement works on a copy), and returned when the refined one is not kept.
    energy_report, controller_report : StageReport
        Of the stages that produced it (their :attr:`StageReport.rows` are the rows kept).
    build : callable
        ``(problem, frame, energy, controller, sigma, cap) -> StablePolicy``
        (:func:`lsdtorch.learn.fit.stable_policy`), to rebuild the policy on a new energy.
    """
    c = problem.config
    t0 = time.perf_counter()
    report = RefineReport()
    plain = (policy, energy_report, controller_report)
    report.sea_before = _timed(report, lambda: swept_areas(policy, problem, frame))[0]
    energy_steps, iterations = c.refinement.energy_steps, _iterations(problem)
    if c.refinement.folds:
        energy_steps, iterations = held_out_schedule(
            problem, frame, policy, energy_report, controller_report, build, report
        )
    if energy_steps < 0:  # the held-out demonstrations chose the plain fit
        report.loss_before = report.loss_after = math.nan
        report.sea_refined = report.sea_before
        report.message = "held-out selection: " + report.held_out_message
        report.total_seconds = time.perf_counter() - t0
        return *plain, report
    offset = c.refinement.start_offset
    loss = TrajectoryLoss(problem.demos, c.refinement.stride, start_offset=offset)
    policy, energy_report, controller_report, iterates = _refine(
        problem,
        frame,
        policy,
        energy_report,
        controller_report,
        build,
        loss,
        report,
        energy_steps,
        iterations,
    )
    thetas = torch.stack([theta for theta, _ in iterates])  # their full-resolution SEA, one batch
    report.sea_checked = _timed(report, lambda: swept_areas(policy, problem, frame, thetas))
    k = int(np.argmin(report.sea_checked))  # the lowest is the result
    theta, f = iterates[k]
    with torch.no_grad():
        cast(Controller, policy.base).weights.copy_(theta)
    area = float(frame.length) ** 2
    report.loss_after = f * area
    report.sea_refined = report.sea_checked[k]
    report.kept = report.sea_refined < report.sea_before
    if report.kept:
        report.message = "done" + (
            f"; held-out selection: {report.held_out_message}" if c.refinement.folds else ""
        )
    else:
        policy, energy_report, controller_report = plain
        report.loss_after = report.loss_before
        report.message = (
            f"the refined SEA {report.sea_refined:.4g} is not below the plain fit's "
            f"{report.sea_before:.4g}: kept the plain fit"
        )
    report.total_seconds = time.perf_counter() - t0
    return policy, energy_report, controller_report, report


def _refine(
    problem,
    frame,
    policy,
    energy_report,
    controller_report,
    build,
    loss,
    report,
    energy_steps: int,
    iterations: int,
    trace: list | None = None,
):
    """``energy_steps`` energy steps, then ``iterations`` controller SQP iterations on
    ``loss``, from a copy of ``policy``: the policy (its energy and controller re-solved
    by the energy steps), the reports, and the controller iterates to score
    (:func:`_refine_controller`).  ``trace`` (a list) receives the best controller
    weights so far after each iteration (the first: the weights the SQP started from)."""
    area = float(frame.length) ** 2
    policy = copy.deepcopy(policy)
    run = _run(report, loss, policy)
    f = float(run.values[0])
    if math.isnan(report.loss_before):
        report.loss_before = f * area
    for _ in range(energy_steps):
        out = _energy_step(problem, frame, policy, loss, run, energy_report, report, build)
        report.energy_steps += 1
        if out is not None:
            policy, energy_report, controller_report, run = out
            f = float(run.values[0])
            report.energy_accepted += 1
        report.history.append(f * area)
    weights = cast(Controller, policy.base).weights
    iterates = [(weights.detach().clone(), f)]
    if trace is not None:
        trace.append(weights.detach().clone())
    if iterations > 0:
        iterates = _refine_controller(
            problem, policy, loss, controller_report, run, report, iterations, trace
        )
    return policy, energy_report, controller_report, iterates


def held_out_schedule(
    problem, frame, policy, energy_report, controller_report, build, report
) -> tuple[int, int]:
    """The refinement's length, chosen on demonstrations it did not see: ``(energy_steps,
    iterations)``, ``(-1, 0)`` for the plain fit.

    The demonstrations are dealt into ``refinement.folds`` folds (demonstration
    ``k`` into fold ``k mod folds``).  For each fold, the refinement (``refinement.energy_steps``
    energy steps, then ``refinement.iterations`` controller iterations) runs on the trajectory loss of
    the other folds' demonstrations, and the benchmark's SEA of the fold's own
    (full-resolution Euler reproductions) is scored for the plain fit and after every
    iteration (the best iterate so far on the loss), demonstration by demonstration.  The
    length chosen has the lowest mean ratio of held-out SEA to the plain fit's over the
    held-out demonstrations among those whose mean ratio is below 1 and where no
    demonstration's ratio exceeds ``refinement.tolerance`` -- so it never raises the
    held-out SEA on average, nor any one demonstration's past that tolerance; none: the
    plain fit.  The curves (per fold, ``"ratio"``, and per demonstration,
    ``"demonstrations"``) go into :attr:`RefineReport.held_out`.

    The baseline and the start of every fold's refinement is the plain fit of *all* the
    demonstrations, which saw the fold's own (stage 2 regresses their velocities): the
    refinement on the other folds' loss draws away from them, so the rule is
    conservative (LASA: the plain fit kept on 26 of 30 motions).  Fitting each fold's
    plain fit again without it removes that bias and gains in sample, but held out the
    choice then turns on which starts a fold holds out, and some motions lose more than
    5% (``docs/benchmarks.md``, "The held-out selection's own folds")."""
    c = problem.config
    demos = problem.demos
    folds = [list(range(j, demos.n_demos, c.refinement.folds)) for j in range(c.refinement.folds)]
    folds = [f for f in folds if f]
    if len(folds) < 2:
        report.held_out_message = (
            f"{demos.n_demos} demonstration: none to hold out, kept the plain fit"
        )
        return -1, 0
    area = float(frame.length) ** 2
    offset, limit = c.refinement.start_offset, _iterations(problem)  # controller iterations
    ratios = []
    for held in folds:
        train = [k for k in range(demos.n_demos) if k not in held]
        loss = TrajectoryLoss(demos.subset(train), c.refinement.stride, start_offset=offset)
        score = TrajectoryLoss(demos.subset(held), stride=1, scheme="euler")
        plain_run = _timed(report, lambda s=score: s.run(policy))
        before = float(plain_run.values[0])
        before_each = score.areas(plain_run.trajectory)[0]  # (held,)
        fold_report = RefineReport()
        trace: list[torch.Tensor] = []
        fold_policy, *_ = _refine(
            problem,
            frame,
            policy,
            energy_report,
            controller_report,
            build,
            loss,
            fold_report,
            c.refinement.energy_steps,
            limit,
            trace,
        )
        report._absorb(fold_report)
        thetas = torch.stack(trace)
        run = _timed(report, lambda s=score, p=fold_policy, t=thetas: s.run(p, t))
        after, after_each = run.values, score.areas(run.trajectory)  # (T,), (T, held)
        length = limit + 2  # plain, after the energy steps, iterations
        curve = _curve(after, before, length)
        each = [_curve(after_each[:, i], float(before_each[i]), length) for i in range(len(held))]
        ratios += each
        report.held_out.append(
            {"held_out": held, "sea_plain": before * area, "ratio": curve, "demonstrations": each}
        )
    r = np.array(ratios)  # (held-out demonstrations, 1 + 1 + refine)
    j = choose_length(r, c.refinement.tolerance)
    mean, worst = r.mean(0), r.max(0)
    report.held_out_ratio = float(mean[j])
    if j == 0:
        # without energy steps, column 1 is the plain fit again: the best tried is after it
        first = 1 if c.refinement.energy_steps else 2
        b = first + int(np.argmin(mean[first:]))
        report.held_out_message = (
            f"{len(folds)} folds: no refinement length lowered the mean held-out SEA with every "
            f"held-out demonstration within {c.refinement.tolerance:g} x its plain SEA (the "
            f"best, {c.refinement.energy_steps} energy steps and {b - 1} controller iterations: "
            f"{mean[b]:.3f} x the plain fit's, worst demonstration {worst[b]:.3f} x); "
            "kept the plain fit"
        )
        return -1, 0
    iterations = j - 1
    report.held_out_message = (
        f"{len(folds)} folds chose {c.refinement.energy_steps} energy steps and {iterations} of "
        f"{limit} controller iterations (held-out SEA {mean[j]:.3f} x the plain fit's, "
        f"worst demonstration {worst[j]:.3f} x)"
    )
    return c.refinement.energy_steps, iterations


def _iterations(problem: Problem) -> int:
    """The controller iterations of ``problem``'s refinement (``refinement.iterations``
    resolved for its dimension and obstacles)."""
    return problem.config.refinement.resolved_iterations(
        problem.demos.n, problem.obstacles is not None
    )


def _curve(after: torch.Tensor, before: float, length: int) -> list[float]:
    """Held-out SEA ratios ``[1, after / before...]``, padded to ``length`` with the last
    (a fold whose SQP stopped early keeps its last iterate for the later lengths)."""
    curve = [1.0] + [float(a) / max(before, 1e-300) for a in after]
    return curve + [curve[-1]] * (length - len(curve))


def choose_length(ratios: np.ndarray, tolerance: float = 1.0) -> int:
    """The column of ``ratios`` ``(held-out demonstrations, lengths)`` (each one's SEA
    over the plain fit's; column 0 the plain fit, all ones) with the lowest mean among
    those whose mean is below 1 and where no row exceeds ``tolerance``; the first on a
    tie, so the shortest.  ``0`` (the plain fit) when there is none."""
    r = np.asarray(ratios, dtype=float)
    allowed = np.array((r <= tolerance).all(0)) & (r.mean(0) < 1.0)
    allowed[0] = True
    return int(np.argmin(np.where(allowed, r.mean(0), np.inf)))


def swept_areas(
    policy: StablePolicy, problem: Problem, frame: Frame, thetas: torch.Tensor | None = None
) -> list[float]:
    """The SEA of ``policy`` on the fit's demonstrations with each of the controller
    weights ``thetas`` ``(C, n_vars)`` (default: its own), data units squared, mean over
    the demonstrations: :func:`~lsdtorch.check.metrics.score`'s -- Euler at every
    demonstration point, the benchmark's quadrilaterals -- run in the canonical frame,
    all ``C`` in one batch (the same as :func:`~lsdtorch.check.metrics.reproduce` in data
    coordinates, up to the rounding of the frame's transform)."""
    full = TrajectoryLoss(problem.demos, stride=1, scheme="euler")
    return [float(a) * float(frame.length) ** 2 for a in full.run(policy, thetas).values]


def _timed(report: RefineReport, fn):
    t = time.perf_counter()
    try:
        return fn()
    finally:
        report.rollout_seconds += time.perf_counter() - t
        report.rollouts += 1


def _run(report, loss, policy, theta=None, energy_weights=None) -> Rollouts:
    """:meth:`TrajectoryLoss.run`, timed; the energy weights always given (default: the
    policy's), so that :meth:`Rollouts.gradient` can take either gradient."""
    if energy_weights is None:
        energy_weights = policy.energy_model.weights
    return _timed(report, lambda: loss.run(policy, theta, energy_weights))


def _gradient(report, run: Rollouts, k: int = 0, wrt: str = "controller") -> np.ndarray:
    """:meth:`Rollouts.gradient`, timed, as NumPy."""
    return _timed(report, lambda: run.gradient(k, wrt)).numpy()


def _model_scale(P: np.ndarray, g: np.ndarray, f: float) -> float:
    """``tau`` such that the step of the model ``tau P`` predicts half the loss as the decrease."""
    step = np.linalg.lstsq(P, g, rcond=None)[0]
    pred = float(g @ step)
    return max(pred / max(f, 1e-300), 1e-12)


class _NullSpaceSearch:
    """A stage search seen in null-space coordinates ``theta = base + N y``."""

    def __init__(self, search, base: np.ndarray, N: np.ndarray):
        self.search, self.base, self.N = search, base, N

    def theta(self, y: np.ndarray) -> np.ndarray:
        return self.base + self.N @ y

    def rows(self, cuts: Cuts) -> Cuts:
        return Cuts(cuts.G @ self.N, cuts.h - cuts.G @ self.base, cuts.kind, cuts.n_violations)

    def __call__(self, y: np.ndarray) -> Cuts:
        return self.rows(self.search(self.theta(y)))


def _refine_controller(
    problem, policy, loss, controller_report, run, report, iterations: int, trace=None
):
    """``iterations`` SQP iterations on the controller weights (module docstring).

    Returns the iterates to score: ``[(theta, loss)]``, the best so far at the end of each
    of :data:`SEA_CHECKS` equal parts of the iterations (distinct ones, each re-checked
    by the stage-2 search; the weights it started from in place of one that fails it).  The
    policy's weights are left as they were.  ``trace`` (a list) receives the best weights
    so far after each iteration (not re-checked: for scoring only)."""
    c = problem.config
    ctrl = policy.base
    sigma, cap = float(policy.law.sigma), float(policy.law.descent_cap)
    theta0 = ctrl.weights.detach().numpy().copy()  # the weights of ``run``
    A = ctrl.features(torch.zeros(1, problem.demos.n, dtype=torch.float64))[0].numpy()
    # f(0) = A theta: move only in the null space of A, from the nearest point of it
    _, s, Vt = np.linalg.svd(A)
    rank = int((s > s.max() * 1e-12).sum()) if len(s) else 0
    N = Vt[rank:].T  # (n_vars, n_vars - rank)
    base = theta0 - np.linalg.pinv(A) @ (A @ theta0)
    search = _NullSpaceSearch(ControllerSearch(problem, ctrl, sigma, cap, all_levels=True), base, N)
    rows = controller_report.rows
    y = np.zeros(N.shape[1])  # theta0 up to the rounding of f(0) = 0
    cuts = [] if rows is None or not len(rows) else [_nearest_rows(search.rows(rows), y)]
    P, _ = controller_objective(problem, ctrl)
    Py = N.T @ P @ N
    f, gy = float(run.values[0]), N.T @ _gradient(report, run)
    B = _model_scale(Py, gy, f) * Py
    best = f0 = (f, y)
    checks = {math.ceil(iterations * (j + 1) / SEA_CHECKS) for j in range(SEA_CHECKS)}
    kept: list[tuple[float, np.ndarray]] = []
    area = float(policy.frame.length) ** 2
    steps = progress(iterations, "refinement SQP", c.verbose, unit="it")
    with steps:
        for i in range(1, iterations + 1):
            steps.update()
            if i - 1 in checks and (not kept or kept[-1][0] != best[0]):
                kept.append(best)
            report.iterations += 1
            rep = StageReport("controller refinement")
            try:
                y_new = constraint_generation(
                    B, gy - B @ y, search, rep, max_iter=c.max_iter, verbose=False, cuts=cuts
                )
            except QPSolveError:
                report._add(rep)
                report.message = "a refinement QP failed; kept the best iterate"
                break
            report._add(rep)
            if not rep.converged:
                break
            assert rep.rows is not None  # constraint_generation fills them in
            cuts = [_nearest_rows(rep.rows, y_new)]
            d = y_new - y
            cand = np.stack([y + a * d for a in LINE_STEPS])
            thetas = torch.from_numpy(base[None] + cand @ N.T)
            trial = _run(report, loss, policy, thetas)
            values = trial.values.numpy()
            k = int(np.argmin(values))
            if values[k] >= f:
                B = B * DAMPING_GROWTH
                _log(report, steps, best[0] * area)
                if trace is not None:
                    trace.append(torch.from_numpy(search.theta(best[1])))
                continue
            report.accepted += 1
            y_next, f_next = cand[k], float(values[k])
            gy_next = N.T @ _gradient(report, trial, k)  # only the step taken needs one
            B = _bfgs(B, y_next - y, gy_next - gy)
            if k == 0:
                B = B / STEP_ADAPT
            elif k == len(LINE_STEPS) - 1:
                B = B * STEP_ADAPT
            y, f, gy = y_next, f_next, gy_next
            if f < best[0]:
                best = (f, y)
            _log(report, steps, best[0] * area)
            if trace is not None:
                trace.append(torch.from_numpy(search.theta(best[1])))
    if not kept or kept[-1][0] != best[0]:
        kept.append(best)
    out = []
    for f, y in kept:
        theta = search.theta(y)
        if len(search.search(theta)):  # a line-search point between certified ones: re-check
            theta, f = theta0, f0[0]
        out.append((torch.from_numpy(theta), f))
    return out


def _nearest_rows(rows: Cuts, y: np.ndarray) -> Cuts:
    """The rows of ``rows`` nearest to active at ``y``: at most :data:`KEPT_ROWS` times the
    number of variables, by slack over the row's norm (the next QP's; the stage search
    finds any other that the next step would break, so only the QP's size changes)."""
    keep = int(KEPT_ROWS * len(y))
    if len(rows) <= keep:
        return rows
    slack = (rows.h - rows.G @ y) / np.linalg.norm(rows.G, axis=1).clip(min=1e-300)
    idx = np.sort(np.argpartition(slack, keep)[:keep])
    return Cuts(rows.G[idx], rows.h[idx], rows.kind, rows.n_violations)


def _log(report: RefineReport, steps, loss: float) -> None:
    """The best loss so far (data units squared) into the history and the progress bar."""
    report.history.append(loss)
    steps.set_postfix(loss=f"{loss:.4g}")


def _bfgs(B: np.ndarray, s: np.ndarray, yv: np.ndarray) -> np.ndarray:
    """Powell-damped BFGS update of ``B`` with step ``s`` and gradient change ``yv``."""
    Bs = B @ s
    sBs = float(s @ Bs)
    if sBs <= 0:
        return B
    sy = float(s @ yv)
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    r = theta * yv + (1 - theta) * Bs
    return B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / float(s @ r)


def energy_qp_step(
    problem: Problem,
    energy: Energy,
    grad: np.ndarray,
    loss: float,
    rows: Cuts | None = None,
    damping: float = 1.0,
    objective: np.ndarray | None = None,
) -> tuple[Energy, StageReport]:
    """One certified energy step: the QP of a trajectory loss's linear model, under the cut set.

    ``minimize 1/2 d^T (tau P) d + grad^T d`` over the step ``d`` of the weights ``w``
    (``P``: the stage-1 objective's Hessian, ``tau`` so that the model's own step
    predicts half of ``loss`` as the decrease), subject to the origin equalities and the
    bowl bound, the rows ``rows`` (the stage-1 cut set) and every row the stage-1 search
    (:class:`~lsdtorch.learn.energy_stage.EnergySearch`) finds at the new weights --
    constraint generation to the end, so the new ``V`` has no spurious minimum.

    Parameters
    ----------
    problem : Problem
    energy : Energy
        The current energy (unchanged).
    grad : np.ndarray, shape (K + 1,)
        The gradient of the loss with respect to ``energy.weights``.
    loss : float
        The loss there (canonical units).
    rows : Cuts, optional
        The cut set to keep (``StageReport.rows`` of stage 1).
    damping : float
        A factor on the model's curvature (``tau``): larger, a shorter step.
    objective : np.ndarray, shape (K + 1, K + 1), optional
        ``P`` when known (:func:`~lsdtorch.learn.energy_stage.energy_objective` of
        ``energy``; steps with several dampings share it).

    Returns
    -------
    energy : Energy
        A new module on the same bases (its weights: the step taken).
    report : StageReport
        Of the constraint generation (``rows``: the cut set now; ``converged``).
    """
    c = problem.config
    w0 = energy.weights.detach().numpy().copy()
    P = energy_objective(problem, energy)[0] if objective is None else objective
    B = damping * _model_scale(P, grad, loss) * P
    A, b, lb = origin_constraints(problem, energy)
    trial = Energy(energy.rbf, energy.weights.detach().clone())
    search = EnergySearch(problem, trial)
    rep = StageReport("energy refinement")
    w = constraint_generation(
        B,
        grad - B @ w0,
        search,
        rep,
        A=A,
        b=b,
        lb=lb,
        max_iter=c.max_iter,
        verbose=False,
        cuts=[] if rows is None else [rows],
    )
    trial.weights.copy_(torch.from_numpy(w.copy()))
    return trial, rep


def _energy_step(problem, frame, policy, loss, run, energy_report, report, build):
    """One energy QP step from ``policy`` (``run``: its :func:`_run`); the new policy, reports
    and run, or ``None`` if it does not lower the loss.

    The step is tried with the model's curvature times each of :data:`ENERGY_DAMPING` in
    turn (shorter steps) until the loss with the controller weights held falls; only
    then is stage 2 re-solved on the new energy (and the loss checked again)."""
    energy = policy.energy_model
    theta = policy.base.weights.detach().clone()
    f = float(run.values[0])
    g = _gradient(report, run, wrt="energy")
    trial = None
    P, _ = energy_objective(problem, energy)
    for damping in ENERGY_DAMPING:
        rep = StageReport("energy refinement")
        try:
            trial, rep = energy_qp_step(problem, energy, g, f, energy_report.rows, damping, P)
        except QPSolveError:
            return None
        finally:
            report._add(rep)
        if not rep.converged:
            return None
        f_held = float(_run(report, loss, policy, theta, trial.weights).values[0])
        if f_held < f:
            break
    else:
        return None
    assert trial is not None
    t = time.perf_counter()
    ctrl, sigma, cap, c_rep = fit_controller_stage(problem, trial)
    new = build(problem, frame, trial, ctrl, sigma, cap)
    report.stage_seconds += time.perf_counter() - t
    if not c_rep.converged:
        return None
    run_new = _run(report, loss, new)
    if float(run_new.values[0]) >= f:
        return None
    merged = StageReport(
        "energy",
        iterations=energy_report.iterations + rep.iterations,
        constraints=rep.constraints,
        converged=True,
        qp_seconds=energy_report.qp_seconds,
        search_seconds=energy_report.search_seconds,
        feature_seconds=energy_report.feature_seconds,
        total_seconds=energy_report.total_seconds,
        evaluations=energy_report.evaluations,
        fallbacks=energy_report.fallbacks + rep.fallbacks,
        cuts_by_kind=dict(energy_report.cuts_by_kind),
        message=energy_report.message,
        objective=energy_report.objective,
        free_objective=energy_report.free_objective,
        rows=rep.rows,
    )
    return new, merged, c_rep, run_new
