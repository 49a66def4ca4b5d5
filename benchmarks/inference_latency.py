"""Inference latency and throughput of trained lsdtorch policies on the CPU.

Times, under ``torch.no_grad()``, for float64 and float32:

* ``controller``  -- the fitted :class:`~lsdtorch.Controller` alone (``f(x)``, goal-relative);
* ``stable``      -- the fitted :class:`~lsdtorch.StablePolicy` (controller + runtime projection
  + escape: the wrapper around the controller); in float64 also after
  :meth:`~lsdtorch.StablePolicy.realtime` (one state and small batches compiled);
* ``stabilize(MLP)`` -- :func:`lsdtorch.stabilize` around a 2-64-64-2 MLP (the drop-in case);
* ``joint-space`` -- :class:`lsdtorch.robot.JointSpacePolicy` on the Panda (``load_panda()``)
  around the 2-D stable policy (``position_dims=(0, 1)``; the LASA policy is re-goaled at the
  home tool position, so the numbers are kinematics + policy cost, not a meaningful motion);

* ``MLP floor`` -- a bare 2-K-K-2 tanh MLP, K the energy's RBF count (the same width as the
  policy: what any network of that size costs, no guarantee);

for one state (latency: median of many calls) and batches of 1,000 and 100,000 states
(throughput), with ``--million`` 1,000,000 states of the stable policy, and a rollout of the stable policy (``--rollout 10000x1000``: 10,000 starts,
1,000 Euler steps at the policy's ``dt``, float64).  ``--json`` keeps the figures and
``--baseline`` (an earlier ``--json``, e.g. of the code before a change, run with that
code on ``PYTHONPATH``) adds them as "before" columns.  It prints a markdown table and, with ``--docs``, writes it into
``docs/benchmarks.md`` between ``<!-- latency:start -->`` and ``<!-- latency:end -->``
(creating the file, or the section, if missing; the rest of the file is left untouched).

Run::

    .venv/bin/python benchmarks/inference_latency.py            # fits LASA "Angle" first
    .venv/bin/python benchmarks/inference_latency.py --policy outputs/Angle.lsd --docs
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import re
import statistics
import time
from pathlib import Path

import torch

import lsdtorch
from lsdtorch.robot import PANDA_HOME, JointSpacePolicy, load_panda

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "benchmarks.md"
START, END = "<!-- latency:start -->", "<!-- latency:end -->"
BATCHES = (1, 1_000, 100_000)


def _time(fn, x, budget_s: float) -> tuple[float, float]:
    """(median, best) seconds per call of ``fn(x)`` over repeats filling about ``budget_s``.

    The best of the repeats is the least sensitive to other load on a shared machine."""
    for _ in range(3):
        fn(x)
    t0 = time.perf_counter()
    fn(x)
    one = max(time.perf_counter() - t0, 1e-7)
    reps = int(min(2000, max(3, budget_s / one)))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def _models(policy: lsdtorch.StablePolicy, dtype: torch.dtype):
    p = copy.deepcopy(policy).to(dtype)
    ctrl = p.base
    goal = p.goal

    def controller(x):
        return ctrl(x - goal)

    torch.manual_seed(0)
    mlp = torch.nn.Sequential(
        torch.nn.Linear(2, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, 2),
    ).to(dtype)
    wrapped = lsdtorch.stabilize(mlp, p)
    K = len(p.energy_model.rbf)
    floor = torch.nn.Sequential(
        torch.nn.Linear(2, K), torch.nn.Tanh(), torch.nn.Linear(K, K), torch.nn.Tanh(),
        torch.nn.Linear(K, 2),
    ).to(dtype)  # fmt: skip
    robot = load_panda(dtype=dtype)
    task = copy.deepcopy(p)
    home = robot.forward_kinematics(torch.tensor(PANDA_HOME, dtype=dtype))[0]
    task.goal = home[:2]
    joint = JointSpacePolicy(
        task, robot, position_dims=(0, 1), workspace=torch.stack([home[:2] - 1, home[:2] + 1])
    )
    lo, hi = p.workspace
    q_home = torch.tensor(PANDA_HOME, dtype=dtype)

    def states(b):
        g = torch.Generator().manual_seed(b)
        return lo + (hi - lo) * torch.rand(b, 2, generator=g, dtype=dtype)

    def joints(b):
        g = torch.Generator().manual_seed(b)
        return q_home + 0.3 * (torch.rand(b, 7, generator=g, dtype=dtype) - 0.5)

    # float64 on the CPU: one state and small batches through the compiled map
    realtime = [("stable policy, realtime()", copy.deepcopy(p).realtime(), states)]
    return [
        ("controller", controller, states),
        ("stable policy", p, states),
        *(realtime if dtype == torch.float64 else []),
        ("stabilize(MLP)", wrapped, states),
        ("joint-space (Panda)", joint, joints),
        (f"MLP floor (2-{K}-{K}-2)", floor, states),
    ]


def run(policy: lsdtorch.StablePolicy, budget_s: float) -> list[dict]:
    rows = []
    for dtype in (torch.float64, torch.float32):
        for name, fn, sample in _models(policy, dtype):
            row: dict = {"model": name, "dtype": str(dtype).removeprefix("torch.")}
            with torch.no_grad():
                for b in BATCHES:
                    x = sample(b)
                    row[b] = _time(fn, x[0] if b == 1 else x, budget_s if b > 1 else 2 * budget_s)
            rows.append(row)
            print(
                f"  {row['model']:<20} {row['dtype']:<8} "
                + "  ".join(f"{b}: {row[b][1] * 1e3:.3f} ms" for b in BATCHES),
                flush=True,
            )
    return rows


def time_million(policy: lsdtorch.StablePolicy) -> dict[str, float]:
    """Seconds (best of 3) for 1,000,000 states of the workspace, float32 and float64."""
    out = {}
    for dtype in (torch.float32, torch.float64):
        p = copy.deepcopy(policy).to(dtype)
        lo, hi = p.workspace
        g = torch.Generator().manual_seed(0)
        x = lo + (hi - lo) * torch.rand(1_000_000, p.n, generator=g, dtype=dtype)
        with torch.no_grad():
            p(x[:1000])
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                p(x)
                times.append(time.perf_counter() - t0)
        out[str(dtype).removeprefix("torch.")] = min(times)
        print(f"  1,000,000 states {out[str(dtype).removeprefix('torch.')]:.3f} s ({dtype})")
    return out


def time_rollout(policy: lsdtorch.StablePolicy, starts: int, steps: int) -> float:
    """Seconds for ``starts`` Euler rollouts of ``steps`` steps at the policy's ``dt`` (float64)."""
    from lsdtorch.check import rollout

    lo, hi = policy.workspace
    g = torch.Generator().manual_seed(0)
    x0 = lo + (hi - lo) * torch.rand(starts, policy.n, generator=g, dtype=torch.float64)
    dt = policy.dt or 0.01
    with torch.no_grad():
        rollout(policy, x0[:10], dt, 10)  # warm the caches
        t0 = time.perf_counter()
        traj = rollout(policy, x0, dt, steps)
        seconds = time.perf_counter() - t0
    assert bool(torch.isfinite(traj).all())
    return seconds


def _key(row: dict) -> tuple[str, str]:
    return row["model"], row["dtype"]


def table(
    rows: list[dict],
    command: str,
    note: str,
    baseline: dict | None = None,
    roll: dict | None = None,
) -> str:
    before = {_key(r): r for r in (baseline or {}).get("rows", [])}
    cols = [
        "1 state, median (µs)",
        "1 state, best (µs)",
        "1,000 states (ms)",
        "100,000 states (ms)",
    ]
    head = "| model | dtype | " + " | ".join(cols)
    sep = "|---|---|" + "---:|" * len(cols)
    if before:
        head += " | before: 1 state, median (µs) | before: 1,000 (ms) | before: 100,000 (ms)"
        sep += "---:|---:|---:|"
    lines = [head + " |", sep]
    for r in rows:
        line = (
            f"| {r['model']} | {r['dtype']} | {r['1'][0] * 1e6:.0f} | {r['1'][1] * 1e6:.0f} | "
            f"{r['1000'][1] * 1e3:.2f} | {r['100000'][1] * 1e3:.1f} |"
        )
        if before:
            b = before.get(_key(r))
            line += (
                f" {b['1'][0] * 1e6:.0f} | {b['1000'][1] * 1e3:.2f} | {b['100000'][1] * 1e3:.1f} |"
                if b
                else " – | – | – |"
            )
        lines.append(line)
    text = (
        f"Wall time per call (batches: best of the repeats; the median is in `--json`), "
        f"`torch.no_grad()`, {torch.get_num_threads()} thread(s), torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}; policy: {note}. Targets (issue 30): 1 state "
        f"≤ 100 µs, 100,000 states ≤ 50 ms (float32) / ≤ 100 ms (float64), 10,000 starts × "
        f"1,000 steps ≤ 60 s.\n\nCommand: `{command}`\n\n" + "\n".join(lines) + "\n"
    )
    if roll:
        text += f"\nRollout, stable policy (float64, Euler at its `dt`): {roll['starts']:,} starts × {roll['steps']:,} steps in **{roll['seconds']:.1f} s**"
        b = (baseline or {}).get("rollout")
        if b and (b["starts"], b["steps"]) == (roll["starts"], roll["steps"]):
            text += f" (before: {b['seconds']:.1f} s)"
        text += ".\n"
    return text


def write_docs(section_body: str, path: Path = DOCS) -> None:
    """Replace (or add) only the marked section of ``path``."""
    section = f"{START}\n## Inference latency\n\n{section_body}{END}\n"
    text = path.read_text() if path.exists() else ""
    if START in text and END in text:
        text = re.sub(
            re.escape(START) + r".*?" + re.escape(END) + r"\n?", lambda _: section, text, flags=re.S
        )
    else:
        text = (text.rstrip() + "\n\n" if text.strip() else "") + section
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--policy",
        help="a saved StablePolicy (lsdtorch.save or torch.save); default: fit LASA Angle",
    )
    ap.add_argument("--shape", default="Angle", help="LASA shape to fit when no --policy (Angle)")
    ap.add_argument(
        "--budget", type=float, default=0.5, help="seconds of repeats per measurement (0.5)"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1)")
    ap.add_argument(
        "--rollout", default="10000x1000", help="STARTSxSTEPS of the rollout ('' skips)"
    )
    ap.add_argument(
        "--million",
        action="store_true",
        help="also time 1,000,000 states of the stable policy (float32, float64: best of 3)",
    )
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--baseline", help="an earlier --json: its figures become 'before' columns")
    ap.add_argument("--docs", action="store_true", help="write the table into docs/benchmarks.md")
    ap.add_argument("--out", help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.policy:
        policy = lsdtorch.load(args.policy)
        note = f"`{args.policy}`"
    else:
        t0 = time.perf_counter()
        policy = lsdtorch.fit(lsdtorch.load_lasa(args.shape), verbose=False).policy
        print(f"fitted LASA {args.shape} in {time.perf_counter() - t0:.1f} s")
        note = f"LASA {args.shape} fitted with the default configuration"
    note += f" ({len(policy.energy_model.rbf)} energy RBFs, {len(policy.base.rbf)} controller RBFs, chunk_size={policy.chunk_size})"
    rows = [
        {k if isinstance(k, str) else str(k): v for k, v in r.items()}
        for r in run(policy, args.budget)
    ]
    roll = None
    if args.rollout:
        starts, steps = (int(v) for v in args.rollout.lower().split("x"))
        roll = {"starts": starts, "steps": steps, "seconds": time_rollout(policy, starts, steps)}
        print(f"  rollout {starts} x {steps}: {roll['seconds']:.1f} s", flush=True)
    million = time_million(policy) if args.million else None
    baseline = json.loads(Path(args.baseline).read_text()) if args.baseline else None
    cmd = "python benchmarks/inference_latency.py" + "".join(
        f" {a}" for a in (argv if argv is not None else __import__("sys").argv[1:])
    )
    md = table(rows, cmd, note, baseline, roll)
    if million:
        md += (
            "\n1,000,000 states, stable policy (best of 3): "
            + ", ".join(f"{k} {v:.3f} s" for k, v in million.items())
            + ".\n"
        )
    print("\n" + md)
    if args.json:
        Path(args.json).write_text(
            json.dumps({"rows": rows, "rollout": roll, "million": million}, indent=1)
        )
    if args.out:
        Path(args.out).write_text(md)
    if args.docs:
        write_docs(md)
        print(f"wrote the section into {DOCS}")


if __name__ == "__main__":
    main()
