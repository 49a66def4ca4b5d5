"""Demonstrations that end at their own goals (a target that moved between recordings)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import SMALL

from lsdtorch import converge, fit
from lsdtorch.check.metrics import reproduce
from lsdtorch.datasets import Demonstrations, load_npz, save_npz
from lsdtorch.exceptions import DataError, DataWarning, ShapeError


def _approach(n_steps: int = 60) -> torch.Tensor:
    """One approach, ending at the origin: over, then down into the goal (metres)."""
    s = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    return torch.stack([0.3 * (1 - s) ** 2, 0.2 * (1 - s) * (1 + s)], -1)


TARGETS = torch.tensor([[0.0, 0.0], [0.4, 0.1], [0.1, 0.5]], dtype=torch.float64)
OFFSET = torch.tensor([0.02, -0.01], dtype=torch.float64)  # the hand stops 2 cm past the handle


def _task_demos(**kwargs) -> Demonstrations:
    shape = _approach()
    pos = [shape * (1 + 0.05 * k) + t + OFFSET for k, t in enumerate(TARGETS)]
    return Demonstrations(pos, dt=0.0125, targets=TARGETS, **kwargs)


def test_targets_give_goal_relative_demonstrations_and_the_offset():
    demos = _task_demos()
    torch.testing.assert_close(demos.target_offset, OFFSET, rtol=0, atol=1e-12)
    torch.testing.assert_close(demos.goals, TARGETS + OFFSET, rtol=0, atol=1e-12)
    torch.testing.assert_close(demos.goal, (TARGETS + OFFSET).mean(0), rtol=0, atol=1e-12)
    assert demos.target_spread < 1e-12 and not demos.shared_goal
    for k, p in enumerate(demos.positions):  # each about its own end
        torch.testing.assert_close(p[-1], torch.zeros(2, dtype=torch.float64))
        torch.testing.assert_close(
            demos.demonstration(k), _approach() * (1 + 0.05 * k) + TARGETS[k] + OFFSET
        )


def test_pooled_demonstrations_at_three_targets_reach_a_fourth():
    demos = _task_demos()
    result = fit(demos, **SMALL)
    assert result.verified, result.summary()
    policy = result.policy
    torch.testing.assert_close(policy.target_offset, OFFSET, rtol=0, atol=1e-12)
    new_target = torch.tensor([-0.3, 0.25], dtype=torch.float64)
    policy.target = new_target
    torch.testing.assert_close(policy.goal, new_target + OFFSET, rtol=0, atol=1e-12)
    start = (_approach()[0] * 1.02 + new_target + OFFSET)[None]
    final, arrival, finite = converge(
        policy, start, policy.goal, dt=0.0125, max_time=20.0, tol=1e-3 * 0.3
    )
    assert bool(finite.all()) and bool(torch.isfinite(arrival).all())
    torch.testing.assert_close(final[0], new_target + OFFSET, rtol=0, atol=1e-3 * 0.3)
    # each reproduction runs at its own demonstration's goal: the same path, translated
    reps = reproduce(policy, demos)
    for k, r in enumerate(reps):
        d = torch.cdist(r, demos.demonstration(k))
        hausdorff = float(torch.maximum(d.min(0).values.max(), d.min(1).values.max()))
        assert hausdorff < 0.1 * 0.3, (k, hausdorff)
        policy.goal = demos.goals[k]
        alone = reproduce(policy, Demonstrations([demos.demonstration(k)], dt=0.0125))[0]
        torch.testing.assert_close(r, alone, rtol=0, atol=1e-12)


def test_goals_per_demonstration():
    shape = _approach()
    goals = TARGETS + 1.0
    demos = Demonstrations([shape + g for g in goals], dt=0.0125, goals=goals)
    torch.testing.assert_close(demos.goals, goals)
    assert demos.target_offset is None
    # scattered ends within tolerance keep the common goal (today's behaviour)
    with pytest.warns(DataWarning, match="end off the goal"):
        common = Demonstrations([shape, shape + 1e-3], dt=0.0125)
    assert common.shared_goal


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (
            {"targets": TARGETS[:2]},
            ShapeError,
            r"targets: expected one point per demonstration, shape \(3, 2\), got shape \(2, 2\)",
        ),
        (
            {"targets": TARGETS[:, :1]},
            ShapeError,
            r"targets: expected one point per demonstration, shape \(3, 2\), got shape \(3, 1\)",
        ),
        (
            {"targets": [[0.0, 0.0], [1.0], [0.0, 1.0]]},
            ShapeError,
            r"targets\[1\]: expected a point of shape \(2,\), got shape \(1,\)",
        ),
        ({"targets": TARGETS * float("nan")}, DataError, "targets: expected finite values"),
        (
            {"targets": TARGETS * 1000},
            DataError,
            "targets: the demonstrations end .* more than the data scale",
        ),
        ({"goals": TARGETS[:1]}, ShapeError, r"goals: expected one point per demonstration"),
        (
            {"goal": [0.0, 0.0], "goals": TARGETS},
            DataError,
            "goals: expected one of goal .* got goal and goals",
        ),
        (
            {"goals": TARGETS, "targets": TARGETS},
            DataError,
            "targets: expected one of goal .* got goals and targets",
        ),
    ],
)
def test_bad_goals_and_targets(kwargs, error, match):
    shape = _approach()
    pos = [shape + t + OFFSET for t in TARGETS]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        with pytest.raises(error, match=match):
            Demonstrations(pos, dt=0.0125, **kwargs)


def test_ends_scattered_about_target_plus_offset_warn():
    shape = _approach()
    jitter = torch.tensor([[0.0, 0.0], [0.05, 0.0], [0.0, -0.05]], dtype=torch.float64)
    pos = [shape + t + OFFSET + j for t, j in zip(TARGETS, jitter, strict=True)]
    with pytest.warns(DataWarning, match="scatter about target \\+ offset"):
        demos = Demonstrations(pos, dt=0.0125, targets=TARGETS, goal_tol=0.01)
    assert demos.target_spread > 0.01


def test_demonstrations_that_miss_the_goal_point_to_goals_and_targets():
    shape = _approach()
    with pytest.raises(DataError, match="pass goals= .* or targets="):
        Demonstrations([shape + t for t in TARGETS], dt=0.0125)


@pytest.mark.parametrize(
    "dt", [np.float64(0.0125), np.array(0.0125), torch.tensor(0.0125), np.full(3, 0.0125)]
)
def test_dt_as_numpy_or_tensor(dt):
    demos = Demonstrations([_approach() + t for t in TARGETS], dt=dt, goals=TARGETS)
    torch.testing.assert_close(demos.dts()[0], torch.full((59,), 0.0125, dtype=torch.float64))


@pytest.mark.parametrize("dt", [np.full(2, 0.0125), np.full((3, 1), 0.0125), "0.1"])
def test_dt_of_the_wrong_shape_is_refused(dt):
    with pytest.raises((DataError, ShapeError), match="dt"):
        Demonstrations([_approach() + t for t in TARGETS], dt=dt, goals=TARGETS)


def test_npz_with_targets_round_trips(tmp_path):
    demos = _task_demos()
    path = tmp_path / "task.npz"
    save_npz(path, demos)
    back = load_npz(path)
    torch.testing.assert_close(back.targets, TARGETS)
    torch.testing.assert_close(back.target_offset, OFFSET, rtol=0, atol=1e-12)
    for k in range(3):
        torch.testing.assert_close(back.demonstration(k), demos.demonstration(k))
    # the per-demonstration layout of recorded files: positions_k and target_k
    arrays = {f"positions_{k}": demos.demonstration(k).numpy() for k in range(3)}
    arrays |= {f"target_{k}": TARGETS[k].numpy() for k in range(3)}
    np.savez(tmp_path / "rec.npz", dt=0.0125, **arrays)
    rec = load_npz(tmp_path / "rec.npz")
    torch.testing.assert_close(rec.goals, demos.goals)
    with pytest.raises(DataError, match="targets"):
        load_npz(tmp_path / "rec.npz", targets=TARGETS)
