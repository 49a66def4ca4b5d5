"""The verification with its rollouts through the compiled map and through the modules.

Fits each LASA motion with the defaults (no verification in the fit), then runs
:func:`lsdtorch.verify_policy` on the same policy with the rollouts' batches through the
compiled map (:func:`lsdtorch.models.fast.rollout_map`, the default where the kernel is
compiled) and through the policy's modules (the map disabled), alternately, ``--repeats``
times each: the best time of each, the verdicts and the worst arrival.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/verify_paths.py --shapes Angle,Trapezoid
"""

from __future__ import annotations

import argparse
import time

import torch

from lsdtorch import fit, load_lasa, verify_policy
from lsdtorch.models import fast, fused


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default="Angle,Trapezoid,BendedLine,PShape,Spoon")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    fused.warm_up_velocity()
    compiled = fast.rollout_map
    paths = {"compiled": compiled, "modules": lambda policy: None}
    try:
        for name in args.shapes.split(","):
            policy = fit(load_lasa(name), **{"verification.starts": 0}).policy
            best = {label: float("inf") for label in paths}
            reports = {}
            for _ in range(args.repeats):
                for label, rollout_map in paths.items():
                    fast.rollout_map = rollout_map
                    t0 = time.perf_counter()
                    reports[label] = verify_policy(policy)
                    best[label] = min(best[label], time.perf_counter() - t0)
            c, m = reports["compiled"], reports["modules"]
            print(
                f"{name}: compiled {best['compiled']:.3f} s, modules {best['modules']:.3f} s "
                f"({best['modules'] / best['compiled']:.2f}x); verified {c.verified} / "
                f"{m.verified}, worst arrival {c.worst_arrival:.4f} / {m.worst_arrival:.4f}"
            )
    finally:
        fast.rollout_map = compiled


if __name__ == "__main__":
    main()
