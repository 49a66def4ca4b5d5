"""Lift and Stack in robosuite: a scripted expert, 5 demonstrations, sequenced lsdtorch skills.

robosuite's Panda with its operational-space *position* controller (``OSC_POSITION``: the
arm's action is the change of the end-effector position over one control period, at most
5 cm per axis, at 20 Hz; the fourth action dimension is the gripper, -1 open, +1 closed):

1. **A scripted expert** (:func:`expert_skills`): closed-loop velocity laws on the measured
   end-effector position ``x`` towards each skill's goal, the gripper set by the sequence.
   ``reach`` comes from above (the height to spare shrinks with the horizontal distance, so
   the fingers never sweep the cube), ``lift`` goes straight up; Stack's place is a
   ``carry`` to 5 cm over cube B and a ``lower`` onto it, both straight.
2. **5 demonstrations per task** (:func:`collect`): the expert's episodes on 5 seeds,
   recorded per moving skill as states ``x_k`` and the velocities ``v_k`` the expert
   commanded, each ending at its own goal (``Demonstrations(..., goals=...)``), and the
   mean offset from the target each was recorded for (the cube, where the grasp ended,
   cube B) to that goal.
3. **One lsdtorch policy per moving skill** (:func:`fit_skills`): ``lsdtorch.fit``.
4. **The skills sequenced** (:func:`run_sequence`): reach -> grasp -> lift (-> place, as
   carry and lower, -> release for Stack). Each skill's goal comes from the state the previous one measurably
   ended in (``policy.target = t``: the cube where it stands when the reach starts, the
   hand where the grasp ended, the other cube), its velocity becomes the action through
   :class:`lsdtorch.control.ActionMap` and the gripper command passes through
   :class:`lsdtorch.control.PolicyRunner`. A moving skill ends within ``TOL`` of its goal
   or after ``SKILL_STEPS`` steps; the grasp and the release hold the arm for
   ``GRIP_STEPS`` steps while the gripper closes or opens.
5. **Success** on held-out seeds: robosuite's own check (``env._check_success()``: Lift, the
   cube 4 cm above the table; Stack, cube A on cube B and released).

Run with the separate environment of ``docs/robot.md`` ("robosuite"):
``/work/rsvenv/bin/python examples/robosuite_tasks.py [--episodes 10]``.
``benchmarks/robosuite_tasks.py`` compares it with the expert, a behaviour-cloning MLP and
``lsdtorch.stabilize`` round that MLP on 50 held-out seeds per task.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

DT = 0.05  # s: robosuite's control period at control_freq=20
MAX_DELTA = 0.05  # m: OSC_POSITION's output_max (an action of 1 moves the target 5 cm)
TOL = 0.004  # m: a moving skill has arrived within 4 mm of its goal
SKILL_STEPS = 120  # the most steps (6 s) of one moving skill
GRIP_STEPS = 12  # steps (0.6 s) of the grasp and of the release
OPEN, CLOSED = -1.0, 1.0
TRAIN_SEEDS = range(0, 100)  # demonstrations: the first 5 seeds the expert succeeds on
HELD_OUT = 1000  # held-out seeds: 1000, 1001, ...

# the expert's laws (commanded velocities; the OSC arm moves at about a third of them)
GAIN = 6.0  # 1/s
SPEED = 0.5  # m/s, the largest commanded speed
HOVER = 0.06  # m: the most height to spare above the goal when still far from it
SLOPE = 1.5  # height to spare per metre of horizontal distance
LIFT = 0.12  # m: the lift's rise
CUBE_A_HALF, CUBE_B_HALF = 0.02, 0.025  # Stack's cubes (half sizes, m)
PLACE_ABOVE = CUBE_A_HALF + CUBE_B_HALF + 0.01  # the held cube's centre over cube B's
CARRY_ABOVE = 0.05  # m: the carry ends this much above the set-down point

TASKS = {  # skills in order: (name, moving?, gripper during it, where its target comes from)
    "lift": (
        ("reach", True, OPEN, "cube"),
        ("grasp", False, CLOSED, None),
        ("lift", True, CLOSED, "hand"),
    ),
    "stack": (
        ("reach", True, OPEN, "cube"),
        ("grasp", False, CLOSED, None),
        ("lift", True, CLOSED, "hand"),
        ("carry", True, CLOSED, "base"),
        ("lower", True, CLOSED, "base"),
        ("release", False, OPEN, None),
    ),
}
ENVS = {"lift": "Lift", "stack": "Stack"}
OBJECT = {"lift": ("cube_pos", None), "stack": ("cubeA_pos", "cubeB_pos")}


def import_robosuite():
    """robosuite, or a clear exit when it is not installed (it is no lsdtorch dependency)."""
    try:
        import robosuite
        from robosuite.controllers import (
            load_composite_controller_config,
            load_part_controller_config,
        )
    except ImportError as e:
        raise SystemExit(
            f"robosuite is not installed ({e}). It needs its own environment (it pins numpy "
            "below 2): see docs/robot.md, section 'robosuite':\n"
            "  python3 -m venv /work/rsvenv && /work/rsvenv/bin/pip install torch==2.13.0\n"
            "  /work/rsvenv/bin/pip install robosuite==1.5.2 mujoco==3.3.7\n"
            "  /work/rsvenv/bin/pip install --no-deps -e . && /work/rsvenv/bin/pip install piqp safetensors"
        ) from e
    return robosuite, load_composite_controller_config, load_part_controller_config


def make_env(task: str, seed: int = 0):
    """The task's robosuite environment: Panda, OSC_POSITION arm, gripper, no rendering."""
    suite, composite, part = import_robosuite()
    config = composite(robot="Panda")  # BASIC composite with an OSC_POSE arm ...
    arm = part(default_controller="OSC_POSITION")  # ... whose arm becomes OSC_POSITION
    arm["gripper"] = config["body_parts"]["right"]["gripper"]
    config["body_parts"]["right"] = arm
    return suite.make(
        ENVS[task],
        robots="Panda",
        controller_configs=config,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        control_freq=round(1 / DT),
        horizon=10_000,  # the skills' own step budgets end an episode
        hard_reset=False,  # one model; the cubes' sizes are drawn once, at construction
        seed=seed,
    )


def reset(env, seed: int) -> dict:
    """``env.reset()`` with the initial state of ``seed`` (cube placement, joint noise)."""
    env.rng = np.random.default_rng(seed)
    env.placement_initializer.rng = env.rng
    return env.reset()


def hand(obs) -> np.ndarray:
    """The state: the end-effector (grip site) position, metres, world frame."""
    return np.asarray(obs["robot0_eef_pos"], dtype=np.float64)


# -- skills as policies ------------------------------------------------------------------------
class Retargetable(nn.Module):
    """A velocity field with a goal set from a target: ``target = t`` -> ``goal = t + offset``."""

    dt = DT  # the control period (ActionMap.for_policy)

    def __init__(self, offset):
        super().__init__()
        self.register_buffer("goal", torch.zeros(3, dtype=torch.float64))
        self.register_buffer("target_offset", torch.as_tensor(offset, dtype=torch.float64))

    @property
    def target(self) -> torch.Tensor:
        return self.goal - self.target_offset

    @target.setter
    def target(self, t) -> None:
        self.goal = torch.as_tensor(t, dtype=torch.float64) + self.target_offset


class GoalRelative(Retargetable):
    """Any velocity field on goal-relative states (a behaviour-cloning network) as a skill."""

    def __init__(self, base: nn.Module, offset):
        super().__init__(offset)
        self.base = base

    def forward(self, x):
        return self.base(x - self.goal)


class FromAbove(Retargetable):
    """The expert's reach: ``v = k (g + [0, 0, h] - x)``, ``|v| <= speed``, with
    the height to spare ``h = min(HOVER, SLOPE |x_xy - g_xy|)``."""

    def __init__(self, offset, hover: float = HOVER):
        super().__init__(offset)
        self.hover = hover

    def forward(self, x):
        e = self.goal - x
        spare = torch.clamp(SLOPE * torch.linalg.vector_norm(e[..., :2], dim=-1), max=self.hover)
        e = e + torch.nn.functional.pad(spare[..., None], (2, 0))
        return _capped(GAIN * e)


class Straight(Retargetable):
    """The expert's lift, carry and lower: ``v = k (g - x)``, ``|v| <= speed``."""

    def forward(self, x):
        return _capped(GAIN * (self.goal - x))


def _capped(v):
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v * torch.clamp(SPEED / norm.clamp_min(1e-12), max=1.0)


class Hold(nn.Module):
    """Grasp and release: the arm stays where it is (zero velocity)."""

    dt = DT

    def forward(self, x):
        return torch.zeros_like(x)


def expert_skills(task: str) -> dict[str, nn.Module]:
    """The scripted expert's moving skills, each re-targeted per episode like a learned one."""
    skills = {
        "reach": FromAbove([0.0, 0.0, 0.0]),  # the grip site at the cube's centre
        "lift": Straight([0.0, 0.0, LIFT]),
    }
    if task == "stack":  # the place: carried over cube B, then lowered onto it
        skills["carry"] = Straight([0.0, 0.0, PLACE_ABOVE + CARRY_ABOVE])
        skills["lower"] = Straight([0.0, 0.0, PLACE_ABOVE])
    return skills


# -- the sequence ------------------------------------------------------------------------------
@dataclass
class Run:
    """One sequenced episode: success, steps, and each moving skill's record."""

    success: bool
    steps: int
    arrived: dict[str, bool] = field(default_factory=dict)
    records: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Skill -> (states (T + 1, 3), commanded velocities (T + 1, 3), target (3,))."""


def targets(task: str, source: str, obs) -> np.ndarray:
    """Where a skill's target comes from, read off the state when it starts."""
    if source == "hand":  # the lift: from where the grasp ended
        return hand(obs)
    key = OBJECT[task][0 if source == "cube" else 1]
    return np.asarray(obs[key], dtype=np.float64)


def run_sequence(env, obs, task: str, skills: dict[str, nn.Module], record: bool = False) -> Run:
    """Reach -> grasp -> lift (-> carry -> lower -> release): each skill's goal from the state the
    last one ended in, its velocity to an OSC_POSITION action, the gripper passed through."""
    from lsdtorch.control import ActionMap, PolicyRunner

    low, high = env.action_spec
    space = SimpleNamespace(low=low, high=high)
    actions = ActionMap("delta", dt=DT, scale=MAX_DELTA)
    steps, run = 0, Run(False, 0)
    for name, moving, grip, source in TASKS[task]:
        policy = skills[name] if moving else Hold()
        if moving:
            policy.target = torch.as_tensor(targets(task, source, obs))
            goal = policy.goal.detach().numpy().copy()
        runner = PolicyRunner(
            policy, actions, state=hand, passthrough=lambda obs, k, g=grip: [g], clip=True
        )
        xs, vs = [hand(obs)], []
        for k in range(SKILL_STEPS if moving else GRIP_STEPS):
            if moving and np.linalg.norm(xs[-1] - goal) < TOL:
                run.arrived[name] = True
                break
            a = runner.act(obs, k, space)
            obs, _, _, _ = env.step(a)
            steps += 1
            xs.append(hand(obs))
            vs.append(actions.to_velocity(torch.as_tensor(xs[-2]), torch.as_tensor(a[:3])).numpy())
        if moving:
            run.arrived.setdefault(name, False)
            if record:
                v = np.concatenate([np.asarray(vs).reshape(-1, 3), np.zeros((1, 3))])
                run.records[name] = (np.asarray(xs), v, goal - policy.target_offset.numpy())
    run.success, run.steps = bool(env._check_success()), steps
    return run


# -- demonstrations and fits -------------------------------------------------------------------
def collect(env, task: str, n_demos: int = 5):
    """The expert's first ``n_demos`` successful episodes on the training seeds, per moving
    skill as :class:`lsdtorch.datasets.Demonstrations` (commanded velocities, targets)."""
    from lsdtorch.datasets import Demonstrations

    expert = expert_skills(task)
    runs, seeds = [], []
    for seed in TRAIN_SEEDS:
        run = run_sequence(env, reset(env, seed), task, expert, record=True)
        if run.success and all(run.arrived.values()):
            runs.append(run)
            seeds.append(seed)
        if len(runs) == n_demos:
            break
    demos, offsets = {}, {}
    for name in expert:
        xs, vs, ts = zip(*(r.records[name] for r in runs), strict=True)
        ends = np.stack([x[-1] for x in xs])
        # each demonstration ends at its own goal (goals=); the offset from the target to
        # the goal is their mean. (targets= would learn it too, but refuses an offset
        # longer than the motion, as the lower's 6 cm over cube B for a 5 cm motion.)
        demos[name] = Demonstrations(
            [torch.as_tensor(x) for x in xs],
            [torch.as_tensor(v) for v in vs],
            dt=DT,
            goals=torch.as_tensor(ends),
            smooth=None,  # simulated, noise-free
        )
        offsets[name] = torch.as_tensor((ends - np.stack(ts)).mean(0))
    return demos, offsets, seeds


def fit_skills(demos, offsets) -> tuple[dict[str, nn.Module], dict[str, float], dict[str, bool]]:
    """One lsdtorch policy per moving skill (``lsdtorch.fit``), re-targetable
    (``policy.target = t`` puts its goal at ``t + offset``); wall times; verified?"""
    import lsdtorch

    policies, seconds, verified = {}, {}, {}
    for name, d in demos.items():
        t0 = time.perf_counter()
        result = lsdtorch.fit(d, verbose=False)
        seconds[name] = time.perf_counter() - t0
        result.policy.target_offset = offsets[name]
        policies[name], verified[name] = result.policy, bool(result.verified)
    return policies, seconds, verified


def evaluate(env, task: str, skills, seeds) -> list[Run]:
    return [run_sequence(env, reset(env, s), task, skills) for s in seeds]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10, help="held-out seeds per task")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    import warnings

    from lsdtorch.exceptions import DataWarning

    warnings.filterwarnings("ignore", category=DataWarning)
    for task in args.tasks:
        env = make_env(task)
        demos, offsets, seeds = collect(env, task)
        print(f"{task}: demonstrations from seeds {seeds}")
        policies, seconds, verified = fit_skills(demos, offsets)
        for name in policies:
            print(
                f"  {name}: {demos[name].n_demos} demos, offset "
                f"{np.round(offsets[name].numpy(), 4).tolist()} m, fit "
                f"{seconds[name]:.1f} s, verified {verified[name]}"
            )
        held_out = range(HELD_OUT, HELD_OUT + args.episodes)
        for label, skills in (("expert", expert_skills(task)), ("lsdtorch", policies)):
            runs = evaluate(env, task, skills, held_out)
            rate = np.mean([r.success for r in runs])
            print(f"  {label:8s}: success {rate:.2f} on {len(runs)} held-out seeds")
        env.close()


if __name__ == "__main__":
    main()
