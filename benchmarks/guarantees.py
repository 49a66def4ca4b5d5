"""The guarantees for every user, measured on LASA: units, orientation, far starts, arrival.

For each LASA motion this fits the default configuration four times -- the data in
millimetres, in metres (x 0.001), x 1000, and rotated by 37 degrees and translated -- and
reports, against the millimetre fit: the verdict, the SEA ratio (each SEA divided by the
scale squared), the learning-time ratio and the IQP iterations.  For the millimetre
policy it reports the verification's rollouts from the training box padded by 50% and
from up to ten times its size, the worst arrival over the longest demonstration's
duration, and the same for ``stabilize()`` round a random 2-64-64-2 MLP and round the
adversary ``u = 5 (x - x*)`` (Euler at the policy's ``dt``, 1 mm tolerance, from ``--starts``
random starts in the constraint region).

    python benchmarks/guarantees.py --jobs 2 --json outputs/guarantees.json
    python benchmarks/guarantees.py --from-json outputs/guarantees.json --docs

``--docs`` writes the tables into ``docs/benchmarks.md`` (section "Guarantees").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lsdtorch import DataWarning, Demonstrations, converge, fit, load_lasa, stabilize  # noqa: E402
from lsdtorch.check.metrics import score  # noqa: E402
from lsdtorch.datasets import LASA_NAMES  # noqa: E402

VARIANTS = {"mm": (1.0, 0.0), "m": (1e-3, 0.0), "x1000": (1e3, 0.0), "rotated": (1.0, 37.0)}
SHIFT = (250.0, -120.0)  # mm, with the rotation


def transformed(name: str, scale: float, degrees: float) -> Demonstrations:
    d = load_lasa(name)
    a = math.radians(degrees)
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    shift = torch.tensor(SHIFT if degrees else (0.0, 0.0), dtype=torch.float64)
    pos = [scale * ((p + d.goal) @ R.T + shift) for p in d.positions]
    vel = [scale * (v @ R.T) for v in d.velocities]
    return Demonstrations(pos, vel, times=d.times)


class Away(torch.nn.Module):
    """The adversary: straight away from the goal, ``u = 5 (x - x*)``."""

    def __init__(self, goal: torch.Tensor):
        super().__init__()
        self.register_buffer("goal", goal.clone())

    def forward(self, x):
        return 5.0 * (x - self.goal)


def mlp(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(
        torch.nn.Linear(2, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, 2),
    ).double()


def arrival(policy, starts: torch.Tensor, duration: float, tol: float) -> dict:
    """Euler at ``policy.dt`` for up to ten durations: worst arrival over the duration, and how
    many starts arrive within three."""
    _, t, finite = converge(
        policy, starts, policy.goal, dt=policy.dt, max_time=10 * duration, tol=tol, method="euler"
    )
    ok = torch.isfinite(t) & finite
    worst = float(t[ok].max()) / duration if ok.all() else math.inf
    return {"worst_ratio": worst, "within_3x": int((t <= 3 * duration).sum()), "starts": len(t)}


def one(args) -> dict:
    name, n_starts = args
    torch.set_num_threads(1)
    row: dict = {"shape": name}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for key, (scale, deg) in VARIANTS.items():
            demos = transformed(name, scale, deg)
            t0 = time.perf_counter()
            result = fit(demos, verbose=False)
            row[key] = {
                "verified": result.verified,
                "sea": score(result.policy, demos, dtw=False).sea / scale**2,
                "train_seconds": result.seconds,
                "fit_seconds": time.perf_counter() - t0,
                "energy_iterations": result.energy.iterations,
                "controller_iterations": result.controller.iterations,
            }
            if key == "mm":
                policy, rep = result.policy, result.verification
                duration = max(float(t[-1]) for t in demos.times)
                row["rollouts"] = {
                    "region": [rep.converged, rep.rollouts],
                    "padded": [rep.padded_converged, rep.padded_rollouts],
                    "far": [rep.far_converged, rep.far_rollouts],
                    "worst_arrival_ratio": rep.worst_arrival / duration,
                }
                lo, hi = policy.region
                gen = torch.Generator().manual_seed(0)
                starts = lo + (hi - lo) * torch.rand(
                    n_starts, 2, generator=gen, dtype=torch.float64
                )
                row["fitted_euler"] = arrival(policy, starts, duration, tol=1.0)
                row["mlp"] = arrival(stabilize(mlp(), policy), starts, duration, tol=1.0)
                row["adversary"] = arrival(
                    stabilize(Away(policy.goal), policy), starts, duration, 1.0
                )
    print(f"{name}: done", flush=True)
    return row


def tables(rows: list[dict]) -> str:
    out = []
    out.append(
        "| motion | SEA mm² | verified mm / m / ×1000 / rot | SEA ratio m / ×1000 / rot | time ratio m / ×1000 / rot | iterations equal |"
    )
    out.append("|---|---|---|---|---|---|")
    for r in rows:
        ref = r["mm"]
        ver = " / ".join("yes" if r[k]["verified"] else "NO" for k in VARIANTS)
        sea = " / ".join(f"{r[k]['sea'] / ref['sea']:.4f}" for k in ("m", "x1000", "rotated"))
        tim = " / ".join(
            f"{r[k]['train_seconds'] / ref['train_seconds']:.2f}" for k in ("m", "x1000", "rotated")
        )
        same = all(
            r[k]["energy_iterations"] == ref["energy_iterations"]
            and r[k]["controller_iterations"] == ref["controller_iterations"]
            for k in VARIANTS
        )
        out.append(
            f"| {r['shape']} | {ref['sea']:.1f} | {ver} | {sea} | {tim} | {'yes' if same else 'no'} |"
        )
    n = len(rows)
    counts = {k: sum(r[k]["verified"] for r in rows) for k in VARIANTS}
    out.append("")
    out.append(
        f"Verified: mm {counts['mm']}/{n}, m {counts['m']}/{n}, ×1000 {counts['x1000']}/{n}, "
        f"rotated {counts['rotated']}/{n}; mean SEA (mm²) "
        + ", ".join(f"{k} {sum(r[k]['sea'] for r in rows) / n:.2f}" for k in VARIANTS)
        + "; total learning time (s) "
        + ", ".join(f"{k} {sum(r[k]['train_seconds'] for r in rows):.1f}" for k in VARIANTS)
        + "."
    )
    out.append("")
    out.append(
        "| motion | rollouts reaching the goal: region / padded 50% / 10× | worst arrival ÷ longest demo: fitted (RK4 check) / fitted (Euler at dt) / MLP / adversary | within 3×: MLP / adversary |"
    )
    out.append("|---|---|---|---|")
    for r in rows:
        ro = r["rollouts"]
        rr = " / ".join(f"{a}/{b}" for a, b in (ro["region"], ro["padded"], ro["far"]))
        arr = " / ".join(
            f"{x:.2f}"
            for x in (
                ro["worst_arrival_ratio"],
                r["fitted_euler"]["worst_ratio"],
                r["mlp"]["worst_ratio"],
                r["adversary"]["worst_ratio"],
            )
        )
        w3 = f"{r['mlp']['within_3x']}/{r['mlp']['starts']} / {r['adversary']['within_3x']}/{r['adversary']['starts']}"
        out.append(f"| {r['shape']} | {rr} | {arr} | {w3} |")
    return "\n".join(out)


def write_docs(text: str, command: str) -> None:
    path = ROOT / "docs" / "benchmarks.md"
    doc = path.read_text()
    start, end = "<!-- guarantees:start -->", "<!-- guarantees:end -->"
    block = f"{start}\nCommand: `{command}`\n\n{text}\n{end}"
    if start in doc:
        doc = doc[: doc.index(start)] + block + doc[doc.index(end) + len(end) :]
    else:
        doc = (
            doc.rstrip()
            + "\n\n## Guarantees: units, orientation, far starts, arrival\n\n"
            + block
            + "\n"
        )
    path.write_text(doc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shapes", help="comma-separated LASA motions (default: all 30)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--starts", type=int, default=500, help="starts for the arrival rollouts")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--from-json", help="read the rows from here instead of running")
    ap.add_argument("--docs", action="store_true", help="write the tables into docs/benchmarks.md")
    args = ap.parse_args()
    if args.from_json:
        rows = json.loads(Path(args.from_json).read_text())["rows"]
        command = json.loads(Path(args.from_json).read_text())["command"]
    else:
        names = args.shapes.split(",") if args.shapes else list(LASA_NAMES)
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(one, [(n, args.starts) for n in names]))
        command = "python benchmarks/guarantees.py " + " ".join(sys.argv[1:])
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(
                json.dumps(
                    {"rows": rows, "command": command, "seconds": time.perf_counter() - t0},
                    indent=1,
                )
            )
    text = tables(rows)
    print(text)
    if args.docs:
        write_docs(text, command)


if __name__ == "__main__":
    warnings.simplefilter("ignore", DataWarning)
    main()
