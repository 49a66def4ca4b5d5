"""Generalisation of a fit: held-out demonstrations and noisy positions, for several methods.

* **Leave one demonstration out**: fit on all demonstrations but one; the held-out one's
  SEA and path distance (symmetric Hausdorff, :func:`~lsdtorch.check.metrics.path_distance`)
  against the in-sample ones (means over the demonstrations fitted), per fold -- the
  approach path from a start no demonstration of the fit began at.  Demonstrations with
  goals of their own (a task's targets) are scored at each one's own goal.  Each fold
  says whether the held-out start lies inside the convex hull of the other starts
  (goal-relative; :func:`start_inside`): between demonstrated starts, or beyond them,
  where the fit extrapolates; the summary gives the held-out SEA of each kind.
* **Noise** (LASA): Gaussian noise of ``--noise`` mm (standard deviation, per coordinate)
  on the positions (first and last point kept, velocities by finite differences), SEA of
  the fit against the *clean* demonstrations: as recorded (``smooth=None``), with the
  default intake (``smooth="auto"``: smoothed where noise is detected, window by
  generalised cross-validation) and optionally with a fixed ``--smooth`` window.
* **Peers under the same protocol** (``--methods lsd-iqp,seds,clf-dm,unconstrained``): every
  method of :data:`lsdtorch.bench.METHODS` trained through
  :func:`lsdtorch.bench.train_method` (the settings of ``lsdtorch bench``) on the same
  folds and the same noisy copies, scored by the same code in the same run.  The JSON has
  per method the per-motion rows and a summary (held-out / in-sample SEA and path
  distance, noisy SEA against clean, verified counts, learning and verification seconds).

Every fit is one job (:func:`lsdtorch._jobs.map_jobs`): ``--jobs N`` runs N at a time,
each with one torch thread, on local processes or, with ``--backend ray``, on Ray.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/generalisation.py \\
        --shapes Angle,Leaf_1,Sshape,GShape,BendedLine,Worm --folds 3 --noise 0.5,2 \\
        [--methods lsd-iqp,seds,clf-dm,unconstrained] [--jobs 2] [--backend ray] \\
        [--smooth 31] [--set refinement.iterations=10] [--set seds:max_iter=200] --json generalisation.json
    python benchmarks/generalisation.py --markdown generalisation.json
    PYTHONPATH=. python benchmarks/generalisation.py --npz ../shared/data/drawer_push_demos.npz

``--set NAME=VALUE`` applies to every method given; ``--set METHOD:NAME=VALUE`` to that one.
Files of the single-method format (``{"method", "config", "rows"}``) still print with
``--markdown``.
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

import numpy as np
import torch
from scipy.optimize import linprog

from lsdtorch import load_lasa
from lsdtorch._jobs import BACKENDS, map_jobs
from lsdtorch.bench import METHODS, _check_overrides, _warm_up, machine_info, train_method
from lsdtorch.check.metrics import path_distance, reproduce, score
from lsdtorch.datasets import LASA_NAMES, Demonstrations, load_npz
from lsdtorch.exceptions import ConfigError

SUBSET = "Angle,Leaf_1,Sshape,GShape,BendedLine,Worm"
FOLD_KEYS = ("sea_held_out", "sea_in_sample", "path_held_out", "path_in_sample")


def _scores(policy, demos: Demonstrations) -> tuple[float, float]:
    """Mean SEA and mean path distance (Hausdorff) of ``policy`` on ``demos``."""
    reps = reproduce(policy, demos)
    sea = score(policy, demos, dtw=False).sea
    return sea, float(path_distance(reps, demos).mean())


def start_inside(demos: Demonstrations, k: int) -> bool:
    """Whether demonstration ``k``'s start (goal-relative) lies in the convex hull of the
    other demonstrations' starts: weights ``w >= 0`` summing to 1 with ``sum_j w_j s_j =
    s_k`` exist (a linear program's feasibility).  Held out, inside is an interpolation
    between demonstrated starts and outside an extrapolation beyond them.

    >>> from lsdtorch.datasets import load_lasa
    >>> demos = load_lasa("Sharpc")
    >>> [start_inside(demos, k) for k in range(demos.n_demos)]
    [False, False, False, False, True, True, False]
    """
    starts = np.stack([p[0].numpy() for p in demos.positions])
    others = np.delete(starts, k, axis=0)  # (m, n)
    a_eq = np.vstack([others.T, np.ones(len(others))])
    b_eq = np.append(starts[k], 1.0)
    res = linprog(np.zeros(len(others)), A_eq=a_eq, b_eq=b_eq, bounds=(0, None), method="highs")
    return bool(res.status == 0)


def noisy(demos: Demonstrations, sigma: float, seed: int, smooth) -> Demonstrations:
    gen = torch.Generator().manual_seed(seed)
    pos = []
    for p in demos.positions:
        e = sigma * torch.randn(p.shape, generator=gen, dtype=p.dtype)
        e[0] = e[-1] = 0.0
        pos.append(p + e + demos.goal)
    return Demonstrations(pos, times=demos.times, goal=demos.goal, smooth=smooth)


def _noise_key(sigma: float, smooth) -> str:
    suffix = {None: "", "auto": "_auto"}.get(smooth, f"_sg{smooth}")
    return f"sea_noise_{sigma:g}" + suffix


def _load(name: str, npz: bool) -> Demonstrations:
    return load_npz(name) if npz else load_lasa(name)  # a few ms: read again in every job


# -- one job: one fit of one method, scored ------------------------------------------------------
def run_job(job: dict) -> dict:
    """One fit and its scores: ``job`` = method, motion, overrides and what to fit.

    ``job["task"]`` is ``["clean"]`` (all demonstrations), ``["loo", k]`` (all but
    demonstration ``k``) or ``["noise", sigma, smooth]``.  The result holds the scores,
    ``verified``, ``seconds`` (learning), ``verify_seconds`` and ``error`` (``None``, or
    why the method raised: the scores are then absent); a fold also ``start_inside``
    (:func:`start_inside`).
    """
    demos = _load(job["name"], job["npz"])
    task = job["task"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the noise detection's note, a fit's verdict
        if task[0] == "clean":
            train = demos
        elif task[0] == "loo":
            k = task[1]
            train = demos.subset([j for j in range(demos.n_demos) if j != k])
        else:
            train = noisy(demos, task[1], 0, task[2])
        policy, row = train_method(job["method"], train, overrides=job["overrides"])
        out = dict(
            verified=bool(row.verified),
            seconds=row.train_seconds,
            verify_seconds=row.verification_seconds,
            error=row.error,
        )
        if task[0] == "loo":
            out["start_inside"] = start_inside(demos, task[1])
        if policy is None:
            return out
        if task[0] == "clean":
            out["sea"], out["path"] = _scores(policy, demos)
        elif task[0] == "loo":
            out["sea_held_out"], out["path_held_out"] = _scores(policy, demos.subset([k]))
            out["sea_in_sample"], out["path_in_sample"] = _scores(policy, train)
        else:
            out["sea"] = score(policy, demos, dtw=False).sea  # against the clean demos
    return out


def jobs_for(
    methods: list[str],
    names: list[str],
    overrides: dict[str, dict],
    *,
    folds: int,
    levels: list[float],
    smooths: list,
    npz: bool = False,
) -> list[dict]:
    """Every fit of the run, motion by motion (so rows finish early), each method alike."""
    out = []
    for name in names:
        n_demos = _load(name, npz).n_demos
        tasks: list[list] = [["clean"]] + [["loo", k] for k in range(min(folds, n_demos))]
        tasks += [["noise", s, m] for s in levels for m in smooths]
        for method in methods:
            for task in tasks:
                out.append(
                    dict(method=method, name=name, npz=npz, overrides=overrides[method], task=task)
                )
    return out


def assemble(jobs: list[dict], results: dict[int, dict]) -> dict[str, list[dict]]:
    """Per method, the per-motion rows of the finished jobs (the rows' keys as before)."""
    rows: dict[tuple[str, str], dict] = {}
    counts: dict[tuple[str, str], int] = {}
    for i, job in enumerate(jobs):
        key = (job["method"], job["name"])
        counts[key] = counts.get(key, 0) + 1
        row = rows.setdefault(
            key, dict(shape=Path(job["name"]).stem if job["npz"] else job["name"])
        )
        if i not in results:
            continue
        r, task = results[i], job["task"]
        row["_done"] = row.get("_done", 0) + 1
        if r["error"] is not None:
            row.setdefault("errors", []).append(f"{task}: {r['error']}")
        if task[0] == "clean":
            row.update(seconds=r["seconds"], verify_seconds=r["verify_seconds"])
            row["verified"] = r["verified"]
            if r["error"] is None:
                row.update(sea_clean=r["sea"], path_clean=r["path"])
        elif task[0] == "loo":
            fold = dict(held_out=task[1], **{k: r[k] for k in FOLD_KEYS if k in r})
            fold.update(
                verified=r["verified"], seconds=r["seconds"], verify_seconds=r["verify_seconds"]
            )
            if "start_inside" in r:
                fold["start_inside"] = r["start_inside"]
            row.setdefault("loo", []).append(fold)
        else:
            key_ = _noise_key(task[1], task[2])
            if r["error"] is None:
                row[key_] = r["sea"]
            row[key_.replace("sea_", "verified_")] = r["verified"]
            row[key_.replace("sea_", "seconds_")] = r["seconds"]
            row[key_.replace("sea_", "verify_seconds_")] = r["verify_seconds"]
    out: dict[str, list[dict]] = {}
    for key, row in rows.items():
        done = row.pop("_done", 0)
        if done == 0:
            continue
        row["complete"] = done == counts[key]
        loo = sorted(row.get("loo", []), key=lambda f: f["held_out"])
        if loo:
            row["loo"] = loo
            for k in FOLD_KEYS:
                vals = [f[k] for f in loo if k in f]
                if vals:
                    row[k] = sum(vals) / len(vals)
        out.setdefault(key[0], []).append(row)
    return out


def _mean(vals) -> float:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def noise_keys(rows: list[dict]) -> list[str]:
    return sorted(
        {k[len("sea_noise_") :] for r in rows for k in r if k.startswith("sea_noise_")},
        key=lambda k: (float(k.split("_")[0]), k),
    )


def summary(rows: list[dict]) -> dict:
    """One method's summary over its motions: means, ratios, verified counts, seconds.

    Ratios are of the means (held out over in sample, noisy over clean, over the motions
    where both exist); ``worst_noise_ratio_<level>`` and ``n_noise_within_1.5_<level>`` are
    per motion.  ``verified`` counts ``[passed, fits]`` for the clean, leave-one-out and
    noisy fits; ``learning_seconds`` and ``verification_seconds`` are summed over the clean
    fits, ``all_fits_seconds`` over every fit (learning + verification).
    ``sea_held_out_inside`` / ``sea_held_out_outside``: the held-out SEA, mean over the
    folds whose held-out start lies inside / outside the hull of the other starts
    (:func:`start_inside`), with their counts ``n_folds_inside`` / ``n_folds_outside``.
    """
    s: dict = {"n_motions": len(rows)}
    s["sea_clean"] = _mean(r.get("sea_clean") for r in rows)
    both = [r for r in rows if "sea_held_out" in r and "sea_in_sample" in r]
    for what in ("sea", "path"):
        held = _mean(r[f"{what}_held_out"] for r in both)
        inside = _mean(r[f"{what}_in_sample"] for r in both)
        s[f"{what}_held_out"], s[f"{what}_in_sample"] = held, inside
        s[f"{what}_held_out_ratio"] = held / inside if both else float("nan")
    for k in noise_keys(rows):
        pair = [r for r in rows if f"sea_noise_{k}" in r and "sea_clean" in r]
        noise, clean = _mean(r[f"sea_noise_{k}"] for r in pair), _mean(r["sea_clean"] for r in pair)
        per = [r[f"sea_noise_{k}"] / r["sea_clean"] for r in pair]
        s[f"sea_noise_{k}"] = noise
        s[f"noise_ratio_{k}"] = noise / clean if pair else float("nan")
        s[f"worst_noise_ratio_{k}"] = max(per) if per else float("nan")
        s[f"n_noise_within_1.5_{k}"] = [sum(p <= 1.5 for p in per), len(per)]
    loo = [f for r in rows for f in r.get("loo", [])]
    for where, flag in (("inside", True), ("outside", False)):
        held = [
            f["sea_held_out"] for f in loo if f.get("start_inside") is flag and "sea_held_out" in f
        ]
        s[f"sea_held_out_{where}"], s[f"n_folds_{where}"] = _mean(held), len(held)
    noisy_flags = [v for r in rows for k, v in r.items() if k.startswith("verified_noise_")]
    s["verified"] = {
        "clean": [sum(bool(r.get("verified")) for r in rows), len(rows)],
        "held_out": [sum(f["verified"] for f in loo), len(loo)],
        "noisy": [sum(noisy_flags), len(noisy_flags)],
    }
    s["learning_seconds"] = sum(r.get("seconds", 0.0) for r in rows)
    s["verification_seconds"] = sum(r.get("verify_seconds", 0.0) for r in rows)
    s["all_fits_seconds"] = (
        s["learning_seconds"]
        + s["verification_seconds"]
        + sum(f["seconds"] + f["verify_seconds"] for f in loo)
        + sum(
            v
            for r in rows
            for k, v in r.items()
            if k.startswith(("seconds_noise_", "verify_seconds_noise_"))
        )
    )
    s["errors"] = sum(len(r.get("errors", [])) for r in rows)
    return s


def normalise(data: dict) -> dict:
    """A ``--json`` file in the multi-method format; the single-method one is migrated."""
    if "results" in data:
        return data
    method = data.get("method", "lsd-iqp")
    return {
        "methods": [method],
        "config": {method: data.get("config", {})},
        "results": {method: {"rows": data["rows"], "summary": summary(data["rows"])}},
    }


# -- the tables ----------------------------------------------------------------------------------
def _noise_head(k: str) -> str:
    return f"σ {k.replace('_sg', ' mm, SG ').replace('_auto', ' mm, auto')}" + (
        "" if "_" in k else " mm, raw"
    )


def motion_table(rows: list[dict]) -> str:
    """Per motion, clean / held out / noisy SEA (mm²) and path distance, then the means."""
    noise = noise_keys(rows)
    head = ["motion", "SEA clean fit", "held out / in sample (ratio)"]
    head += [_noise_head(k) for k in noise]
    head.append("path held out / in sample (ratio)")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]

    def pair(r, what, fmt):
        if f"{what}_held_out" not in r:
            return "–"
        ratio = r[f"{what}_held_out"] / r[f"{what}_in_sample"]
        return f"{r[f'{what}_held_out']:{fmt}} / {r[f'{what}_in_sample']:{fmt}} ({ratio:.2f}×)"

    def cell(r, key):
        return f"{r[key]:.1f}" if key in r else "–"

    for r in rows:
        cells = [r["shape"], cell(r, "sea_clean"), pair(r, "sea", ".1f")]
        cells += [cell(r, f"sea_noise_{k}") for k in noise]
        cells.append(pair(r, "path", ".3g"))
        lines.append("| " + " | ".join(cells) + " |")
    s = summary(rows)
    held_out = any("sea_held_out" in r for r in rows)
    cells = [f"**mean ({len(rows)})**", f"{s['sea_clean']:.1f}"]
    cells.append(f"{s['sea_held_out']:.1f} / {s['sea_in_sample']:.1f}" if held_out else "–")
    cells += [f"{s[f'sea_noise_{k}']:.1f}" for k in noise]
    cells.append(f"{s['path_held_out']:.3g} / {s['path_in_sample']:.3g}" if held_out else "–")
    lines.append("| " + " | ".join(cells) + " |")
    v = s["verified"]
    fits = [v[k] for k in ("held_out", "noisy")]
    lines += [
        "",
        f"Fits verified: {sum(f[0] for f in fits)}/{sum(f[1] for f in fits)} (noisy and leave-one-out).",
    ]
    if s["n_folds_inside"] + s["n_folds_outside"]:
        lines.append(
            f"Held-out SEA by where the held-out start lies: inside the hull of the other "
            f"starts {s['sea_held_out_inside']:.1f} ({s['n_folds_inside']} folds), outside "
            f"{s['sea_held_out_outside']:.1f} ({s['n_folds_outside']} folds)."
        )
    return "\n".join(lines)


def summary_table(data: dict) -> str:
    """One row per method: the summaries side by side."""
    data = normalise(data)
    methods = list(data["results"])
    sums = {m: data["results"][m]["summary"] for m in methods}
    noise = sorted(
        {
            k[len("noise_ratio_") :]
            for s in sums.values()
            for k in s
            if k.startswith("noise_ratio_")
        },
        key=lambda k: (float(k.split("_")[0]), k),
    )
    head = ["method", "motions", "SEA clean", "SEA held out / in sample (ratio)"]
    head += ["path held out / in sample (ratio)"]
    head += [f"{_noise_head(k)}: SEA (× clean; worst; ≤ 1.5×)" for k in noise]
    head += ["verified clean / held out / noisy", "learning s", "verification s", "all fits s"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for m in methods:
        s = sums[m]

        def frac(pair):
            return f"{pair[0]}/{pair[1]}"

        cells = [m, str(s["n_motions"]), f"{s['sea_clean']:.1f}"]
        cells.append(
            f"{s['sea_held_out']:.1f} / {s['sea_in_sample']:.1f} ({s['sea_held_out_ratio']:.2f}×)"
        )
        cells.append(
            f"{s['path_held_out']:.3g} / {s['path_in_sample']:.3g} ({s['path_held_out_ratio']:.2f}×)"
        )
        for k in noise:
            cells.append(
                f"{s[f'sea_noise_{k}']:.1f} ({s[f'noise_ratio_{k}']:.2f}×; "
                f"{s[f'worst_noise_ratio_{k}']:.2f}×; {frac(s[f'n_noise_within_1.5_{k}'])})"
            )
        v = s["verified"]
        cells.append(" / ".join(frac(v[k]) for k in ("clean", "held_out", "noisy")))
        cells += [
            f"{s['learning_seconds']:.1f}",
            f"{s['verification_seconds']:.1f}",
            f"{s['all_fits_seconds']:.1f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    errors = {m: sums[m].get("errors", 0) for m in methods if sums[m].get("errors", 0)}
    if errors:
        lines += ["", "Fits that raised: " + ", ".join(f"{m} {n}" for m, n in errors.items())]
    return "\n".join(lines)


def compare_table(data: dict, keys: list[str]) -> str:
    """Per motion, ``keys`` (row fields, e.g. ``sea_held_out``) of every method side by side."""
    data = normalise(data)
    methods = list(data["results"])
    by = {m: {r["shape"]: r for r in data["results"][m]["rows"]} for m in methods}
    shapes = list(dict.fromkeys(s for m in methods for s in by[m]))
    head = ["motion"] + [f"{k}: {m}" for k in keys for m in methods]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for shape in shapes:
        cells = [shape]
        for k in keys:
            for m in methods:
                v = by[m].get(shape, {}).get(k)
                cells.append("–" if v is None else f"{v:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown(data: dict) -> str:
    """The tables of a ``--json`` file: the summary per method, then each method per motion."""
    data = normalise(data)
    parts = [summary_table(data)]
    for m, res in data["results"].items():
        parts += [
            f"\n**{m}**, per motion (SEA mm², path distance mm):\n",
            motion_table(res["rows"]),
        ]
    return "\n".join(parts)


# -- the command line ----------------------------------------------------------------------------
def _value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_overrides(items: list[str], methods: list[str]) -> dict[str, dict]:
    """``--set [METHOD:]NAME=VALUE`` per method, each checked as ``lsdtorch bench`` does."""
    out: dict[str, dict] = {m: {} for m in methods}
    for item in items:
        target, _, assignment = item.rpartition(":")
        if "=" not in assignment:
            raise SystemExit(f"--set: expected [METHOD:]NAME=VALUE, got {item!r}")
        if target and target not in methods:
            raise SystemExit(f"--set: {target!r} is not one of --methods ({', '.join(methods)})")
        name, _, value = assignment.partition("=")
        for m in [target] if target else methods:
            out[m][name] = _value(value)
    for m in methods:
        try:
            _check_overrides(m, out[m])
        except ConfigError as e:
            raise SystemExit(f"--set (for {m}; prefix METHOD: to set one method's): {e}") from e
    return out


def _write(path: str | None, doc: dict) -> None:
    if path:
        tmp = Path(path).with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--shapes", default=SUBSET, help="comma-separated LASA names, or 'all'")
    ap.add_argument("--folds", type=int, default=7, help="held-out demonstrations per motion")
    ap.add_argument("--noise", default="0.5,2", help="noise levels, mm")
    ap.add_argument("--smooth", type=int, default=None, help="also fit noisy data smoothed so")
    ap.add_argument("--npz", default=None, help="leave-one-out on these demonstrations instead")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--method", choices=METHODS, help="one method (as --methods METHOD)")
    which.add_argument(
        "--methods", default=None, help=f"comma-separated, of {','.join(METHODS)} (default lsd-iqp)"
    )
    ap.add_argument("--set", action="append", default=[], help="[METHOD:]NAME=VALUE")
    ap.add_argument("--jobs", type=int, default=1, help="fits at the same time (one thread each)")
    ap.add_argument("--backend", default="process", choices=BACKENDS, help="where the fits run")
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--markdown", default=None, help="print the tables of this --json file and exit"
    )
    ap.add_argument(
        "--compare",
        default=None,
        help="with --markdown: per motion, these row fields (e.g. sea_held_out) per method",
    )
    args = ap.parse_args(argv)
    if args.markdown:
        data = json.loads(Path(args.markdown).read_text())
        print(compare_table(data, args.compare.split(",")) if args.compare else markdown(data))
        return
    methods = (args.methods or args.method or "lsd-iqp").split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad or len(set(methods)) != len(methods):
        raise SystemExit(
            f"--methods: expected distinct names of {', '.join(METHODS)}, got {methods}"
        )
    overrides = parse_overrides(args.set, methods)
    levels = [float(s) for s in args.noise.split(",") if s]
    if args.npz:
        names, levels = [args.npz], []
    else:
        names = list(LASA_NAMES) if args.shapes == "all" else args.shapes.split(",")
        unknown = [n for n in names if n not in LASA_NAMES]
        if unknown:
            raise SystemExit(f"--shapes: unknown LASA motion(s) {', '.join(unknown)}")
    smooths = [None, "auto"] + ([args.smooth] if args.smooth else [])
    jobs = jobs_for(
        methods,
        names,
        overrides,
        folds=args.folds,
        levels=levels,
        smooths=smooths,
        npz=bool(args.npz),
    )
    torch.set_num_threads(1)
    doc: dict = {
        "methods": methods,
        "config": overrides,
        "command": " ".join(["python", "benchmarks/generalisation.py", *sys.argv[1:]]),
        "settings": dict(
            shapes=names,
            folds=args.folds,
            noise=levels,
            smooth=smooths,
            jobs=args.jobs,
            backend=args.backend,
            threads_per_job=1,
            fits=len(jobs),
        ),
        "machine": {**machine_info(), "load_average_start": list(os.getloadavg())},
    }
    results: dict[int, dict] = {}
    printed: set[tuple[str, str]] = set()
    t0 = time.perf_counter()
    for i, result in map_jobs(
        run_job, jobs, backend=args.backend, jobs=args.jobs, threads=1, setup=_warm_up
    ):
        results[i] = result
        per_method = assemble(jobs, results)
        doc["results"] = {
            m: {"rows": rows, "summary": summary(rows)} for m, rows in per_method.items()
        }
        doc["complete"] = len(results) == len(jobs)
        doc["wall_seconds"] = time.perf_counter() - t0
        _write(args.json, doc)  # after every fit, so a long run can be read while it goes
        for m, rows in per_method.items():
            for row in rows:
                if row["complete"] and (m, row["shape"]) not in printed:
                    printed.add((m, row["shape"]))
                    short = {
                        k: (round(v, 1) if isinstance(v, float) else v)
                        for k, v in row.items()
                        if k not in ("loo", "complete")
                    }
                    print(json.dumps({"method": m, **short}), flush=True)
    doc["machine"]["load_average_end"] = list(os.getloadavg())
    # the methods in the order asked
    doc["results"] = {m: doc["results"][m] for m in methods if m in doc.get("results", {})}
    _write(args.json, doc)
    print(markdown(doc))


if __name__ == "__main__":
    main()
