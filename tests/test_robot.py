"""Tests of lsdtorch.robot, the Panda model and the pick-and-place demonstrations."""

from __future__ import annotations

import doctest
import importlib
import io
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.experiments.pick_place import demo_path as pick_place_demo_path
from lsdtorch.robot import (
    PANDA_HOME,
    JointSpacePolicy,
    down_quaternion,
    load_panda,
    load_robot,
    panda_urdf_path,
    solve_ik,
    yaw_of,
)

ROOT = Path(__file__).resolve().parents[1]
DEMOS = pick_place_demo_path()
F64 = torch.float64

# Franka's modified DH table (a, d, alpha), joints 1..7 and the flange
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),
]
LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def _mdh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Craig's modified DH transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_fk(q: np.ndarray) -> np.ndarray:
    """TCP pose (4, 4) of the Panda from the DH table, independent of the URDF."""
    T = np.eye(4)
    for (a, d, alpha), theta in zip(DH, list(q) + [0.0], strict=True):
        T = T @ _mdh(a, d, alpha, theta)
    c, s = math.cos(-math.pi / 4), math.sin(-math.pi / 4)
    hand = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    tcp = np.eye(4)
    tcp[2, 3] = 0.1034
    return T @ hand @ tcp


class Attractor(nn.Module):
    """Stand-in task policy: ``f(x) = -k (x - goal)``."""

    def __init__(self, goal, k: float = 2.0, workspace=None):
        super().__init__()
        self.register_buffer("goal", torch.as_tensor(goal, dtype=F64))
        if workspace is not None:
            self.register_buffer("workspace", torch.as_tensor(workspace, dtype=F64))
        self.k = k

    def forward(self, x):
        return -self.k * (x - self.goal)


class RadialYaw(nn.Module):
    """Stand-in dependent model: yaw facing the goal from the base, ``atan2(g_y, g_x)``."""

    def forward(self, x, g):
        return torch.atan2(g[1], g[0]).expand(x.shape[0], 1)


@pytest.fixture(scope="module")
def panda():
    return load_panda()


@pytest.fixture
def home():
    return torch.tensor(PANDA_HOME, dtype=F64)


def random_q(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.uniform(LOWER, UPPER, size=(n, 7)))


# -- the model ------------------------------------------------------------------------------
def test_urdf_fk_matches_dh_table(panda):
    q = random_q(64, seed=1)
    expected = torch.as_tensor(np.stack([dh_fk(qi) for qi in q.numpy()]))
    pos, rot = panda.forward_kinematics(q)
    torch.testing.assert_close(pos, expected[:, :3, 3], atol=1e-9, rtol=0)
    torch.testing.assert_close(rot, expected[:, :3, :3], atol=1e-9, rtol=0)


def test_home_pose(panda, home):
    pos, rot = panda.forward_kinematics(home)
    torch.testing.assert_close(
        pos, torch.tensor([0.30689, 0.0, 0.48688], dtype=F64), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        rot, torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)), atol=1e-12, rtol=0
    )
    assert abs(float(yaw_of(rot))) < 1e-12


def test_limits_from_urdf(panda):
    torch.testing.assert_close(panda.lower, torch.as_tensor(LOWER), atol=0, rtol=0)
    torch.testing.assert_close(panda.upper, torch.as_tensor(UPPER), atol=0, rtol=0)
    assert panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]


def test_urdf_file_is_generated_output():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "make_panda_urdf", ROOT / "data" / "robots" / "make_panda_urdf.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.make_panda_urdf() == panda_urdf_path().read_text()


def test_jacobian_matches_finite_differences(panda):
    q = random_q(8, seed=2)
    J = panda.jacobian(q)  # (8, 6, 7)
    assert J.shape == (8, 6, 7)
    h = 1e-6
    for i in range(7):
        e = torch.zeros(7, dtype=F64)
        e[i] = h
        p_plus, R_plus = panda.forward_kinematics(q + e)
        p_minus, R_minus = panda.forward_kinematics(q - e)
        v = (p_plus - p_minus) / (2 * h)
        dR = (R_plus - R_minus) / (2 * h)
        _, R = panda.forward_kinematics(q)
        W = dR @ R.transpose(-1, -2)  # skew(omega)
        w = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], dim=-1)
        torch.testing.assert_close(J[:, :3, i], v, atol=1e-8, rtol=0)
        torch.testing.assert_close(J[:, 3:, i], w, atol=1e-8, rtol=0)


def test_batched_equals_loop(panda):
    q = random_q(5, seed=3)
    J = panda.jacobian(q)
    p, _ = panda.forward_kinematics(q)
    for k in range(5):
        torch.testing.assert_close(panda.jacobian(q[k]), J[k], atol=1e-14, rtol=0)
        torch.testing.assert_close(panda(q[k]), p[k], atol=1e-14, rtol=0)
    assert panda.jacobian(q.reshape(5, 1, 7)).shape == (5, 1, 6, 7)


def test_unknown_link_lists_valid_names():
    with pytest.raises(
        ConfigError, match=r"end_link: expected one of .*'panda_hand_tcp'.*got 'gripper'"
    ):
        load_robot(panda_urdf_path(), "gripper")


def test_load_robot_text_and_bad_path():
    text = panda_urdf_path().read_text()
    r = load_robot(text, "panda_link8")
    assert r.n_dof == 7
    with pytest.raises(ConfigError, match="urdf: expected URDF text or the path"):
        load_robot("no/such/file.urdf", "panda_link8")


def test_wrong_joint_length_raises(panda, home):
    with pytest.raises(
        ShapeError, match=r"q: expected joint positions of shape \(\.\.\., 7\).*got shape \(6,\)"
    ):
        panda.forward_kinematics(home[:6])
    policy = JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), panda)
    with pytest.raises(ShapeError, match=r"q: expected .*\(\.\.\., 7\).*got shape \(2, 8\)"):
        policy(torch.zeros(2, 8, dtype=F64))
    with pytest.raises(ShapeError, match=r"q0: expected"):
        policy.rollout(home[:3], 0.01, 5)


# -- the policy -----------------------------------------------------------------------------
def test_singular_configurations_are_finite(panda):
    q = torch.tensor(
        [
            [0.0, 0.0, 0.0, -0.0698, 0.0, 1.5, 0.0],  # elbow at its straight-arm limit
            [0.0, 0.0, 0.0, -0.0698, 0.0, 0.0, 0.0],  # stretched straight up, wrist aligned
            [0.0, -0.5, 0.0, -2.0, 0.0, 0.0, 0.7],  # wrist axes 5 and 7 parallel (q6 = 0)
            [0.0, 0.0, 0.0, -0.0698, 0.0, -0.0175, 0.0],  # stretched up, q6 at its lower limit
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # exactly singular (q4 = 0, beyond its limit)
        ],
        dtype=F64,
    )
    s_min = torch.linalg.svdvals(panda.jacobian(q))[:, -1]
    assert bool((s_min[[0, 1, 3, 4]] < 0.05).all()) and float(s_min[4]) < 1e-9  # damping zone
    policy = JointSpacePolicy(Attractor([0.4, 0.3, 0.2], k=5.0), panda, yaw=1.0)
    qdot = policy(q)
    assert qdot.shape == (5, 7)
    assert bool(torch.isfinite(qdot).all())
    assert bool((qdot.abs() <= panda.velocity_limit + 1e-12).all())


def _run(policy, q, dt, n_steps):
    """Euler without clamping: the policy alone must keep q inside the limits."""
    lo, hi = policy.robot.lower, policy.robot.upper
    for _ in range(n_steps):
        q = q + dt * policy(q)
        assert bool(((q >= lo) & (q <= hi)).all()), "joint limit crossed"
    return q


def test_reaches_goal_grid(panda, home):
    block = torch.tensor([0.5, 0.0, 0.05], dtype=F64)
    policy = JointSpacePolicy(Attractor(block), panda, yaw_model=RadialYaw())
    for dx in (-0.05, 0.0, 0.05):
        for dy in (-0.05, 0.0, 0.05):
            goal = block + torch.tensor([dx, dy, 0.0], dtype=F64)
            policy.goal = goal
            q = _run(policy, home.clone(), dt=0.02, n_steps=250)
            p, yaw = policy.end_effector(q)
            assert float((p - goal).norm()) < 5e-3
            yaw_goal = math.atan2(float(goal[1]), float(goal[0]))
            assert abs(float(yaw) - yaw_goal) < math.radians(5)
            _, R = panda.forward_kinematics(q)
            assert float(R[2, 2]) < -math.cos(math.radians(5))  # still pointing down


def test_goal_moved_mid_run(panda, home):
    a = torch.tensor([0.45, 0.15, 0.1], dtype=F64)
    b = torch.tensor([0.55, -0.15, 0.05], dtype=F64)
    policy = JointSpacePolicy(Attractor(a), panda, yaw=0.4)
    goals = torch.cat([a.expand(120, 3), b.expand(200, 3)])
    out = policy.rollout(home, dt=0.02, n_steps=320, goal=goals)
    assert out.q.shape == (321, 7) and out.position.shape == (321, 3) and out.yaw.shape == (321,)
    assert float((out.position[119] - a).norm()) < 0.02  # was heading to a
    assert float((out.position[-1] - b).norm()) < 5e-3
    assert abs(float(out.yaw[-1]) - 0.4) < math.radians(5)
    torch.testing.assert_close(policy.goal, a)  # restored
    batched = policy.rollout(home.expand(2, 7), dt=0.02, n_steps=10)
    assert batched.q.shape == (2, 11, 7)


def test_planar_policy_holds_height(panda, home):
    goal = torch.tensor([0.5, 0.1], dtype=F64)
    hold = torch.tensor([0.0, 0.0, 0.15], dtype=F64)
    policy = JointSpacePolicy(Attractor(goal), panda, position_dims=(0, 1), hold_position=hold)
    out = policy.rollout(home, dt=0.02, n_steps=250)
    torch.testing.assert_close(
        out.position[-1], torch.tensor([0.5, 0.1, 0.15], dtype=F64), atol=5e-3, rtol=0
    )


class Descend(nn.Module):
    """Stand-in dependent height: ``z = 0.05 + 0.5 ||x - g||``."""

    def forward(self, x, g):
        return 0.05 + 0.5 * (x - g).norm(dim=-1, keepdim=True)


class WrongWidth(nn.Module):
    def forward(self, x, g):
        return torch.zeros(x.shape[0], 2, dtype=x.dtype)


def test_planar_policy_with_dependent_height(panda, home):
    goal = torch.tensor([0.5, -0.1], dtype=F64)
    policy = JointSpacePolicy(
        Attractor(goal), panda, position_dims=(0, 1), position_model=Descend()
    )
    out = policy.rollout(home, dt=0.02, n_steps=250)
    torch.testing.assert_close(
        out.position[-1], torch.tensor([0.5, -0.1, 0.05], dtype=F64), atol=5e-3, rtol=0
    )
    bad = JointSpacePolicy(
        Attractor(goal), panda, position_dims=(0, 1), position_model=WrongWidth()
    )
    with pytest.raises(ShapeError, match=r"position_model: expected an output of shape \(1, 1\)"):
        bad(home)


def test_save_load_round_trip(panda, home):
    policy = JointSpacePolicy(Attractor([0.5, 0.1, 0.1]), panda, yaw_model=RadialYaw())
    q = torch.stack([home, home + 0.1])
    expected = policy(q)
    buf = io.BytesIO()
    torch.save(policy, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    assert torch.equal(loaded(q), expected)
    fresh = JointSpacePolicy(Attractor([0.0, 0.0, 0.0]), load_panda(), yaw_model=RadialYaw())
    fresh.load_state_dict(policy.state_dict())
    assert torch.equal(fresh(q), expected)
    assert "robot._extra_state" in policy.state_dict()


class Decay(nn.Module):
    """Stand-in tangent controller: ``r_dot = -r``."""

    def forward(self, r):
        return -r


def _turn(goal_yaw: float):
    """An orientation policy with the tangent flow ``r_dot = -r`` on the rotation vector from
    the goal (the tool pointing down at ``goal_yaw``)."""
    from lsdtorch.models import Energy, GaussianRBF, StablePolicy
    from lsdtorch.models.orientation import OrientationPolicy

    V = Energy(GaussianRBF(torch.zeros(1, 3, dtype=F64), 1.0))
    box = [[-4.0] * 3, [4.0] * 3]
    tangent = StablePolicy(V, Decay(), goal=[0.0] * 3, workspace=box, sigma=0.1)
    return OrientationPolicy(tangent, goal=down_quaternion(goal_yaw), order="wxyz")


def test_down_quaternion_points_down_at_the_yaw():
    from lsdtorch.models.rotations import quaternion_to_matrix

    yaws = torch.tensor([-2.0, -0.7, 0.0, 0.4, 1.5], dtype=F64)
    R = quaternion_to_matrix(down_quaternion(yaws))
    torch.testing.assert_close(yaw_of(R), yaws, atol=1e-12, rtol=0)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(5, 3)
    torch.testing.assert_close(R[..., :, 2], down, atol=1e-12, rtol=0)
    torch.testing.assert_close(
        R[2], torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)), atol=1e-12, rtol=0
    )


def test_orientation_policy_turns_the_tool(panda, home):
    """With ``orientation_policy`` the tool's angular velocity is that policy's ω at the tool
    quaternion (J θ̇ = (v, ω) away from limits and the speed cap), and the tool arrives at its
    goal orientation, re-targeted by setting its goal."""
    from lsdtorch.models.rotations import matrix_to_quaternion, quaternion_angle

    turn = _turn(0.3)
    policy = JointSpacePolicy(Attractor([0.45, 0.05, 0.2]), panda, orientation_policy=turn)
    q = home + 0.02
    p, R, J = panda.kinematics(q[None])
    twist = (J @ policy(q)[None, :, None])[0, :, 0]
    w = turn(matrix_to_quaternion(R, "R"))[0]
    torch.testing.assert_close(twist[3:], w, atol=1e-9, rtol=0)
    torch.testing.assert_close(twist[:3], -2.0 * (p[0] - policy.goal), atol=1e-9, rtol=0)
    for yaw in (0.3, -0.6):
        turn.goal = down_quaternion(yaw)
        out = policy.rollout(home, dt=0.02, n_steps=400)
        R_end = panda.forward_kinematics(out.q[-1])[1]
        angle = quaternion_angle(matrix_to_quaternion(R_end, "R"), down_quaternion(yaw))
        # r_dot = -r for 8 s from 0.3 or 0.6 rad: e^-8 of it, 1e-4 and 2e-4 rad
        assert float(angle) < math.radians(0.05)
        assert float((out.position[-1] - policy.goal).norm()) < 1e-4
        assert float(out.yaw[-1]) == pytest.approx(yaw, abs=1e-3)
    with pytest.raises(ConfigError, match="orientation_policy: expected yaw_model=None"):
        JointSpacePolicy(
            Attractor([0.5, 0.0, 0.1]), panda, yaw_model=RadialYaw(), orientation_policy=turn
        )
    with pytest.raises(ConfigError, match="orientation_policy: expected an OrientationPolicy"):
        JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), panda, orientation_policy=nn.Linear(4, 3))


def test_orientation_policy_saves_and_loads(panda, home, tmp_path):
    import lsdtorch

    policy = JointSpacePolicy(Attractor([0.45, 0.05, 0.2]), panda, orientation_policy=_turn(0.3))
    q = torch.stack([home, home + 0.1])
    path = tmp_path / "turn.lsd"
    lsdtorch.save(policy, path)
    loaded = lsdtorch.load(path, classes=[Attractor, Decay])
    assert torch.equal(loaded(q), policy(q))
    torch.testing.assert_close(loaded.orientation_policy.goal, down_quaternion(0.3))
    # a policy saved before the attribute existed has none: the yaw law, as before
    plain = JointSpacePolicy(Attractor([0.45, 0.05, 0.2]), panda)
    expected = plain(q)
    del plain.orientation_policy
    assert torch.equal(plain(q), expected)


def test_to_float32(panda, home):
    policy = JointSpacePolicy(Attractor([0.5, 0.1, 0.1]), load_panda()).to(torch.float32)
    out = policy(home.float())
    assert out.dtype == torch.float32
    expected = JointSpacePolicy(Attractor([0.5, 0.1, 0.1]), panda)(home)
    torch.testing.assert_close(out.double(), expected, atol=1e-4, rtol=1e-4)


def test_goal_checks(panda):
    ws = [[0.2, -0.5, 0.0], [0.7, 0.5, 0.5]]
    policy = JointSpacePolicy(Attractor([0.5, 0.0, 0.1], workspace=ws), panda)
    with pytest.warns(UserWarning, match="goal: .* outside the workspace box"):
        policy.goal = torch.tensor([0.9, 0.0, 0.1], dtype=F64)
    with pytest.raises(ShapeError, match=r"goal: expected shape \(\.\.\., 3\)"):
        policy.goal = torch.zeros(2, dtype=F64)
    with pytest.raises(ShapeError, match=r"workspace: expected shape \(2, 3\)"):
        JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), panda, workspace=torch.zeros(2, 2))
    with pytest.raises(ConfigError, match="position_dims"):
        JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), panda, position_dims=(0, 3))
    with pytest.raises(ConfigError, match="damping: expected a positive number"):
        JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), panda, damping=-1.0)


def test_solve_ik(panda):
    target = torch.tensor([[0.5, 0.2, 0.05], [0.3, -0.45, 0.025]], dtype=F64)
    res = solve_ik(panda, target, torch.tensor([0.5, -math.pi / 2], dtype=F64))
    assert bool(res.converged.all())
    torch.testing.assert_close(panda(res.q), target, atol=1e-4, rtol=0)


@pytest.mark.parametrize("module", ["model", "joint_policy", "ik", "resolve"])
def test_docstring_examples(module):
    mod = importlib.import_module(f"lsdtorch.robot.{module}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


# -- the demonstrations ---------------------------------------------------------------------
def test_pick_place_demos():
    data = np.load(DEMOS)
    n = int(data["n_demos"])
    assert n == 8
    modes, phases = set(), set()
    for k in range(n):
        pos, t, goal, yaw = (
            data[f"positions_{k}"],
            data[f"times_{k}"],
            data[f"goal_{k}"],
            data[f"yaw_{k}"],
        )
        assert (
            pos.ndim == 2
            and pos.shape[1] == 3
            and t.shape == (len(pos),)
            and yaw.shape == (len(pos),)
        )
        assert goal.shape == (3,)
        np.testing.assert_array_equal(pos[-1], goal)
        assert pos[:, 2].min() >= float(data["table_z"]) + 0.02 - 1e-12
        assert np.all(np.diff(t) > 0) and t[0] == 0.0
        assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 0.01  # smooth, no jumps
        modes.add(str(data[f"mode_{k}"]))
        phases.add(str(data[f"phase_{k}"]))
    assert modes == {"side", "front"} and phases == {"pick", "place"}
    goals = {tuple(data[f"goal_{k}"]) for k in range(n)}
    assert len(goals) == 4


def test_the_generator_writes_the_model_the_package_reads():
    """One copy of the Panda: package data, written by data/robots/make_panda_urdf.py."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "make_panda_urdf", ROOT / "data" / "robots" / "make_panda_urdf.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.model_path() == panda_urdf_path()
    assert load_panda().urdf == panda_urdf_path().read_text()
