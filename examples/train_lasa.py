"""Train, verify, score and plot LSD-IQP policies for a few LASA handwriting motions.

Run ``python examples/train_lasa.py [Shape ...]`` (default: Angle, CShape, Multi_Models_1).
For each motion it fits the energy and the controller, prints the fit report, scores the
policy (swept error area, DTW distance, velocity RMSE), saves it with ``torch.save`` and
writes a streamline figure with the energy's level sets to ``outputs/lasa/<Shape>.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

import lsdtorch
from lsdtorch.check.metrics import reproduce
from lsdtorch.plotting import plot_policy, save_figure


def main(shapes: list[str]) -> None:
    out = Path("outputs/lasa")
    out.mkdir(parents=True, exist_ok=True)
    for shape in shapes:
        demos = lsdtorch.load_lasa(shape)
        result = lsdtorch.fit(demos, verbose=False)
        scores = lsdtorch.score(result.policy, demos)
        print(f"== {shape}\n{result.summary()}")
        print(
            f"SEA {scores.sea:.1f} mm^2, DTWD {scores.dtwd:.0f} mm, velocity RMSE {scores.vrmse:.2f} mm/s"
        )
        torch.save(result.policy, out / f"{shape}.pt")
        ax = plot_policy(
            result.policy,
            demos,
            reproductions=reproduce(result.policy, demos),
            title=f"{shape}: SEA {scores.sea:.0f} mm²",
        )
        print(f"figure: {save_figure(ax, out / f'{shape}.png')}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["Angle", "CShape", "Multi_Models_1"])
