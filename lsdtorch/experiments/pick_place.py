"""The pick-and-place experiment (paper §IV-B, Figs. 3-4): data, fit, execution, scoring.

The formulation is the paper's: the state ``x`` is the end effector's position on the table
plane, ``(x, y)`` in metres in the arm's base frame, learned goal-relative (the block is the
origin); everything else is a dependent dimension ``y = h(x, g)`` (eq. (20)) -- the height
``z`` and the gripper yaw (as ``(cos, sin)``) -- tracked proportionally by
:class:`~lsdtorch.robot.JointSpacePolicy`. Pick and place are two phases, each with its own
task policy (their demonstrations cross: a place starts where a pick ends) and dependent
models; each phase pools its four demonstrations (two goals x two) relative to their goals.

Goal variation for ``h``: each phase has only two demonstrated goals, and the mode (front or
side) changes with the goal, so ``h(x, g)`` needs the goal (at the goal itself, ``x = g``
for both modes, yet the yaw differs). The training set therefore translates every
demonstration to goals on a small grid around its own goal (``goal_jitter``): the
assumption -- the same one under which the goal-relative policy generalises -- is that
near a demonstrated goal the task looks the same after a translation of the block.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..datasets import Demonstrations
from ..exceptions import ConfigError, DataError
from ..learn import FitConfig, FitResult, fit
from ..robot import (
    PANDA_HOME,
    DependentModel,
    JointRollout,
    JointSpacePolicy,
    SerialRobot,
    down_quaternion,
    fit_dependent,
    load_panda,
    solve_ik,
    yaw_of,
)

__all__ = [
    "FAST_CONFIG",
    "PHASES",
    "PickPlaceDemo",
    "PickPlaceModel",
    "Trial",
    "approach_direction",
    "demo_path",
    "dependent_training_set",
    "evaluate",
    "expected_mode",
    "fit_hand_orientation",
    "fit_pick_place",
    "load_pick_place",
    "mode_direction",
    "mode_yaw",
    "novel_grid",
    "task_demonstrations",
]

PHASES = ("pick", "place")

#: Small fit settings that serve these demonstrations (metres): 6 energy and 8 controller
#: centres per axis, the default eps (longest workspace side / 30, about 3 cm), a light
#: verification (the eps grid, 16 rollouts).
FAST_CONFIG = {
    "energy.centers": 6,
    "controller.centers": 8,
    "grid.subdivision": 1,
    "verification.subdivision": 1,
    "verification.starts": 16,
    "verbose": False,
}


def demo_path() -> Path:
    """Path of the demonstrations shipped in the package (``data/pick_place/README.md`` describes them)."""
    return Path(__file__).resolve().parent / "data" / "pick_place_demos.npz"


@dataclass(frozen=True)
class PickPlaceDemo:
    """One demonstration of the pick-and-place file (see ``data/pick_place/README.md``)."""

    positions: np.ndarray
    """TCP positions, shape ``(n_steps, 3)``, metres."""
    times: np.ndarray
    """Time stamps, shape ``(n_steps,)``, seconds."""
    goal: np.ndarray
    """Block centre, shape ``(3,)``."""
    yaw: np.ndarray
    """Gripper yaw, shape ``(n_steps,)``, radians, unwrapped."""
    mode: str
    """``"front"`` or ``"side"``."""
    phase: str
    """``"pick"`` or ``"place"``."""


def load_pick_place(path: str | Path | None = None) -> list[PickPlaceDemo]:
    """Read the eight pick-and-place demonstrations.

    Parameters
    ----------
    path : str or Path, optional
        The ``.npz`` file; :func:`demo_path` by default.

    Returns
    -------
    demos : list of PickPlaceDemo
    """
    path = Path(path) if path is not None else demo_path()
    if not path.is_file():
        raise DataError(
            f"path: expected the pick-and-place file (an .npz), got {str(path)!r} (no such file)"
        )
    with np.load(path, allow_pickle=False) as data:
        n = int(data["n_demos"])
        return [
            PickPlaceDemo(
                positions=data[f"positions_{k}"].astype(float),
                times=data[f"times_{k}"].astype(float),
                goal=data[f"goal_{k}"].astype(float),
                yaw=data[f"yaw_{k}"].astype(float),
                mode=str(data[f"mode_{k}"]),
                phase=str(data[f"phase_{k}"]),
            )
            for k in range(n)
        ]


def _phase(demos: list[PickPlaceDemo], phase: str) -> list[PickPlaceDemo]:
    if phase not in PHASES:
        raise ConfigError(f"phase: expected one of {PHASES}, got {phase!r}")
    out = [d for d in demos if d.phase == phase]
    if not out:
        raise DataError(f"demos: expected demonstrations of phase {phase!r}, got none")
    return out


def task_demonstrations(demos: list[PickPlaceDemo], phase: str) -> Demonstrations:
    """The phase's demonstrations on the table plane, each relative to its own goal, pooled.

    Returns
    -------
    Demonstrations
        ``n = 2`` (x, y), goal at the origin.
    """
    ds = _phase(demos, phase)
    return Demonstrations(
        [d.positions[:, :2] - d.goal[:2] for d in ds],
        times=[d.times for d in ds],
        goal=[0.0, 0.0],
    )


def dependent_training_set(
    demos: list[PickPlaceDemo], phase: str, goal_jitter: float = 0.1, n_jitter: int = 5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Samples ``(x, g) -> [z, cos yaw, sin yaw]`` for the dependent models of one phase.

    Every demonstration is translated (in ``x, y``) onto goals on an ``n_jitter x n_jitter``
    grid of half-width ``goal_jitter`` (m) around its own goal (module docstring).

    Returns
    -------
    states : torch.Tensor, shape (N, 2)
        Absolute table-plane positions.
    goals : torch.Tensor, shape (N, 2)
    targets : torch.Tensor, shape (N, 3)
        Height ``z`` (m), ``cos`` and ``sin`` of the yaw.
    """
    offsets = np.linspace(-goal_jitter, goal_jitter, n_jitter) if n_jitter > 1 else np.zeros(1)
    xs, gs, ys = [], [], []
    for d in _phase(demos, phase):
        rel = d.positions[:, :2] - d.goal[:2]
        y = np.stack([d.positions[:, 2], np.cos(d.yaw), np.sin(d.yaw)], axis=-1)
        for ox in offsets:
            for oy in offsets:
                g = d.goal[:2] + [ox, oy]
                xs.append(rel + g)
                gs.append(np.broadcast_to(g, rel.shape))
                ys.append(y)
    cat = [torch.as_tensor(np.concatenate(a), dtype=torch.float64) for a in (xs, gs, ys)]
    return cat[0], cat[1], cat[2]


@dataclass
class PickPlaceModel:
    """What :func:`fit_pick_place` returns: per phase, the fit and the joint-space policy."""

    policies: dict[str, JointSpacePolicy]
    """``"pick"``/``"place"`` -> joint-space module (task policy + dependent models)."""
    fits: dict[str, FitResult]
    """The task-space fits."""
    dependent: dict[str, dict[str, DependentModel]]
    """Per phase, ``{"height": h_z, "yaw": h_yaw}``: ``h_z(x, g) -> (B, 1)`` (m) on
    ``x - g``, ``h_yaw(x, g) -> (B, 2)`` ``(cos, sin)`` on ``[x - g, g]``."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Wall time per phase: task fit, dependent fit (keys ``"<phase>"``, ``"<phase>_dependent"``)."""

    @property
    def train_seconds(self) -> float:
        """Total training time (s)."""
        return float(sum(self.seconds.values()))


def fit_pick_place(
    demos: list[PickPlaceDemo] | None = None,
    *,
    robot: SerialRobot | None = None,
    phases: tuple[str, ...] = PHASES,
    config: FitConfig | None = None,
    n_centers: int = 300,
    goal_jitter: float = 0.1,
    goal_box: float = 0.15,
    **overrides,
) -> PickPlaceModel:
    """Fit the task policies and dependent models and wrap them for the arm.

    Parameters
    ----------
    demos : list of PickPlaceDemo, optional
        :func:`load_pick_place` by default.
    robot : SerialRobot, optional
        :func:`~lsdtorch.robot.load_panda` by default.
    phases : tuple of str
        Which phases to fit.
    config : FitConfig, optional
        Task-policy fit; :data:`FAST_CONFIG` then ``overrides`` by default.
    n_centers : int
        Radial bases of each dependent model (height and yaw).
    goal_jitter : float
        Half-width (m) of the goal translations of :func:`dependent_training_set`.
    goal_box : float
        Goals further than this (m, per axis) from every demonstrated goal of the phase lie
        outside the joint-space policy's ``workspace``: setting one warns.

    Returns
    -------
    PickPlaceModel
    """
    demos = load_pick_place() if demos is None else demos
    robot = load_panda() if robot is None else robot
    config = (FitConfig().with_overrides(FAST_CONFIG) if config is None else config).with_overrides(
        overrides
    )
    policies, fits, deps, seconds = {}, {}, {}, {}
    for phase in phases:
        t0 = time.perf_counter()
        result = fit(task_demonstrations(demos, phase), config)
        seconds[phase] = time.perf_counter() - t0
        t0 = time.perf_counter()
        # the height depends on the goal only through x - g (both modes end at the grasp
        # height); the yaw needs the goal too (at x = g the two modes differ)
        x, g, y = dependent_training_set(demos, phase, 0.0, 1)
        h_z = fit_dependent(x, g, y[:, :1], n_centers=n_centers, ridge=1e-8, inputs="offset")
        x, g, y = dependent_training_set(demos, phase, goal_jitter)
        h_yaw = fit_dependent(x, g, y[:, 1:], n_centers=n_centers, ridge=1e-8, inputs="relative")
        seconds[f"{phase}_dependent"] = time.perf_counter() - t0
        goals = np.stack([d.goal[:2] for d in _phase(demos, phase)])
        box = torch.as_tensor(
            np.stack([goals.min(0) - goal_box, goals.max(0) + goal_box]), dtype=torch.float64
        )
        task = result.policy
        task.goal = torch.as_tensor(goals[0], dtype=torch.float64)
        policies[phase] = JointSpacePolicy(
            task,
            robot,
            yaw_model=h_yaw,
            position_dims=(0, 1),
            position_model=h_z,
            workspace=box,
        )
        fits[phase], deps[phase] = result, {"height": h_z, "yaw": h_yaw}
    return PickPlaceModel(policies, fits, deps, seconds)


# -- the hand's orientation ------------------------------------------------------------------------
#: Synthetic roll and pitch (rad) added to the demonstrated yaw turns, one pair per turn, by
#: :func:`fit_hand_orientation` (decaying as ``(1 - s)^2`` over each recording).
HAND_TILTS = ((0.2, 0.1), (-0.15, 0.2), (0.1, -0.2), (-0.2, -0.15))


def fit_hand_orientation(
    demos: list[PickPlaceDemo] | None = None,
    *,
    config: FitConfig | None = None,
    **overrides,
):
    """A certified orientation policy for the hand, learned from the demonstrated yaw turns.

    The recordings are the demonstrations whose yaw turns (by 90 degrees: the side picks,
    the front place from the side and the side place from the front; the 180-degree turn
    reaches the cut locus and the others do not turn), each in the tangent space of its own
    end orientation: ``r(t) = (a (1 - s)^2, b (1 - s)^2, yaw(t) - yaw(T))`` with ``s = t / T``,
    the recorded yaw profile about the world ``z`` axis plus a **synthetic** roll and pitch
    decay ``(a, b)`` from :data:`HAND_TILTS` (the demonstrations hold the hand pointing down
    throughout: their tangent set is a flat line, which a 3-D fit cannot take; the tilts give
    it the two other directions). :func:`~lsdtorch.learn.orientation.fit_orientation` fits it
    at the pointing-down goal of yaw 0 (:func:`down_quaternion`) and certifies its angle;
    re-target it per episode by setting ``policy.goal`` (e.g. a grasp orientation), which
    keeps the motion's world-frame rotation vectors relative to the goal.

    Parameters
    ----------
    demos : list of PickPlaceDemo, optional
        :func:`load_pick_place` by default.
    config : FitConfig, optional
        The tangent fit; :data:`FAST_CONFIG` then ``overrides`` by default.

    Returns
    -------
    OrientationFit
        ``.policy`` the :class:`~lsdtorch.models.orientation.OrientationPolicy`,
        ``.certificate.degrees`` its certified angle.
    """
    from ..learn.orientation import fit_orientation
    from ..models.rotations import quaternion_exp, quaternion_multiply

    demos = load_pick_place() if demos is None else demos
    config = (FitConfig().with_overrides(FAST_CONFIG) if config is None else config).with_overrides(
        overrides
    )
    goal = down_quaternion(0.0)
    recordings: list[torch.Tensor] = []
    times: list[torch.Tensor] = []
    for d in demos:
        turn = np.asarray(d.yaw - d.yaw[-1], dtype=float)
        if not 1e-3 < float(np.abs(turn).max()) < math.pi - 0.1:
            continue
        a, b = HAND_TILTS[len(recordings) % len(HAND_TILTS)]
        t = torch.as_tensor(d.times - d.times[0], dtype=torch.float64)
        decay = ((1.0 - t / t[-1]) ** 2)[:, None]
        r = torch.cat(
            [decay * torch.tensor([a, b], dtype=torch.float64), torch.as_tensor(turn)[:, None]], -1
        )
        recordings.append(quaternion_multiply(quaternion_exp(r), goal))
        times.append(t)
    if not recordings:
        raise DataError("demos: expected demonstrations whose yaw turns (by less than 180 deg)")
    return fit_orientation(recordings, form="wxyz", times=times, goal=goal, config=config)


# -- scoring -----------------------------------------------------------------------------------
def mode_direction(mode: str, goal) -> np.ndarray:
    """Unit approach direction (x, y) of a mode: front ``+x``; side ``+y`` left, ``-y`` right."""
    if mode == "front":
        return np.array([1.0, 0.0])
    if mode == "side":
        return np.array([0.0, 1.0 if float(goal[1]) > 0 else -1.0])
    raise ConfigError(f"mode: expected 'front' or 'side', got {mode!r}")


def mode_yaw(mode: str, goal) -> float:
    """Gripper yaw of a mode (rad): front 0, side ``+-pi/2`` (the approach direction's angle)."""
    d = mode_direction(mode, goal)
    return 0.0 if mode == "front" else math.atan2(d[1], d[0])


def expected_mode(demos: list[PickPlaceDemo], phase: str, goal) -> str:
    """The demonstrated mode for a (novel) goal: that of the nearest demonstrated goal."""
    ds = _phase(demos, phase)
    g = np.asarray(goal, dtype=float)[:2]
    return min(ds, key=lambda d: float(np.linalg.norm(d.goal[:2] - g))).mode


def approach_direction(positions, goal, distance: float = 0.05) -> np.ndarray:
    """Unit direction (x, y) of the last ``distance`` metres of travel before the goal.

    Parameters
    ----------
    positions : array-like, shape (n_steps, 3)
        End-effector path.
    goal : array-like, shape (2,) or (3,)

    Returns
    -------
    direction : numpy.ndarray, shape (2,)
        From the last point farther than ``distance`` (in x, y) from the goal to the goal.
    """
    p = np.asarray(positions, dtype=float)[:, :2]
    g = np.asarray(goal, dtype=float)[:2]
    far = np.nonzero(np.linalg.norm(p - g, axis=1) > distance)[0]
    start = p[far[-1]] if len(far) else p[0]
    d = g - start
    return d / max(float(np.linalg.norm(d)), 1e-12)


def novel_grid(center, spacing: float = 0.05) -> np.ndarray:
    """A 3 x 3 grid of goals, shape ``(3, 3, 2)``: ``[i, j] = center + spacing (i - 1, j - 1)``."""
    c = np.asarray(center, dtype=float)
    off = spacing * np.arange(-1, 2)
    return np.stack(np.meshgrid(c[0] + off, c[1] + off, indexing="ij"), axis=-1)


@dataclass
class Trial:
    """Scores of one joint-space run toward one goal."""

    goal: np.ndarray
    """Goal (x, y), m."""
    position_error: float
    """Final distance of the TCP to ``(goal, grasp height)`` (m)."""
    approach: np.ndarray
    """Unit approach direction (x, y) of the last 5 cm."""
    approach_angle_error: float
    """Angle between ``approach`` and the demonstrated mode's direction (deg)."""
    mode: str
    """Demonstrated mode for this goal (:func:`expected_mode`)."""
    yaw_error: float
    """Final yaw minus the mode's yaw, absolute, wrapped (deg)."""
    clearance: float
    """Lowest TCP height above the table over the run (m)."""
    limit_violations: int
    """Samples with a joint outside its limits."""
    rollout: JointRollout = field(repr=False)

    @property
    def success(self) -> bool:
        """Within 5 mm and 5 deg, approach within 30 deg of the mode, no limit violation."""
        return (
            self.position_error <= 5e-3
            and self.yaw_error <= 5.0
            and self.approach_angle_error <= 30.0
            and self.limit_violations == 0
        )


def evaluate(
    policy: JointSpacePolicy,
    demos: list[PickPlaceDemo],
    phase: str,
    goal,
    q0=None,
    *,
    dt: float = 0.04,
    n_steps: int = 250,
    grasp_z: float = 0.025,
    table_z: float = 0.0,
) -> Trial:
    """Run the joint-space policy toward ``goal`` from ``q0`` and score it.

    Parameters
    ----------
    policy : JointSpacePolicy
    demos : list of PickPlaceDemo
        For the demonstrated mode of the goal.
    phase : str
    goal : array-like, shape (2,) or (n_steps, 2)
        Fixed goal, or one per step (a moving goal: scored against its last value).
    q0 : array-like, shape (n_dof,), optional
        :data:`~lsdtorch.robot.PANDA_HOME` by default.
    dt, n_steps : float, int
        Euler step (s) and number of steps (10 s by default).
    grasp_z, table_z : float
        Height of the grasp point and of the table (m).

    Returns
    -------
    Trial
    """
    robot = policy.robot
    if q0 is None:
        q0 = torch.tensor(PANDA_HOME, dtype=robot.lower.dtype)
    goal_t = torch.as_tensor(np.asarray(goal, dtype=float), dtype=robot.lower.dtype)
    with torch.no_grad():
        out = policy.rollout(q0, dt=dt, n_steps=n_steps, goal=goal_t)
    g = out.goal[-1].numpy()
    pos = out.position.numpy()
    target = np.r_[g, grasp_z]
    mode = expected_mode(demos, phase, g)
    app = approach_direction(pos, g)
    ang = math.degrees(math.acos(float(np.clip(app @ mode_direction(mode, g), -1.0, 1.0))))
    yaw_err = abs((float(out.yaw[-1]) - mode_yaw(mode, g) + math.pi) % (2 * math.pi) - math.pi)
    q = out.q
    viol = int(((q < robot.lower) | (q > robot.upper)).any(-1).sum())
    return Trial(
        goal=g,
        position_error=float(np.linalg.norm(pos[-1] - target)),
        approach=app,
        approach_angle_error=ang,
        mode=mode,
        yaw_error=math.degrees(yaw_err),
        clearance=float(pos[:, 2].min() - table_z),
        limit_violations=viol,
        rollout=out,
    )


def lift_configuration(robot: SerialRobot, q, height: float = 0.2, yaw: float | None = None):
    """Joint configuration ``height`` m straight above the TCP at ``q`` (the place phase's start).

    Parameters
    ----------
    robot : SerialRobot
    q : torch.Tensor, shape (n_dof,)
    height : float
    yaw : float, optional
        Yaw to hold; the current one by default.

    Returns
    -------
    q_lift : torch.Tensor, shape (n_dof,)
    """
    p, R = robot.forward_kinematics(q)
    y = float(yaw_of(R)) if yaw is None else float(yaw)
    target = (p + torch.tensor([0.0, 0.0, height], dtype=p.dtype))[None]
    res = solve_ik(robot, target, torch.tensor([y], dtype=p.dtype), q[None])
    return res.q[0]
