"""The ``lsdtorch`` command line.

``lsdtorch verify policy.pt [--resolution R] [--starts N] [--trusted]``
    Check a saved policy on a grid ``R`` times finer than its training grid, between
    the nodes, and from ``N`` random starts; exit 0 when verified, 3 when not.  The file
    is loaded safely (:func:`lsdtorch.load`: an ``lsdtorch.save`` checkpoint or a
    whole-module ``torch.save`` read with ``weights_only=True``); a pickle that would
    import anything else is refused unless ``--trusted``.

``lsdtorch train lasa:<Shape> --out policy.pt [--plot fig.png]``
    Train one LASA motion (or ``lsdtorch train demos.npz``), print SEA, training time,
    IQP iterations and the verification verdict, save the policy with ``torch.save``.
    Exit status 0 when verified, 3 when the policy failed verification (it is still
    saved, and the report says what failed).  ``--obstacles FILE.json`` adds polygonal
    obstacles (``docs/obstacles.md``).
``lsdtorch bench lasa [--shapes A,B,...] [--json results.json] [--save-dir DIR] [--jobs N] [--backend process|ray] [--method lsd-iqp|unconstrained|seds|clf-dm]``
    Train, time and score a method on every LASA motion (see :mod:`lsdtorch.bench`),
    print the table and write the JSON.

``lsdtorch warm-up``
    Compile lsdtorch's numba kernels now, once per machine (some 20 to 40 s; numba keeps
    them on disk): afterwards the verification's rollouts, ``policy.realtime()`` and the
    trajectory refinement run compiled from their first call.  ``make setup`` does it.

Exit status (every command): ``0`` done (verified), ``2`` usage or input error (a bad
argument, file or configuration: one line on stderr, no traceback), ``3`` trained or
checked but not verified, ``1`` an internal error (a bug: the traceback is printed).
Outputs (``--out``, ``--json``, ``--plot``, ``--save-dir`` files) are checked before any
work: an existing file is refused unless ``--overwrite``, an output that is an input or
another output is refused, and every file is written atomically (``docs/robustness.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path

__all__ = ["main"]

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_NOT_VERIFIED = 0, 1, 2, 3


class UsageError(Exception):
    """A bad command line (exit status 2)."""


def _load_demos(source: str, shift_to_goal: bool):
    from .datasets import load_lasa, load_npz

    if source.startswith("lasa:"):
        return load_lasa(source[len("lasa:") :]), source[len("lasa:") :]
    path = Path(source)
    if path.suffix != ".npz":
        raise UsageError(f"demos: expected 'lasa:<Shape>' or a .npz file, got {source!r}")
    return load_npz(path, shift_to_goal=shift_to_goal), path.stem


_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def parse_value(name: str, text: str, annotation: str):
    """``--set NAME=TEXT`` -> a value of the setting's type ``annotation`` (:meth:`FitConfig.settings`).

    ``bool``: ``true/false`` (also ``yes/no``, ``on/off``, ``1/0``, any case), nothing else;
    ``int``: an integer literal; ``float``: a number; ``str``: the text; ``... | None``:
    also ``none``/``null``.  Anything else raises :class:`ConfigError` naming the field.
    """
    from .exceptions import ConfigError

    kinds = [k.strip() for k in annotation.split("|")]
    low = text.strip().lower()
    if "None" in kinds and low in ("none", "null"):
        return None
    kind = next(k for k in kinds if k != "None")
    if kind == "bool":
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"--set {name}: expected a boolean (true or false), got {text!r}")
    if kind == "int":
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"--set {name}: expected an integer, got {text!r}") from None
    if kind == "float":
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"--set {name}: expected a number, got {text!r}") from None
    return text.strip().strip("'\"")


def _config_overrides(args, fields: dict | None = None) -> dict:
    """``--set`` items typed by ``fields`` (name -> annotation; default FitConfig's)."""
    from .exceptions import ConfigError

    fitting = fields is None  # FitConfig's fields (else a baseline's options)
    if fields is None:
        from .learn import FitConfig

        fields = FitConfig.settings()
    out = {}
    for item in args.set or []:
        if "=" not in item:
            raise UsageError(f"--set: expected NAME=VALUE, got {item!r}")
        k, v = (part.strip() for part in item.split("=", 1))
        if k not in fields and fitting:
            from .learn.config import RENAMED, field_name

            if k in RENAMED:  # said on stderr: a DeprecationWarning is hidden outside __main__
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", DeprecationWarning)
                    k = field_name(k)
                for w in caught:
                    print(f"lsdtorch: --set: {w.message}", file=sys.stderr)
        if k not in fields:
            raise ConfigError(f"--set: unknown field {k!r}; valid: {', '.join(sorted(fields))}")
        out[k] = parse_value(k, v, fields[k]) if fields[k] else _loose(v)
    if args.eps is not None:
        out["grid.eps"] = args.eps
    out["verbose"] = not args.quiet
    return out


def _loose(text: str):
    """An untyped option (SEDS): JSON if it parses, else the text."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _train_outputs(args) -> dict:
    from ._files import check_outputs

    inputs = {"demos": None if args.demos.startswith("lasa:") else args.demos}
    inputs["--obstacles"] = getattr(args, "obstacles", None)
    paths = check_outputs(
        {"--out": args.out, "--json": args.json, "--plot": args.plot},
        inputs,
        overwrite=args.overwrite,
    )
    if args.plot:
        from .plotting import figure_format

        figure_format(args.plot, "--plot")
    return paths


def _train(args) -> int:

    from ._files import save_torch
    from .check.metrics import reproduce, score
    from .learn import fit
    from .obstacles import ObstacleWarning

    overrides = _config_overrides(args)
    paths = _train_outputs(args)  # before any work: nothing the user gave is lost
    out = paths["--out"]
    if args.plot:  # before the fit, not after it
        from ._optional import require

        require("matplotlib", "lsdtorch train --plot")
    demos, name = _load_demos(args.demos, args.shift_to_goal)
    obstacles = None
    if getattr(args, "obstacles", None):
        from .obstacles import load_obstacles

        obstacles = load_obstacles(args.obstacles)  # data coordinates, like the demonstrations
    if args.chain:
        return _train_chain(args, demos, name, obstacles, overrides, paths)
    result = fit(demos, obstacles=obstacles, **overrides)
    scores = score(result.policy, demos, dtw=not args.no_dtw)
    save_torch(result.policy, out, overwrite=args.overwrite)
    refinement = result.refinement
    split = f"energy {result.energy.total_seconds:.2f} s, controller {result.controller.total_seconds:.2f} s"
    if refinement is not None:
        split += f", refinement {refinement.total_seconds:.2f} s"
    lines = [
        f"motion: {name} ({demos.n_demos} demonstrations, n={demos.n})",
        f"SEA: {scores.sea:.2f} (data units^2){'' if args.no_dtw else f'   DTWD: {scores.dtwd:.1f}'}   velocity RMSE: {scores.vrmse:.3f}",
        f"learning time: {result.seconds:.2f} s ({split})",
        f"IQP iterations: energy {result.energy.iterations}, controller {result.controller.iterations}; "
        f"constraints: energy {result.energy.constraints}, controller {result.controller.constraints}",
        *([refinement.summary()] if refinement is not None else []),
        result.verification.summary(),
        *(f"note: {n} (lsdtorch train --chain)" for n in result.notes),
        f"verified: {'yes' if result.verified else 'NO'}",
        f"policy saved to {out}",
    ]
    if args.plot:
        from .plotting import plot_policy, save_figure

        shown = None if obstacles is None else result.policy.obstacles
        units = "mm" if args.demos.startswith("lasa:") else "data units"
        with warnings.catch_warnings():  # the field is drawn inside the obstacles too
            warnings.simplefilter("ignore", ObstacleWarning)
            ax = plot_policy(
                result.policy,
                demos,
                reproductions=reproduce(result.policy, demos),
                obstacles=shown,
                title=f"{name}: SEA {scores.sea:.1f} {units}², "
                f"{'verified' if result.verified else 'NOT verified'}",
                units=units,
            )
        saved = save_figure(ax, paths["--plot"], overwrite=args.overwrite)
        lines.append(f"figure saved to {saved}")
    _write_report(
        args,
        paths,
        lines,
        {
            "shape": name,
            "sea": scores.sea,
            "dtwd": scores.dtwd,
            "vrmse": scores.vrmse,
            "train_seconds": result.seconds,
            "energy": result.energy.as_dict(),
            "controller": result.controller.as_dict(),
            "refinement": None if refinement is None else dataclasses.asdict(refinement),
            "verified": result.verified,
            "failures": result.verification.failures(),
        },
    )
    print("\n".join(lines))
    return EXIT_OK if result.verified else EXIT_NOT_VERIFIED


def _train_chain(args, demos, name: str, obstacles, overrides: dict, paths: dict) -> int:
    """``lsdtorch train --chain``: :func:`lsdtorch.fit_chain`, scored and saved."""
    from ._files import save_torch
    from .check.metrics import path_distance, reproduce, score
    from .learn import fit_chain

    result = fit_chain(demos, obstacles=obstacles, **overrides)
    chain = result.policy
    scores = score(chain, demos, dtw=not args.no_dtw)
    hausdorff = path_distance(reproduce(chain, demos), demos)
    save_torch(chain, paths["--out"], overwrite=args.overwrite)
    lines = [
        f"motion: {name} ({demos.n_demos} demonstrations, n={demos.n})",
        f"SEA: {scores.sea:.4g} (data units^2){'' if args.no_dtw else f'   DTWD: {scores.dtwd:.4g}'}"
        f"   velocity RMSE: {scores.vrmse:.4g}   path distance: mean {float(hausdorff.mean()):.4g}, "
        f"max {float(hausdorff.max()):.4g}",
        result.summary(),
        f"verified: {'yes' if result.verified else 'NO'}",
        f"policy saved to {paths['--out']}",
    ]
    if args.plot:  # one panel per leg, and the whole motion
        from .plotting import plot_chain, save_figure

        units = "mm" if args.demos.startswith("lasa:") else "data units"
        fig = plot_chain(result, demos, units=units)
        saved = save_figure(fig.axes[0], paths["--plot"], overwrite=args.overwrite)
        lines.append(f"figure saved to {saved}")
    _write_report(
        args,
        paths,
        lines,
        {
            "shape": name,
            "legs": chain.legs,
            "sea": scores.sea,
            "dtwd": scores.dtwd,
            "vrmse": scores.vrmse,
            "path_distance": hausdorff.tolist(),
            "train_seconds": result.seconds,
            "verify_seconds": result.verify_seconds,
            "via": [{"kind": v.kind, "held_out_error": v.held_out_error} for v in result.via],
            "verified": result.verified,
            "failures": [r.verification.failures() for r in result.legs],
        },
    )
    print("\n".join(lines))
    return EXIT_OK if result.verified else EXIT_NOT_VERIFIED


def _write_report(args, paths: dict, lines: list[str], report: dict) -> None:
    """``--json``: write ``report`` there (and say so in ``lines``); nothing without it."""
    if not args.json:
        return
    from ._files import write_text

    write_text(paths["--json"], json.dumps(report, indent=2), overwrite=args.overwrite)
    lines.append(f"report saved to {paths['--json']}")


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
        *(["--backend", args.backend] if args.backend != "process" else []),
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
    from ._files import check_outputs, check_writable, write_text
    from .bench import _check_overrides, _check_shapes, bench

    if args.dataset != "lasa":
        raise UsageError(f"bench: expected the dataset 'lasa', got {args.dataset!r}")
    fields = None if args.method != "seds" else {k: "" for k in _seds_fields()}
    overrides = _config_overrides(args, fields)
    overrides.pop("verbose", None)
    _check_overrides(args.method, overrides)
    shapes = _check_shapes(args.shapes)
    out = check_outputs({"--json": args.json}, {}, overwrite=args.overwrite).get("--json")
    if args.save_dir:
        d = Path(args.save_dir)
        if d.exists() and not d.is_dir():
            raise UsageError(f"--save-dir: expected a directory, {str(d)!r} is a file")
        for shape in shapes:
            p = check_writable(d / f"{shape}.pt", "--save-dir", overwrite=args.overwrite)
            if out is not None and p.resolve() == out.resolve():
                raise UsageError(f"--save-dir: {str(p)!r} is also the --json output")

    created: list[bool] = []  # after its first write the --json file is this run's own

    def write(result) -> None:
        assert out is not None  # only called with --json
        data = result.to_dict()
        data["command"] = _bench_command(args)
        write_text(out, json.dumps(data, indent=2), overwrite=args.overwrite or bool(created))
        created.append(True)

    result = bench(
        args.shapes,
        args.method,
        jobs=args.jobs,
        backend=args.backend,
        seed=args.seed,
        overrides=overrides,
        save_dir=args.save_dir,
        latency=not args.no_latency,
        dtw=not args.no_dtw,
        verbose=not args.quiet,
        on_row=write if out else None,
        overwrite=args.overwrite,
    )
    print(result.table())
    if out:
        write(result)
        print(f"results written to {out}")
    if args.save_dir:
        print(f"policies saved to {args.save_dir}/<Shape>.pt")
    return EXIT_OK


def _seds_fields() -> set[str]:
    from .bench import SEDS_OPTIONS

    return {*SEDS_OPTIONS, "em_max_iter", "margin"}


def _verify(args) -> int:

    from .checkpoint import load
    from .exceptions import CheckpointError, DataError
    from .models import PolicyChain, StablePolicy

    path = Path(args.policy)
    if not path.is_file():
        raise DataError(
            "policy: expected an existing file saved with lsdtorch.save or "
            f"torch.save, got {str(path)!r}"
        )
    try:
        with warnings.catch_warnings():  # a whole-module torch.save file is fine here
            warnings.filterwarnings("ignore", "lsdtorch.load: .* is a whole-module")
            policy = load(path, trusted=args.trusted)
    except CheckpointError:
        raise  # an LSDError: exit status 2, its message names the refused global
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same input error
        raise DataError(
            f"policy: expected a file saved with lsdtorch.save or torch.save, {str(path)!r} "
            f"does not load ({type(e).__name__}: {e})"
        ) from e
    from .models.orientation import OrientationPolicy, PosePolicy, SpherePolicy

    if isinstance(policy, OrientationPolicy | SpherePolicy):
        return _verify_manifold(args, path, policy)
    if isinstance(policy, PosePolicy):  # the position part here, then the orientation
        print(f"pose policy: {path} (position and orientation, product form)")
        position = _verify_stable(args, path, policy.position)
        orientation = _verify_manifold(args, path, policy.orientation)
        verified = position == EXIT_OK and orientation == EXIT_OK
        print(f"pose verified: {'yes' if verified else 'NO'}")
        return EXIT_OK if verified else EXIT_NOT_VERIFIED
    if isinstance(policy, PolicyChain):  # every leg's certificate: the chain's guarantee
        legs = policy.policies
        if not all(isinstance(p, StablePolicy) for p in legs):
            raise DataError(
                "policy: expected a chain of StablePolicy legs (lsdtorch.fit_chain), got "
                f"{[type(p).__name__ for p in legs]}"
            )
        print(f"policy chain: {path} ({len(legs)} legs)")
        codes = [_verify_stable(args, f"{path} leg {j}", p) for j, p in enumerate(legs)]
        verified = all(c == EXIT_OK for c in codes)
        print(f"chain verified: {'yes' if verified else 'NO'}")
        return EXIT_OK if verified else EXIT_NOT_VERIFIED
    if not isinstance(policy, StablePolicy):
        raise DataError(
            "policy: expected a saved lsdtorch StablePolicy, OrientationPolicy, SpherePolicy, "
            f"PosePolicy or PolicyChain, got {type(policy).__name__}"
        )
    return _verify_stable(args, path, policy)


def _verify_stable(args, path, policy) -> int:
    """``lsdtorch verify`` of a :class:`StablePolicy`: its certificate, printed."""
    from .check import verify_policy
    from .models.policy import fit_record

    record = fit_record(policy)
    eps = (
        record.grid_eps if record else float((policy.workspace[1] - policy.workspace[0]).max()) / 30
    )
    search = args.search or (record.search if record else "auto")
    report = verify_policy(
        policy,
        eps=eps,
        subdivision=args.resolution,
        n_starts=args.starts,
        seed=args.seed,
        search=search,
        samples=args.samples,
        verbose=not args.quiet,
    )
    print(f"policy: {path} (n={policy.n}, goal={[round(v, 6) for v in policy.goal.tolist()]})")
    print(report.summary())
    print(f"verified: {'yes' if report.verified else 'NO'}")
    return EXIT_OK if report.verified else EXIT_NOT_VERIFIED


def _verify_manifold(args, path, policy) -> int:
    """``lsdtorch verify`` of an orientation or sphere policy: the tangent policy's
    certificate, the certified angle (stated: the one it was saved with) and rollouts on
    the manifold from ``--starts`` uniform starts within it."""
    import math

    from .check.orientation import verify_orientation
    from .models.policy import fit_record

    tp = policy.tangent
    tp_record = fit_record(tp)
    # the longest demonstration, as fitted (else the canonical time unit: about a demonstration)
    horizon = getattr(policy, "horizon", None) or float(tp.frame.time)
    report = verify_orientation(
        policy,
        max_angle=policy.certified_angle,
        n_starts=args.starts,
        seed=args.seed,
        horizon=horizon,
        subdivision=args.resolution,
        search=args.search or (tp_record.search if tp_record else "auto"),
        samples=args.samples,
        verbose=not args.quiet,
    )
    stated = (
        "none saved"
        if policy.certified_angle is None
        else f"{math.degrees(policy.certified_angle):.2f}°"
    )
    print(
        f"policy: {path} ({type(policy).__name__}, goal={[round(v, 6) for v in policy.goal.tolist()]}, certified angle {stated})"
    )
    print(report.summary())
    print(f"verified: {'yes' if report.verified else 'NO'}")
    return EXIT_OK if report.verified else EXIT_NOT_VERIFIED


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
        help="override a fit setting, section.key=value (e.g. grid.eps=2 or "
        "refinement.iterations=20; repeatable; `lsdtorch settings` lists them)",
    )
    train.add_argument(
        "--shift-to-goal",
        action="store_true",
        help="translate demonstrations that miss the goal onto it",
    )
    train.add_argument("--no-dtw", action="store_true", help="skip the (slower) DTW distance")
    train.add_argument(
        "--overwrite",
        action="store_true",
        help="replace existing --out/--json/--plot files (never an input)",
    )
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.add_argument(
        "--chain",
        action="store_true",
        help="one policy per leg where the demonstrations leave their goal first "
        "(lsdtorch.fit_chain; saves a PolicyChain)",
    )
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
        "--jobs", type=int, default=1, help="motions trained at the same time (default 1)"
    )
    bench.add_argument(
        "--backend",
        default="process",
        choices=["process", "ray"],
        help="where the jobs run: local processes (default) or Ray (the 'ray' extra; "
        "RAY_ADDRESS's cluster, else a local instance)",
    )
    bench.add_argument("--seed", type=int, default=0, help="seed of every fit (default 0)")
    bench.add_argument(
        "--eps", type=float, help="grid spacing of the violation search (data units)"
    )
    bench.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override a fit setting (section.key=value) / fit_seds / fit_clfdm option "
        "(repeatable)",
    )
    bench.add_argument("--no-dtw", action="store_true", help="skip the (slower) DTW distance")
    bench.add_argument(
        "--no-latency", action="store_true", help="skip timing a 100,000-state forward"
    )
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument(
        "--overwrite", action="store_true", help="replace existing --json/--save-dir files"
    )
    bench.set_defaults(func=_bench)

    verify = sub.add_parser("verify", help="check a saved policy's stability certificate")
    verify.add_argument(
        "policy", help="a policy saved with lsdtorch.save or torch.save (e.g. by 'lsdtorch train')"
    )
    verify.add_argument(
        "--trusted",
        action="store_true",
        help="unpickle a file that a safe load refuses (it can run code: trusted files only)",
    )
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
    verify.add_argument("--quiet", action="store_true", help="no progress bar")
    verify.set_defaults(func=_verify)

    warm = sub.add_parser(
        "warm-up", help="compile the numba kernels once (faster verification and realtime)"
    )
    warm.set_defaults(func=_warm_up)

    settings = sub.add_parser(
        "settings", help="list every fit setting (section.key) with its default, for --set"
    )
    settings.add_argument("section", nargs="?", help="only this section (grid, energy, ...)")
    settings.set_defaults(func=_settings)
    return parser


def _settings(args) -> int:
    """``lsdtorch settings [SECTION]``: every setting ``--set`` takes, its default and what
    it does (:meth:`FitConfig.describe`)."""
    from .learn.config import SECTIONS, FitConfig

    rows = FitConfig.describe()
    if args.section is not None:
        if args.section not in SECTIONS:
            raise UsageError(
                f"settings: expected one of {', '.join(SECTIONS)}, got {args.section!r}"
            )
        rows = [r for r in rows if r[0].startswith(args.section + ".")]
    width = max(len(r[0]) for r in rows)
    for name, _, default, what in rows:
        print(f"{name:<{width}}  {default!r:<10}  {what}")
    print("\nset with --set NAME=VALUE (lsdtorch train / bench), or fit(demos, **{NAME: VALUE})")
    return EXIT_OK


def _warm_up(args) -> int:
    import time

    from .models import fused

    if fused.numba is None:
        raise UsageError("warm-up: numba is not installed (pip install numba)")
    start = time.perf_counter()
    fused.warm_up()
    print(f"kernels ready ({time.perf_counter() - start:.1f} s; cached on disk by numba)")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lsdtorch`` command: returns the exit status (module docstring)."""
    from .exceptions import LSDError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse: --help/--version (0) or a usage error (2)
        return int(e.code or 0) if isinstance(e.code, int) else EXIT_USAGE
    try:
        return args.func(args)
    except (LSDError, UsageError) as e:
        print(f"lsdtorch: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # an input that cannot be read (permissions, a device, ...)
        where = f" {e.filename!r}" if getattr(e, "filename", None) else ""
        print(f"lsdtorch: error: cannot read{where}: {e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("lsdtorch: interrupted", file=sys.stderr)
        return 130
    except Exception:  # a bug: say so, with the traceback to report
        import traceback

        traceback.print_exc()
        print(
            "lsdtorch: internal error (a bug in lsdtorch; please report it with the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
