"""Starts everywhere in the demonstration box padded by 50%: how many reach the goal, how fast.

DESIGN.md's region measurement on the landed code (default Leaf_1, 5000 uniform starts in
the demo box padded 50%, explicit Euler at dt = 0.01, 1 mm tolerance, up to 20 times the
longest demonstration), repeatable for any LASA motion:

    python benchmarks/padded_starts.py --shape Leaf_1 --starts 5000
"""

from __future__ import annotations

import argparse
import time

import torch

from lsdtorch import converge, fit, load_lasa


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shape", default="Leaf_1")
    ap.add_argument("--starts", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    demos = load_lasa(args.shape)
    t0 = time.perf_counter()
    result = fit(demos, verbose=False)
    policy = result.policy
    print(f"fit {time.perf_counter() - t0:.1f} s, verified: {result.verified}")
    points = torch.cat(demos.positions) + demos.goal
    lo, hi = points.min(0).values, points.max(0).values
    centre, size = (lo + hi) / 2, hi - lo
    gen = torch.Generator().manual_seed(args.seed)
    x0 = centre + (torch.rand(args.starts, 2, generator=gen, dtype=torch.float64) - 0.5) * 2 * size
    duration = max(float(t[-1]) for t in demos.times)
    _, arrival, _ = converge(policy, x0, policy.goal, dt=0.01, max_time=20 * duration, tol=1.0)
    ok = torch.isfinite(arrival)
    worst = float(arrival[ok].max()) if ok.any() else float("nan")
    print(
        f"{args.shape}: {int(ok.sum())}/{args.starts} starts of the demo box padded 50% within 1 mm; "
        f"worst arrival {worst:.2f} s = {worst / duration:.2f} x the longest demonstration ({duration:.2f} s)"
    )


if __name__ == "__main__":
    main()
