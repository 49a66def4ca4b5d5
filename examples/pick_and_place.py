"""Pick and place with novel goals on a simulated Franka Panda (paper §IV-B, Figs. 3-4).

Trains, for each phase (pick, place), a stable task-space policy on the table plane
``(x, y)`` from the eight demonstrations of the package's pick-and-place file (``data/pick_place/README.md``) (pooled relative
to their goals), plus the dependent dimensions of eq. (20) -- the height ``z`` and the
gripper yaw -- and drives the arm model ``data/robots/panda.urdf`` in joint space through
the damped pseudo-inverse of its Jacobian (:class:`lsdtorch.robot.JointSpacePolicy`).

Then, for a 3 x 3 grid of novel block positions with 5 cm spacing, it picks the block from
the home configuration and places it at the matching cell of a second 3 x 3 grid (starting
20 cm above the pick, like the place demonstrations), and reports for each run the final
position error, the approach direction against the demonstrated mode, the final yaw error,
the lowest TCP height above the table and the joint-limit violations; plus one pick whose
goal moves mid-run. Writes into ``outputs/pick_place/``:

- ``streamlines.png``: the pick policy's flow for two goal positions (like Fig. 4);
- ``joints.png``: joint angles of one pick and place against their limits;
- ``results.md``: the tables; ``pick_place.pt``: the two joint-space modules (``torch.save``).

Run ``python examples/pick_and_place.py`` (no arguments; about a minute on 2 cores, one torch
thread: training about 40 s).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from lsdtorch.experiments import pick_place as pp
from lsdtorch.robot import PANDA_HOME

OUT = Path("outputs/pick_place")
PICK_CENTER = (0.525, 0.0)  # in front of the arm, between the demonstrated goals' rows
PLACE_CENTER = (0.325, -0.40)  # to the right of the arm


def table(trials: list[pp.Trial], title: str) -> str:
    """Markdown table of a 3 x 3 grid of trials (row-major, x then y)."""
    lines = [
        f"**{title}**",
        "",
        "| goal x, y (m) | pos. error (mm) | approach (deg from mode) | mode | yaw error (deg) "
        "| min. height (mm) | limit viol. | success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in trials:
        lines.append(
            f"| {t.goal[0]:.3f}, {t.goal[1]:.3f} | {1e3 * t.position_error:.2f} "
            f"| {t.approach_angle_error:.1f} | {t.mode} | {t.yaw_error:.2f} "
            f"| {1e3 * t.clearance:.1f} | {t.limit_violations} | {'yes' if t.success else 'NO'} |"
        )
    ok = sum(t.success for t in trials)
    lines += ["", f"{ok}/{len(trials)} succeeded.", ""]
    return "\n".join(lines)


def plot_streamlines(model: pp.PickPlaceModel, demos, path: Path) -> None:
    """Fig. 4: the pick policy's flow around two goals, with the shifted demonstrations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policy = model.fits["pick"].policy
    saved = policy.goal.clone()
    goals = [(0.55, 0.05), (0.30, 0.45)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, goal in zip(axes, goals, strict=True):
        policy.goal = torch.tensor(goal, dtype=torch.float64)
        xs = np.linspace(goal[0] - 0.35, goal[0] + 0.25, 60)
        ys = np.linspace(goal[1] - 0.7, goal[1] + 0.15, 60)
        X, Y = np.meshgrid(xs, ys)
        pts = torch.as_tensor(np.stack([X.ravel(), Y.ravel()], -1))
        with torch.no_grad():
            V = policy(pts).numpy()
        ax.streamplot(
            X,
            Y,
            V[:, 0].reshape(X.shape),
            V[:, 1].reshape(X.shape),
            density=1.3,
            color="0.55",
            linewidth=0.7,
            arrowsize=0.8,
        )
        for d in demos:
            if d.phase != "pick":
                continue
            p = d.positions[:, :2] - d.goal[:2] + goal
            ax.plot(
                p[:, 0],
                p[:, 1],
                "r" if d.mode == "side" else "b",
                lw=2,
                label=f"demo ({d.mode}), shifted",
            )
        ax.plot(*goal, "k*", ms=14)
        ax.plot(0.307, 0.0, "ks", ms=7, label="home TCP")
        ax.set_title(f"pick policy, goal ({goal[0]:.2f}, {goal[1]:.2f}) m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
        ax.set_xlim(xs[0], xs[-1])
        ax.set_ylim(ys[0], ys[-1])
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    axes[0].legend(uniq.values(), uniq.keys(), loc="lower right", fontsize=8)
    policy.goal = saved
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_joints(pick: pp.Trial, place: pp.Trial, robot, path: Path) -> None:
    """Joint angles of one pick then place, with the joint limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = torch.cat([pick.rollout.q, place.rollout.q]).numpy()
    t = np.arange(len(q)) * float(pick.rollout.time[1])
    fig, axes = plt.subplots(7, 1, figsize=(8, 11), sharex=True)
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    for i, ax in enumerate(axes):
        ax.plot(t, q[:, i], "k")
        ax.axhline(lo[i], color="r", ls="--", lw=0.8)
        ax.axhline(hi[i], color="r", ls="--", lw=0.8)
        ax.axvline(t[len(pick.rollout.q)], color="0.6", lw=0.8)
        ax.set_ylabel(f"q{i + 1} (rad)")
    axes[0].set_title(
        f"pick at ({pick.goal[0]:.3f}, {pick.goal[1]:.3f}), then place at "
        f"({place.goal[0]:.3f}, {place.goal[1]:.3f}); dashed: limits; grey: lift (IK)"
    )
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    # the problems are small: one thread avoids oversubscription on a shared 2-core machine
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    demos = pp.load_pick_place()
    t0 = time.perf_counter()
    model = pp.fit_pick_place(demos)
    train = time.perf_counter() - t0
    for phase in pp.PHASES:
        print(
            f"{phase}: {model.fits[phase].summary().splitlines()[-1]}, "
            f"task fit {model.seconds[phase]:.1f} s, dependent fit "
            f"{model.seconds[phase + '_dependent']:.1f} s"
        )
    print(f"training time: {train:.1f} s")
    torch.save(model.policies, OUT / "pick_place.pt")

    robot = model.policies["pick"].robot
    home = torch.tensor(PANDA_HOME, dtype=torch.float64)
    picks, places = [], []
    for goal, place_goal in zip(
        pp.novel_grid(PICK_CENTER).reshape(-1, 2),
        pp.novel_grid(PLACE_CENTER).reshape(-1, 2),
        strict=True,
    ):
        pick = pp.evaluate(model.policies["pick"], demos, "pick", goal, home)
        q_lift = pp.lift_configuration(robot, pick.rollout.q[-1], 0.2)
        place = pp.evaluate(model.policies["place"], demos, "place", place_goal, q_lift)
        picks.append(pick)
        places.append(place)

    # a goal that moves mid-run: 5 cm in x and 5 cm in y, starting at t = 3 s, over 2 s
    n_steps, dt = 300, 0.04
    t = np.arange(n_steps) * dt
    s = np.clip((t - 3.0) / 2.0, 0.0, 1.0)[:, None]
    path = np.array(PICK_CENTER) + s * np.array([0.05, 0.05])
    moving = pp.evaluate(model.policies["pick"], demos, "pick", path, home, n_steps=n_steps, dt=dt)
    moving_ok = (
        moving.position_error <= 5e-3 and moving.yaw_error <= 5.0 and moving.limit_violations == 0
    )

    text = "\n".join(
        [
            "# Pick and place on novel goals (examples/pick_and_place.py)",
            "",
            f"Training time (both phases, task policies and dependent models): {train:.1f} s.",
            "",
            table(picks, f"Pick from the home configuration, 3x3 grid around {PICK_CENTER} m"),
            table(places, f"Place from 20 cm above the pick, 3x3 grid around {PLACE_CENTER} m"),
            "**Moving goal** (pick; the goal moves 5 cm in x and in y during t = 3-5 s of 12 s): "
            f"final error {1e3 * moving.position_error:.2f} mm, yaw error "
            f"{moving.yaw_error:.2f} deg, approach {moving.approach_angle_error:.1f} deg from "
            f"the mode, limit violations {moving.limit_violations}: reached "
            f"{'yes' if moving_ok else 'NO'} (within 5 mm and 5 deg, no violation; the "
            "approach is not scored since the goal moved during it).",
            "",
        ]
    )
    (OUT / "results.md").write_text(text)
    print(text)
    plot_streamlines(model, demos, OUT / "streamlines.png")
    plot_joints(picks[4], places[4], robot, OUT / "joints.png")
    for name in ("streamlines.png", "joints.png", "results.md", "pick_place.pt"):
        print(f"wrote {OUT / name}")
    if not (all(tr.success for tr in picks + places) and moving_ok):
        raise SystemExit("some runs failed (see the tables)")


if __name__ == "__main__":
    main()
