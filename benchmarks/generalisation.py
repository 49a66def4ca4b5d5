"""Generalisation of a fit on LASA: held-out demonstrations and noisy positions.

* **Leave one demonstration out**: fit on all demonstrations but one, SEA of the held-out
  one against the in-sample SEA (mean over the demonstrations fitted), per fold.
* **Noise**: Gaussian noise of ``--noise`` mm (standard deviation, per coordinate) on the
  positions (first and last point kept, velocities by finite differences), SEA of the
  fit against the *clean* demonstrations; optionally with Savitzky-Golay smoothing of
  the noisy positions on intake (``Demonstrations(..., smooth=window)``).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/generalisation.py \\
        --shapes Angle,Leaf_1,Sshape,GShape,BendedLine,Worm --folds 3 --noise 0.5,2 \\
        --smooth 31 [--set refine=10] --json generalisation.json
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.check.metrics import score
from lsdtorch.datasets import LASA_NAMES, Demonstrations

SUBSET = "Angle,Leaf_1,Sshape,GShape,BendedLine,Worm"


def _subset(demos: Demonstrations, keep: list[int]) -> Demonstrations:
    return Demonstrations(
        [demos.positions[k] + demos.goal for k in keep],
        times=[demos.times[k] for k in keep],
        goal=demos.goal,
    )


def _fit(demos, kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit(demos, verbose=False, **kw)


def leave_one_out(demos: Demonstrations, folds: int, kw: dict) -> list[dict]:
    out = []
    for k in range(min(folds, demos.n_demos)):
        train = [j for j in range(demos.n_demos) if j != k]
        r = _fit(_subset(demos, train), kw)
        held = score(r.policy, _subset(demos, [k]), dtw=False).sea
        inside = score(r.policy, _subset(demos, train), dtw=False).sea
        out.append(dict(held_out=k, sea_held_out=held, sea_in_sample=inside, verified=r.verified))
    return out


def noisy(demos: Demonstrations, sigma: float, seed: int, smooth: int | None) -> Demonstrations:
    gen = torch.Generator().manual_seed(seed)
    pos = []
    for p in demos.positions:
        e = sigma * torch.randn(p.shape, generator=gen, dtype=p.dtype)
        e[0] = e[-1] = 0.0
        pos.append(p + e + demos.goal)
    return Demonstrations(pos, times=demos.times, goal=demos.goal, smooth=smooth)


def markdown(data: dict) -> str:
    """The table of a ``--json`` file: per motion, clean / held out / noisy SEA (mm²), then the means."""
    rows = data["rows"]
    noise = sorted(
        {k[len("sea_noise_") :] for r in rows for k in r if k.startswith("sea_noise_")},
        key=lambda k: (float(k.split("_")[0]), k),
    )
    head = ["motion", "SEA clean fit", "held out / in sample (ratio)"]
    head += [f"σ {k.replace('_sg', ' mm, SG')}" + ("" if "_sg" in k else " mm") for k in noise]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]

    def held(r):
        if "sea_held_out" not in r:
            return "–"
        ratio = r["sea_held_out"] / r["sea_in_sample"]
        return f"{r['sea_held_out']:.1f} / {r['sea_in_sample']:.1f} ({ratio:.2f}×)"

    for r in rows:
        cells = [r["shape"], f"{r['sea_clean']:.1f}", held(r)]
        cells += [f"{r[f'sea_noise_{k}']:.1f}" for k in noise]
        lines.append("| " + " | ".join(cells) + " |")

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return sum(vals) / len(vals) if vals else float("nan")

    cells = [f"**mean ({len(rows)})**", f"{mean('sea_clean'):.1f}"]
    held_out = any("sea_held_out" in r for r in rows)
    cells.append(f"{mean('sea_held_out'):.1f} / {mean('sea_in_sample'):.1f}" if held_out else "–")
    cells += [f"{mean(f'sea_noise_{k}'):.1f}" for k in noise]
    lines.append("| " + " | ".join(cells) + " |")
    flags = [v for r in rows for k, v in r.items() if k.startswith("verified_")]
    flags += [f["verified"] for r in rows for f in r.get("loo", [])]
    lines += ["", f"Fits verified: {sum(flags)}/{len(flags)} (noisy and leave-one-out)."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default=SUBSET, help="comma-separated LASA names, or 'all'")
    ap.add_argument("--folds", type=int, default=7, help="held-out demonstrations per motion")
    ap.add_argument("--noise", default="0.5,2", help="noise levels, mm")
    ap.add_argument("--smooth", type=int, default=None, help="also fit smoothed noisy data")
    ap.add_argument("--set", action="append", default=[], help="FitConfig field=int")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None, help="print the table of this --json file and exit")
    args = ap.parse_args()
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())))
        return
    torch.set_num_threads(1)
    kw = {k: int(v) for k, v in (s.split("=") for s in args.set)}
    levels = [float(s) for s in args.noise.split(",") if s]
    names = list(LASA_NAMES) if args.shapes == "all" else args.shapes.split(",")
    rows = []
    for name in names:
        demos = load_lasa(name)
        clean = _fit(demos, kw)
        row = dict(shape=name, sea_clean=score(clean.policy, demos, dtw=False).sea)
        loo = leave_one_out(demos, args.folds, kw) if args.folds > 0 else []
        if loo:
            row["loo"] = loo
            row["sea_held_out"] = sum(f["sea_held_out"] for f in loo) / len(loo)
            row["sea_in_sample"] = sum(f["sea_in_sample"] for f in loo) / len(loo)
        for sigma in levels:
            for smooth in [None] + ([args.smooth] if args.smooth else []):
                r = _fit(noisy(demos, sigma, 0, smooth), kw)
                key = f"sea_noise_{sigma:g}" + (f"_sg{smooth}" if smooth else "")
                row[key] = score(r.policy, demos, dtw=False).sea  # against the clean demos
                row[key.replace("sea_", "verified_")] = r.verified
        rows.append(row)
        if args.json:  # after every motion, so a long run can be read while it goes
            Path(args.json).write_text(json.dumps({"config": kw, "rows": rows}, indent=1))
        print(
            json.dumps(
                {
                    k: (round(v, 1) if isinstance(v, float) else v)
                    for k, v in row.items()
                    if k != "loo"
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
