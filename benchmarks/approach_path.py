"""The approach path from new starts (issue 25): does the flow follow the demonstrated path?

For each configuration (``--config NAME=JSON``, ``FitConfig`` settings, ``section.key``; by default the
presets below) on one file of demonstrations (``--npz``, default the recorded drawer
pushes) or LASA motions (``--shapes``):

* the fit on all demonstrations: learning and verification seconds, verified, the path
  distance (symmetric Hausdorff, :func:`~lsdtorch.check.metrics.path_distance`) of each
  reproduction and the energy's climb along each demonstration
  (:func:`~lsdtorch.check.metrics.energy_climb`: 0 when ``V`` decreases along it);
* the same policy with parts of the descent law turned off, to say which part moves the
  flow off the path: ``law off`` (the stage-2 controller alone, ``policy.project = False``)
  and ``step bound off`` (the law without its discrete-time step bound, ``law.dt = 0``).
  Neither is a policy to run: they attribute the error;
* with ``--folds N``, leave one demonstration out for the first ``N``: the held-out
  demonstration's path distance and swept error area (a start no fitted demonstration
  began at) against the in-sample ones, verified, seconds;
* the ``chain`` preset (``{"chain": true}``: :func:`lsdtorch.fit_chain`, one policy per
  leg where the demonstrations leave their goal) has no energy, law or ``3×`` columns;
* ``3× as long``: the path distance of rollouts three times the demonstration's
  duration (a flow on the path but too slow reaches the end of it there).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/approach_path.py --folds 5 \\
        --json outputs/approach/drawer.json
    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/approach_path.py --folds 5 \\
        --config default --config chain --json outputs/approach/drawer_chain.json
    PYTHONPATH=. python benchmarks/approach_path.py --shapes Angle,Worm --folds 3 \\
        --config default={} --config grid-uncapped='{"grid.search": "grid", "energy.cap": "inf"}'
    python benchmarks/approach_path.py --markdown outputs/approach/drawer.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

import torch

from lsdtorch import fit, fit_chain, load_lasa
from lsdtorch.check.metrics import (
    _at_goal,
    _goal_for,
    energy_climb,
    path_distance,
    reproduce,
    swept_error_area,
)
from lsdtorch.check.rollout import rollout
from lsdtorch.datasets import Demonstrations, load_npz

DRAWER = "../shared/data/drawer_push_demos.npz"  # from the repository root of /work/main

#: The configurations measured in docs/benchmarks.md ("The drawer's approach path").
PRESETS = {
    "default": {},
    # the full eps-grid search (no slope floor; cuts down the demonstration potential) and
    # no RBF weight cap: V decreases along the drawer demonstrations
    "grid-uncapped": {"grid.search": "grid", "energy.cap": math.inf, "energy.ridge": 0.001},
    # lsdtorch.fit_chain: one policy per leg where the demonstrations leave their goal
    "chain": {"chain": True},
}


def paths(policy, demos: Demonstrations) -> list[float]:
    return [float(v) for v in path_distance(reproduce(policy, demos), demos)]


def areas(policy, demos: Demonstrations) -> list[float]:
    """Each reproduction's swept error area (data units squared)."""
    return [float(v) for v in swept_error_area(reproduce(policy, demos), demos)]


def slow_paths(policy, demos: Demonstrations, repeat: int = 3) -> list[float]:
    """Path distances of Euler rollouts ``repeat`` times as long as each demonstration
    (same steps): a flow that follows the path too slowly reaches its end here."""
    out = []
    with torch.no_grad():
        for k, dt in enumerate(demos.dts()):
            x = demos.demonstration(k)
            with _at_goal(policy, _goal_for(policy, demos.goals[k], demos.shared_goal)):
                y = rollout(policy, x[0], dt.repeat(repeat), method="euler")
            d = torch.cdist(y.to(torch.float64), x)
            out.append(float(torch.maximum(d.min(0).values.max(), d.min(1).values.max())))
    return out


def attribute(policy, demos: Demonstrations) -> dict:
    """Path distances with the law off and with its step bound off (the policy restored)."""
    out = {}
    policy.project = False
    try:
        out["path_law_off"] = paths(policy, demos)
    finally:
        policy.project = True
    dt = policy.law.dt.clone()
    policy.law.dt.zero_()
    try:
        out["path_step_bound_off"] = paths(policy, demos)
    finally:
        policy.law.dt.copy_(dt)
    return out


def one_fit(demos: Demonstrations, overrides: dict) -> tuple[object, dict]:
    """``overrides`` with ``"chain": true``: :func:`lsdtorch.fit_chain` (one policy per leg)."""
    overrides = dict(overrides)
    chain = bool(overrides.pop("chain", False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = (fit_chain if chain else fit)(demos, **overrides)
    row = dict(verified=bool(r.verified), seconds=r.seconds, verify_seconds=r.verify_seconds)
    if chain:
        row.update(legs=r.policy.legs, via=[v.kind for v in r.via])
    else:
        row.update(energy_iterations=r.energy.iterations)
    return r.policy, row


def measure(demos: Demonstrations, overrides: dict, folds: int) -> dict:
    policy, row = one_fit(demos, overrides)
    row["path"] = paths(policy, demos)
    row["sea"] = areas(policy, demos)
    if not overrides.get("chain"):  # one policy: where its energy and law take it off the path
        row["climb"] = [float(v) for v in energy_climb(policy, demos)]
        row["path_3x"] = slow_paths(policy, demos)
        row.update(attribute(policy, demos))
    loo = []
    for k in range(min(folds, demos.n_demos)):
        train = demos.subset([j for j in range(demos.n_demos) if j != k])
        held = demos.subset([k])
        p, fold = one_fit(train, overrides)
        fold.update(
            held_out=k,
            path_held_out=paths(p, held)[0],
            path_in_sample=sum(paths(p, train)) / train.n_demos,
            sea_held_out=areas(p, held)[0],
            sea_in_sample=sum(areas(p, train)) / train.n_demos,
        )
        loo.append(fold)
    if loo:
        row["loo"] = loo
        for key in ("path_held_out", "path_in_sample", "sea_held_out", "sea_in_sample"):
            row[key] = sum(f[key] for f in loo) / len(loo)
        row["loo_verified"] = [sum(f["verified"] for f in loo), len(loo)]
        row["loo_seconds"] = [f["seconds"] + f["verify_seconds"] for f in loo]
    return row


def _mean(v: list[float]) -> float:
    return sum(v) / len(v)


def markdown(doc: dict) -> str:
    head = (
        "| motion | config | verified | learning + verification s | path, mean (max) | "
        "SEA, mean | V's climb, mean (max) | 3× as long | law off | step bound off | "
        "path held out / in sample (ratio) | SEA held out / in sample (ratio) | "
        "folds verified | fold s, median |"
    )
    lines = [head, "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:

        def pm(key, r=r):
            v = r.get(key)
            return f"{_mean(v):.3g} ({max(v):.3g})" if v else "–"

        def mean(key, r=r):
            return f"{_mean(r[key]):.3g}" if r.get(key) else "–"

        cells = [
            r["motion"],
            r["config"] + (f" ({r['legs']} legs)" if "legs" in r else ""),
            "yes" if r["verified"] else "**no**",
            f"{r['seconds']:.1f} + {r['verify_seconds']:.1f}",
            pm("path"),
            mean("sea"),
            pm("climb"),
            pm("path_3x"),
            mean("path_law_off"),
            mean("path_step_bound_off"),
        ]
        if "loo" in r:
            secs = sorted(r["loo_seconds"])
            cells += [
                f"{r['path_held_out']:.3g} / {r['path_in_sample']:.3g} "
                f"({r['path_held_out'] / r['path_in_sample']:.2f}×)",
                f"{r['sea_held_out']:.3g} / {r['sea_in_sample']:.3g} "
                f"({r['sea_held_out'] / r['sea_in_sample']:.2f}×)",
                f"{r['loo_verified'][0]}/{r['loo_verified'][1]}",
                f"{secs[len(secs) // 2]:.1f}",
            ]
        else:
            cells += ["–", "–", "–", "–"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _config(text: str) -> tuple[str, dict]:
    name, _, body = text.partition("=")
    if not body:
        if name not in PRESETS:
            raise SystemExit(
                f"--config: expected NAME=JSON or one of {sorted(PRESETS)}, got {text!r}"
            )
        return name, PRESETS[name]
    try:
        ov = json.loads(body)
    except json.JSONDecodeError as e:
        raise SystemExit(
            f"--config {name}: expected a JSON object of FitConfig settings (section.key), got {body!r}"
        ) from e
    return name, {k: (math.inf if v == "inf" else v) for k, v in ov.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--npz", default=None, help=f"demonstrations (default {DRAWER})")
    ap.add_argument("--shapes", default=None, help="comma-separated LASA names instead")
    ap.add_argument("--config", action="append", default=[], help="NAME=JSON or a preset name")
    ap.add_argument("--folds", type=int, default=0, help="held-out demonstrations per motion")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None, help="print the table of this --json file")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())))
        return
    configs = dict(_config(c) for c in args.config) if args.config else dict(PRESETS)
    if args.shapes:
        sets = [(name, load_lasa(name)) for name in args.shapes.split(",")]
    else:
        path = args.npz or DRAWER
        sets = [(Path(path).stem, load_npz(path))]
    torch.set_num_threads(1)
    doc = {
        "command": " ".join(["python", "benchmarks/approach_path.py", *sys.argv[1:]]),
        "configs": {k: {f: str(v) for f, v in ov.items()} for k, ov in configs.items()},
        "load_average_start": list(os.getloadavg()),
        "rows": [],
    }
    t0 = time.perf_counter()
    for motion, demos in sets:
        for name, ov in configs.items():
            row = dict(motion=motion, config=name, **measure(demos, ov, args.folds))
            doc["rows"].append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "loo"}), flush=True)
            if args.json:
                Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                Path(args.json).write_text(json.dumps(doc, indent=1))
    doc["wall_seconds"] = time.perf_counter() - t0
    doc["load_average_end"] = list(os.getloadavg())
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
    print(markdown(doc))


if __name__ == "__main__":
    main()
