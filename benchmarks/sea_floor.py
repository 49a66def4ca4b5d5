"""How low can SEA go for a velocity field fitted to the LASA demonstrations?

The 7 demonstrations of a LASA motion pass the same places at different speeds, so any
autonomous field ``xdot = f(x)`` that regresses their velocities reproduces an average
timing.  This script scores two references with the same rollout and metric as
``lsdtorch bench`` (:func:`lsdtorch.check.metrics.reproduce`, :func:`~lsdtorch.check.metrics.swept_error_area`):

* ``kernel h``: the Nadaraya-Watson regression of the demonstrated velocities with a
  Gaussian kernel of bandwidth ``h`` mm over every 4th demonstration point -- a
  nonparametric fit as rich as the data (no stability constraint, no basis limit);
* ``mean demo``: the time-aligned mean of the 7 demonstrations, shifted to each start
  and blended into the mean (no field at all: the best single "average" motion).

    python benchmarks/sea_floor.py                 # prints a table, writes outputs/bench/sea_floor.json
    python benchmarks/sea_floor.py --bandwidths 1,3

It is the reference for the SEA target of issue 3: a mean SEA far under these means
reproducing each demonstration's own timing, which a first-order field fitted by
velocity regression does not do.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lsdtorch.check.metrics import reproduce, swept_error_area
from lsdtorch.datasets import LASA_NAMES, load_lasa


class KernelRegression(torch.nn.Module):
    """``f(x) = sum_j w_j(x) xi_dot_j`` with Gaussian weights of bandwidth ``h`` (data coordinates)."""

    def __init__(
        self, points: torch.Tensor, velocities: torch.Tensor, h: float, goal: torch.Tensor
    ):
        super().__init__()
        self.register_buffer("points", points)
        self.register_buffer("velocities", velocities)
        self.register_buffer("goal", goal)
        self.h = h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d2 = torch.cdist(x - self.goal, self.points) ** 2
        return torch.softmax(-d2 / (2 * self.h**2), -1) @ self.velocities


def mean_demo_sea(demos) -> float:
    paths = torch.stack(demos.positions)  # (7, T, n), goal-relative
    mean = paths.mean(0)
    blend = torch.linspace(1, 0, mean.shape[0], dtype=mean.dtype)[:, None]
    reps = [mean + (p[0] - mean[0]) * blend + demos.goal for p in paths]
    return float(swept_error_area(reps, demos).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bandwidths", default="1,3", help="kernel bandwidths in mm (default 1,3)")
    parser.add_argument("--json", default="outputs/bench/sea_floor.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bandwidths = [float(h) for h in args.bandwidths.split(",")]
    rows = {name: {} for name in LASA_NAMES}
    t0 = time.perf_counter()
    for name in LASA_NAMES:
        demos = load_lasa(name)
        xi, xi_dot = demos.stacked()
        for h in bandwidths:
            f = KernelRegression(xi[::4], xi_dot[::4], h, demos.goal)
            rows[name][f"kernel {h:g}"] = float(swept_error_area(reproduce(f, demos), demos).mean())
        rows[name]["mean demo"] = mean_demo_sea(demos)
    columns = list(next(iter(rows.values())))
    means = {c: float(np.mean([r[c] for r in rows.values()])) for c in columns}
    print(f"{'shape':18s}" + "".join(f"{c:>14s}" for c in columns))
    for name, r in rows.items():
        print(f"{name:18s}" + "".join(f"{r[c]:14.1f}" for c in columns))
    print(f"{'mean':18s}" + "".join(f"{means[c]:14.1f}" for c in columns))
    print(f"({time.perf_counter() - t0:.0f} s)")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"shapes": rows, "means": means, "unit": "mm^2"}, indent=2))
    print(f"written to {out}")


if __name__ == "__main__":
    main()
