"""The pick-and-place experiment with the LEARNED policy (paper §IV-B).

One fit of the pick phase (small config, :data:`lsdtorch.experiments.pick_place.FAST_CONFIG`) serves
every test of the module.
"""

from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
import torch

from lsdtorch.exceptions import ConfigError, DataError
from lsdtorch.experiments import pick_place as pp
from lsdtorch.robot import PANDA_HOME, JointSpacePolicy
from lsdtorch.robot.dependent import DependentModel

PICK_CENTER = (0.525, 0.0)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small problems: one thread avoids oversubscription on a shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def demos():
    return pp.load_pick_place()


@pytest.fixture(scope="module")
def model(demos, one_thread):
    return pp.fit_pick_place(demos, phases=("pick",))


@pytest.fixture(scope="module")
def home():
    return torch.tensor(PANDA_HOME, dtype=torch.float64)


def test_fit_is_verified(model):
    assert model.fits["pick"].verified
    assert set(model.policies) == {"pick"}
    assert model.train_seconds > 0


def test_nine_novel_goals_from_home(model, demos, home):
    grid = pp.novel_grid(PICK_CENTER)
    demo_goals = np.stack([d.goal[:2] for d in demos])
    assert np.linalg.norm(grid.reshape(-1, 1, 2) - demo_goals, axis=-1).min() > 0.02  # novel
    for goal in grid.reshape(-1, 2):
        trial = pp.evaluate(model.policies["pick"], demos, "pick", goal, home)
        assert trial.position_error < 5e-3, (goal, trial.position_error)
        assert trial.yaw_error < 5.0, (goal, trial.yaw_error)
        assert trial.limit_violations == 0
        assert trial.approach_angle_error < 30.0  # the demonstrated (front) mode
        assert trial.clearance > 0.02
        assert trial.success


def test_goal_moved_mid_run(model, demos, home):
    n_steps, dt = 300, 0.04
    s = np.clip((np.arange(n_steps) * dt - 3.0) / 2.0, 0.0, 1.0)[:, None]
    path = np.array(PICK_CENTER) + s * np.array([0.05, 0.05])
    trial = pp.evaluate(model.policies["pick"], demos, "pick", path, home, dt=dt, n_steps=n_steps)
    torch.testing.assert_close(trial.rollout.goal[-1], torch.as_tensor(path[-1]))
    assert trial.position_error < 5e-3 and trial.yaw_error < 5.0 and trial.limit_violations == 0
    # the goal restored afterwards
    torch.testing.assert_close(
        model.policies["pick"].goal, torch.tensor([0.55, 0.05], dtype=torch.float64)
    )


def test_goal_set_before_rollout(model, demos, home):
    policy = model.policies["pick"]
    saved = policy.goal.clone()
    try:
        policy.goal = [0.50, -0.05]
        trial = pp.evaluate(policy, demos, "pick", policy.goal.clone(), home)
        assert trial.position_error < 5e-3
    finally:
        policy.goal = saved


def test_dependent_reproduces_demo_yaw(model, demos):
    """Yaw from h(x, g) on the demonstrations' own points: max 6 deg, rms 2 deg, 1 deg at the goal."""
    h = model.dependent["pick"]["yaw"]
    for d in demos:
        if d.phase != "pick":
            continue
        y = h(torch.as_tensor(d.positions[:, :2]), torch.as_tensor(d.goal[:2]))
        yaw = torch.atan2(y[:, 1], y[:, 0]).numpy()
        err = np.degrees(np.abs((yaw - d.yaw + np.pi) % (2 * np.pi) - np.pi))
        assert err.max() < 6.0 and np.sqrt((err**2).mean()) < 2.0 and err[-1] < 1.0, err.max()
    hz = model.dependent["pick"]["height"]
    for d in demos:
        if d.phase == "pick":
            z = hz(torch.as_tensor(d.positions[:, :2]), torch.as_tensor(d.goal[:2]))[:, 0].numpy()
            assert np.abs(z - d.positions[:, 2]).max() < 5e-3


def test_save_load_round_trip(model, home):
    policy = model.policies["pick"]
    buf = io.BytesIO()
    torch.save(policy, buf)
    buf.seek(0)
    loaded = torch.load(buf)  # weights_only=True (the default) reads it
    assert isinstance(loaded, JointSpacePolicy)
    q = home + 0.05 * torch.randn(
        4, 7, generator=torch.Generator().manual_seed(3), dtype=torch.float64
    )
    with torch.no_grad():
        torch.testing.assert_close(loaded(q), policy(q))
        a = policy.rollout(home, 0.02, 50, goal=torch.tensor([0.5, 0.0]))
        b = loaded.rollout(home, 0.02, 50, goal=torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(a.q, b.q)
    # state_dict round trip into a copy whose weights were zeroed
    copy = torch.load(io.BytesIO(buf.getvalue()))
    for p in copy.parameters():
        p.data.zero_()
    copy.load_state_dict(policy.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(copy(q), policy(q))


def test_goal_outside_workspace_warns(model):
    policy = model.policies["pick"]
    saved = policy.goal.clone()
    try:
        with pytest.warns(UserWarning, match="goal: .* outside the workspace box"):
            policy.goal = [1.5, 0.0]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            policy.goal = [0.5, 0.0]  # inside: no warning
    finally:
        policy.goal = saved


def test_scoring_helpers(demos):
    assert pp.expected_mode(demos, "pick", [0.5, 0.0]) == "front"
    assert pp.expected_mode(demos, "pick", [0.3, 0.4]) == "side"
    assert pp.mode_yaw("side", [0.3, -0.4]) == pytest.approx(-math.pi / 2)
    path = np.stack([np.linspace(0.2, 0.5, 31), np.zeros(31), np.zeros(31)], -1)
    np.testing.assert_allclose(pp.approach_direction(path, [0.5, 0.0]), [1.0, 0.0])
    assert pp.novel_grid([0.5, 0.0]).shape == (3, 3, 2)
    with pytest.raises(ConfigError, match="phase: expected one of"):
        pp.task_demonstrations(demos, "lift")
    with pytest.raises(ConfigError, match="mode: expected"):
        pp.mode_direction("up", [0, 0])
    with pytest.raises(DataError, match="no such file"):
        pp.load_pick_place("/nonexistent/demos.npz")


def test_task_demonstrations_are_goal_relative(demos):
    d = pp.task_demonstrations(demos, "place")
    assert d.n == 2 and d.n_demos == 4
    torch.testing.assert_close(d.goal, torch.zeros(2, dtype=torch.float64))
    for p in d.positions:
        torch.testing.assert_close(p[-1], torch.zeros(2, dtype=torch.float64))
    x, g, y = pp.dependent_training_set(demos, "pick", 0.1, 3)
    assert x.shape == g.shape and y.shape == (len(x), 3)
    assert len(x) == 9 * sum(len(d.times) for d in demos if d.phase == "pick")
    assert isinstance(DependentModel(2, 1, 3, inputs="offset"), DependentModel)


def test_lift_configuration_raises_the_tcp(home):
    """The place phase's start: the TCP ``height`` m straight up, the yaw held."""
    from lsdtorch.robot import load_panda, yaw_of

    robot = load_panda()
    p0, R0 = robot.forward_kinematics(home)
    q = pp.lift_configuration(robot, home, height=0.1)
    p1, R1 = robot.forward_kinematics(q)
    torch.testing.assert_close(
        p1 - p0, torch.tensor([0.0, 0.0, 0.1], dtype=p0.dtype), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(yaw_of(R1), yaw_of(R0), atol=1e-3, rtol=0)
