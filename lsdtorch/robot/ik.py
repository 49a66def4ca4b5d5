"""Batched inverse kinematics for "tool pointing down" poses, by the same resolved-rate law."""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._validation import as_tensor, check_finite, check_last_dim, check_positive
from ..exceptions import ConfigError, ShapeError
from .model import PANDA_HOME, SerialRobot, yaw_of
from .resolve import Resolver, orientation_velocity, wrap

__all__ = ["IKResult", "solve_ik"]


class IKResult(NamedTuple):
    """Result of :func:`solve_ik`."""

    q: torch.Tensor
    """Joint positions, shape ``(B, n_dof)``."""
    position_error: torch.Tensor
    """Distance to the target positions (m), shape ``(B,)``."""
    yaw_error: torch.Tensor
    """Absolute yaw error (rad), shape ``(B,)``."""
    tilt_error: torch.Tensor
    """Angle between the tool axis and ``-z`` (rad), shape ``(B,)``."""
    converged: torch.Tensor
    """Whether all three errors are within tolerance, shape ``(B,)`` (bool)."""


class _IKLaw(Resolver):
    def __init__(self, robot, damping, singular_threshold, null_gain, limit_margin):
        super().__init__()
        self.robot = robot
        self.damping = damping
        self.singular_threshold = singular_threshold
        self.null_gain = null_gain
        self.limit_margin = limit_margin
        self.velocity_scale = 1.0


def solve_ik(
    robot: SerialRobot,
    position,
    yaw=None,
    q0=None,
    *,
    n_iters: int = 300,
    step: float = 0.1,
    gain: float = 5.0,
    damping: float = 0.05,
    tol_position: float = 1e-4,
    tol_angle: float = 1e-3,
) -> IKResult:
    """Batched damped-least-squares inverse kinematics for "tool pointing down" poses.

    Integrates the same resolved-rate law as :class:`JointSpacePolicy` (damped
    pseudo-inverse, null-space push toward mid-range, joint-limit brake) toward fixed
    targets from ``q0``, so a converged solution is reachable within the joint limits.

    Parameters
    ----------
    robot : SerialRobot
        The arm.
    position : array-like, shape (B, 3)
        Target end-effector positions.
    yaw : array-like, shape (B,), optional
        Target yaw (radians); 0 if None.
    q0 : array-like, shape (n_dof,) or (B, n_dof), optional
        Start configuration(s); :data:`PANDA_HOME` for a 7-joint arm if None.
    n_iters : int, optional
        Number of iterations.
    step : float, optional
        Integration step of each iteration (s).
    gain : float, optional
        Proportional gain toward the target (1/s).
    damping : float, optional
        Largest damping of the pseudo-inverse.
    tol_position, tol_angle : float, optional
        Tolerances (m, rad) of ``converged``.

    Returns
    -------
    IKResult
    """
    check_positive(n_iters, "n_iters", integer=True)
    for name, v in (("step", step), ("gain", gain), ("damping", damping)):
        check_positive(v, name)
    dtype, device = robot.lower.dtype, robot.lower.device
    pos = as_tensor(position, "position", dtype=dtype, device=device)
    check_last_dim(pos, "position", 3, ndim=2)
    check_finite(pos, "position")
    B = pos.shape[0]
    if yaw is None:
        yaw_t = torch.zeros(B, dtype=dtype, device=device)
    else:
        yaw_t = as_tensor(yaw, "yaw", dtype=dtype, device=device)
        if yaw_t.shape != (B,):
            raise ShapeError(f"yaw: expected shape ({B},), got shape {tuple(yaw_t.shape)}")
    if q0 is None:
        if robot.n_dof != len(PANDA_HOME):
            raise ConfigError(
                f"q0: expected a start configuration for a {robot.n_dof}-joint arm, got None"
            )
        q0 = torch.tensor(PANDA_HOME, dtype=dtype, device=device)
    q = robot.check_joints(q0, "q0").expand(B, robot.n_dof).clone()
    law = _IKLaw(robot, damping, 0.05, 0.5, 0.1)
    for _ in range(n_iters):
        p, R, J = robot.kinematics(q)
        w = orientation_velocity(R, yaw_t, gain, gain)
        twist = torch.cat([gain * (pos - p), w], dim=-1)
        q = torch.minimum(
            torch.maximum(q + step * law._joint_velocity(q, twist, J), robot.lower), robot.upper
        )
    p, R = robot.forward_kinematics(q)
    perr = (p - pos).norm(dim=-1)
    yerr = wrap(yaw_t - yaw_of(R)).abs()
    terr = torch.arccos((-R[:, 2, 2]).clamp(-1.0, 1.0))
    ok = (perr <= tol_position) & (yerr <= tol_angle) & (terr <= tol_angle)
    return IKResult(q=q, position_error=perr, yaw_error=yerr, tilt_error=terr, converged=ok)
