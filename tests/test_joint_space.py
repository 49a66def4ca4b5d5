"""The 6-D and 7-D robot demonstrations (lsdtorch.experiments.joint_space) and the synthetic ones."""

from __future__ import annotations

import math

import pytest
import torch

from lsdtorch.datasets import helix_demos, synthetic_demos
from lsdtorch.exceptions import ConfigError
from lsdtorch.experiments.joint_space import (
    PICK_GOAL,
    panda_joint_demos,
    panda_pose_demos,
    rotation_vector,
)
from lsdtorch.robot import load_panda

D = torch.float64


def test_joint_demos_end_at_one_configuration_that_reaches_the_block():
    demos = panda_joint_demos(n_steps=30, n_demos=2)
    assert demos.n == 7 and demos.n_demos == 2
    assert [tuple(p.shape) for p in demos.positions] == [(30, 7), (30, 7)]
    for p in demos.positions:  # goal-relative: every demonstration ends at the goal
        torch.testing.assert_close(p[-1], torch.zeros(7, dtype=D), atol=1e-12, rtol=0)
    robot = load_panda()
    pos, R = robot.forward_kinematics(demos.goal[None])
    torch.testing.assert_close(pos[0], torch.tensor(PICK_GOAL, dtype=D), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        R[0, :, 2], torch.tensor([0.0, 0.0, -1.0], dtype=D), atol=1e-3, rtol=0
    )
    # the joint paths move continuously (no IK branch jumps)
    for p in demos.positions:
        assert float((p[1:] - p[:-1]).norm(dim=-1).max()) < 0.5


def test_pose_demos_are_position_and_rotation_vector_relative_to_the_goal_pose():
    joints = panda_joint_demos(n_steps=30, n_demos=2)
    poses = panda_pose_demos(n_steps=30, n_demos=2)
    assert poses.n == 6
    robot = load_panda()
    q0 = joints.positions[1][0] + joints.goal
    p0, R0 = robot.forward_kinematics(q0[None])
    pg, Rg = robot.forward_kinematics(joints.goal[None])
    torch.testing.assert_close(poses.positions[1][0, :3], (p0 - pg)[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(
        poses.positions[1][0, 3:], rotation_vector(Rg[0].T @ R0[0]), atol=1e-12, rtol=0
    )


def test_rotation_vector_inverts_axis_angle():
    axis = torch.tensor([1.0, -2.0, 0.5], dtype=D)
    axis = axis / axis.norm()
    for angle in (1e-8, 0.3, 2.5):
        K = torch.tensor(
            [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=D
        )
        R = torch.linalg.matrix_exp(angle * K)
        torch.testing.assert_close(rotation_vector(R), angle * axis, atol=1e-10, rtol=0)
    with pytest.raises(ConfigError, match=r"R: expected rotation matrices"):
        rotation_vector(torch.eye(4, dtype=D))
    with pytest.raises(ConfigError, match="n_demos: expected 1 to 4"):
        panda_joint_demos(n_steps=30, n_demos=5)


def test_synthetic_and_helix_demos_end_at_rest_at_the_goal():
    for demos, n in ((synthetic_demos(5, 3, 50), 5), (helix_demos(4, 60), 3)):
        assert demos.n == n
        for p in demos.positions:
            torch.testing.assert_close(p[-1], torch.zeros(n, dtype=D), atol=1e-12, rtol=0)
            assert float(p[0].norm()) > 0.5
    with pytest.raises(ConfigError, match="n_steps: expected at least 10"):
        synthetic_demos(3, 3, 5)
    assert math.isfinite(float(torch.cat(helix_demos().positions).sum()))
