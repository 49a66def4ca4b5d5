"""The ``lsdtorch`` command line.

``lsdtorch verify policy.pt [--resolution R] [--starts N]``
    Check a saved policy on a grid ``R`` times finer than its training grid, between
    the nodes, and from ``N`` random starts; exit 0 when verified, 3 when not.

``lsdtorch train lasa:<Shape> --out policy.pt [--plot fig.png]``
    Train one LASA motion (or ``lsdtorch train demos.npz``), print SEA, training time,
    IQP iterations and the verification verdict, save the policy with ``torch.save``.
    Exit status 0 when verified, 3 when the policy failed verification (it is still
    saved, and the report says what failed).  ``--obstacles FILE.json`` adds polygonal
    obstacles (``docs/obstacles.md``).
``lsdtorch bench lasa [--shapes A,B,...] [--json results.json] [--save-dir DIR] [--jobs N] [--method lsd-iqp|unconstrained|seds|clf-dm]``
    Train, time and score a method on every LASA motion (see :mod:`lsdtorch.bench`),
    print the table and write the JSON.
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
    import warnings

    import torch

    from .check.metrics import reproduce, score
    from .learn import fit
    from .obstacles import ObstacleWarning

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise SystemExit(f"lsdtorch: --out: {out} exists; pass --overwrite to replace it")
    demos, name = _load_demos(args.demos, args.shift_to_goal)
    obstacles = None
    if getattr(args, "obstacles", None):
        from .obstacles import load_obstacles

        obstacles = load_obstacles(args.obstacles)  # data coordinates, like the demonstrations
    result = fit(demos, obstacles=obstacles, **_config_overrides(args))
    scores = score(result.policy, demos, dtw=not args.no_dtw)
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

        shown = None if obstacles is None else result.policy.obstacles
        with warnings.catch_warnings():  # the field is drawn inside the obstacles too
            warnings.simplefilter("ignore", ObstacleWarning)
            ax = plot_policy(
                result.policy,
                demos,
                reproductions=reproduce(result.policy, demos),
                obstacles=shown,
                title=f"{name}: SEA {scores.sea:.1f}",
            )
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


def _bench_command(args) -> str:
    """The canonical command line that reproduces a bench run."""
    parts = [
        "lsdtorch",
        "bench",
        args.dataset,
        "--method",
        args.method,
        "--jobs",
        str(args.jobs),
        "--seed",
        str(args.seed),
    ]
    for flag, value in (
        ("--shapes", args.shapes),
        ("--eps", args.eps),
        ("--json", args.json),
        ("--save-dir", args.save_dir),
    ):
        if value is not None:
            parts += [flag, str(value)]
    for item in args.set or []:
        parts += ["--set", item]
    parts += [
        flag for flag, on in (("--no-dtw", args.no_dtw), ("--no-latency", args.no_latency)) if on
    ]
    return " ".join(parts)


def _bench(args) -> int:
    from .bench import bench

    if args.dataset != "lasa":
        raise SystemExit(f"lsdtorch: bench: expected the dataset 'lasa', got {args.dataset!r}")
    overrides = _config_overrides(args)
    overrides.pop("verbose", None)
    out = Path(args.json) if args.json else None

    def write(result) -> None:
        data = result.to_dict()
        data["command"] = _bench_command(args)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=2))

    result = bench(
        args.shapes,
        args.method,
        jobs=args.jobs,
        seed=args.seed,
        overrides=overrides,
        save_dir=args.save_dir,
        latency=not args.no_latency,
        dtw=not args.no_dtw,
        verbose=not args.quiet,
        on_row=write if out else None,
    )
    print(result.table())
    if out:
        write(result)
        print(f"results written to {out}")
    if args.save_dir:
        print(f"policies saved to {args.save_dir}/<Shape>.pt")
    return 0


def _verify(args) -> int:
    import torch

    from .check import verify_policy
    from .models import StablePolicy

    path = Path(args.policy)
    if not path.is_file():
        raise SystemExit(
            f"lsdtorch: policy: expected an existing file saved with torch.save, got {str(path)!r}"
        )
    policy = torch.load(path, weights_only=False)
    if not isinstance(policy, StablePolicy):
        raise SystemExit(
            f"lsdtorch: policy: expected a saved lsdtorch StablePolicy, got {type(policy).__name__}"
        )
    eps = getattr(policy, "grid_eps", None)
    if eps is None:
        eps = float((policy.workspace[1] - policy.workspace[0]).max()) / 30
    search = args.search or getattr(policy, "search", "auto")
    report = verify_policy(
        policy,
        eps=eps,
        refine=args.resolution,
        n_starts=args.starts,
        seed=args.seed,
        search=search,
        samples=args.samples,
    )
    print(f"policy: {path} (n={policy.n}, goal={[round(v, 6) for v in policy.goal.tolist()]})")
    print(report.summary())
    print(f"verified: {'yes' if report.verified else 'NO'}")
    return 0 if report.verified else EXIT_NOT_VERIFIED


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    parser = argparse.ArgumentParser(
        prog="lsdtorch", description="Learn provably convergent motion policies (LSD-IQP)."
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"lsdtorch {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a policy on one motion")
    train.add_argument(
        "demos", help="'lasa:<Shape>' (e.g. lasa:Angle) or a demonstrations .npz file"
    )
    train.add_argument("--out", required=True, help="where to torch.save the policy (.pt)")
    train.add_argument("--plot", help="write a streamline + energy figure (.png)")
    train.add_argument("--json", help="write the scores and fit report as JSON")
    train.add_argument(
        "--eps", type=float, help="grid spacing of the violation search (data units)"
    )
    train.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override a FitConfig field (repeatable)",
    )
    train.add_argument(
        "--shift-to-goal",
        action="store_true",
        help="translate demonstrations that miss the goal onto it",
    )
    train.add_argument("--no-dtw", action="store_true", help="skip the (slower) DTW distance")
    train.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.add_argument(
        "--obstacles",
        metavar="FILE.json",
        help='polygonal obstacles {"polygons": [[[x, y], ...], ...]} in data coordinates (docs/obstacles.md)',
    )
    train.set_defaults(func=_train)

    bench = sub.add_parser("bench", help="train and score every motion of a data set (Table I)")
    bench.add_argument("dataset", choices=["lasa"], help="the data set (only 'lasa')")
    bench.add_argument("--shapes", help="comma-separated motion names (default: all 30)")
    bench.add_argument(
        "--method",
        default="lsd-iqp",
        choices=["lsd-iqp", "unconstrained", "seds", "clf-dm"],
        help="what to train (default lsd-iqp)",
    )
    bench.add_argument("--json", help="write the per-shape results, means and totals as JSON")
    bench.add_argument("--save-dir", help="save each policy as DIR/<Shape>.pt")
    bench.add_argument(
        "--jobs", type=int, default=1, help="motions trained in parallel processes (default 1)"
    )
    bench.add_argument("--seed", type=int, default=0, help="seed of every fit (default 0)")
    bench.add_argument(
        "--eps", type=float, help="grid spacing of the violation search (data units)"
    )
    bench.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override a FitConfig field / fit_seds / fit_clfdm option (repeatable)",
    )
    bench.add_argument("--no-dtw", action="store_true", help="skip the (slower) DTW distance")
    bench.add_argument(
        "--no-latency", action="store_true", help="skip timing a 100,000-state forward"
    )
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.set_defaults(func=_bench)

    verify = sub.add_parser("verify", help="check a saved policy's stability certificate")
    verify.add_argument("policy", help="a policy saved with torch.save (e.g. by 'lsdtorch train')")
    verify.add_argument(
        "--resolution",
        type=int,
        default=4,
        help="check grid = training eps / RESOLUTION (default 4)",
    )
    verify.add_argument(
        "--starts",
        type=int,
        default=1000,
        help="random rollout starts in the certified region (default 1000)",
    )
    verify.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    verify.add_argument(
        "--search",
        choices=["auto", "grid", "adaptive"],
        help="full check grid, or the adaptive certificate + sampled states (default: as the policy was trained)",
    )
    verify.add_argument(
        "--samples",
        type=int,
        default=100_000,
        help="adaptive search: random states where descent is checked (default 100000)",
    )
    verify.set_defaults(func=_verify)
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
