"""The pose policy on the Panda: (v, ω) through the full 6-D Jacobian (lsdtorch.robot.pose_joint)."""

from __future__ import annotations

import doctest
import math
import warnings

import pytest
import torch
from conftest import SMALL

from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.learn.orientation import fit_pose
from lsdtorch.models.rotations import (
    matrix_to_quaternion,
    quaternion_exp,
    quaternion_multiply,
)
from lsdtorch.robot import PANDA_HOME, PoseJointPolicy, load_panda

D = torch.float64
_CACHE: dict[str, object] = {}


def _home():
    return torch.tensor(PANDA_HOME, dtype=D)


def _fitted():
    """A pose policy fitted on 3 synthetic demonstrations near the Panda's home tool pose
    (goal: 5 cm off home, turned 0.3 rad about the world z axis)."""
    if "fit" not in _CACHE:
        robot = load_panda()
        p0, R0 = robot.forward_kinematics(_home())
        gp = p0 + torch.tensor([0.05, -0.03, -0.04], dtype=D)
        gq = quaternion_multiply(
            quaternion_exp(torch.tensor([0.0, 0.0, 0.3], dtype=D)), matrix_to_quaternion(R0)
        )
        s = torch.linspace(0, 1, 100, dtype=D)[:, None]
        dp = torch.tensor([[0.10, 0.08, 0.06], [-0.08, 0.10, -0.05], [0.06, -0.10, 0.08]], dtype=D)
        dr = torch.tensor([[0.3, -0.2, 0.4], [-0.25, 0.3, -0.3], [0.2, 0.25, 0.5]], dtype=D)
        positions = [gp + (1 - s) ** 2 * a for a in dp]
        orientations = [quaternion_multiply(quaternion_exp((1 - s) ** 2 * r), gq) for r in dr]
        with warnings.catch_warnings():
            warnings.simplefilter("error", category=UserWarning)
            res = fit_pose(positions, orientations, form="wxyz", dt=0.02, **SMALL)
        assert res.verified
        _CACHE["fit"] = res
        _CACHE["policy"] = PoseJointPolicy(res.policy, robot)
    return _CACHE["fit"], _CACHE["policy"]


def _starts(n=4, seed=0, spread=0.15):
    g = torch.Generator().manual_seed(seed)
    return _home() + spread * (2 * torch.rand(n, 7, generator=g, dtype=D) - 1)


def test_jacobian_rows_match_finite_differences_of_the_tool_pose():
    """pytorch-kinematics' Jacobian is in the base (world) frame, linear rows first: for
    each joint, ``J_v = dp/dθ`` and ``q̇ = ½ (0, J_ω) ⊗ q`` (world-frame ω, w-first) against
    central differences of the tool position and quaternion."""
    robot = load_panda()
    _, policy = _fitted()
    q = torch.cat([_home()[None], _starts(5, seed=1, spread=0.5)])  # (6, 7)
    J = robot.jacobian(q)  # (6, 6, 7)
    x = policy.tool_pose(q)
    h = 1e-6
    for i in range(7):
        e = torch.zeros(7, dtype=D)
        e[i] = h
        xp, xm = policy.tool_pose(q + e), policy.tool_pose(q - e)
        # one hemisphere (matrix_to_quaternion picks w >= 0, which can flip near w = 0)
        xp[:, 3:] *= torch.sign((xp[:, 3:] * x[:, 3:]).sum(-1, keepdim=True))
        xm[:, 3:] *= torch.sign((xm[:, 3:] * x[:, 3:]).sum(-1, keepdim=True))
        d = (xp - xm) / (2 * h)
        torch.testing.assert_close(J[:, :3, i], d[:, :3], atol=1e-8, rtol=0)
        w = torch.cat([torch.zeros(6, 1, dtype=D), J[:, 3:, i]], -1)
        torch.testing.assert_close(
            0.5 * quaternion_multiply(w, x[:, 3:]), d[:, 3:], atol=1e-8, rtol=0
        )


def test_the_tool_twist_is_the_pose_policys():
    """Away from singularities, limits and the speed cap, ``J θ̇`` is the pose policy's twist
    exactly (the null-space push does not disturb it); ``q`` and ``-q`` give one twist."""
    fit, policy = _fitted()
    q = _starts(3, seed=2, spread=0.05)
    qdot = policy(q)
    assert qdot.shape == (3, 7)
    twist = (load_panda().jacobian(q) @ qdot.unsqueeze(-1)).squeeze(-1)
    x = policy.tool_pose(q)
    torch.testing.assert_close(twist, fit.policy(x), atol=1e-9, rtol=0)
    xf = torch.cat([x[:, :3], -x[:, 3:]], -1)
    torch.testing.assert_close(fit.policy(xf), fit.policy(x), atol=1e-12, rtol=0)


def test_rollout_reaches_the_goal_pose(capsys):
    """From 4 starts near home (±0.15 rad per joint: 6 to 12 cm, 10° to 25° from the goal)
    the tool reaches the goal within 1 mm and 1°; the angular error at arrival is reported."""
    _, policy = _fitted()
    out = policy.rollout(_starts(4), dt=0.02, n_steps=400)
    assert out.q.shape == (4, 401, 7) and out.pose.shape == (4, 401, 7)
    assert float(out.position_error[:, 0].min()) > 0.05
    assert float(out.angle_error[:, 0].min()) > math.radians(5)
    assert float(out.position_error[:, -1].max()) < 1e-3
    assert float(out.angle_error[:, -1].max()) < math.radians(1)

    # arrival: the first step from which the position stays within 1 mm, the angle within 1°
    def arrival(inside):
        return inside.flip(-1).cumprod(-1).flip(-1).int().argmax(-1)  # (4,)

    a_pos = arrival(out.position_error < 1e-3)
    a_ang = arrival(out.angle_error < math.radians(1))
    assert bool((a_pos > 0).all() and (a_ang > 0).all())
    angle_at = out.angle_error.gather(-1, a_pos[:, None])[:, 0]
    with capsys.disabled():
        print(
            f"\npose on the Panda, 4 starts: position arrival (1 mm) {out.time[a_pos].tolist()} s, "
            f"orientation arrival (1°) {out.time[a_ang].tolist()} s; angular error at position "
            f"arrival {[round(math.degrees(a), 3) for a in angle_at.tolist()]} deg; final "
            f"{out.position_error[:, -1].max().item():.1e} m, "
            f"{math.degrees(out.angle_error[:, -1].max().item()):.1e} deg"
        )


def test_bad_input_names_the_argument():
    fit, policy = _fitted()
    robot = load_panda()
    with pytest.raises(ConfigError, match="pose_policy: expected a PosePolicy.*JointSpacePolicy"):
        PoseJointPolicy(fit.position.policy, robot)
    with pytest.raises(ConfigError, match="robot: expected a SerialRobot"):
        PoseJointPolicy(fit.policy, "panda")
    with pytest.raises(ConfigError, match="damping"):
        PoseJointPolicy(fit.policy, robot, damping=-1.0)
    with pytest.raises(ShapeError, match="q: expected joint positions of shape"):
        policy(torch.zeros(2, 6, dtype=D))
    with pytest.raises(ShapeError, match="q0: expected joint positions of shape"):
        policy.rollout(torch.zeros(3, dtype=D), dt=0.02, n_steps=2)
    with pytest.raises(ConfigError, match="dt"):
        policy.rollout(_home(), dt=0.0, n_steps=2)


def test_save_load_round_trip(tmp_path):
    """``lsdtorch.save/load`` and plain ``torch.load`` (weights only) give the same policy."""
    import lsdtorch

    _, policy = _fitted()
    q = _starts(2, seed=4)
    lsdtorch.save(policy, tmp_path / "pose_joint.lsd")
    again = lsdtorch.load(tmp_path / "pose_joint.lsd")
    assert isinstance(again, PoseJointPolicy)
    torch.testing.assert_close(again(q), policy(q), rtol=0, atol=0)
    torch.save(policy, tmp_path / "pose_joint.pt")
    torch.testing.assert_close(torch.load(tmp_path / "pose_joint.pt")(q), policy(q), rtol=0, atol=0)


def test_docstring_examples():
    import lsdtorch.robot.pose_joint as mod

    assert doctest.testmod(mod, optionflags=doctest.ELLIPSIS).failed == 0
