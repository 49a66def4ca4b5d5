"""Scaling of the violation search with dimension and grid spacing: full grid vs adaptive.

For each problem (2-D LASA ``Angle``; 3-D ``Angle`` + ``Sine`` x; 4-D ``Angle`` + ``Sine``
x, y -- :func:`lsdtorch.datasets.load_lasa_lifted`) and each ``eps = L / k`` it fits
with ``search="grid"`` (the paper's full grids) and ``search="adaptive"``, each in its own
process, and records the training seconds, the points evaluated by the violation
searches, the QP sizes, the verdict of the same independent check for both (the
adaptive verifier: the Lipschitz cell certificate, descent at 100,000 random states,
256 rollouts) and the peak memory.  A run past ``--timeout`` seconds is recorded as such.

    python benchmarks/scaling.py                 # all cases -> outputs/bench/scaling.json
    python benchmarks/scaling.py --docs          # ... and the table in docs/benchmarks.md
    python benchmarks/scaling.py --cases 3:30    # one case: dimension 3, eps = L / 30

``--suite dims`` (issue 17) fits one motion per state dimension n = 2 ... 7 with the
defaults (data centres and the near-centre certificate for n >= 3): 2-D LASA ``Angle``;
3 synthetic 3-D demonstrations x 200 points and a 5-demonstration helix; the 4-D LASA
lift; 3 synthetic 5-D demonstrations; the Panda's pick demonstrations as tool poses
(6-D: position and rotation vector) and in joint space (7-D,
:mod:`lsdtorch.experiments.joint_space`).  Each case runs twice, each time in its own
process: with the stability constraints (the default ``fit``, whose verification rolls
out 256 random starts in the region and 64 each in the padded and the far box, then
2,000 more random starts in the region through
:func:`~lsdtorch.check.rollout.converge`) and without (``stability=False``, the same
bases' unconstrained fit: the SEA reference).  It records the training, verification
and whole ``fit()`` seconds, the peak resident memory of the process (``ru_maxrss``,
demonstrations included), the centres, the QP sizes, the certified box and the share of
its volume the bowl bound cleared, the SEA of both fits, the starts that reached the goal
and the verdict.

    python benchmarks/scaling.py --suite dims --docs   # -> outputs/bench/scaling_dims.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = ("2:20", "2:30", "2:45", "3:20", "3:30", "3:40", "4:12", "4:16")
START, END = "<!-- scaling:start -->", "<!-- scaling:end -->"

_CHILD = r"""
import json, resource, sys, time, warnings
import torch
torch.set_num_threads(1)
warnings.simplefilter("ignore")
from lsdtorch import fit, load_lasa, load_lasa_lifted
n, k, search = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
demos = {2: lambda: load_lasa("Angle"), 3: lambda: load_lasa_lifted("Angle", "Sine", 0), 4: lambda: load_lasa_lifted("Angle", "Sine", (0, 1))}[n]()
from lsdtorch.check.workspace import Workspace
xi = torch.cat(demos.positions)
L = float(Workspace.around(torch.cat([xi, torch.zeros(1, n, dtype=xi.dtype)]), 0.2).size.max())
r = fit(demos, grid={"eps": L / k, "search": search}, verification={"search": "adaptive"}, verbose=False)
out = dict(n=n, k=k, search=search, eps=L / k, train_seconds=r.seconds, verified=r.verified,
           energy_evaluations=r.energy.evaluations, controller_evaluations=r.controller.evaluations,
           energy_iterations=r.energy.iterations, controller_iterations=r.controller.iterations,
           energy_vars=r.policy.energy_model.n_vars, controller_vars=r.policy.base.n_vars,
           energy_constraints=r.energy.constraints, controller_constraints=r.controller.constraints,
           verification_seconds=r.verification.seconds, failures=r.verification.failures(),
           peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print("RESULT " + json.dumps(out))
"""


DIM_CASES = ("2:lasa", "3:synthetic", "3:helix", "4:lasa-lift", "5:synthetic", "6:pose", "7:joints")
DIM_START, DIM_END = "<!-- scaling-dims:start -->", "<!-- scaling-dims:end -->"

_DIM_CHILD = r"""
import json, math, resource, sys, time, warnings
import torch
torch.set_num_threads(1)
warnings.simplefilter("ignore")
from lsdtorch import fit, load_lasa, load_lasa_lifted
from lsdtorch.check.metrics import score
from lsdtorch.datasets import helix_demos, synthetic_demos
case, stability = sys.argv[1], sys.argv[2] == "1"
def demos():
    from lsdtorch.experiments.joint_space import panda_joint_demos, panda_pose_demos
    return {
        "2:lasa": lambda: load_lasa("Angle"),
        "3:synthetic": lambda: synthetic_demos(3, 3, 200),
        "3:helix": lambda: helix_demos(5),
        "4:lasa-lift": lambda: load_lasa_lifted("Angle", "Sine", (0, 1)),
        "5:synthetic": lambda: synthetic_demos(5, 3, 200),
        "6:pose": lambda: panda_pose_demos(n_demos=3),
        "7:joints": lambda: panda_joint_demos(n_demos=3),
    }[case]()
d = demos()
t0 = time.perf_counter()
r = fit(d, verbose=False, stability=stability)  # the default verification (256 starts)
total = time.perf_counter() - t0
v = r.verification
reached, start_seconds = 0, 0.0
if stability:  # 2,000 more random starts in the constraint region
    from lsdtorch.check.rollout import converge
    from lsdtorch.check.workspace import Workspace
    box = r.policy.region
    x0 = Workspace(box[0], box[1]).sample(2000, torch.Generator().manual_seed(17))
    h = float(max(t[-1] for t in d.times))
    t1 = time.perf_counter()
    _, arrival, finite = converge(r.policy, x0, r.policy.goal, dt=h / 200, max_time=20 * h, tol=v.tol)
    start_seconds = time.perf_counter() - t1
    reached = int((torch.isfinite(arrival) & finite).sum())
out = dict(case=case, n=d.n, stability=stability, train_seconds=r.seconds,
           verification_seconds=v.seconds, verified=r.verified,
           sea=score(r.policy, d, dtw=False).sea,
           energy_centers=len(r.policy.energy_model.rbf), controller_centers=len(r.policy.base.rbf),
           energy_vars=r.policy.energy_model.n_vars, controller_vars=r.policy.base.n_vars,
           energy_constraints=r.energy.constraints, controller_constraints=r.controller.constraints,
           certificate=v.certificate, boxes=v.cells_tested, certified_volume=v.certified_volume,
           bowl_fraction=v.bowl_volume_fraction, certified_radius=v.certified_radius,
           rollouts=v.rollouts + v.padded_rollouts + v.far_rollouts,
           converged=v.converged + v.padded_converged + v.far_converged,
           fit_seconds=total, starts=2000 if stability else 0, reached=reached,
           start_seconds=start_seconds,
           failures=v.failures() if stability else [],
           peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print("RESULT " + json.dumps(out))
"""


def run_dim_case(case: str, stability: bool, timeout: float) -> dict:
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _DIM_CHILD, case, "1" if stability else "0"],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
    except subprocess.TimeoutExpired:
        return dict(case=case, stability=stability, error=f"over {timeout:.0f} s")
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    err = (proc.stderr.strip().splitlines() or ["failed"])[-1][:200]
    return dict(case=case, stability=stability, error=err)


def dim_table(rows: list[dict]) -> str:
    """One line per case: the stable fit, with the unconstrained fit's SEA next to it."""
    free = {r["case"]: r for r in rows if not r.get("stability", True) and "error" not in r}
    head = (
        "| n | case | train s | verify s | fit() s | peak MiB | centres (E / C) | QP vars (E / C) | rows (E / C) "
        "| certified box (canonical volume) | bowl-cleared share | boxes tested | SEA (unconstrained) | ratio "
        "| verification rollouts | 2,000 starts reached (s) | verified |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        if not r.get("stability", True):
            continue
        if "error" in r:
            lines.append(f"| {r['case'].split(':')[0]} | {r['case']} | {r['error']} |" + " |" * 14)
            continue
        f = free.get(r["case"])
        ref = f"{f['sea']:.4g}" if f else "-"
        ratio = f"{r['sea'] / f['sea']:.2f}" if f and f["sea"] > 0 else "-"
        vol = f"{r['certified_volume']:.3g}" if r.get("certified_volume") else "-"
        share = f"{100 * r['bowl_fraction']:.1f}%" if r.get("bowl_fraction") is not None else "-"
        lines.append(
            f"| {r['n']} | {r['case']} | {r['train_seconds']:.2f} | {r['verification_seconds']:.2f} "
            f"| {r['fit_seconds']:.2f} | {r['peak_mib']:.0f} | {r['energy_centers']} / {r['controller_centers']} "
            f"| {r['energy_vars']} / {r['controller_vars']} | {r['energy_constraints']} / {r['controller_constraints']} "
            f"| {vol} ({r['certificate']}) | {share} | {r['boxes']:,} | {r['sea']:.4g} ({ref}) | {ratio} "
            f"| {r['converged']}/{r['rollouts']} | {r['reached']}/{r['starts']} ({r['start_seconds']:.1f}) "
            f"| {'yes' if r['verified'] else 'NO'} |"
        )
    return head + "\n".join(lines) + "\n"


def main_dims(args) -> None:
    out = Path(args.out or ROOT / "outputs" / "bench" / "scaling_dims.json")
    if args.from_json:
        saved = json.loads(out.read_text())
        rows, meta = saved["rows"], {k: saved[k] for k in ("machine", "command")}
    else:
        rows = []
        for case in (args.cases or ",".join(DIM_CASES)).split(","):
            for stability in (True, False):
                r = run_dim_case(case, stability, args.timeout)
                rows.append(r)
                print(json.dumps(r), flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(
            machine=f"{_cpu()}, 1 thread per fit",
            command="python benchmarks/scaling.py " + " ".join(sys.argv[1:]),
        )
        out.write_text(json.dumps(dict(rows=rows, **meta), indent=1))
    print(dim_table(rows))
    if args.docs:
        _write_docs(
            DIM_START,
            DIM_END,
            f"{dim_table(rows)}\nMeasured with `{meta['command']}` ({meta['machine']}).",
        )


def _write_docs(start: str, end: str, body: str) -> None:
    doc = ROOT / "docs" / "benchmarks.md"
    text = doc.read_text()
    block = f"{start}\n{body}\n{end}"
    if start in text:
        text = text[: text.index(start)] + block + text[text.index(end) + len(end) :]
    else:
        text += "\n" + block + "\n"
    doc.write_text(text)


def run_case(n: int, k: float, search: str, timeout: float) -> dict:
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _CHILD, str(n), str(k), search],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
    except subprocess.TimeoutExpired:
        return dict(n=n, k=k, search=search, error=f"over {timeout:.0f} s")
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    return dict(
        n=n, k=k, search=search, error=(proc.stderr.strip().splitlines() or ["failed"])[-1][:200]
    )


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def table(rows: list[dict]) -> str:
    head = (
        "| n | eps | search | train s | evaluations (energy + controller) | QP vars (E / C) | rows (E / C) | iterations (E / C) | peak MiB | verified |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['n']} | L/{r['k']:g} | {r['search']} | {r['error']} | | | | | | |")
            continue
        ev = r["energy_evaluations"] + r["controller_evaluations"]
        lines.append(
            f"| {r['n']} | L/{r['k']:g} | {r['search']} | {r['train_seconds']:.2f} | {ev:,} ({r['energy_evaluations']:,} + {r['controller_evaluations']:,}) "
            f"| {r['energy_vars']} / {r['controller_vars']} | {r['energy_constraints']} / {r['controller_constraints']} "
            f"| {r['energy_iterations']} / {r['controller_iterations']} | {r['peak_mib']:.0f} | {'yes' if r['verified'] else 'NO'} |"
        )
    return head + "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--suite",
        choices=("eps", "dims"),
        default="eps",
        help="eps: grid vs adaptive; dims: n = 2..7",
    )
    ap.add_argument(
        "--cases",
        default=None,
        help="comma-separated n:k (eps = L / k), or with --suite dims n:name (default: all)",
    )
    ap.add_argument("--searches", default="grid,adaptive")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per fit")
    ap.add_argument("--out", default=None, help="JSON (default outputs/bench/scaling[_dims].json)")
    ap.add_argument("--docs", action="store_true", help="rewrite the table in docs/benchmarks.md")
    ap.add_argument(
        "--from-json", action="store_true", help="only (re)write the table from --out, do not run"
    )
    args = ap.parse_args()
    if args.suite == "dims":
        main_dims(args)
        return
    args.cases = args.cases or ",".join(CASES)
    args.out = args.out or str(ROOT / "outputs" / "bench" / "scaling.json")
    if args.from_json:
        saved = json.loads(Path(args.out).read_text())
        rows, meta = saved["rows"], {k: saved[k] for k in ("machine", "command")}
    else:
        rows = []
        for case in args.cases.split(","):
            n, k = case.split(":")
            for search in args.searches.split(","):
                r = run_case(int(n), float(k), search, args.timeout)
                rows.append(r)
                print(json.dumps(r), flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        meta = dict(
            machine=f"{_cpu()}, 1 thread per fit",
            command="python benchmarks/scaling.py " + " ".join(sys.argv[1:]),
        )
        Path(args.out).write_text(json.dumps(dict(rows=rows, **meta), indent=1))
    print(table(rows))
    if args.docs:
        doc = ROOT / "docs" / "benchmarks.md"
        text = doc.read_text()
        block = (
            f"{START}\n{table(rows)}\nMeasured with `{meta['command']}` ({meta['machine']}).\n{END}"
        )
        if START in text:
            text = text[: text.index(START)] + block + text[text.index(END) + len(END) :]
        else:
            text += "\n" + block + "\n"
        doc.write_text(text)


if __name__ == "__main__":
    main()
