"""Point-to-point motion around a non-convex obstacle: the paper's experiment 3 (Fig. 5).

Trains a policy on the four demonstrations of ``data/obstacle/demos.npz`` around the
C-shaped obstacle of ``data/obstacle/obstacles.json`` (the motion goes over it and
slides along its top), verifies it (eqs. 6-7 at the boundary samples, no spurious
minimum of V on the feasible grid, rollouts that never enter the obstacle), and writes

- ``outputs/obstacle/energy.png``: the energy V with the obstacle outlined and the ridge
  of V inside it (dashed), as in the paper's Fig. 5;
- ``outputs/obstacle/streamlines.png``: the streamlines of the policy, the demonstrations
  and rollouts from random feasible starts.

Run with no arguments: ``python examples/obstacle_avoidance.py`` (about half a minute
on two cores).  ``--layout blocked`` uses the second layout of ``data/obstacle``.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
import torch

from lsdtorch import fit
from lsdtorch.check.rollout import rollout
from lsdtorch.datasets import load_npz
from lsdtorch.obstacles import ObstacleWarning, load_obstacles
from lsdtorch.plotting import _plt, plot_policy, save_figure

ROOT = Path(__file__).resolve().parents[1]


def ridge_inside(V: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Mesh points inside the obstacle where ``V`` is a strict local maximum along x or y."""
    ridge = np.zeros_like(inside)
    for axis in (0, 1):
        c = np.moveaxis(V, axis, 0)
        r = np.zeros_like(c, dtype=bool)
        r[1:-1] = (c[1:-1] > c[:-2]) & (c[1:-1] > c[2:])
        ridge |= np.moveaxis(r, 0, axis)
    return ridge & inside


def main(layout: str = "", out_dir: Path = ROOT / "outputs" / "obstacle") -> None:
    demos = load_npz(ROOT / "data" / "obstacle" / f"{layout}demos.npz")
    obstacles = load_obstacles(ROOT / "data" / "obstacle" / f"{layout}obstacles.json")
    result = fit(
        demos,
        obstacles=obstacles,
        verbose=False,
        **{"verification.starts": 256, "verification.subdivision": 2},
    )
    print(result.summary())
    policy = result.policy
    shown = policy.obstacles  # data coordinates
    plt = _plt()

    # the energy, with the ridge inside the obstacle (Fig. 5)
    box = policy.region.numpy()
    xs = np.linspace(box[0, 0], box[1, 0], 300)
    ys = np.linspace(box[0, 1], box[1, 1], 300)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    pts = torch.from_numpy(np.stack([X.ravel(), Y.ravel()], -1))
    with torch.no_grad():
        V = policy.energy(pts).numpy().reshape(X.shape)
    inside = shown.contains(pts).numpy().reshape(X.shape)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    cs = ax.contourf(X, Y, V, levels=30, cmap="viridis")
    ax.contour(X, Y, V, levels=30, colors="k", linewidths=0.3, alpha=0.5)
    fig.colorbar(cs, ax=ax, label="V")
    for poly in shown.polygons:
        p = np.vstack([poly.vertices.numpy(), poly.vertices.numpy()[:1]])
        ax.plot(p[:, 0], p[:, 1], color="w", lw=1.5)
    r = ridge_inside(V, inside)
    ax.plot(X[r], Y[r], "k.", ms=1.5, label="ridge of V inside the obstacle")
    ax.plot(*policy.goal.numpy(), "*", color="gold", ms=12, mec="k", label="goal")
    ax.set_aspect("equal")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title("energy V (obstacle outlined in white)")
    print(f"figure saved to {save_figure(ax, out_dir / 'energy.png')}")

    # streamlines, demonstrations, rollouts from random feasible starts
    gen = torch.Generator().manual_seed(0)
    lo, hi = policy.region
    starts = lo + torch.rand(200, 2, generator=gen, dtype=torch.float64) * (hi - lo)
    starts = starts[shown.feasible_mask(starts)][:24]
    paths = rollout(policy, starts, policy.max_step, 1500)
    entered = int(shown.contains(paths).any(-1).sum())
    final = (paths[:, -1] - policy.goal).norm(dim=-1)
    print(
        f"{len(starts)} rollouts: {int((final < 1.0).sum())} within 1 mm of the goal, {entered} entered an obstacle"
    )
    with warnings.catch_warnings():  # the field is also drawn inside the obstacle
        warnings.simplefilter("ignore", ObstacleWarning)
        ax = plot_policy(
            policy,
            demos,
            reproductions=list(paths),
            obstacles=shown,
            title="LSD-IQP with a non-convex obstacle",
        )
    print(f"figure saved to {save_figure(ax, out_dir / 'streamlines.png')}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=["c_shape", "blocked"], default="c_shape")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "outputs" / "obstacle")
    args = parser.parse_args()
    main("" if args.layout == "c_shape" else "blocked_", args.out_dir)
