"""Make the pick-and-place file: multi-modal pick-and-place demonstrations for a Panda arm.

The paper's experiment 2 (§IV-B) taught a Panda to pick a block from a table and place it,
with "two demonstrations ... for both picking and placing at two different goal
locations, totaling eight demonstrations", and an approach angle that keeps the fingers
clear of the block. Its kinesthetic recordings are not public, so this script synthesises
demonstrations of the same structure.

Scene (base frame of the arm, metres): the arm stands on the table, whose top is the plane
``z = 0``; the block is a 5 cm cube, grasped at its centre, so every goal has
``z = 0.025``. Two approach modes:

- ``front``: the block is in front of the arm; the gripper comes in straight forward
  (along ``+x``) for the last 12 cm, just above table height, yaw 0 (fingers on both sides of
  the path);
- ``side``: the block is to one side of the arm; the gripper comes in sideways (along
  ``+y`` on the left, ``-y`` on the right), yaw ``+-pi/2``.

Phases and goals (two goals per phase, two demonstrations per goal, eight in all):

=====  =====  ======================  ========================================
phase  mode   goal (block centre)     starts
=====  =====  ======================  ========================================
pick   front  (0.55, 0.05, 0.025)     the home pose; a pose up and to the right
pick   side   (0.30, 0.45, 0.025)     the home pose; a pose up and to the right
place  front  (0.60, -0.10, 0.025)    20 cm above each pick goal (block lifted)
place  side   (0.30, -0.45, 0.025)    20 cm above each pick goal (block lifted)
=====  =====  ======================  ========================================

Each path is a cubic spline (chord-length parameter) through its start, one or two via
points (a high transit point, a pre-approach point 12 cm before the block and 3.5 cm up,
one 5 cm before it and 0.5 cm up), and the goal, with its end tangent along the approach
direction; the two demonstrations of a goal differ in start and via points, as two
teachings would. The path is re-timed by arc length with a minimum-jerk profile
``s(t) = 10 t^3 - 15 t^4 + 6 t^5`` (zero velocity and acceleration at both ends) over a
duration of ``length / 0.15 m/s`` (at least 2.5 s), sampled every ``DT = 0.02 s``. The last
sample is the goal exactly. The yaw goes from its start value (the yaw at the start pose)
to the approach yaw with the same minimum-jerk law over the first 70 % of the path length,
so it is settled before the final approach.

Checks (the script stops with an error if one fails): every point lies at least
``CLEARANCE = 0.02 m`` above the table; every pose (position, yaw, tool pointing down) is
reached by damped-least-squares inverse kinematics (:func:`lsdtorch.robot.solve_ik`) from
the home configuration within 0.1 mm and 1 mrad, inside the joint limits, on the model
``lsdtorch/robot/panda.urdf``.

File format (``numpy.savez``; ``k = 0 .. n_demos - 1``): ``positions_<k>`` ``(n_steps_k, 3)``
metres, ``times_<k>`` ``(n_steps_k,)`` seconds from 0, ``goal_<k>`` ``(3,)``, ``yaw_<k>``
``(n_steps_k,)`` radians (unwrapped, continuous), ``mode_<k>`` ``"side"``/``"front"``,
``phase_<k>`` ``"pick"``/``"place"``, ``n_demos``; plus ``table_z`` and ``dt``.

Run ``python data/pick_place/make_demos.py`` (from anywhere) to regenerate the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from lsdtorch.robot import PANDA_HOME, load_panda, solve_ik  # noqa: E402

__all__ = [
    "CLEARANCE",
    "DT",
    "TABLE_Z",
    "check_demos",
    "demo_specs",
    "make_demos",
    "make_trajectory",
]

DT = 0.02
TABLE_Z = 0.0
GRASP_Z = 0.025
CLEARANCE = 0.02
SPEED = 0.15
HOME_TCP = (0.30689, 0.0, 0.48688)  # TCP at PANDA_HOME (checked in main)

GOALS = {
    ("pick", "front"): (0.55, 0.05, GRASP_Z),
    ("pick", "side"): (0.30, 0.45, GRASP_Z),
    ("place", "front"): (0.60, -0.10, GRASP_Z),
    ("place", "side"): (0.30, -0.45, GRASP_Z),
}


def _approach(goal, mode: str) -> tuple[np.ndarray, float]:
    """Approach direction (unit, horizontal) and yaw for a goal and mode."""
    if mode == "front":
        return np.array([1.0, 0.0, 0.0]), 0.0
    side = 1.0 if goal[1] > 0 else -1.0
    return np.array([0.0, side, 0.0]), side * np.pi / 2


def demo_specs() -> list[dict]:
    """The eight demonstrations as start, via points, goal, mode, phase and start yaw.

    Returns
    -------
    specs : list of dict
        Keys ``start`` ``(3,)``, ``transit`` list of ``(3,)``, ``pre`` (distance before the
        block of the pre-approach point), ``rise`` (its height above the goal), ``goal``,
        ``mode``, ``phase``, ``yaw0``.
    """
    specs = []
    pick_starts = [(np.array(HOME_TCP), 0.0), (np.array([0.40, -0.20, 0.40]), 0.0)]
    lifted = {
        mode: (
            np.array(GOALS[("pick", mode)]) + [0.0, 0.0, 0.20],
            _approach(GOALS[("pick", mode)], mode)[1],
        )
        for mode in ("front", "side")
    }
    place_starts = [lifted["front"], lifted["side"]]
    variants = [dict(pre=0.12, rise=0.035, lift=0.20), dict(pre=0.13, rise=0.045, lift=0.15)]
    for phase, starts in (("pick", pick_starts), ("place", place_starts)):
        for mode in ("front", "side"):
            goal = np.array(GOALS[(phase, mode)])
            d, _ = _approach(goal, mode)
            for k, (start, yaw0) in enumerate(starts):
                v = variants[k]
                pre = goal - v["pre"] * d + [0.0, 0.0, v["rise"]]
                # a transit point over the pre-approach point, a little toward the start
                transit = 0.7 * pre + 0.3 * start
                transit[2] = max(pre[2] + v["lift"], 0.5 * (start[2] + pre[2]))
                specs.append(
                    dict(
                        start=start,
                        via=[transit, pre, goal - 0.05 * d + [0.0, 0.0, 0.005]],
                        goal=goal,
                        mode=mode,
                        phase=phase,
                        yaw0=yaw0,
                        direction=d,
                    )
                )
    return specs


def _min_jerk(t: np.ndarray) -> np.ndarray:
    return 10 * t**3 - 15 * t**4 + 6 * t**5


def make_trajectory(spec: dict, dt: float = DT) -> dict:
    """Sample one demonstration from its spec (see the module docstring).

    Parameters
    ----------
    spec : dict
        One entry of :func:`demo_specs`.
    dt : float
        Sampling period (s).

    Returns
    -------
    demo : dict
        ``positions`` ``(n_steps, 3)``, ``times`` ``(n_steps,)``, ``yaw`` ``(n_steps,)``,
        ``goal`` ``(3,)``, ``mode``, ``phase``.
    """
    pts = np.vstack([spec["start"], *spec["via"], spec["goal"]])  # (K, 3)
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    end_tangent = spec["direction"] * 1.0
    spline = CubicSpline(chord, pts, bc_type=("natural", (1, end_tangent)))
    # arc length of the spline on a fine grid, to re-time by arc length
    u = np.linspace(0.0, chord[-1], 4001)
    seg = np.linalg.norm(np.diff(spline(u), axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    length = arc[-1]
    duration = max(2.5, length / SPEED)
    n_steps = int(np.ceil(duration / dt)) + 1
    times = np.arange(n_steps) * dt
    tau = np.clip(times / times[-1], 0.0, 1.0)
    s = _min_jerk(tau) * length  # (n_steps,) arc length
    positions = spline(np.interp(s, arc, u))
    positions[-1] = spec["goal"]
    _, yaw_f = _approach(spec["goal"], spec["mode"])
    yaw = spec["yaw0"] + (yaw_f - spec["yaw0"]) * _min_jerk(np.clip(s / (0.7 * length), 0.0, 1.0))
    return dict(
        positions=positions,
        times=times,
        yaw=yaw,
        goal=np.array(spec["goal"], dtype=float),
        mode=spec["mode"],
        phase=spec["phase"],
    )


def check_demos(demos: list[dict]) -> None:
    """Raise ``RuntimeError`` unless every point is above the table and reachable."""
    robot = load_panda()
    home = torch.tensor(PANDA_HOME, dtype=torch.float64)
    tcp = robot.forward_kinematics(home)[0].numpy()
    if not np.allclose(tcp, HOME_TCP, atol=1e-5):
        raise RuntimeError(f"HOME_TCP: expected the TCP at PANDA_HOME {tcp}, got {HOME_TCP}")
    for k, demo in enumerate(demos):
        z_min = demo["positions"][:, 2].min()
        if z_min < TABLE_Z + CLEARANCE:
            raise RuntimeError(
                f"demo {k}: lowest point z = {z_min:.4f} m, expected >= {TABLE_Z + CLEARANCE}"
            )
        if not np.array_equal(demo["positions"][-1], demo["goal"]):
            raise RuntimeError(f"demo {k}: does not end at its goal")
        res = solve_ik(
            robot,
            torch.as_tensor(demo["positions"]),
            torch.as_tensor(demo["yaw"]),
            home,
            n_iters=200,
        )
        if not bool(res.converged.all()):
            bad = (~res.converged).nonzero()[:, 0].tolist()
            raise RuntimeError(
                f"demo {k}: {len(bad)} points not reached by IK from home (first: step {bad[0]}, "
                f"position error {float(res.position_error[bad[0]]):.2e} m)"
            )
        margin = torch.minimum(res.q - robot.lower, robot.upper - res.q).min()
        print(
            f"demo {k} {demo['phase']:5s} {demo['mode']:5s}: {len(demo['times'])} steps, "
            f"{demo['times'][-1]:.2f} s, z >= {z_min:.3f} m, IK ok, joint margin {float(margin):.3f} rad"
        )


def make_demos() -> list[dict]:
    """Return the eight demonstrations (dicts of :func:`make_trajectory`), checked."""
    demos = [make_trajectory(s) for s in demo_specs()]
    check_demos(demos)
    return demos


def main() -> None:
    demos = make_demos()
    out = {"n_demos": np.array(len(demos)), "table_z": np.array(TABLE_Z), "dt": np.array(DT)}
    for k, d in enumerate(demos):
        out[f"positions_{k}"] = d["positions"]
        out[f"times_{k}"] = d["times"]
        out[f"goal_{k}"] = d["goal"]
        out[f"yaw_{k}"] = d["yaw"]
        out[f"mode_{k}"] = np.array(d["mode"])
        out[f"phase_{k}"] = np.array(d["phase"])
    path = Path(__file__).resolve().parents[2] / "lsdtorch" / "experiments" / "data" / "pick_place_demos.npz"
    np.savez(path, **out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
