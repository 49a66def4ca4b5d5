"""The joint-space policy: a task-space policy driven through a serial chain's Jacobian.

A learned policy ``f`` maps an end-effector position to a Cartesian velocity. A
:class:`JointSpacePolicy` turns it into a joint-velocity policy ``q -> q_dot`` for a serial
arm (the paper's experiments 2 and 3, §IV-B: "motions were executed by mapping learned
Cartesian velocities to joint velocities with the pseudo-inverse of the Jacobian"):

1. forward kinematics ``p(q)``, ``R(q)`` and the geometric Jacobian ``J(q)``, shape
   ``(6, n_dof)``, linear rows first (pytorch_kinematics);
2. the task velocity ``[v; w]``: ``v`` from the task policy at ``p`` (the coordinates in
   ``position_dims``; the other position coordinates are held by proportional control),
   ``w`` a proportional law that keeps the tool pointing down (roll, pitch) and tracks a
   desired yaw about the world ``z`` axis, given by a dependent model ``h(x, g)`` (eq. 20) or
   a constant -- or, with an ``orientation_policy``, that certified orientation policy's
   world-frame angular velocity at the tool's quaternion (its goal the tool orientation to
   reach, e.g. a grasp orientation set per episode);
3. ``q_dot = J^# [v; w] + (I - J^# J) q_dot_0``, where ``J^#`` is a damped least-squares
   pseudo-inverse and ``q_dot_0`` pushes the joints toward the middle of their range;
4. joint-velocity limits (a uniform scaling, so the direction is kept) and a brake that
   stops any joint velocity that would run into a position limit.

Conventions (yaw, "pointing down"): :mod:`lsdtorch.robot.model`.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple, cast

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim, check_positive
from ..exceptions import ConfigError, ShapeError
from ..models.orientation import OrientationPolicy
from ..models.rotations import matrix_to_quaternion
from .model import PANDA_HOME, SerialRobot, yaw_of
from .resolve import Resolver, check_gains, orientation_velocity

__all__ = ["JointRollout", "JointSpacePolicy"]


class JointSpacePolicy(Resolver):
    """Drive a serial arm with a task-space policy: joint positions to joint velocities.

    ``q_dot = J^# [v; w] + (I - J^# J) q_dot_0``, then joint-speed scaling and limit
    braking (the module docstring gives the whole law):

    - ``v`` (linear velocity, base frame): the task policy's output at the end-effector
      coordinates ``position_dims``; a position coordinate outside ``position_dims`` (e.g.
      the height under a planar policy) tracks ``position_model(x, goal)`` if given (a
      dependent dimension, eq. 20), else ``hold_position``, by ``gain_hold (target - p)``;
    - ``w`` (angular velocity): roll and pitch brought to "tool pointing down" with gain
      ``gain_tilt``; yaw brought to ``yaw_model(x, goal)`` (or the constant ``yaw``) with
      gain ``gain_yaw`` (paper eq. 20 with proportional tracking); or, if
      ``orientation_policy`` is given, ``w = orientation_policy(quat(R))`` (world frame),
      which brings every tool orientation within its ``certified_angle`` of its goal to the
      goal (:class:`~lsdtorch.models.orientation.OrientationPolicy`);
    - ``J^#``: damped least squares, ``J^T (J J^T + lambda^2 I)^-1`` with
      ``lambda^2 = damping^2 (1 - (s_min / singular_threshold)^2)`` when the smallest
      singular value ``s_min < singular_threshold``, else 0: exact away from singularities,
      finite at them;
    - joint limits: ``q_dot_0 = -null_gain (q - q_mid) / (half range)`` pushes toward the
      middle of the ranges inside the null space (it does not disturb the task); the result
      is scaled uniformly so that ``|q_dot_i| <= velocity_scale * velocity_limit_i``; and a
      velocity component toward a position limit is multiplied by
      ``distance / limit_margin`` inside ``limit_margin`` of it, so it vanishes at the limit
      (with explicit Euler at ``dt * |q_dot| < limit_margin`` no limit is crossed;
      :meth:`rollout` also clamps ``q``). The brake may slow the task near limits: it
      favours safety over tracking.

    Parameters
    ----------
    task_policy : nn.Module
        Maps end-effector coordinates ``(B, n)`` to velocities ``(B, n)`` and has a settable
        ``goal`` ``(n,)`` (a :class:`~lsdtorch.models.policy.StablePolicy` does). Units: metres,
        base frame.
    robot : SerialRobot
        The arm (:func:`load_panda`, :func:`load_robot`).
    yaw_model : nn.Module, optional
        ``h(x (B, n), goal (n,)) -> (B, 1)`` desired yaw (radians), or ``(B, 2)`` as
        ``(cos, sin)``; e.g. a :class:`~lsdtorch.robot.dependent.DependentModel`. If None the
        constant ``yaw`` is tracked.
    position_dims : tuple of int, optional
        Which end-effector coordinates (0: x, 1: y, 2: z) the task policy sees, in order;
        ``(0, 1, 2)`` by default, ``(0, 1)`` for a planar policy.
    position_model : nn.Module, optional
        ``h(x (B, n), goal (n,)) -> (B, 3 - n)``: desired values of the coordinates not in
        ``position_dims`` (in increasing index order), e.g. the height for a planar policy.
        If None they are held at ``hold_position``.
    yaw : float, optional
        Desired yaw when there is no ``yaw_model`` (radians, 0 by default).
    hold_position : array-like, shape (3,), optional
        Where the coordinates outside ``position_dims`` are held; by default the
        end effector at :data:`PANDA_HOME` if ``robot`` has 7 joints, else the origin.
    damping : float, optional
        Largest damping ``lambda`` of the pseudo-inverse (0.05).
    singular_threshold : float, optional
        Smallest singular value below which damping starts (0.05).
    gain_yaw, gain_tilt, gain_hold : float, optional
        Proportional gains (1/s) of yaw, roll/pitch and held coordinates (2, 4, 2).
    null_gain : float, optional
        Gain of the null-space push toward mid-range (0.5 rad/s at a limit; 0 disables).
    limit_margin : float, optional
        Width of the braking zone at each position limit (0.1 rad).
    velocity_scale : float, optional
        Fraction of the URDF joint speed limits allowed (1.0).
    workspace : array-like, shape (2, n), optional
        Lower and upper corners of the region where goals make sense; by default
        ``task_policy.workspace`` if it exists. Setting a goal outside it warns.
    orientation_policy : OrientationPolicy, optional
        A stable orientation policy ``quaternion (B, 4) -> ω (B, 3)`` (world frame, rad/s;
        e.g. :func:`~lsdtorch.learn.orientation.fit_orientation`'s) whose goal is the tool
        orientation to reach (set ``orientation_policy.goal`` to re-target it). It replaces
        the roll/pitch/yaw law, so ``yaw_model`` must be None (``yaw``, ``gain_yaw`` and
        ``gain_tilt`` are then unused).

    Examples
    --------
    >>> import torch
    >>> from torch import nn
    >>> from lsdtorch.robot import PANDA_HOME, JointSpacePolicy, load_panda
    >>> class Attractor(nn.Module):
    ...     def __init__(self, goal):
    ...         super().__init__()
    ...         self.register_buffer("goal", torch.as_tensor(goal, dtype=torch.float64))
    ...     def forward(self, x):
    ...         return -2.0 * (x - self.goal)
    >>> policy = JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), load_panda())
    >>> out = policy.rollout(torch.tensor(PANDA_HOME, dtype=torch.float64), dt=0.02, n_steps=300)
    >>> bool((out.position[-1] - policy.goal).norm() < 1e-3)
    True
    """

    task_policy: nn.Module
    yaw_model: nn.Module | None
    orientation_policy: OrientationPolicy | None
    position_model: nn.Module | None
    yaw: torch.Tensor
    hold_position: torch.Tensor
    workspace: torch.Tensor | None

    def __init__(
        self,
        task_policy: nn.Module,
        robot: SerialRobot,
        *,
        yaw_model: nn.Module | None = None,
        position_dims: tuple[int, ...] = (0, 1, 2),
        position_model: nn.Module | None = None,
        yaw: float = 0.0,
        hold_position=None,
        damping: float = 0.05,
        singular_threshold: float = 0.05,
        gain_yaw: float = 2.0,
        gain_tilt: float = 4.0,
        gain_hold: float = 2.0,
        null_gain: float = 0.5,
        limit_margin: float = 0.1,
        velocity_scale: float = 1.0,
        workspace=None,
        orientation_policy: OrientationPolicy | None = None,
    ):
        super().__init__()
        _check_parts(task_policy, robot, yaw_model, position_model)
        if orientation_policy is not None:
            if not isinstance(orientation_policy, OrientationPolicy):
                raise ConfigError(
                    "orientation_policy: expected an OrientationPolicy (quaternion -> world-frame "
                    f"angular velocity) or None, got {type(orientation_policy).__name__}"
                )
            if yaw_model is not None:
                raise ConfigError(
                    "orientation_policy: expected yaw_model=None with an orientation policy "
                    "(it sets the whole tool orientation), got both"
                )
        dims = _position_dims(position_dims)
        check_gains(
            damping=damping,
            singular_threshold=singular_threshold,
            gain_yaw=gain_yaw,
            gain_tilt=gain_tilt,
            gain_hold=gain_hold,
            null_gain=null_gain,
            limit_margin=limit_margin,
            velocity_scale=velocity_scale,
        )
        if isinstance(yaw, bool) or not isinstance(yaw, int | float) or not math.isfinite(yaw):
            raise ConfigError(f"yaw: expected a finite number (radians), got {yaw!r}")
        self.task_policy = task_policy
        self.robot = robot
        self.yaw_model = yaw_model
        self.orientation_policy = orientation_policy
        self.position_dims = dims
        self.position_model = position_model
        self.damping = float(damping)
        self.singular_threshold = float(singular_threshold)
        self.gain_yaw = float(gain_yaw)
        self.gain_tilt = float(gain_tilt)
        self.gain_hold = float(gain_hold)
        self.null_gain = float(null_gain)
        self.limit_margin = float(limit_margin)
        self.velocity_scale = float(velocity_scale)
        like = robot.lower
        self.register_buffer("yaw", torch.tensor(float(yaw), dtype=like.dtype, device=like.device))
        self.register_buffer("hold_position", _hold_position(robot, hold_position))
        if workspace is None:
            workspace = getattr(task_policy, "workspace", None)
        if workspace is not None:
            self.register_buffer("workspace", _workspace_box(workspace, len(dims), like))
        else:
            self.workspace = None
        goal = torch.as_tensor(task_policy.goal)
        if goal.shape != (len(dims),):
            raise ShapeError(
                f"task_policy.goal: expected shape ({len(dims)},) to match position_dims={dims}, got shape {tuple(goal.shape)}"
            )

    # -- goal ----------------------------------------------------------------------------
    @property
    def goal(self) -> torch.Tensor:
        """The task policy's goal, shape ``(n,)``; setting it checks the shape and warns
        (``UserWarning``) when the new goal lies outside ``workspace``."""
        return cast(torch.Tensor, self.task_policy.goal)

    @goal.setter
    def goal(self, value) -> None:
        self._set_goal(value, "goal")

    def _set_goal(self, value, name: str) -> None:
        n = len(self.position_dims)
        old = torch.as_tensor(self.task_policy.goal)
        g = as_tensor(value, name, dtype=old.dtype, device=old.device)
        check_last_dim(g, name, n, ndim=1)
        check_finite(g, name)
        ws = self.workspace
        if ws is not None:
            ws = ws.to(g)
            if ((g < ws[0]) | (g > ws[1])).any():
                warnings.warn(
                    f"{name}: {g.tolist()} lies outside the workspace box "
                    f"[{ws[0].tolist()}, {ws[1].tolist()}] the task policy was trained on; "
                    "its behaviour there is not covered by training",
                    UserWarning,
                    stacklevel=3,
                )
        self.task_policy.goal = g

    # -- the law -------------------------------------------------------------------------
    def _desired_yaw(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> desired yaw ``(B,)``."""
        if self.yaw_model is None:
            return self.yaw.expand(x.shape[0])
        g = torch.as_tensor(self.task_policy.goal).to(x)
        y = self.yaw_model(x, g)
        if y.ndim == 2 and y.shape[-1] == 2:
            return torch.atan2(y[:, 1], y[:, 0])
        if y.ndim == 2 and y.shape[-1] == 1:
            return y[:, 0]
        if y.ndim == 1 and y.shape[0] == x.shape[0]:
            return y
        raise ShapeError(
            f"yaw_model: expected an output of shape (B, 1) or (B, 2) (cos, sin), got shape {tuple(y.shape)}"
        )

    def _task_velocity(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector positions ``(B, 3)`` -> linear velocity ``(B, 3)``, task state ``(B, n)``."""
        dims = list(self.position_dims)
        x = p[:, dims]  # (B, n)
        v_task = self.task_policy(x)  # (B, n)
        if v_task.shape != x.shape:
            raise ShapeError(
                f"task_policy: expected an output of shape {tuple(x.shape)}, got shape {tuple(v_task.shape)}"
            )
        target = self.hold_position.expand_as(p).clone()  # (B, 3)
        free = [i for i in range(3) if i not in dims]
        if self.position_model is not None and free:
            g = torch.as_tensor(self.task_policy.goal).to(x)
            y = self.position_model(x, g)
            if y.shape != (p.shape[0], len(free)):
                raise ShapeError(
                    f"position_model: expected an output of shape ({p.shape[0]}, {len(free)}) "
                    f"(coordinates {free}), got shape {tuple(y.shape)}"
                )
            target[:, free] = y.to(p)
        v = self.gain_hold * (target - p)  # (B, 3)
        v[:, dims] = v_task.to(p)
        return v, x

    def forward(self, q) -> torch.Tensor:
        """Joint velocities for joint positions.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)
            Joint positions.

        Returns
        -------
        q_dot : torch.Tensor, shape (..., n_dof)
            Joint velocities (finite, also at singular configurations).

        Raises
        ------
        ShapeError
            If ``q`` does not end in ``n_dof``.
        """
        q = self.robot.check_joints(q, "q")
        lead = q.shape[:-1]
        qb = q.reshape(-1, self.robot.n_dof)  # (B, n_dof)
        p, R, J = self.robot.kinematics(qb)
        v, x = self._task_velocity(p)
        turn = getattr(self, "orientation_policy", None)  # none in files saved before it
        if turn is not None:
            quat = matrix_to_quaternion(R.to(torch.float64), "R")  # (B, 4) w-first
            w = turn(quat).to(p)  # (B, 3), world frame
        else:
            w = orientation_velocity(R, self._desired_yaw(x), self.gain_yaw, self.gain_tilt)
        qdot = self._joint_velocity(qb, torch.cat([v, w], dim=-1), J)
        return qdot.reshape(*lead, self.robot.n_dof)

    def end_effector(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector position and yaw.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)

        Returns
        -------
        position : torch.Tensor, shape (..., 3)
        yaw : torch.Tensor, shape (...)
        """
        p, R = self.robot.forward_kinematics(q)
        return p, yaw_of(R)

    def rollout(self, q0, dt: float, n_steps: int, goal=None) -> JointRollout:
        """Integrate ``q_dot = self(q)`` with explicit Euler steps, clamping ``q`` to its limits.

        Parameters
        ----------
        q0 : torch.Tensor, shape (..., n_dof)
            Start configurations.
        dt : float
            Time step (s).
        n_steps : int
            Number of steps.
        goal : torch.Tensor, shape (n,) or (n_steps, n), optional
            A fixed goal, or a goal for each step (step ``t`` uses ``goal[t]``), e.g. a goal
            that moves mid-run. The task policy's goal is restored afterwards. The
            convergence guarantee is for a fixed goal; for a moving one the arm converges
            once the goal stops (from inside the certified region) and, while it moves
            slowly, stays where ``||grad V|| <= |goal speed| / sigma`` (``docs/robot.md``).

        Returns
        -------
        JointRollout
            ``q`` ``(..., n_steps + 1, n_dof)``, ``position`` ``(..., n_steps + 1, 3)``,
            ``yaw`` ``(..., n_steps + 1)``, ``goal`` ``(n_steps, n)`` and ``time``
            ``(n_steps + 1,)``; index 0 is the start.
        """
        check_positive(dt, "dt")
        check_positive(n_steps, "n_steps", integer=True)
        q = self.robot.check_joints(q0, "q0")
        n = len(self.position_dims)
        saved = torch.as_tensor(self.task_policy.goal).clone()  # the setter may copy in place
        goal_t = torch.as_tensor(saved).to(q).expand(n_steps, n).clone()
        if goal is not None:
            gt = as_tensor(goal, "goal", dtype=q.dtype, device=q.device)
            if gt.ndim == 1:
                check_last_dim(gt, "goal", n, ndim=1)
                goal_t = gt.expand(n_steps, n).clone()
            elif gt.shape == (n_steps, n):
                goal_t = gt.clone()
            else:
                raise ShapeError(
                    f"goal: expected shape ({n},) or (n_steps, n) = ({n_steps}, {n}), got shape {tuple(gt.shape)}"
                )
        lo, hi = self.robot.lower, self.robot.upper
        qs = [q]
        try:
            last = None
            for t in range(n_steps):
                if last is None or not torch.equal(goal_t[t], last):
                    self._set_goal(goal_t[t], "goal")
                    last = goal_t[t]
                q = torch.minimum(torch.maximum(q + dt * self(q), lo), hi)
                qs.append(q)
        finally:
            self.task_policy.goal = saved
        qtraj = torch.stack(qs, dim=-2)  # (..., n_steps + 1, n_dof)
        pos, yaw = self.end_effector(qtraj)
        time = torch.arange(n_steps + 1, dtype=q.dtype, device=q.device) * dt
        return JointRollout(q=qtraj, position=pos, yaw=yaw, goal=goal_t, time=time)


class JointRollout(NamedTuple):
    """Result of :meth:`JointSpacePolicy.rollout` (index 0 along time is the start)."""

    q: torch.Tensor
    """Joint positions, shape ``(..., n_steps + 1, n_dof)``."""
    position: torch.Tensor
    """End-effector positions, shape ``(..., n_steps + 1, 3)``."""
    yaw: torch.Tensor
    """End-effector yaw, shape ``(..., n_steps + 1)``."""
    goal: torch.Tensor
    """Goal used at each step, shape ``(n_steps, n)``."""
    time: torch.Tensor
    """Time stamps, shape ``(n_steps + 1,)``."""


def _check_parts(task_policy, robot, yaw_model, position_model) -> None:
    """The modules a :class:`JointSpacePolicy` is made of, checked by kind."""
    if not isinstance(task_policy, nn.Module):
        raise ConfigError(f"task_policy: expected an nn.Module, got {type(task_policy).__name__}")
    if not hasattr(task_policy, "goal"):
        raise ConfigError(
            "task_policy: expected a module with a settable `goal` (n,) tensor, it has no `goal`"
        )
    if not isinstance(robot, SerialRobot):
        raise ConfigError(
            f"robot: expected a SerialRobot (see load_robot), got {type(robot).__name__}"
        )
    for name, model in (("yaw_model", yaw_model), ("position_model", position_model)):
        if model is not None and not callable(model):
            raise ConfigError(
                f"{name}: expected a callable h(x, goal) or None, got {type(model).__name__}"
            )


def _position_dims(position_dims) -> tuple[int, ...]:
    """1 to 3 distinct indices in {0, 1, 2}."""
    dims = tuple(position_dims)
    if (
        not 1 <= len(dims) <= 3
        or len(set(dims)) != len(dims)
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 3 for d in dims)
    ):
        raise ConfigError(
            f"position_dims: expected 1 to 3 distinct indices in {{0, 1, 2}}, got {position_dims!r}"
        )
    return dims


def _hold_position(robot: SerialRobot, hold_position) -> torch.Tensor:
    """``(3,)``: the given point, else the end effector at :data:`PANDA_HOME` (7 joints) or the origin."""
    like = robot.lower
    if hold_position is not None:
        hold = as_tensor(hold_position, "hold_position", dtype=like.dtype, device=like.device)
        check_last_dim(hold, "hold_position", 3, ndim=1)
        check_finite(hold, "hold_position")
        return hold.clone()
    if robot.n_dof == len(PANDA_HOME):
        return robot.forward_kinematics(torch.tensor(PANDA_HOME).to(like))[0]
    return torch.zeros(3).to(like)


def _workspace_box(workspace, n: int, like: torch.Tensor) -> torch.Tensor:
    """``(2, n)`` lower and upper corners, checked."""
    ws = as_tensor(workspace, "workspace", dtype=like.dtype, device=like.device)
    if ws.shape != (2, n):
        raise ShapeError(
            f"workspace: expected shape (2, {n}) (lower and upper corners), got shape {tuple(ws.shape)}"
        )
    check_finite(ws, "workspace")
    if (ws[0] > ws[1]).any():
        raise ConfigError("workspace: expected lower corner <= upper corner in every coordinate")
    return ws.clone()
