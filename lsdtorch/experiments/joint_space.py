"""Robot state spaces beyond the table plane: the pick demonstrations in the Panda's joints (7-D)
and as tool poses (6-D: position and rotation vector).

The pick-and-place file (:func:`~lsdtorch.experiments.pick_place.load_pick_place`) holds
tool paths with two goals per phase.  For one policy with one goal, every pick
demonstration is translated to a common block position (``goal``) and its yaw made
relative to its final yaw (so every one ends pointing down with yaw 0), resampled to
``n_steps`` samples, and solved for the arm by inverse kinematics
(:func:`~lsdtorch.robot.solve_ik`) *backwards from the goal configuration*: the goal's
joints are solved once, and each earlier sample starts from the solution of the next,
so every joint trajectory ends exactly at the same configuration and moves continuously.

* :func:`panda_joint_demos` -- the joint trajectories, ``n = 7`` (radians), learned
  directly in joint space;
* :func:`panda_pose_demos` -- the same motions as tool poses relative to the goal pose,
  ``(p - p*, log(R*^T R))``: 3 positions (metres) and a rotation vector (radians),
  ``n = 6``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from .._validation import check_positive
from ..datasets import Demonstrations
from ..exceptions import ConfigError, DataError
from ..robot import load_panda, solve_ik
from .pick_place import load_pick_place

__all__ = ["PICK_GOAL", "panda_joint_demos", "panda_pose_demos", "rotation_vector"]

#: The common block position of :func:`panda_joint_demos` (metres, the arm's base frame).
PICK_GOAL = (0.45, 0.25, 0.025)


def rotation_vector(R: torch.Tensor) -> torch.Tensor:
    """The rotation vector (axis times angle, ``log`` of SO(3)): ``(..., 3, 3) -> (..., 3)``.

    For angles below ``pi`` (``angle = acos((tr R - 1) / 2)``, axis from the skew part);
    ``sin(angle) / angle`` is expanded near 0.
    """
    if R.shape[-2:] != (3, 3):
        raise ConfigError(f"R: expected rotation matrices (..., 3, 3), got shape {tuple(R.shape)}")
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.arccos(cos)
    skew = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    small = angle < 1e-6
    sinc = torch.where(small, 1 - angle**2 / 6, torch.sin(angle) / angle.clamp_min(1e-300))
    return skew / (2 * sinc[..., None])


def _resample(values: np.ndarray, n_steps: int) -> np.ndarray:
    """``(T, d)`` samples at ``n_steps`` evenly spaced indices (linear interpolation)."""
    T = len(values)
    s = np.linspace(0, T - 1, n_steps)
    return np.stack([np.interp(s, np.arange(T), values[:, j]) for j in range(values.shape[1])], -1)


@functools.lru_cache(maxsize=4)
def _joint_paths(phase: str, n_steps: int, goal: tuple[float, ...], iters: int):
    if phase not in ("pick", "place"):
        raise ConfigError(f"phase: expected 'pick' or 'place', got {phase!r}")
    demos = [d for d in load_pick_place() if d.phase == phase]
    robot = load_panda()
    g = torch.tensor(goal, dtype=torch.float64)
    pos, yaw, dur = [], [], []
    for d in demos:
        pos.append(_resample(d.positions - d.goal, n_steps) + np.asarray(goal))
        yaw.append(_resample((d.yaw - d.yaw[-1])[:, None], n_steps)[:, 0])
        dur.append(float(d.times[-1] - d.times[0]))
    P = torch.tensor(np.stack(pos), dtype=torch.float64)  # (D, T, 3)
    Y = torch.tensor(np.stack(yaw), dtype=torch.float64)  # (D, T)
    end = solve_ik(robot, g[None], torch.zeros(1, dtype=torch.float64), n_iters=600)
    if not bool(end.converged.all()):
        raise DataError(
            f"goal: expected a reachable block position, got {list(goal)} "
            f"(IK error {float(end.position_error.max()):.3g} m)"
        )
    q = end.q.expand(len(demos), -1).clone()
    out = [q.clone()]  # from the goal backwards
    worst = 0.0
    for t in range(n_steps - 2, -1, -1):
        r = solve_ik(robot, P[:, t], Y[:, t], q, n_iters=iters)
        q = r.q
        worst = max(worst, float(r.position_error.max()))
        out.append(q.clone())
    out.reverse()
    Q = torch.stack(out, 1)  # (D, T, 7)
    if worst > 1e-3:
        raise DataError(
            f"demos: expected the {phase} paths within the Panda's reach, got an IK error of {worst:.3g} m"
        )
    return Q, dur, robot


def panda_joint_demos(
    phase: str = "pick",
    n_steps: int = 200,
    *,
    goal=PICK_GOAL,
    n_demos: int | None = None,
    iters: int = 40,
) -> Demonstrations:
    """The pick demonstrations as Panda joint trajectories, ``n = 7`` (module docstring).

    Parameters
    ----------
    phase : {"pick", "place"}
    n_steps : int
        Samples per demonstration (resampled, each keeps its duration).
    goal : sequence of 3 floats
        The common block position (metres).
    n_demos : int, optional
        The first ``n_demos`` of the phase's four demonstrations (default all).
    iters : int
        IK iterations per sample (warm-started from the next sample's solution).

    Returns
    -------
    Demonstrations
        Joint positions ``(n_steps, 7)`` in radians, goal: the goal configuration.
    """
    check_positive(n_steps, "n_steps", integer=True)
    check_positive(iters, "iters", integer=True)
    Q, dur, _ = _joint_paths(phase, n_steps, tuple(float(v) for v in goal), iters)
    k = len(Q) if n_demos is None else n_demos
    if not 1 <= k <= len(Q):
        raise ConfigError(f"n_demos: expected 1 to {len(Q)}, got {n_demos!r}")
    return Demonstrations(
        [Q[i] for i in range(k)], dt=[dur[i] / (n_steps - 1) for i in range(k)], goal=Q[0, -1]
    )


def panda_pose_demos(
    phase: str = "pick",
    n_steps: int = 200,
    *,
    goal=PICK_GOAL,
    n_demos: int | None = None,
    iters: int = 40,
) -> Demonstrations:
    """The same motions as tool poses, ``n = 6``: ``(p - p*, log(R*^T R))`` (module docstring).

    Parameters as :func:`panda_joint_demos`.

    Returns
    -------
    Demonstrations
        ``(n_steps, 6)``: position relative to the goal (metres), then the rotation vector
        of the tool relative to its goal orientation (radians); goal at the origin.
    """
    joints = panda_joint_demos(phase, n_steps, goal=goal, n_demos=n_demos, iters=iters)
    _, _, robot = _joint_paths(phase, n_steps, tuple(float(v) for v in goal), iters)
    q_goal = joints.goal[None]
    p_goal, R_goal = robot.forward_kinematics(q_goal)
    out = []
    for q in joints.positions:
        p, R = robot.forward_kinematics(q + joints.goal)
        rel = R_goal.transpose(-1, -2) @ R  # (T, 3, 3)
        out.append(torch.cat([p - p_goal, rotation_vector(rel)], -1))
    dts = [float(t[1] - t[0]) for t in joints.times]
    return Demonstrations(out, dt=dts, goal=[0.0] * 6, shift_to_goal=True)
