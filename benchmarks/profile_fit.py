"""Where the learning time of LSD-IQP goes: QP vs violation search vs features.

Reads a ``lsdtorch bench`` JSON (default ``outputs/bench/lsd-iqp.json``), sums each
stage's :class:`~lsdtorch.StageReport` timings over the shapes, and writes
``outputs/bench/profile.json`` and ``outputs/bench/profile.md``.  With ``--run`` it first
runs the bench itself (``--shapes`` to pick motions).

    python benchmarks/profile_fit.py                      # from the saved bench JSON
    python benchmarks/profile_fit.py --run --shapes Angle,Line
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

KINDS = ("qp", "search", "feature")


def split(data: dict) -> dict:
    """Seconds per stage and kind, summed over the shapes of a bench JSON dict.

    ``other`` is the stage total minus QP, search and features (bookkeeping, the
    objective's small linear algebra).  Verification and scoring are outside the
    learning time and listed separately.
    """
    rows = data["shapes"]
    out = {"method": data["method"], "n_shapes": len(rows), "stages": {}}
    for stage in ("energy", "controller"):
        d = {k: sum(r[f"{stage}_{k}_seconds"] for r in rows) for k in KINDS}
        total = sum(r[f"{stage}_total_seconds"] for r in rows)
        d["other"] = max(total - sum(d.values()), 0.0)
        d["total"] = total
        out["stages"][stage] = d
    both = {
        k: sum(out["stages"][s][k] for s in ("energy", "controller"))
        for k in (*KINDS, "other", "total")
    }
    out["stages"]["both"] = both
    out["train_seconds"] = sum(r["train_seconds"] for r in rows)
    out["verification_seconds"] = sum(r["verification_seconds"] for r in rows)
    out["score_seconds"] = sum(r["score_seconds"] for r in rows)
    out["iterations"] = {
        s: sum(r[f"{s}_iterations"] for r in rows) for s in ("energy", "controller")
    }
    out["constraints"] = {
        s: sum(r[f"{s}_constraints"] for r in rows) for s in ("energy", "controller")
    }
    return out


def markdown(prof: dict) -> str:
    """The split as a markdown table."""
    lines = [
        f"Summed over {prof['n_shapes']} motions ({prof['method']}); seconds and share of the stage.",
        "",
        "| stage | QP (PIQP) | violation search | features | other | total |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for stage in ("energy", "controller", "both"):
        d = prof["stages"][stage]
        t = d["total"] or 1.0
        cells = [f"{d[k]:.2f} ({100 * d[k] / t:.0f}%)" for k in (*KINDS, "other")]
        lines.append(f"| {stage} | " + " | ".join(cells) + f" | {d['total']:.2f} |")
    lines += [
        "",
        f"IQP iterations (sum): energy {prof['iterations']['energy']}, controller {prof['iterations']['controller']}; "
        f"constraints in the final QPs (sum): energy {prof['constraints']['energy']}, controller {prof['constraints']['controller']}.",
        f"Outside the learning time: verification {prof['verification_seconds']:.1f} s, scoring (reproductions, SEA, DTW) {prof['score_seconds']:.1f} s.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--json",
        default="outputs/bench/lsd-iqp.json",
        help="bench JSON to read (or write with --run)",
    )
    parser.add_argument("--run", action="store_true", help="run the lsd-iqp bench first")
    parser.add_argument("--shapes", help="with --run: comma-separated motions (default all 30)")
    parser.add_argument(
        "--out", default="outputs/bench/profile", help="output stem (.json and .md)"
    )
    args = parser.parse_args(argv)
    path = Path(args.json)
    if args.run:
        from lsdtorch.cli import main as cli

        cmd = ["bench", "lasa", "--method", "lsd-iqp", "--json", str(path), "--no-latency"]
        cli(cmd + (["--shapes", args.shapes] if args.shapes else []))
    prof = split(json.loads(path.read_text()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(prof, indent=2))
    text = markdown(prof)
    out.with_suffix(".md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
