"""The verification's rollouts, error-controlled (Dormand-Prince 5(4)) against RK4.

Fits each LASA motion with the defaults, draws the verification's 384 starts (256 in the
constraint region, 64 in the training box padded by half, 64 at up to ten times it) and
runs :func:`lsdtorch.check.rollout.converge` with both methods at the verification's
settings (``dt`` a two-hundredth of the longest demonstration, up to 20 times it, the
verification's tolerance): seconds, policy calls, worst arrival, arrivals.
``--tolerances`` adds Dormand-Prince runs at other error controls (``ATOL:RTOL`` pairs of
:data:`lsdtorch.check.rollout.DOPRI_ATOL` / ``DOPRI_RTOL``), each against the tightest.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/verify_rollouts.py --shapes Angle,Worm
    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/verify_rollouts.py --shapes Snake,Angle,Worm \
        --tolerances 1e-4:1e-8,1e-3:1e-6,1e-2:1e-4
"""

from __future__ import annotations

import argparse
import importlib
import time

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.check import Workspace
from lsdtorch.check.rollout import converge

ROLLOUT = importlib.import_module("lsdtorch.check.rollout")  # the module (check exports a function)


class _Counted(torch.nn.Module):
    """The policy, counting its calls."""

    def __init__(self, policy):
        super().__init__()
        self.policy, self.calls = policy, 0

    def forward(self, x):
        self.calls += 1
        return self.policy(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default="Angle,Worm")
    ap.add_argument("--tolerances", default="", help="ATOL:RTOL pairs for dopri5, comma-separated")
    args = ap.parse_args()
    torch.set_num_threads(1)
    default = (ROLLOUT.DOPRI_ATOL, ROLLOUT.DOPRI_RTOL)
    pairs = [tuple(float(v) for v in p.split(":")) for p in args.tolerances.split(",") if p]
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
        for label, method, control in [
            *((f"dopri5 {a:g}:{r:g}", "dopri5", (a, r)) for a, r in pairs or [default]),
            ("rk4", "rk4", default),
        ]:
            ROLLOUT.DOPRI_ATOL, ROLLOUT.DOPRI_RTOL = control
            counted = _Counted(policy)
            t0 = time.perf_counter()
            _, arrival, _ = converge(
                counted,
                starts,
                policy.goal,
                dt=horizon / 200,
                max_time=20 * horizon,
                tol=rep.tol,
                method=method,
            )
            runs[label] = (time.perf_counter() - t0, counted.calls, arrival)
        ROLLOUT.DOPRI_ATOL, ROLLOUT.DOPRI_RTOL = default
        tightest = min(pairs or [default], key=lambda p: p[0])
        ref = runs[f"dopri5 {tightest[0]:g}:{tightest[1]:g}"][2]
        for label, (seconds, calls, arrival) in runs.items():
            both = torch.isfinite(arrival) & torch.isfinite(ref)
            diff = float((arrival - ref)[both].abs().max()) if both.any() else float("nan")
            print(
                f"{name} {label}: {seconds:.2f} s, {calls} calls, worst arrival "
                f"{float(arrival.max()):.3f} s, arrived {int(torch.isfinite(arrival).sum())}/"
                f"{len(starts)}, |arrival - tightest| <= {diff:.4f} s"
            )


if __name__ == "__main__":
    main()
