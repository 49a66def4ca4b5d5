"""examples/robosuite_tasks.py: the scripted expert's laws and the skill plumbing (no robosuite
needed), and one expert episode per task where robosuite is installed (skipped otherwise:
robosuite lives in its own environment, docs/robot.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

PATH = Path(__file__).resolve().parents[1] / "examples" / "robosuite_tasks.py"


@pytest.fixture(scope="module")
def ex():
    spec = importlib.util.spec_from_file_location("robosuite_tasks_example", PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)  # imports no robosuite
    return module


def _t(*v):
    return torch.tensor(v, dtype=torch.float64)


def test_reach_comes_from_above_and_is_capped(ex):
    reach = ex.FromAbove([0.0, 0.0, 0.0])
    reach.target = _t(0.1, -0.2, 0.8)
    torch.testing.assert_close(reach.goal, _t(0.1, -0.2, 0.8), rtol=0, atol=0)
    torch.testing.assert_close(reach(reach.goal), torch.zeros(3, dtype=torch.float64))
    # level with the goal, 10 cm away: it rises (HOVER to spare), never faster than SPEED
    v = reach(_t(0.2, -0.2, 0.8))
    assert float(v[2]) > 0 and float(v[0]) < 0
    x = torch.rand(1000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert float(torch.linalg.vector_norm(reach(x), dim=-1).max()) <= ex.SPEED * (1 + 1e-12)


def test_expert_laws_arrive_from_above(ex):
    """Integrated (the arm following at a third of the command, as the OSC arm does), the
    reach ends within TOL of its goal and never goes below it; the lift rises straight."""
    reach, lift = ex.FromAbove([0.0, 0.0, 0.0]), ex.Straight([0.0, 0.0, ex.LIFT])
    reach.target = _t(0.0, 0.03, 0.83)
    lift.target = _t(0.0, 0.03, 0.83)
    for skill, x in ((reach, _t(-0.1, 0.0, 1.02)), (lift, _t(0.0, 0.03, 0.83))):
        path = [x]
        for _ in range(ex.SKILL_STEPS):
            x = x + ex.DT * skill(x) / 3
            path.append(x)
        path = torch.stack(path)
        assert float(torch.linalg.vector_norm(path[-1] - skill.goal)) < ex.TOL
        assert float(path[:, 2].min()) >= min(float(skill.goal[2]), float(path[0, 2])) - 1e-9
    torch.testing.assert_close(path[:, :2], path[:1, :2].expand(len(path), 2), rtol=0, atol=0)


def test_goal_relative_skill_and_hold(ex):
    net = torch.nn.Linear(3, 3).double()
    skill = ex.GoalRelative(net, [0.0, 0.0, 0.05])
    skill.target = _t(1.0, 2.0, 3.0)
    x = _t(0.5, 0.5, 0.5)
    torch.testing.assert_close(skill(x), net(x - _t(1.0, 2.0, 3.05)), rtol=0, atol=0)
    torch.testing.assert_close(ex.Hold()(x), torch.zeros(3, dtype=torch.float64))
    assert [s[0] for s in ex.TASKS["stack"]] == [
        "reach", "grasp", "lift", "carry", "lower", "release",
    ]  # fmt: skip
    assert set(ex.expert_skills("stack")) == {s[0] for s in ex.TASKS["stack"] if s[1]}


def test_missing_robosuite_exits_with_the_install_steps(ex):
    if importlib.util.find_spec("robosuite") is not None:
        pytest.skip("robosuite is installed here")
    with pytest.raises(SystemExit, match="robosuite is not installed.*docs/robot.md"):
        ex.import_robosuite()


@pytest.mark.parametrize("task", ["lift", "stack"])
def test_one_expert_episode(ex, task):
    pytest.importorskip("robosuite")
    env = ex.make_env(task)
    run = ex.run_sequence(env, ex.reset(env, 0), task, ex.expert_skills(task), record=True)
    env.close()
    assert run.success and all(run.arrived.values())
    x, v, target = run.records["lift"]
    assert x.shape == v.shape and x.shape[1] == 3 and target.shape == (3,)
