"""Refinement on LASA motions: SEA before/after, verification, time split (``docs/benchmarks.md``).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/refine_subset.py --shapes Angle,Leaf_1 \\
        --set refinement.iterations=10 --set refinement.energy_steps=1 --json refine.json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.check.metrics import score
from lsdtorch.datasets import LASA_NAMES

SUBSET = "Angle,Leaf_1,Sshape,GShape,BendedLine,Worm"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default=SUBSET, help="comma-separated LASA names, or 'all'")
    ap.add_argument("--set", action="append", default=[], help="fit setting section.key=int")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    kw = {k: int(v) for k, v in (s.split("=") for s in args.set)}
    rows = []
    names = LASA_NAMES if args.shapes == "all" else args.shapes.split(",")
    for name in names:
        demos = load_lasa(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            plain = fit(demos, verbose=False)
            t = time.perf_counter()
            refined = fit(demos, verbose=False, **kw)
            wall = time.perf_counter() - t
        r = refined.refinement
        row = dict(
            shape=name,
            sea_plain=score(plain.policy, demos, dtw=False).sea,
            sea_refined=score(refined.policy, demos, dtw=False).sea,
            verified_plain=plain.verified,
            verified_refined=refined.verified,
            plain_seconds=plain.seconds,
            refined_seconds=refined.seconds,
            refine_seconds=r.total_seconds,
            rollout_seconds=r.rollout_seconds,
            qp_seconds=r.qp_seconds,
            search_seconds=r.search_seconds,
            stage_seconds=r.stage_seconds,
            rollouts=r.rollouts,
            energy_accepted=r.energy_accepted,
            wall_with_verify=wall,
        )
        rows.append(row)
        print(
            f"{name:16s} SEA {row['sea_plain']:7.1f} -> {row['sea_refined']:7.1f}  "
            f"verified {plain.verified}/{refined.verified}  fit {plain.seconds:5.1f} s -> {refined.seconds:5.1f} s "
            f"(rollouts {r.rollout_seconds:.1f}, QP {r.qp_seconds:.1f}, search {r.search_seconds:.1f}, "
            f"stage 2 {r.stage_seconds:.1f}; energy kept {r.energy_accepted})",
            flush=True,
        )
    n = len(rows)
    print(
        f"mean SEA {sum(r['sea_plain'] for r in rows) / n:.1f} -> {sum(r['sea_refined'] for r in rows) / n:.1f}; "
        f"total fit {sum(r['plain_seconds'] for r in rows):.1f} s -> {sum(r['refined_seconds'] for r in rows):.1f} s"
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"config": kw, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
