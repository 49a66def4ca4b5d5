"""Generalisation of a fit: held-out demonstrations and noisy positions.

* **Leave one demonstration out**: fit on all demonstrations but one; the held-out one's
  SEA and path distance (symmetric Hausdorff, :func:`~lsdtorch.check.metrics.path_distance`)
  against the in-sample ones (means over the demonstrations fitted), per fold -- the
  approach path from a start no demonstration of the fit began at.  Demonstrations with
  goals of their own (a task's targets) are scored at each one's own goal.
* **Noise** (LASA): Gaussian noise of ``--noise`` mm (standard deviation, per coordinate)
  on the positions (first and last point kept, velocities by finite differences), SEA of
  the fit against the *clean* demonstrations: as recorded (``smooth=None``), with the
  default intake (``smooth="auto"``: smoothed where noise is detected, window by
  generalised cross-validation) and optionally with a fixed ``--smooth`` window.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/generalisation.py \\
        --shapes Angle,Leaf_1,Sshape,GShape,BendedLine,Worm --folds 3 --noise 0.5,2 \\
        [--smooth 31] [--set refine=10] --json generalisation.json
    PYTHONPATH=. python benchmarks/generalisation.py --npz ../shared/data/drawer_push_demos.npz
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.bench import METHODS, train_method
from lsdtorch.check.metrics import path_distance, reproduce, score
from lsdtorch.datasets import LASA_NAMES, Demonstrations, load_npz

SUBSET = "Angle,Leaf_1,Sshape,GShape,BendedLine,Worm"


def _subset(demos: Demonstrations, keep: list[int]) -> Demonstrations:
    """Demonstrations ``keep`` of ``demos``, each at its own goal, as they are (no smoothing)."""
    own = {} if demos.shared_goal else {"goals": demos.goals[keep]}
    return Demonstrations(
        [demos.demonstration(k) for k in keep],
        times=[demos.times[k] for k in keep],
        **(own or {"goal": demos.goal}),
        smooth=None,
    )


def _scores(policy, demos: Demonstrations) -> tuple[float, float]:
    """Mean SEA and mean path distance (Hausdorff) of ``policy`` on ``demos``."""
    reps = reproduce(policy, demos)
    sea = score(policy, demos, dtw=False).sea
    return sea, float(path_distance(reps, demos).mean())


class _Fit:
    """What the rows need of a trained policy, for every method alike."""

    def __init__(self, policy, verified, seconds, verify_seconds):
        self.policy, self.verified = policy, verified
        self.seconds, self.verify_seconds = seconds, verify_seconds


METHOD = "lsd-iqp"  # --method


def _fit(demos, kw) -> _Fit:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if METHOD == "lsd-iqp":
            r = fit(demos, verbose=False, **kw)
            return _Fit(r.policy, r.verified, r.seconds, r.verify_seconds)
        policy, row = train_method(METHOD, demos, overrides=kw)
        if policy is None:
            raise RuntimeError(f"{METHOD}: {row.error}")
        return _Fit(policy, row.verified, row.train_seconds, row.verification_seconds)


def leave_one_out(demos: Demonstrations, folds: int, kw: dict) -> list[dict]:
    out = []
    for k in range(min(folds, demos.n_demos)):
        train = [j for j in range(demos.n_demos) if j != k]
        r = _fit(_subset(demos, train), kw)
        held, held_path = _scores(r.policy, _subset(demos, [k]))
        inside, inside_path = _scores(r.policy, _subset(demos, train))
        out.append(
            dict(
                held_out=k,
                sea_held_out=held,
                sea_in_sample=inside,
                path_held_out=held_path,
                path_in_sample=inside_path,
                verified=r.verified,
                seconds=r.seconds,
                verify_seconds=r.verify_seconds,
            )
        )
    return out


def noisy(demos: Demonstrations, sigma: float, seed: int, smooth) -> Demonstrations:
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
    head += [
        f"σ {k.replace('_sg', ' mm, SG ').replace('_auto', ' mm, auto')}"
        + ("" if "_" in k else " mm, raw")
        for k in noise
    ]
    head.append("path held out / in sample (ratio)")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]

    def held(r):
        if "sea_held_out" not in r:
            return "–"
        ratio = r["sea_held_out"] / r["sea_in_sample"]
        return f"{r['sea_held_out']:.1f} / {r['sea_in_sample']:.1f} ({ratio:.2f}×)"

    def path(r):
        if "path_held_out" not in r:
            return "–"
        ratio = r["path_held_out"] / r["path_in_sample"]
        return f"{r['path_held_out']:.3g} / {r['path_in_sample']:.3g} ({ratio:.2f}×)"

    for r in rows:
        cells = [r["shape"], f"{r['sea_clean']:.1f}", held(r)]
        cells += [f"{r[f'sea_noise_{k}']:.1f}" for k in noise]
        cells.append(path(r))
        lines.append("| " + " | ".join(cells) + " |")

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return sum(vals) / len(vals) if vals else float("nan")

    cells = [f"**mean ({len(rows)})**", f"{mean('sea_clean'):.1f}"]
    held_out = any("sea_held_out" in r for r in rows)
    cells.append(f"{mean('sea_held_out'):.1f} / {mean('sea_in_sample'):.1f}" if held_out else "–")
    cells += [f"{mean(f'sea_noise_{k}'):.1f}" for k in noise]
    cells.append(f"{mean('path_held_out'):.3g} / {mean('path_in_sample'):.3g}" if held_out else "–")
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
    ap.add_argument("--smooth", type=int, default=None, help="also fit noisy data smoothed so")
    ap.add_argument("--npz", default=None, help="leave-one-out on these demonstrations instead")
    ap.add_argument("--method", default="lsd-iqp", choices=METHODS, help="as lsdtorch bench")
    ap.add_argument("--set", action="append", default=[], help="FitConfig field=int")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None, help="print the table of this --json file and exit")
    args = ap.parse_args()
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())))
        return
    torch.set_num_threads(1)
    global METHOD
    METHOD = args.method
    kw = {k: int(v) for k, v in (s.split("=") for s in args.set)}
    levels = [float(s) for s in args.noise.split(",") if s]
    if args.npz:
        names, levels = [args.npz], []
    else:
        names = list(LASA_NAMES) if args.shapes == "all" else args.shapes.split(",")
    rows = []
    for name in names:
        demos = load_npz(name) if args.npz else load_lasa(name)
        clean = _fit(demos, kw)
        sea, path = _scores(clean.policy, demos)
        row = dict(
            shape=Path(name).stem if args.npz else name,
            sea_clean=sea,
            path_clean=path,
            seconds=clean.seconds,
            verify_seconds=clean.verify_seconds,
            verified=clean.verified,
        )
        loo = leave_one_out(demos, args.folds, kw) if args.folds > 0 else []
        if loo:
            row["loo"] = loo
            for key in ("sea_held_out", "sea_in_sample", "path_held_out", "path_in_sample"):
                row[key] = sum(f[key] for f in loo) / len(loo)
        for sigma in levels:
            for smooth in [None, "auto"] + ([args.smooth] if args.smooth else []):
                r = _fit(noisy(demos, sigma, 0, smooth), kw)
                suffix = {None: "", "auto": "_auto"}.get(smooth, f"_sg{smooth}")
                key = f"sea_noise_{sigma:g}" + suffix
                row[key] = score(r.policy, demos, dtw=False).sea  # against the clean demos
                row[key.replace("sea_", "verified_")] = r.verified
        rows.append(row)
        if args.json:  # after every motion, so a long run can be read while it goes
            Path(args.json).write_text(
                json.dumps({"method": METHOD, "config": kw, "rows": rows}, indent=1)
            )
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
