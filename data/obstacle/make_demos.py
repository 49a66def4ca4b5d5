"""Make the obstacle demonstrations: the paper's experiment 3 in the plane, and a blocked layout.

Run with no arguments (``python data/obstacle/make_demos.py``); it rewrites, next to itself,

- ``obstacles.json`` + ``demos.npz``: the analogue of the paper's experiment 3 (Sec. IV-C,
  Fig. 5). A side view (x horizontal, y up), millimetres, goal at the origin. A C-shaped
  obstacle (its pocket opens to the left, away from the goal) sits below and left of the
  goal; its top surface is at y = -10 mm. Four demonstrations start to the left, above,
  level with the pocket and below the obstacle, go *over* it and then slide along its top
  surface at about 10 mm clearance to the goal.
- ``blocked_obstacles.json`` + ``blocked_demos.npz``: a cup (a C opening upwards, towards
  the starts) between a start region above it and the goal below it, so that the straight
  line from every start in ``[-25, 25] x [80, 100]`` to the goal is blocked, plus a square
  post to its right that leaves a 20 mm passage. Four demonstrations go round the cup, two
  on each side (one of them right of the post).

Each demonstration is a cubic spline through hand-placed waypoints, traversed with a
minimum-jerk profile in arc length (zero velocity at both ends) at a mean speed of
60 mm/s, sampled every 10 ms; its last point is exactly the goal. The script checks that
every demonstration point lies outside the obstacles with at least ``MARGIN_MM`` clearance,
that consecutive points are closer than that (so no segment can cross an obstacle), that
the goal reaches every feasible node of the workspace grid, and, for the blocked layout,
that the straight lines from the start region are blocked.

File format (the one ``lsdtorch`` loads): ``positions_<k>`` ``(n_steps_k, 2)`` float64 mm,
``times_<k>`` ``(n_steps_k,)`` float64 s, ``n_demos`` (int), ``goal`` ``(2,)`` mm, for
``k = 0 .. n_demos - 1``. Obstacles: ``{"polygons": [[[x, y], ...], ...]}`` in mm (plus
``units`` and ``description``). Pass ``--plot FILE.png`` to draw both layouts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.interpolate import CubicSpline

HERE = Path(__file__).resolve().parent
try:
    from lsdtorch.obstacles import Obstacles, goal_reachable, sample_boundary
except ImportError:  # run from a source checkout without installing the package
    sys.path.insert(0, str(HERE.parents[1]))
    from lsdtorch.obstacles import Obstacles, goal_reachable, sample_boundary

#: Required clearance between every demonstration point and every obstacle (mm).
MARGIN_MM = 6.0
#: Sampling period (s) and mean speed (mm/s) of the demonstrations.
DT_S = 0.01
SPEED_MM_S = 60.0
#: Grid spacing (mm) of the reachability check.
GRID_MM = 3.0

GOAL = np.array([0.0, 0.0])

# ---------------------------------------------------------------- layout 1: experiment 3
C_SHAPE = [  # counter-clockwise; pocket x in [-70, -30], y in [-45, -25], open to the left
    [-70.0, -60.0],
    [-10.0, -60.0],
    [-10.0, -10.0],
    [-70.0, -10.0],
    [-70.0, -25.0],
    [-30.0, -25.0],
    [-30.0, -45.0],
    [-70.0, -45.0],
]
WORKSPACE = (np.array([-120.0, -90.0]), np.array([30.0, 40.0]))
WAYPOINTS = [
    # from the upper left: come down onto the top surface and slide along it
    [[-110, 25], [-90, 18], [-70, 6], [-45, 0.5], [-20, 0], [0, 0]],
    # level with the pocket: rise past its mouth, over the top-left corner, slide
    [[-105, -35], [-92, -30], [-86, -10], [-80, 2], [-65, 3], [-40, 0.5], [-20, 0], [0, 0]],
    # below the obstacle: up its left side, over, slide
    [[-100, -80], [-90, -65], [-87, -40], [-84, -12], [-74, 3], [-55, 1.5], [-25, 0.2], [0, 0]],
    # from above the middle: descend and slide the last stretch
    [[-55, 35], [-45, 22], [-35, 8], [-18, 1], [0, 0]],
]

# ---------------------------------------------------------------- layout 2: blocked
CUP = [  # counter-clockwise; opening upwards, inner floor at y = 23
    [-40.0, 15.0],
    [40.0, 15.0],
    [40.0, 55.0],
    [32.0, 55.0],
    [32.0, 23.0],
    [-32.0, 23.0],
    [-32.0, 55.0],
    [-40.0, 55.0],
]
POST = [[60.0, 25.0], [75.0, 25.0], [75.0, 40.0], [60.0, 40.0]]
BLOCKED_WORKSPACE = (np.array([-90.0, -25.0]), np.array([90.0, 110.0]))
BLOCKED_START_REGION = (np.array([-25.0, 80.0]), np.array([25.0, 100.0]))
BLOCKED_WAYPOINTS = [
    [[-20, 95], [-35, 80], [-52, 60], [-54, 30], [-45, 8], [-25, -2], [0, 0]],
    [[-5, 100], [-25, 88], [-50, 68], [-57, 40], [-50, 12], [-30, 2], [0, 0]],
    # through the passage between the cup and the post
    [[10, 92], [30, 80], [48, 62], [50, 35], [47, 10], [25, 1], [0, 0]],
    # right of the post
    [[25, 100], [55, 88], [80, 62], [84, 32], [72, 10], [40, 1], [15, 0], [0, 0]],
]


def smooth_demo(waypoints, goal=GOAL, dt=DT_S, speed=SPEED_MM_S):
    """A demonstration through ``waypoints``, ending exactly at ``goal``.

    Parameters
    ----------
    waypoints : array-like, shape (n_waypoints, 2)
        Points to pass through, in order; the last one must be the goal.
    goal : numpy.ndarray, shape (2,)
    dt : float
        Sampling period, s.
    speed : float
        Mean speed, mm/s.

    Returns
    -------
    positions : numpy.ndarray, shape (n_steps, 2)
    times : numpy.ndarray, shape (n_steps,)
    """
    w = np.asarray(waypoints, dtype=np.float64)
    assert np.array_equal(w[-1], goal), "the last waypoint must be the goal"
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))]
    spline = CubicSpline(chord, w, bc_type="natural")
    # Arc-length reparametrisation from a dense sampling.
    u = np.linspace(0.0, chord[-1], 20_001)
    dense = spline(u)  # (20001, 2)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    length = arc[-1]
    duration = length / speed
    n_steps = int(round(duration / dt)) + 1
    times = np.arange(n_steps) * dt
    tau = times / times[-1]
    s = length * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)  # minimum jerk, zero end speeds
    positions = spline(np.interp(s, arc, u))
    positions[0] = w[0]
    positions[-1] = goal  # exactly, not up to spline round-off
    return positions, times


def check_demos(demos, obstacles: Obstacles, goal, margin=MARGIN_MM) -> float:
    """Assert clearance and that every demo ends at the goal; return the smallest clearance."""
    worst = np.inf
    for k, (pos, _) in enumerate(demos):
        sd = obstacles.signed_distance(torch.from_numpy(pos)).numpy()
        assert (sd >= margin).all(), (
            f"demo {k}: clearance {sd.min():.2f} mm < {margin} mm at {pos[sd.argmin()]}"
        )
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1).max()
        assert step < margin, f"demo {k}: step {step:.2f} mm >= margin"
        assert np.array_equal(pos[-1], goal), f"demo {k}: does not end at the goal"
        worst = min(worst, float(sd.min()))
    return worst


def save(name_demos: str, name_obstacles: str, demos, obstacles: Obstacles, goal) -> None:
    """Write ``demos`` as ``positions_<k>``/``times_<k>``/``n_demos``/``goal`` and the obstacles."""
    arrays = {"n_demos": np.array(len(demos)), "goal": np.asarray(goal, dtype=np.float64)}
    for k, (pos, t) in enumerate(demos):
        arrays[f"positions_{k}"] = pos
        arrays[f"times_{k}"] = t
    np.savez(HERE / name_demos, **arrays)
    obstacles.to_json(HERE / name_obstacles)


def blocked_fraction(obstacles: Obstacles, region, goal, n: int = 21) -> float:
    """Share of an ``n x n`` grid of starts in ``region`` whose straight line to ``goal`` is blocked."""
    xs = np.linspace(region[0][0], region[1][0], n)
    ys = np.linspace(region[0][1], region[1][1], n)
    starts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 1, 2)  # (n*n, 1, 2)
    s = np.linspace(0.0, 1.0, 2001)[None, :, None]  # (1, 2001, 1)
    lines = torch.from_numpy(starts + s * (goal - starts))  # (n*n, 2001, 2)
    return float(obstacles.contains(lines).any(-1).double().mean())


def build():
    """Build, check and save both layouts; return them for plotting."""
    layouts = []
    for tag, polys, ways, ws, desc in (
        (
            "",
            [C_SHAPE],
            WAYPOINTS,
            WORKSPACE,
            "Experiment 3 analogue: C-shaped obstacle (pocket open to the left, away from the "
            "goal at the origin); demos go over it and slide along its top. Workspace "
            "[-120, 30] x [-90, 40] mm.",
        ),
        (
            "blocked_",
            [CUP, POST],
            BLOCKED_WAYPOINTS,
            BLOCKED_WORKSPACE,
            "Blocked layout: a cup opening upwards between the starts above it and the goal at "
            "the origin below it, and a square post. Workspace [-90, 90] x [-25, 110] mm.",
        ),
    ):
        obstacles = Obstacles(polys, units="mm", description=desc)
        demos = [smooth_demo(w) for w in ways]
        worst = check_demos(demos, obstacles, GOAL)
        reach = goal_reachable(obstacles, GOAL, ws[0], ws[1], GRID_MM)
        reach.check()
        line = f"{tag or 'main '}layout: {len(demos)} demos, steps {[len(d[0]) for d in demos]}, "
        line += f"min clearance {worst:.2f} mm, {reach.n_feasible} feasible grid nodes all reach the goal"
        for k, (pos, _) in enumerate(demos):
            seg = torch.from_numpy(pos[0] + np.linspace(0, 1, 2001)[:, None] * (GOAL - pos[0]))
            line += f"\n  demo {k}: start {pos[0].tolist()}, straight line blocked: {bool(obstacles.contains(seg).any())}"
        if tag == "blocked_":
            frac = blocked_fraction(obstacles, BLOCKED_START_REGION, GOAL)
            assert frac == 1.0, f"only {frac:.0%} of the start region is blocked"
            line += f"\n  straight line to the goal blocked from {frac:.0%} of the start region"
        save(f"{tag}demos.npz", f"{tag}obstacles.json", demos, obstacles, GOAL)
        print(line)
        layouts.append((tag, obstacles, demos, ws))
    return layouts


def plot(layouts, path) -> None:
    """Draw both layouts side by side into ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(layouts), figsize=(6 * len(layouts), 5))
    for ax, (tag, obstacles, demos, ws) in zip(axes, layouts, strict=True):
        for poly in obstacles.polygons:
            v = poly.vertices.numpy()
            ax.fill(v[:, 0], v[:, 1], color="0.6")
        pts, nrm = sample_boundary(obstacles, 5.0)
        ax.quiver(pts[:, 0], pts[:, 1], nrm[:, 0], nrm[:, 1], scale=40, width=0.003, color="C3")
        for pos, _ in demos:
            ax.plot(pos[:, 0], pos[:, 1], "C0")
            ax.plot(*pos[0], "C0o")
        ax.plot(*GOAL, "k*", ms=12)
        ax.set_xlim(ws[0][0], ws[1][0])
        ax.set_ylim(ws[0][1], ws[1][1])
        ax.set_aspect("equal")
        ax.set_title(f"{tag}obstacles.json  (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> None:
    """Command-line entry point: build, check, save; optionally plot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", metavar="FILE.png", help="also draw both layouts")
    args = parser.parse_args(argv)
    layouts = build()
    if args.plot:
        plot(layouts, args.plot)


if __name__ == "__main__":
    main()
