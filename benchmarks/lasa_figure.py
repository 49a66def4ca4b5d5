"""The 30 learned LASA fields in one figure (6 x 5 panels of ``plot_policy``).

Reads the policies that ``lsdtorch bench lasa --save-dir outputs/policies`` saved, and the
bench JSON for the SEA in each title, and writes ``docs/figures/lasa_all.png``.

    python benchmarks/lasa_figure.py
    python benchmarks/lasa_figure.py --policies outputs/policies --reproductions
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from lsdtorch.check.metrics import reproduce
from lsdtorch.datasets import LASA_NAMES, load_lasa
from lsdtorch.plotting import _plt, plot_policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default="outputs/policies", help="folder with <Shape>.pt")
    parser.add_argument(
        "--json", default="outputs/bench/lsd-iqp.json", help="bench JSON for the titles"
    )
    parser.add_argument("--out", default="docs/figures/lasa_all.png")
    parser.add_argument("--resolution", type=int, default=60, help="field grid points per axis")
    parser.add_argument(
        "--reproductions", action="store_true", help="also draw the reproductions (slower)"
    )
    args = parser.parse_args(argv)
    rows = {}
    if Path(args.json).is_file():
        rows = {r["shape"]: r for r in json.loads(Path(args.json).read_text())["shapes"]}
    plt = _plt()
    fig, axes = plt.subplots(6, 5, figsize=(15, 18))
    for ax, name in zip(axes.flat, LASA_NAMES, strict=True):
        path = Path(args.policies) / f"{name}.pt"
        if not path.is_file():
            ax.set_axis_off()
            ax.set_title(f"{name}: not run", fontsize=9)
            continue
        policy = torch.load(path, weights_only=False)
        demos = load_lasa(name)
        reps = reproduce(policy, demos) if args.reproductions else None
        row = rows.get(name)
        title = (
            name
            if row is None or row["sea_mm2"] is None
            else f"{name}: SEA {row['sea_mm2']:.0f} mm²{'' if row['verified'] else ' (NOT verified)'}"
        )
        plot_policy(
            policy, demos, ax=ax, reproductions=reps, resolution=args.resolution, title=title
        )
        ax.title.set_fontsize(9)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    print(f"figure written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
