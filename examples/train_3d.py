"""Train and verify a 3-D policy: two LASA motions lifted into one 3-D motion.

Run ``python examples/train_3d.py [XY Z]`` (default: ``Angle Sine``).  The k-th
demonstration is ``(x, y)`` of the k-th ``XY`` demonstration with the ``x`` coordinate of
the k-th ``Z`` demonstration as its third coordinate
(:func:`lsdtorch.datasets.load_lasa_lifted`).  In 3-D ``fit`` uses the adaptive
violation search (no full grid, ``docs/method.md``).  The script prints the fit and
verification reports, rolls out from 2,000 random starts, scores the reproductions,
saves the policy and writes ``outputs/3d/<XY>+<Z>.png``: the three coordinate-plane
projections (streamlines through the goal, energy level sets, demonstrations in
black, reproductions in red) and a 3-D view.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

import lsdtorch
from lsdtorch.check.metrics import reproduce
from lsdtorch.check.rollout import converge
from lsdtorch.check.workspace import Workspace
from lsdtorch.plotting import _plt, plot_policy


def main(xy: str = "Angle", z: str = "Sine") -> None:
    out = Path("outputs/3d")
    out.mkdir(parents=True, exist_ok=True)
    demos = lsdtorch.load_lasa_lifted(xy, z)
    result = lsdtorch.fit(demos, verbose=True)
    policy = result.policy
    print(result.summary())

    starts = Workspace(policy.region[0], policy.region[1]).sample(
        2000, torch.Generator().manual_seed(0)
    )
    horizon = float(max(t[-1] for t in demos.times))
    length = float((policy.workspace[1] - policy.workspace[0]).max())
    _, arrival, _ = converge(
        policy,
        starts,
        policy.goal,
        dt=horizon / 200,
        max_time=20 * horizon,
        tol=1e-3 * length,
        method="rk4",
    )
    arrived = torch.isfinite(arrival)
    print(
        f"rollouts: {int(arrived.sum())}/2000 within {1e-3 * length:.3g} mm of the goal, slowest {float(arrival[arrived].max()):.1f} s"
    )
    scores = lsdtorch.score(policy, demos)
    print(
        f"SEA {scores.sea:.1f} mm^2 (areas of the 3-D quadrilaterals between reproduction and demonstration), velocity RMSE {scores.vrmse:.2f} mm/s"
    )
    name = f"{xy}+{z}"
    torch.save(policy, out / f"{name}.pt")

    plt = _plt()
    fig = plt.figure(figsize=(16, 4.2))
    reps = reproduce(policy, demos)
    for k, dims in enumerate([(0, 1), (0, 2), (1, 2)]):
        ax = fig.add_subplot(1, 4, k + 1)
        plot_policy(
            policy,
            demos,
            ax=ax,
            dims=dims,
            reproductions=reps,
            title=f"x{dims[0]} - x{dims[1]} through the goal",
        )
    ax = fig.add_subplot(1, 4, 4, projection="3d")
    for p in demos.positions:
        ax.plot(*(p + demos.goal).T.numpy(), color="k", lw=0.8)
    for r in reps:
        ax.plot(*r.T.numpy(), color="tab:red", lw=0.8)
    ax.scatter(*demos.goal.numpy(), color="k", marker="*", s=60)
    ax.set_title("3-D view")
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    print(f"policy: {out / f'{name}.pt'}\nfigure: {out / f'{name}.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
