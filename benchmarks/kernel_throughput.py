"""Per-state cost of the policy's map: the compiled kernel against the modules, by batch size.

For each LASA motion (``--shapes``, default Angle and Worm) the default fit's policy is
evaluated on ``B`` states drawn uniformly in its training box (``--sizes``), through the
modules (``policy(x)``, eager torch) and through the compiled map
(:func:`lsdtorch.models.fast.velocity`, the kernel of ``realtime()`` and of the
verification's rollouts); the median of ``--repeats`` calls, in microseconds per state.
The kernel must be compiled first (``lsdtorch warm-up``).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/kernel_throughput.py [--shapes Angle,Worm] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from functools import partial

import torch

import lsdtorch
from lsdtorch import fit, load_lasa
from lsdtorch.models import fast, fused


def per_state(f, x: torch.Tensor, repeats: int) -> float:
    """Median seconds per state of ``f(x)`` over ``repeats`` calls (after one warm call)."""
    f(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / len(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", default="Angle,Worm")
    ap.add_argument("--sizes", default="64,512,2000,8000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if not fused.velocity_ready():
        raise SystemExit("the kernel is not compiled: run `lsdtorch warm-up` first")
    rows = []
    gen = torch.Generator().manual_seed(0)
    for name in args.shapes.split(","):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", lsdtorch.DataWarning)
            policy = fit(load_lasa(name)).policy
        lo, hi = policy._box
        for size in map(int, args.sizes.split(",")):
            z = lo + (hi - lo) * torch.rand(size, policy.n, dtype=torch.float64, generator=gen)
            x = policy.frame.to_data(z)
            with torch.no_grad():
                modules = per_state(policy, x, args.repeats)
                kernel = per_state(partial(fast.velocity, policy), x, args.repeats)
            rows.append(
                {
                    "motion": name,
                    "states": size,
                    "modules_us": modules * 1e6,
                    "kernel_us": kernel * 1e6,
                }
            )
            print(
                f"{name:10s} {size:6d} states: modules {modules * 1e6:6.2f} us/state, "
                f"kernel {kernel * 1e6:6.2f} us/state",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
