"""Learning time of the default fit on LASA, per stage, without the benchmark's scoring.

``fit`` on each motion (the verification kept cheap: no rollouts, the training grid), and
the stages' own clocks (``FitResult.seconds``, ``StageReport.total_seconds``): the number
the benchmark sums as "total learning time", in a fraction of its wall time.  Run two
checkouts side by side (same machine, same load) to compare them.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/learning_time.py [--shapes Angle,Line] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.datasets import LASA_NAMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="all", help="comma-separated LASA names, or 'all'")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    names = list(LASA_NAMES) if args.shapes == "all" else args.shapes.split(",")
    fit(
        load_lasa("Line"),
        verbose=False,
        **{"verification.starts": 0, "verification.subdivision": 1},
    )  # warm-up
    rows = []
    t0 = time.perf_counter()
    for name in names:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = fit(
                load_lasa(name),
                verbose=False,
                **{"verification.starts": 0, "verification.subdivision": 1},
            )
        rows.append(
            dict(
                shape=name,
                seconds=r.seconds,
                energy_seconds=r.energy.total_seconds,
                controller_seconds=r.controller.total_seconds,
                energy_iterations=r.energy.iterations,
                controller_iterations=r.controller.iterations,
            )
        )
        print(
            json.dumps(
                {k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()}
            ),
            flush=True,
        )
    total = {
        k: sum(r[k] for r in rows) for k in ("seconds", "energy_seconds", "controller_seconds")
    }
    print(json.dumps({"total": total, "wall_seconds": time.perf_counter() - t0}))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "total": total}, indent=1))


if __name__ == "__main__":
    main()
