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
r = fit(demos, eps=L / k, search=search, verify_search="adaptive", verbose=False)
out = dict(n=n, k=k, search=search, eps=L / k, train_seconds=r.seconds, verified=r.verified,
           energy_evaluations=r.energy.evaluations, controller_evaluations=r.controller.evaluations,
           energy_iterations=r.energy.iterations, controller_iterations=r.controller.iterations,
           energy_vars=r.policy.energy_model.n_vars, controller_vars=r.policy.base.n_vars,
           energy_constraints=r.energy.constraints, controller_constraints=r.controller.constraints,
           verification_seconds=r.verification.seconds, failures=r.verification.failures(),
           peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print("RESULT " + json.dumps(out))
"""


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
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated n:k (eps = L / k)")
    ap.add_argument("--searches", default="grid,adaptive")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per fit")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "scaling.json"))
    ap.add_argument("--docs", action="store_true", help="rewrite the table in docs/benchmarks.md")
    ap.add_argument(
        "--from-json", action="store_true", help="only (re)write the table from --out, do not run"
    )
    args = ap.parse_args()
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
