"""The ``lsdtorch`` command line.

``lsdtorch train lasa:<Shape> --out policy.pt [--plot fig.png]``
    Train one LASA motion (or ``lsdtorch train demos.npz``), print SEA, training time,
    IQP iterations and the verification verdict, save the policy with ``torch.save``.
    Exit status 0 when verified, 3 when the policy failed verification (it is still
    saved, and the report says what failed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]

EXIT_NOT_VERIFIED = 3


def _load_demos(source: str, shift_to_goal: bool):
    from .datasets import load_lasa, load_npz

    if source.startswith("lasa:"):
        return load_lasa(source[len("lasa:") :]), source[len("lasa:") :]
    path = Path(source)
    if path.suffix != ".npz":
        raise SystemExit(f"lsdtorch: demos: expected 'lasa:<Shape>' or a .npz file, got {source!r}")
    return load_npz(path, shift_to_goal=shift_to_goal), path.stem


def _config_overrides(args) -> dict:
    out = {}
    for item in args.set or []:
        if "=" not in item:
            raise SystemExit(f"lsdtorch: --set: expected NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    if args.eps is not None:
        out["eps"] = args.eps
    out["verbose"] = not args.quiet
    return out


def _train(args) -> int:
    import torch

    from .fit import fit
    from .metrics import reproduce, score

    demos, name = _load_demos(args.demos, args.shift_to_goal)
    result = fit(demos, **_config_overrides(args))
    scores = score(result.policy, demos, dtw=not args.no_dtw)
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise SystemExit(f"lsdtorch: --out: {out} exists; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(result.policy, out)
    lines = [
        f"motion: {name} ({demos.n_demos} demonstrations, n={demos.n})",
        f"SEA: {scores.sea:.2f} (data units^2){'' if args.no_dtw else f'   DTWD: {scores.dtwd:.1f}'}   velocity RMSE: {scores.vrmse:.3f}",
        f"learning time: {result.seconds:.2f} s (energy {result.energy.total_seconds:.2f} s, controller {result.controller.total_seconds:.2f} s)",
        f"IQP iterations: energy {result.energy.iterations}, controller {result.controller.iterations}; "
        f"constraints: energy {result.energy.constraints}, controller {result.controller.constraints}",
        result.verification.summary(),
        f"verified: {'yes' if result.verified else 'NO'}",
        f"policy saved to {out}",
    ]
    if args.plot:
        from .plotting import plot_policy, save_figure

        ax = plot_policy(result.policy, demos, reproductions=reproduce(result.policy, demos), title=f"{name}: SEA {scores.sea:.1f}")
        lines.append(f"figure saved to {save_figure(ax, args.plot)}")
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "shape": name,
                    "sea": scores.sea,
                    "dtwd": scores.dtwd,
                    "vrmse": scores.vrmse,
                    "train_seconds": result.seconds,
                    "energy": vars(result.energy),
                    "controller": vars(result.controller),
                    "verified": result.verified,
                    "failures": result.verification.failures(),
                },
                indent=2,
            )
        )
    return 0 if result.verified else EXIT_NOT_VERIFIED


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    parser = argparse.ArgumentParser(prog="lsdtorch", description="Learn provably convergent motion policies (LSD-IQP).")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"lsdtorch {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a policy on one motion")
    train.add_argument("demos", help="'lasa:<Shape>' (e.g. lasa:Angle) or a demonstrations .npz file")
    train.add_argument("--out", required=True, help="where to torch.save the policy (.pt)")
    train.add_argument("--plot", help="write a streamline + energy figure (.png)")
    train.add_argument("--json", help="write the scores and fit report as JSON")
    train.add_argument("--eps", type=float, help="grid spacing of the violation search (data units)")
    train.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a FitConfig field (repeatable)")
    train.add_argument("--shift-to-goal", action="store_true", help="translate demonstrations that miss the goal onto it")
    train.add_argument("--no-dtw", action="store_true", help="skip the (slower) DTW distance")
    train.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(func=_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lsdtorch`` command."""
    from .exceptions import LSDError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except LSDError as e:
        print(f"lsdtorch: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
