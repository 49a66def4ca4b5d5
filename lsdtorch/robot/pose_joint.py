"""A pose policy on the arm: position and orientation through the full 6-D Jacobian.

A :class:`~lsdtorch.models.orientation.PosePolicy` maps the tool pose ``x = (p, q)``
(``(..., 7)``: position, then the unit quaternion w-first) to the twist ``(v, ω)``
(``(..., 6)``).  :class:`PoseJointPolicy` turns it into joint velocities:

1. forward kinematics: ``p(θ)`` and ``R(θ)`` of the end link, both in the robot's base
   frame (the world frame here), and ``q(θ)`` the quaternion of ``R`` (w-first, ``w >= 0``;
   the pose policy gives ``q`` and ``-q`` the same ``ω``);
2. the twist ``(v, ω) = pose_policy(p, q)``: ``v`` the linear velocity of the tool point,
   ``ω`` the **world-frame** angular velocity, ``Ṙ = [ω]_× R``;
3. ``θ̇ = J^# (v, ω) + (I - J^# J) θ̇_0`` with the geometric Jacobian ``J(θ)`` ``(6, n_dof)``
   of pytorch-kinematics: linear rows first, then the angular rows, both in the base frame
   (the same frame as ``ω``: ``[J_ω θ̇]_× = Ṙ R^T``, checked by finite differences of the
   forward kinematics in the tests), the damped pseudo-inverse, the null-space push to
   mid-range, the joint-speed scaling and the limit brake of :class:`~lsdtorch.robot.resolve.Resolver`
   (shared with :class:`~lsdtorch.robot.JointSpacePolicy`).

Away from singularities and limits, and while the speed scaling is inactive, the tool
pose follows the pose policy's flow exactly, so its certificate (position on ``R^3``,
orientation within ``certified_angle`` of the goal) carries over to the tool.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._validation import check_positive
from ..exceptions import ConfigError
from ..models.orientation import PosePolicy
from ..models.rotations import matrix_to_quaternion, quaternion_angle
from .model import SerialRobot
from .resolve import Resolver, check_gains

__all__ = ["PoseJointPolicy", "PoseRollout"]


class PoseJointPolicy(Resolver):
    """Drive a serial arm's tool pose with a :class:`PosePolicy`: ``θ (..., n_dof) -> θ̇``.

    Parameters
    ----------
    pose_policy : PosePolicy
        ``(p, q) (..., 7) -> (v, ω) (..., 6)``, world (base) frame, metres and radians.
    robot : SerialRobot
        The arm (:func:`~lsdtorch.robot.load_panda`); its base frame is the world frame.
    damping, singular_threshold, null_gain, limit_margin, velocity_scale : float, optional
        As for :class:`~lsdtorch.robot.JointSpacePolicy` (0.05, 0.05, 0.5, 0.1, 1.0).

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.robot import PANDA_HOME, PoseJointPolicy, load_panda
    >>> PoseJointPolicy(torch.nn.Linear(3, 3), load_panda())
    Traceback (most recent call last):
    ...
    lsdtorch.exceptions.ConfigError: pose_policy: expected a PosePolicy ((p, q) (..., 7) -> (v, ω) (..., 6)), got Linear; for a position-only policy use JointSpacePolicy
    """

    pose_policy: PosePolicy

    def __init__(
        self,
        pose_policy: PosePolicy,
        robot: SerialRobot,
        *,
        damping: float = 0.05,
        singular_threshold: float = 0.05,
        null_gain: float = 0.5,
        limit_margin: float = 0.1,
        velocity_scale: float = 1.0,
    ):
        super().__init__()
        if not isinstance(pose_policy, PosePolicy):
            raise ConfigError(
                "pose_policy: expected a PosePolicy ((p, q) (..., 7) -> (v, ω) (..., 6)), got "
                f"{type(pose_policy).__name__}; for a position-only policy use JointSpacePolicy"
            )
        if not isinstance(robot, SerialRobot):
            raise ConfigError(
                f"robot: expected a SerialRobot (see load_robot), got {type(robot).__name__}"
            )
        check_gains(
            damping=damping,
            singular_threshold=singular_threshold,
            null_gain=null_gain,
            limit_margin=limit_margin,
            velocity_scale=velocity_scale,
        )
        self.pose_policy = pose_policy
        self.robot = robot
        self.damping = float(damping)
        self.singular_threshold = float(singular_threshold)
        self.null_gain = float(null_gain)
        self.limit_margin = float(limit_margin)
        self.velocity_scale = float(velocity_scale)

    @property
    def goal(self) -> torch.Tensor:
        """``(7,)``: the pose policy's goal, position then quaternion (w-first)."""
        return self.pose_policy.goal

    def tool_pose(self, q) -> torch.Tensor:
        """Tool pose ``(p, quaternion w-first)`` in the world frame, ``(..., n_dof) -> (..., 7)``."""
        p, R = self.robot.forward_kinematics(self.robot.check_joints(q, "q"))
        return torch.cat([p, matrix_to_quaternion(R.to(torch.float64), "R").to(p)], dim=-1)

    def forward(self, q) -> torch.Tensor:
        """Joint velocities ``(..., n_dof)`` for joint positions ``q`` ``(..., n_dof)``.

        Raises
        ------
        ShapeError
            If ``q`` does not end in ``n_dof``.
        """
        q = self.robot.check_joints(q, "q")
        lead = q.shape[:-1]
        qb = q.reshape(-1, self.robot.n_dof)  # (B, n_dof)
        p, R, J = self.robot.kinematics(qb)  # (B, 3), (B, 3, 3), (B, 6, n_dof)
        quat = matrix_to_quaternion(R.to(torch.float64), "R").to(p)  # (B, 4) w-first
        twist = self.pose_policy(torch.cat([p, quat], dim=-1))  # (B, 6): v, ω (world)
        qdot = self._joint_velocity(qb, twist.to(p), J)
        return qdot.reshape(*lead, self.robot.n_dof)

    @torch.no_grad()
    def rollout(self, q0, dt: float, n_steps: int) -> PoseRollout:
        """Integrate ``θ̇ = self(θ)`` by explicit Euler steps, clamping ``θ`` to its limits.

        Parameters
        ----------
        q0 : torch.Tensor, shape (..., n_dof)
        dt : float
            Time step (s).
        n_steps : int

        Returns
        -------
        PoseRollout
            Joint path, tool pose path, position and angle errors to the goal, times.
        """
        check_positive(dt, "dt")
        check_positive(n_steps, "n_steps", integer=True)
        q = self.robot.check_joints(q0, "q0")
        lo, hi = self.robot.lower, self.robot.upper
        qs = [q]
        for _ in range(n_steps):
            q = torch.minimum(torch.maximum(q + dt * self(q), lo), hi)
            qs.append(q)
        qtraj = torch.stack(qs, dim=-2)  # (..., n_steps + 1, n_dof)
        pose = self.tool_pose(qtraj)  # (..., n_steps + 1, 7)
        goal = self.goal.to(pose)
        position_error = (pose[..., :3] - goal[:3]).norm(dim=-1)
        angle_error = quaternion_angle(pose[..., 3:], goal[3:])
        time = torch.arange(n_steps + 1, dtype=q.dtype, device=q.device) * dt
        return PoseRollout(qtraj, pose, position_error, angle_error, time)


class PoseRollout(NamedTuple):
    """Result of :meth:`PoseJointPolicy.rollout` (index 0 along time is the start)."""

    q: torch.Tensor
    """Joint positions, ``(..., n_steps + 1, n_dof)``."""
    pose: torch.Tensor
    """Tool poses ``(p, quaternion w-first)``, world frame, ``(..., n_steps + 1, 7)``."""
    position_error: torch.Tensor
    """Distance of the tool point to the goal position (m), ``(..., n_steps + 1)``."""
    angle_error: torch.Tensor
    """Angle between the tool orientation and the goal orientation (rad), ``(..., n_steps + 1)``."""
    time: torch.Tensor
    """Time stamps, ``(n_steps + 1,)``."""
