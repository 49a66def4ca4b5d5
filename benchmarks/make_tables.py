"""Regenerate the tables of docs/benchmarks.md from the bench JSON files.

Reads every ``outputs/bench/<method>.json`` written by ``lsdtorch bench lasa --json ...``
and rewrites the text between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` markers in
docs/benchmarks.md (``summary``, ``targets``, ``per-shape``, ``profile``, ``machine``).
Everything outside the markers is left as it is.

    python benchmarks/make_tables.py                 # after a rerun on a quiet machine
    python benchmarks/make_tables.py --shared        # label the timings as measured on a shared machine
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from profile_fit import markdown as profile_markdown  # noqa: E402
from profile_fit import split  # noqa: E402

ORDER = ("lsd-iqp", "unconstrained", "clf-dm", "seds")
BLOCKS = ("summary", "targets", "per-shape", "profile", "refine", "machine")
PAPER = [  # Table I of the paper: mean SEA (mm^2) and total learning time (s) over LASA
    ("SEDS (paper)", 351.3, 376.7),
    ("CLF-DM (paper)", 181.3, 412.2),
    ("FSM-DS (paper)", 164.3, 351.3),
    ("LSD-IQP (paper)", 93.5, 182.7),
]
SHARED_NOTE = (
    "> **Measured while the machine was shared** with other jobs (load average ~5-10 on 2 cores): "
    "accuracy and verification are exact, but every time is inflated. Rerun the commands below on a "
    "quiet machine and `python benchmarks/make_tables.py` to refresh."
)


def _f(v, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def load(folder: Path) -> dict[str, dict]:
    """``{method: bench JSON}`` for the JSON files in ``folder`` that are bench results."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        data = json.loads(path.read_text())
        if isinstance(data, dict) and data.get("benchmark") == "lasa" and "method" in data:
            out[label(data)] = data

    def rank(item):
        base = item[1]["method"]
        return (ORDER.index(base) if base in ORDER else 99, item[0])

    return dict(sorted(out.items(), key=rank))


def label(data: dict) -> str:
    """The method's name, with the ``--set`` overrides of its run (``lsd-iqp (refinement.iterations=10)``)."""
    overrides = data.get("settings", {}).get("overrides") or {}
    if not overrides:
        return data["method"]
    return f"{data['method']} ({', '.join(f'{k}={v}' for k, v in overrides.items())})"


def _coverage(data: dict) -> str:
    n, want = len(data["shapes"]), len(data["settings"].get("shapes", data["shapes"]))
    return f"{n}/{want}" + ("" if n == want else " (incomplete run)")


def summary(results: dict[str, dict], shared: bool) -> str:
    lines = [SHARED_NOTE, ""] if shared else []
    lines += [
        "| method | motions | mean SEA (mm²) | mean DTWD (mm) | mean Vrmse (mm/s) | total learning time (s) | verified | mean IQP iterations (energy / controller) |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for method, data in results.items():
        m = data["means"]
        its = (
            "– (no IQP)"
            if method == "seds"
            else f"{_f(m['energy_iterations'], '.1f')} / {_f(m['controller_iterations'], '.1f')}"
        )
        lines.append(
            f"| **{method}** (this run) | {_coverage(data)} | {_f(m['sea_mm2'], '.1f')} | {_f(m['dtwd'], '.0f')} | {_f(m['vrmse'], '.2f')} | "
            f"{data['total_train_seconds']:.1f} | {m['n_verified']}/{m['n_shapes']} | {its} |"
        )
    for name, sea, secs in PAPER:
        lines.append(f"| {name} | 30 | {sea} | – | – | {secs} | – | – |")
    return "\n".join(lines)


def targets(results: dict[str, dict]) -> str:
    lsd, unc = results.get("lsd-iqp"), results.get("unconstrained")
    if lsd is None:
        return "No lsd-iqp results yet."
    m = lsd["means"]
    n = m["n_shapes"]
    rows = [
        (
            "mean SEA over the 30 ≤ 70 mm²",
            f"{_f(m['sea_mm2'], '.1f')} mm² over {n}",
            m["sea_mm2"] is not None and m["sea_mm2"] <= 70 and n == 30,
        )
    ]
    rows.append(("all 30 verified", f"{m['n_verified']}/{n}", m["n_verified"] == 30))
    total = lsd["total_train_seconds"]
    rows.append(("total learning time ≤ 10 s", f"{total:.1f} s over {n}", total <= 10 and n == 30))
    if unc is not None:
        ref = {r["shape"]: r["train_seconds"] for r in unc["shapes"]}
        common = [r for r in lsd["shapes"] if r["shape"] in ref]
        t_l, t_u = sum(r["train_seconds"] for r in common), sum(ref[r["shape"]] for r in common)
        ratio = t_l / t_u if t_u else float("nan")
        rows.append(
            (
                "≤ 3× the unconstrained total",
                f"{ratio:.2f}× ({t_l:.1f} s vs {t_u:.1f} s on the {len(common)} shared motions)",
                ratio <= 3 and len(common) == 30,
            )
        )
    lat = m.get("latency_ms_100k")
    rows.append(
        (
            "100,000 states in ≤ 50 ms",
            "not measured in this run (`--no-latency`)"
            if lat is None
            else f"{lat:.0f} ms (mean over motions, float64)",
            lat is not None and lat <= 50,
        )
    )
    lines = ["| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t} | {v} | {'yes' if ok else 'no'} |" for t, v, ok in rows]
    return "\n".join(lines)


def per_shape(results: dict[str, dict]) -> str:
    names = list(dict.fromkeys(r["shape"] for d in results.values() for r in d["shapes"]))
    by = {method: {r["shape"]: r for r in d["shapes"]} for method, d in results.items()}
    methods = list(results)
    head = "| shape | " + " | ".join(f"{m} SEA | {m} s" for m in methods) + " |"
    lines = [
        "SEA (mm²) and learning time (s) side by side:",
        "",
        head,
        "|---|" + "---:|---:|" * len(methods),
    ]
    for name in names:
        cells = []
        for m in methods:
            r = by[m].get(name)
            if r is None:
                cells += ["–", "–"]
            else:
                mark = "" if r["verified"] else " ✗"
                cells += [f"{_f(r['sea_mm2'], '.1f')}{mark}", f"{r['train_seconds']:.2f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "✗: not verified (for the unconstrained fit that is expected: it has no stability constraints).",
        "",
    ]
    for m, d in results.items():
        lines += [
            f"#### {m}",
            "",
            "| shape | SEA (mm²) | DTWD (mm) | Vrmse (mm/s) | train (s) | IQP it. energy | IQP it. controller | constraints (E / C) | verification (s) | verified |",
            "|---|---:|---:|---:|---:|---:|---:|---|---:|---|",
        ]
        for r in d["shapes"]:
            ok = (
                "yes"
                if r["verified"]
                else "**no**" + (f" ({'; '.join(r['failures'])[:80]})" if r["failures"] else "")
            )
            if r.get("error"):
                ok = f"error: {r['error'][:60]}"
            lines.append(
                f"| {r['shape']} | {_f(r['sea_mm2'], '.1f')} | {_f(r['dtwd'], '.0f')} | {_f(r['vrmse'], '.2f')} | {r['train_seconds']:.2f} | "
                f"{r['energy_iterations']} | {r['controller_iterations']} | {r['energy_constraints']} / {r['controller_constraints']} | "
                f"{r['verification_seconds']:.1f} | {ok} |"
            )
        mm = d["means"]
        lines.append(
            f"| **mean / total** | {_f(mm['sea_mm2'], '.1f')} | {_f(mm['dtwd'], '.0f')} | {_f(mm['vrmse'], '.2f')} | **{d['total_train_seconds']:.1f}** (total) | "
            f"{_f(mm['energy_iterations'], '.1f')} | {_f(mm['controller_iterations'], '.1f')} | | {d['totals']['verification_seconds']:.0f} (total) | {mm['n_verified']}/{mm['n_shapes']} |"
        )
        lines.append("")
    return "\n".join(lines).rstrip()


def _refine_iterations(overrides: dict) -> int:
    """The refinement's iterations of a run's overrides, new or old name."""
    return overrides.get("refinement.iterations", overrides.get("refine", 0))


def refine(results: dict[str, dict]) -> str:
    """Plain vs refined fit per motion: every run with ``refine`` in its overrides against the
    plain ``lsd-iqp`` run (SEA, kept, learning time and the refinement's split)."""
    plain = results.get("lsd-iqp")
    runs = {
        k: d for k, d in results.items() if _refine_iterations(d["settings"].get("overrides", {}))
    }
    if plain is None or not runs:
        return "No plain and refined lsd-iqp runs in the results folder."
    base = {r["shape"]: r for r in plain["shapes"]}
    lines = []
    for name, d in runs.items():
        lines += [
            f"`{name}` against the plain fit:",
            "",
            "| motion | SEA plain (mm²) | SEA refined (mm²) | refined kept | verified (plain / refined) | learning plain (s) | learning refined (s) | refinement: rollouts / QP / search / stage 2 (s) |",
            "|---|---:|---:|---|---|---:|---:|---|",
        ]
        seas, times = [], []
        for r in d["shapes"]:
            p = base.get(r["shape"])
            x = r["extra"].get("refine", {})
            kept = {True: "yes", False: "no"}.get(x.get("kept"), "–")
            split = " / ".join(
                f"{x.get(k, float('nan')):.1f}"
                for k in ("rollout_seconds", "qp_seconds", "search_seconds", "stage_seconds")
            )
            pv = "–" if p is None else ("yes" if p["verified"] else "**no**")
            lines.append(
                f"| {r['shape']} | {_f(p and p['sea_mm2'], '.1f')} | {_f(r['sea_mm2'], '.1f')} | {kept} | "
                f"{pv} / {'yes' if r['verified'] else '**no**'} | {_f(p and p['train_seconds'], '.2f')} | "
                f"{r['train_seconds']:.2f} | {split} |"
            )
            if p is not None:
                seas.append((p["sea_mm2"], r["sea_mm2"]))
                times.append((p["train_seconds"], r["train_seconds"]))
        n = len(seas)
        nv = sum(r["verified"] for r in d["shapes"])
        lines.append(
            f"| **mean / total ({n})** | **{sum(a for a, _ in seas) / n:.1f}** | **{sum(b for _, b in seas) / n:.1f}** | "
            f"{sum(1 for r in d['shapes'] if r['extra'].get('refine', {}).get('kept'))} kept | "
            f"{sum(base[r['shape']]['verified'] for r in d['shapes'] if r['shape'] in base)}/{n} / {nv}/{len(d['shapes'])} | "
            f"{sum(a for a, _ in times):.1f} | {sum(b for _, b in times):.1f} | |"
        )
        lines += ["", f"Command: `{d.get('command', '')}`", ""]
    return "\n".join(lines).rstrip()


def machine(results: dict[str, dict]) -> str:
    any_data = next(iter(results.values()))
    mi = any_data["machine"]
    lines = [
        f"- CPU: {mi['cpu']}, {mi['cpu_count']} cores (`lscpu`); {mi['platform']}",
        f"- Python {mi['python']}, torch {mi['torch']}",
        "",
        "Commands that produced the JSON files (wall time of the whole run, with verification and scoring):",
        "",
        "```bash",
    ]
    for method, d in results.items():
        lines.append(
            f"{d.get('command', 'lsdtorch bench lasa --method ' + method)}   # {d['wall_seconds'] / 60:.1f} min, {d['settings']['threads_per_job']} torch thread(s)"
        )
    lines += [
        "python benchmarks/profile_fit.py",
        "python benchmarks/lasa_figure.py",
        "python benchmarks/make_tables.py",
        "```",
    ]
    return "\n".join(lines)


def replace_block(text: str, name: str, body: str) -> str:
    pattern = re.compile(
        rf"(<!-- BEGIN {re.escape(name)} -->\n).*?(<!-- END {re.escape(name)} -->)", re.S
    )
    if not pattern.search(text):
        raise SystemExit(
            f"make_tables: docs file has no '<!-- BEGIN {name} -->' ... '<!-- END {name} -->' markers"
        )
    return pattern.sub(lambda m: m.group(1) + body.rstrip("\n") + "\n" + m.group(2), text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--results", default="outputs/bench", help="folder with the bench JSON files"
    )
    parser.add_argument("--docs", default="docs/benchmarks.md")
    parser.add_argument(
        "--shared", action="store_true", help="label the timings as measured on a shared machine"
    )
    parser.add_argument(
        "--only", default=None, help=f"comma-separated blocks to rewrite (of {', '.join(BLOCKS)})"
    )
    args = parser.parse_args(argv)
    results = load(Path(args.results))
    if not results:
        raise SystemExit(f"make_tables: no bench JSON files in {args.results}")
    only = BLOCKS if args.only is None else tuple(args.only.split(","))
    unknown = set(only) - set(BLOCKS)
    if unknown:
        raise SystemExit(f"make_tables: --only: unknown blocks {sorted(unknown)}; valid: {BLOCKS}")
    blocks = {
        "summary": lambda: summary(results, args.shared),
        "targets": lambda: targets(results),
        "per-shape": lambda: per_shape(results),
        "profile": lambda: profile_markdown(split(results["lsd-iqp"])),
        "refine": lambda: refine(results),
        "machine": lambda: machine(results),
    }
    docs = Path(args.docs)
    text = docs.read_text()
    for name in only:
        if name == "profile" and "lsd-iqp" not in results:
            continue
        text = replace_block(text, name, blocks[name]())
    docs.write_text(text)
    print(f"{docs} updated from {', '.join(results)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
