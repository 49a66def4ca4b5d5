"""Pose control on the Panda: a fitted PosePolicy through the 6-D Jacobian, 16 starts.

The fit and the starts are those of ``tests/test_pose_joint.py`` (three synthetic pose
recordings near the home tool pose; starts at home +/- 0.15 rad per joint, seed 3). Euler
steps of 20 ms, 400 steps: start distances, final errors, the arrival times of position
(1 mm) and orientation (1 degree), their gap, and the angle left when the position arrives.

    PYTHONPATH=. python benchmarks/pose_joint.py
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_pose_joint import _fitted, _starts  # noqa: E402  (the test's fit and starts)


def _first_lasting(inside: torch.Tensor) -> torch.Tensor:
    """Index of the first step from which ``inside`` holds to the end, per row."""
    return inside.flip(-1).cumprod(-1).flip(-1).int().argmax(-1)


def main() -> None:
    torch.set_num_threads(1)
    _, policy = _fitted()
    out = policy.rollout(_starts(16, seed=3), dt=0.02, n_steps=400)
    ap = _first_lasting(out.position_error < 1e-3)
    ao = _first_lasting(out.angle_error < math.radians(1))
    angle_at = out.angle_error.gather(-1, ap[:, None])[:, 0]
    p0, a0 = out.position_error[:, 0], out.angle_error[:, 0]
    print(
        f"starts: {100 * float(p0.min()):.1f}-{100 * float(p0.max()):.1f} cm, "
        f"{math.degrees(float(a0.min())):.0f}-{math.degrees(float(a0.max())):.0f} deg from the goal"
    )
    ok = (out.position_error[:, -1] < 1e-3) & (out.angle_error[:, -1] < math.radians(1))
    print(f"within 1 mm and 1 deg at the end: {int(ok.sum())}/{len(ok)}")
    print(
        f"final error, worst: {float(out.position_error[:, -1].max()):.2g} m, "
        f"{math.degrees(float(out.angle_error[:, -1].max())):.2g} deg"
    )
    gap = out.time[ao] - out.time[ap]
    print(
        f"arrival, latest: position {float(out.time[ap].max()):.2f} s, orientation "
        f"{float(out.time[ao].max()):.2f} s; gap median {float(gap.median()):.2f} s, "
        f"worst {float(gap.abs().max()):.2f} s"
    )
    print(
        f"angle at position arrival: median {math.degrees(float(angle_at.median())):.2f} deg, "
        f"worst {math.degrees(float(angle_at.max())):.2f} deg"
    )


if __name__ == "__main__":
    main()
