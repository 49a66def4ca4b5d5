"""The resolved-rate law shared by the joint-space policy and the IK solver.

A task twist ``[v; w]`` becomes joint velocities ``q_dot = J^# [v; w] + (I - J^# J) q_dot_0``
with a damped least-squares pseudo-inverse ``J^#`` (:func:`dls`), a null-space push
``q_dot_0`` toward the middle of the joint ranges, a uniform scaling to the joint speed
limits and a brake before the position limits (:class:`Resolver`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .._validation import check_positive
from .model import SerialRobot, yaw_of

__all__ = ["Resolver", "check_gains", "dls", "orientation_velocity", "wrap"]


def wrap(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``[-pi, pi)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def orientation_velocity(rotation, yaw_des, gain_yaw: float, gain_tilt: float) -> torch.Tensor:
    """Angular velocity ``(B, 3)`` that points the tool down and turns it to ``yaw_des``.

    Roll/pitch: ``w_xy = k_tilt (z_tool x (-e_z))_xy = k_tilt (-z_y, z_x)``, the small-angle
    rotation that takes the tool axis onto ``-e_z``. Yaw: ``w_z = k_yaw wrap(yaw_des - yaw)``.
    """
    z = rotation[..., :, 2]  # (B, 3) tool z axis
    yaw_err = wrap(yaw_des - yaw_of(rotation))  # (B,)
    return torch.stack([-gain_tilt * z[..., 1], gain_tilt * z[..., 0], gain_yaw * yaw_err], dim=-1)


def dls(J: torch.Tensor, damping: float, threshold: float) -> torch.Tensor:
    """Damped least-squares pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1``, shape ``(B, n_dof, 6)``.

    ``lambda^2 = damping^2 (1 - (s_min / threshold)^2)`` when the smallest singular value
    ``s_min`` of ``J`` is below ``threshold`` and 0 otherwise (plus ``1e-12 damping^2`` to keep
    the solve regular): the exact pseudo-inverse away from singularities, bounded gains
    (at most ``1 / (2 lambda)``) at them.
    """
    s_min = torch.linalg.svdvals(J)[..., -1]  # (B,)
    ratio = (s_min / threshold).clamp(max=1.0)
    lam2 = damping**2 * ((1.0 - ratio**2) + 1e-12)  # (B,)
    JJt = J @ J.transpose(-1, -2)  # (B, 6, 6)
    eye = torch.eye(J.shape[-2], dtype=J.dtype, device=J.device)
    return torch.linalg.solve(JJt + lam2[:, None, None] * eye, J).transpose(-1, -2)  # (B, n_dof, 6)


class Resolver(nn.Module):
    """Shared resolved-rate law: task velocity -> joint velocity with limits (see module doc)."""

    robot: SerialRobot
    damping: float
    singular_threshold: float
    null_gain: float
    velocity_scale: float
    limit_margin: float

    def _joint_velocity(self, q, twist, J) -> torch.Tensor:
        """``q (B, n_dof)``, ``twist (B, 6)``, ``J (B, 6, n_dof)`` -> ``q_dot (B, n_dof)``."""
        r = self.robot
        Jp = dls(J, self.damping, self.singular_threshold)  # (B, n_dof, 6)
        qdot = (Jp @ twist.unsqueeze(-1)).squeeze(-1)  # (B, n_dof)
        if self.null_gain > 0:
            mid = 0.5 * (r.lower + r.upper)
            half = 0.5 * (r.upper - r.lower)
            finite = torch.isfinite(half)
            push = torch.where(
                finite, -(q - mid) / torch.where(finite, half, 1.0), 0.0
            )  # (B, n_dof)
            eye = torch.eye(r.n_dof, dtype=q.dtype, device=q.device)
            N = eye - Jp @ J  # (B, n_dof, n_dof)
            qdot = qdot + self.null_gain * (N @ push.unsqueeze(-1)).squeeze(-1)
        # joint speed limits: one factor for all joints keeps the task direction
        vmax = self.velocity_scale * r.velocity_limit
        factor = (qdot.abs() / vmax).amax(dim=-1, keepdim=True).clamp(min=1.0)  # (B, 1)
        qdot = qdot / factor
        # position limits: brake velocities toward a limit inside the margin, 0 at the limit
        m = self.limit_margin
        to_upper = ((r.upper - q) / m).clamp(0.0, 1.0)
        to_lower = ((q - r.lower) / m).clamp(0.0, 1.0)
        return torch.where(qdot > 0, qdot * to_upper, qdot * to_lower)


def check_gains(**kwargs) -> None:
    for name, value in kwargs.items():
        check_positive(value, name, allow_zero=name in ("null_gain", "gain_hold"))
