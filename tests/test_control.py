"""Action maps and the Gymnasium runner (lsdtorch.control)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL
from problems import linear_system_demos

from lsdtorch import fit
from lsdtorch.control import ActionMap, PolicyRunner
from lsdtorch.exceptions import ConfigError, ShapeError

gym = pytest.importorskip("gymnasium")

F64 = torch.float64


@pytest.mark.parametrize("kind", ["velocity", "delta", "target"])
def test_action_maps_invert(kind, gen):
    amap = ActionMap(kind, dt=0.0125, scale=0.01)
    x, v = torch.randn(5, 3, generator=gen, dtype=F64), torch.randn(5, 3, generator=gen, dtype=F64)
    a = amap.to_action(x, v)
    expected = {"velocity": v / 0.01, "delta": 0.0125 * v / 0.01, "target": (x + 0.0125 * v) / 0.01}
    torch.testing.assert_close(a, expected[kind], rtol=1e-15, atol=0)
    torch.testing.assert_close(amap.to_velocity(x, a), v, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"kind": "torque", "dt": 0.1}, ConfigError, "kind: expected one of"),
        ({"kind": "delta"}, ConfigError, "dt: expected the control period for kind='delta'"),
        ({"kind": "delta", "dt": -1.0}, ConfigError, "dt"),
        ({"kind": "velocity", "scale": 0.0}, ConfigError, "scale"),
    ],
)
def test_bad_action_maps(kwargs, error, match):
    with pytest.raises(error, match=match):
        ActionMap(**kwargs)


class PointMass(gym.Env):
    """A point in the plane moved by position deltas in cm per step, and a gripper command.

    Observation: ``[x, y, gripper]`` (metres, and the last command); action: ``[dx, dy, grip]``
    with ``dx, dy`` in cm per step (at most 2 cm), ``grip`` in [-1, 1].  Success: within
    5 mm of the target with the gripper closed (``grip > 0``).
    """

    def __init__(self, target):
        self.target = np.asarray(target, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (3,), np.float64)
        self.action_space = gym.spaces.Box(
            np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 1.0]), dtype=np.float64
        )
        self.p = np.zeros(2)
        self.grip = -1.0

    def _obs(self):
        return np.concatenate([self.p, [self.grip]])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = self.target + self.np_random.uniform([1.0, -2.5], [2.5, 2.5])
        self.grip = -1.0
        return self._obs(), {}

    def step(self, action):
        self.p = self.p + 0.01 * np.asarray(action[:2], dtype=np.float64)
        self.grip = float(action[2])
        near = float(np.linalg.norm(self.p - self.target)) < 5e-3
        success = near and self.grip > 0
        return self._obs(), float(success), success, False, {"is_success": success}


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized")  # cm per step, as recorded
def test_runner_drives_a_gymnasium_environment_to_success():
    from gymnasium.utils.env_checker import check_env

    result = fit(linear_system_demos(), **SMALL)
    assert result.verified
    policy = result.policy
    target = np.array([0.5, -0.25])
    policy.goal = torch.as_tensor(target, dtype=F64)
    env = PointMass(target)
    check_env(env, skip_render_check=True)

    def grip(obs, step):  # close once near the target
        return [1.0 if np.linalg.norm(obs[:2] - target) < 0.01 else -1.0]

    amap = ActionMap("delta", dt=0.02, scale=0.01)
    runner = PolicyRunner(policy, amap, state=[0, 1], passthrough=grip)
    for seed in range(3):
        ep = runner.run(env, seed=seed, max_steps=3000)
        assert ep.success, (seed, ep.steps, ep.states[-1])
        assert ep.actions.shape == (ep.steps, 3) and ep.states.shape == (ep.steps + 1, 2)
        assert (np.abs(ep.actions[:, :2]) <= 2.0).all()  # clipped to the action space
        assert ep.actions[-1, 2] == 1.0


class OldApiPointMass(PointMass):
    """:class:`PointMass` in the older Gym API (as robosuite's): ``reset()`` takes no seed
    and gives the observation alone, ``step`` gives ``(obs, reward, done, info)``."""

    def reset(self):  # type: ignore[override]
        self.p = self.target + np.array([2.0, 1.5])
        self.grip = -1.0
        return self._obs()

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, info


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized")  # cm per step, as recorded
def test_runner_goes_on_from_the_last_observation_in_the_older_gym_api():
    """Two skills in sequence on one simulation: the first moves to a waypoint, the second
    goes on from its last observation (no reset) to the target; steps in the older
    (obs, reward, done, info) API are read, done as terminated."""
    policy = fit(linear_system_demos(), **SMALL).policy
    target = np.array([0.5, -0.25])
    env = OldApiPointMass(target)
    amap = ActionMap("delta", dt=0.02, scale=0.01)
    waypoint = target + np.array([0.3, 0.0])
    policy.goal = torch.as_tensor(waypoint, dtype=F64)
    runner = PolicyRunner(policy, amap, state=[0, 1], passthrough=lambda obs, k: [-1.0])
    first = runner.run(env, obs=env.reset(), max_steps=400)
    assert first.truncated and not first.terminated  # ran its steps: no goal of the env's
    assert np.linalg.norm(first.states[-1] - waypoint) < 0.01
    np.testing.assert_allclose(first.last_obs[:2], first.states[-1], rtol=0, atol=0)
    policy.goal = torch.as_tensor(target, dtype=F64)
    closer = PolicyRunner(
        policy,
        amap,
        state=[0, 1],
        passthrough=lambda obs, k: [1.0 if np.linalg.norm(obs[:2] - target) < 0.004 else -1.0],
    )
    second = closer.run(env, obs=first.last_obs, max_steps=3000)
    np.testing.assert_allclose(second.states[0], first.states[-1], rtol=0, atol=0)  # no reset
    assert second.terminated and second.success
    with pytest.raises(ConfigError, match="obs: going on from an observation resets nothing"):
        closer.run(env, obs=first.last_obs, seed=0)


def test_runner_places_passthrough_and_checks_shapes():
    class Toward(torch.nn.Module):
        dt = 0.1

        def forward(self, x):
            return -x

    runner = PolicyRunner(
        Toward(),
        ActionMap.for_policy(Toward()),
        state=lambda o: o["pos"],
        passthrough=lambda o, k: [7.0],
        passthrough_at=[0],
    )
    np.testing.assert_allclose(runner.act({"pos": [1.0, 2.0]}), [7.0, -0.1, -0.2])
    space = gym.spaces.Box(-1.0, 1.0, (2,))
    with pytest.raises(ShapeError, match="action_space: expected actions of shape \\(3,\\)"):
        runner.act({"pos": [1.0, 2.0]}, 0, space)
    with pytest.raises(ShapeError, match="state: expected a finite"):
        runner.act({"pos": [float("nan"), 2.0]})
    with pytest.raises(ConfigError, match="state: expected a function"):
        PolicyRunner(Toward(), ActionMap("velocity"), state="xy")
    with pytest.raises(ConfigError, match="policy: expected a policy with a control period"):
        ActionMap.for_policy(torch.nn.Identity())


def test_policy_dt_is_the_sampling_period():
    result = fit(linear_system_demos(dt=0.0125), **SMALL)
    assert result.policy.dt == 0.0125


class _Toward(torch.nn.Module):
    """Stands in for a fitted leg: ``2 (g - x)``."""

    dt = 0.02

    def __init__(self):
        super().__init__()
        self.register_buffer("goal", torch.zeros(2, dtype=F64))

    def forward(self, x):
        return 2.0 * (self.goal - x)


def test_runner_resets_a_chain_at_each_new_episode():
    """A PolicyChain through the runner: each episode's via point from its own start, the
    second leg only after the first reached it, and success at the target."""
    from lsdtorch import PolicyChain

    target = np.array([0.5, -0.25])
    offset = torch.tensor([[0.0, 0.5]], dtype=F64)  # the via point: 5 dm past the start in y
    chain = PolicyChain([_Toward(), _Toward()], offset, torch.eye(2, dtype=F64)[None], [0.01])
    chain.goal = torch.as_tensor(target, dtype=F64)
    env = PointMass(target)

    def grip(obs, step):
        return [1.0 if np.linalg.norm(obs[:2] - target) < 0.004 else -1.0]

    runner = PolicyRunner(
        chain, ActionMap("delta", dt=0.02, scale=0.01), state=[0, 1], passthrough=grip
    )
    for seed in range(2):
        ep = runner.run(env, seed=seed, max_steps=3000)
        assert ep.success, (seed, ep.steps, ep.states[-1])
        via = ep.states[0] + np.array([0.0, 0.5])
        d = np.linalg.norm(ep.states - via, axis=1)
        assert d.min() < 0.012, d.min()  # it went through this episode's via point
        assert int(d.argmin()) < int(np.linalg.norm(ep.states - target, axis=1).argmin())
