"""The verification's rollouts, error-controlled (Dormand-Prince 5(4)) against RK4.

Fits each LASA motion with the defaults, draws the verification's 384 starts (256 in the
constraint region, 64 in the training box padded by half, 64 at up to ten times it) and
runs :func:`lsdtorch.check.rollout.converge` with both methods at the verification's
settings (``dt`` a two-hundredth of the longest demonstration, up to 20 times it, the
verification's tolerance): seconds, worst arrival, arrivals.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/verify_rollouts.py --shapes Angle,Worm
"""

from __future__ import annotations

import argparse
import time

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.check import Workspace
from lsdtorch.check.rollout import converge


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default="Angle,Worm")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name in args.shapes.split(","):
        demos = load_lasa(name)
        result = fit(demos)
        policy, rep = result.policy, result.verification
        gen = torch.Generator().manual_seed(0)
        region = Workspace(policy.region[0], policy.region[1])
        box = Workspace(policy.workspace[0], policy.workspace[1])
        starts = torch.cat(
            [
                region.sample(256, gen),
                box.padded(0.5).sample(64, gen),
                box.padded(4.5).sample(64, gen),
            ]
        )
        horizon = float(max(t[-1] for t in demos.times))
        runs = {}
        for method in ("dopri5", "rk4"):
            t0 = time.perf_counter()
            _, arrival, _ = converge(
                policy,
                starts,
                policy.goal,
                dt=horizon / 200,
                max_time=20 * horizon,
                tol=rep.tol,
                method=method,
            )
            runs[method] = (time.perf_counter() - t0, arrival)
        (s5, a5), (s4, a4) = runs["dopri5"], runs["rk4"]
        print(
            f"{name}: dopri5 {s5:.2f} s, rk4 {s4:.2f} s; worst arrival {float(a5.max()):.3f} / "
            f"{float(a4.max()):.3f} s; arrived {int(torch.isfinite(a5).sum())} / "
            f"{int(torch.isfinite(a4).sum())} of {len(starts)}"
        )


if __name__ == "__main__":
    main()
