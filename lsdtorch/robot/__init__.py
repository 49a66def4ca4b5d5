"""The robot layer: from a task-space policy to a serial arm's joints.

- :mod:`~lsdtorch.robot.model` -- :class:`SerialRobot` from a URDF (pytorch-kinematics),
  :func:`load_panda`, :func:`load_robot` (URDF or MJCF);
- :mod:`~lsdtorch.robot.formats` -- MJCF to URDF, model files inside installed wheels;
- :mod:`~lsdtorch.robot.resolve` -- the resolved-rate law (damped pseudo-inverse, limits);
- :mod:`~lsdtorch.robot.joint_policy` -- :class:`JointSpacePolicy`, ``q -> q_dot``;
- :mod:`~lsdtorch.robot.pose_joint` -- :class:`PoseJointPolicy`, a pose policy through the 6-D Jacobian;
- :mod:`~lsdtorch.robot.ik` -- :func:`solve_ik`;
- :mod:`~lsdtorch.robot.dependent` -- dependent dimensions ``y = h(x, g)`` (paper eq. 20).
"""

from .dependent import DependentModel, fit_dependent
from .formats import installed_model, mjcf_to_urdf
from .ik import IKResult, solve_ik
from .joint_policy import JointRollout, JointSpacePolicy
from .model import (
    PANDA_HOME,
    SerialRobot,
    down_quaternion,
    load_panda,
    load_robot,
    panda_urdf_path,
    yaw_of,
)
from .pose_joint import PoseJointPolicy, PoseRollout

__all__ = [
    "PANDA_HOME",
    "PoseJointPolicy",
    "PoseRollout",
    "DependentModel",
    "IKResult",
    "JointRollout",
    "JointSpacePolicy",
    "SerialRobot",
    "down_quaternion",
    "fit_dependent",
    "installed_model",
    "load_panda",
    "load_robot",
    "mjcf_to_urdf",
    "panda_urdf_path",
    "solve_ik",
    "yaw_of",
]
