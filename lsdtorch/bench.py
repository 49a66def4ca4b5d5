"""The LASA benchmark: train, time and score one method on many motions (the paper's Table I).

:func:`bench` runs a method on a list of LASA motions and returns a :class:`BenchResult`
whose :meth:`~BenchResult.to_dict` is the ``bench`` JSON of the DESIGN.md contract: per
shape ``shape``, ``sea_mm2`` (mean over the 7 demonstrations), ``dtwd``, ``vrmse``,
``train_seconds``, ``energy_iterations``, ``controller_iterations``, ``verified``, plus
extras (constraints, the QP / violation-search / feature split of each stage, the
verification's time, latency on 100,000 states), the means and the total time.

The methods (``method=``):

``lsd-iqp``
    :func:`lsdtorch.fit` with the default :class:`~lsdtorch.FitConfig` (one
    configuration for every motion).  ``train_seconds`` is both stages, without the
    independent verification (reported separately as ``verification_seconds``).
``unconstrained``
    The same bases and objectives without any stability constraint or runtime
    projection (``FitConfig(stability=False)``): the reference for accuracy and for the
    time that constraint generation adds.  Its ``verified`` is the same independent
    check, which it is not built to pass.
``seds``
    :func:`lsdtorch.baselines.fit_seds` (SEDS-MSE, quadratic Lyapunov function).  It has
    no IQP, so ``energy_iterations`` and ``controller_iterations`` are 0 (its L-BFGS
    iterations are in ``seds_lbfgs_iterations``); ``verified`` is its Lyapunov
    condition, ``max_k lambda_max(A_k + A_k^T) < 0``.
``clf-dm``
    :func:`lsdtorch.baselines.fit_clfdm` (CLF-DM: WSAQF energy, GMR field, runtime
    correction).  No IQP either (its L-BFGS iterations are in ``clfdm_energy_iterations``);
    ``verified`` is its certificate: every ``P_l`` of the energy positive definite (so
    ``V`` is positive definite with its only stationary point at the goal), checked with
    ``grad V . v < 0`` on 10,000 seeded states of the workspace padded by 50%.

All methods are scored by the same :func:`lsdtorch.check.metrics.score` (Euler reproduction from
each demonstration's first point with its own time steps).  Results are deterministic for
a fixed ``seed`` and thread count; only the times vary.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import torch

from .datasets import LASA_NAMES, load_lasa
from .exceptions import ConfigError, LSDError

__all__ = [
    "METHODS",
    "BenchResult",
    "ShapeResult",
    "bench",
    "bench_shape",
    "machine_info",
    "train_method",
    "per_shape_fields",
]

METHODS = ("lsd-iqp", "unconstrained", "seds", "clf-dm")

#: SEDS settings of the benchmark.  ``fit_seds`` on all 7000 points of a motion took
#: 30-95 s per motion on this machine; the benchmark trains it on every 10th point (700
#: points, as SEDS implementations subsample their demonstrations) and scores it on all.
SEDS_OPTIONS = {"n_components": 6, "max_iter": 500, "subsample": 10}

#: CLF-DM settings of the benchmark (one configuration for every motion): the GMR on all
#: points, the energy on every 5th point of each demonstration.
CLFDM_OPTIONS = {
    "n_components": 6,
    "n_asymmetric": 3,
    "restarts": 3,
    "max_iter": 300,
    "energy_subsample": 5,
}

_PER_SHAPE_FIELDS = (
    "shape",
    "sea_mm2",
    "dtwd",
    "vrmse",
    "train_seconds",
    "energy_iterations",
    "controller_iterations",
    "verified",
)


@dataclass
class ShapeResult:
    """One row of the benchmark.

    Attributes
    ----------
    shape : str
        LASA motion name.
    sea_mm2, dtwd, vrmse : float or None
        Mean swept error area (mm^2), mean DTW distance (mm), velocity RMSE (mm/s).
        ``None`` when the method raised (see ``error``).
    train_seconds : float
        Learning time (both stages for the IQP methods; the whole fit for SEDS).
    energy_iterations, controller_iterations : int
        QP solves per stage (0 for SEDS).
    verified : bool
        The method's own stability certificate (see the module docstring).
    """

    shape: str
    sea_mm2: float | None = None
    dtwd: float | None = None
    vrmse: float | None = None
    train_seconds: float = 0.0
    energy_iterations: int = 0
    controller_iterations: int = 0
    verified: bool = False
    energy_constraints: int = 0
    controller_constraints: int = 0
    energy_qp_seconds: float = 0.0
    energy_search_seconds: float = 0.0
    energy_feature_seconds: float = 0.0
    energy_total_seconds: float = 0.0
    controller_qp_seconds: float = 0.0
    controller_search_seconds: float = 0.0
    controller_feature_seconds: float = 0.0
    controller_total_seconds: float = 0.0
    verification_seconds: float = 0.0
    score_seconds: float = 0.0
    latency_ms_100k: float | None = None
    sea_per_demo: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    error: str | None = None


@dataclass
class BenchResult:
    """All rows of one benchmark run, with means, totals and how it was run.

    Attributes
    ----------
    method : str
    rows : list of ShapeResult
    wall_seconds : float
        Wall time of the whole run (training, verification, scoring, all shapes).
    settings : dict
        Seed, jobs, threads per job, configuration.
    machine : dict
        See :func:`machine_info`.
    """

    method: str
    rows: list[ShapeResult]
    wall_seconds: float
    settings: dict
    machine: dict

    def means(self) -> dict:
        """Means over the shapes (``None`` where a shape failed) and totals."""
        ok = [r for r in self.rows if r.error is None]

        def mean(key):
            vals = [getattr(r, key) for r in ok if getattr(r, key) is not None]
            return float(sum(vals) / len(vals)) if vals else None

        keys = (
            "sea_mm2",
            "dtwd",
            "vrmse",
            "train_seconds",
            "verification_seconds",
            "energy_iterations",
            "controller_iterations",
            "latency_ms_100k",
        )
        out = {k: mean(k) for k in keys}
        out["n_shapes"] = len(self.rows)
        out["n_verified"] = sum(r.verified for r in self.rows)
        out["n_failed"] = len(self.rows) - len(ok)
        return out

    def totals(self) -> dict:
        """Total seconds over the shapes, per kind."""
        keys = [
            "train_seconds",
            "verification_seconds",
            "score_seconds",
            "energy_qp_seconds",
            "energy_search_seconds",
            "energy_feature_seconds",
            "energy_total_seconds",
            "controller_qp_seconds",
            "controller_search_seconds",
            "controller_feature_seconds",
            "controller_total_seconds",
        ]
        return {k: float(sum(getattr(r, k) for r in self.rows)) for k in keys}

    def to_dict(self) -> dict:
        """The ``bench`` JSON (DESIGN.md contract, extended)."""
        totals = self.totals()
        return {
            "benchmark": "lasa",
            "method": self.method,
            "complete": len(self.rows) == len(self.settings.get("shapes", self.rows)),
            "shapes": [asdict(r) for r in self.rows],
            "means": self.means(),
            "total_train_seconds": totals["train_seconds"],
            "total_verification_seconds": totals["verification_seconds"],
            "total_seconds_to_verified_policies": totals["train_seconds"]
            + totals["verification_seconds"],
            "totals": totals,
            "all_verified": all(r.verified for r in self.rows),
            "wall_seconds": self.wall_seconds,
            "settings": self.settings,
            "machine": self.machine,
        }

    def table(self) -> str:
        """The rows, means and total as a fixed-width text table."""

        def f(v, fmt):
            width = int(fmt.split(".")[0] or 0)
            return "-".rjust(width) if v is None else format(v, fmt)

        head = f"{'shape':<18} {'SEA mm2':>9} {'DTWD':>8} {'Vrmse':>7} {'train s':>8} {'verify s':>8} {'E it':>4} {'C it':>4} {'verified':>8} {'100k ms':>8}"
        lines = [f"method: {self.method}", head, "-" * len(head)]
        for r in self.rows:
            lines.append(
                f"{r.shape:<18} {f(r.sea_mm2, '9.1f')} {f(r.dtwd, '8.1f')} {f(r.vrmse, '7.2f')} {r.train_seconds:8.2f} {r.verification_seconds:8.2f} "
                f"{r.energy_iterations:4d} {r.controller_iterations:4d} {('yes' if r.verified else 'NO'):>8} {f(r.latency_ms_100k, '8.1f')}"
                + (f"  ERROR: {r.error}" if r.error else "")
            )
        m = self.means()
        lines.append("-" * len(head))
        lines.append(
            f"{'mean':<18} {f(m['sea_mm2'], '9.1f')} {f(m['dtwd'], '8.1f')} {f(m['vrmse'], '7.2f')} {f(m['train_seconds'], '8.2f')} {f(m['verification_seconds'], '8.2f')} "
            f"{f(m['energy_iterations'], '4.1f')} {f(m['controller_iterations'], '4.1f')} {m['n_verified']:>5d}/{m['n_shapes']:<2d} {f(m['latency_ms_100k'], '8.1f')}"
        )
        t = self.totals()
        lines.append(
            f"time to verified policies: {t['train_seconds'] + t['verification_seconds']:.2f} s "
            f"(learning {t['train_seconds']:.2f} s + verification {t['verification_seconds']:.2f} s; "
            f"whole run, with scoring and the pool: {self.wall_seconds:.1f} s)"
        )
        return "\n".join(lines)


def machine_info() -> dict:
    """CPU model (from ``lscpu``), core count, Python and torch versions."""
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def _check_shapes(shapes) -> list[str]:
    if shapes is None:
        return list(LASA_NAMES)
    if isinstance(shapes, str):
        shapes = [s for s in shapes.split(",") if s]
    shapes = [s[len("lasa:") :] if s.startswith("lasa:") else s for s in shapes]
    unknown = [s for s in shapes if s not in LASA_NAMES]
    if unknown:
        raise ConfigError(
            f"shapes: unknown LASA motion(s) {', '.join(unknown)}; valid: {', '.join(LASA_NAMES)}"
        )
    if not shapes:
        raise ConfigError("shapes: expected at least one LASA motion, got none")
    return list(shapes)


def _latency_ms(policy: torch.nn.Module, count: int = 100_000, repeats: int = 3) -> float:
    """Median wall time (ms) of one forward on ``count`` states spread over the workspace."""
    box = cast(torch.Tensor, policy.workspace).detach().to(torch.float64)
    dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), torch.float64)
    gen = torch.Generator().manual_seed(0)
    x = (
        box[0]
        + (box[1] - box[0]) * torch.rand(count, box.shape[1], generator=gen, dtype=torch.float64)
    ).to(dtype)
    times = []
    with torch.no_grad():
        policy(x[:1000])  # warm-up
        for _ in range(repeats):
            t0 = time.perf_counter()
            policy(x)
            times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def bench_shape(
    shape: str,
    method: str = "lsd-iqp",
    *,
    seed: int = 0,
    overrides: dict | None = None,
    save_dir: str | Path | None = None,
    latency: bool = True,
    dtw: bool = True,
    overwrite: bool = True,
) -> ShapeResult:
    """Train, time and score ``method`` on one LASA motion (one row of :func:`bench`).

    Parameters
    ----------
    shape : str
        A name in :data:`lsdtorch.LASA_NAMES`.
    method : {"lsd-iqp", "unconstrained", "seds", "clf-dm"}
    seed : int
        Seeds the fit (verification starts for the IQP methods, k-means++ for SEDS).
    overrides : dict, optional
        :class:`~lsdtorch.FitConfig` fields (IQP methods), :func:`fit_seds` or
        :func:`~lsdtorch.baselines.fit_clfdm` keywords.
    save_dir : path, optional
        Save the policy as ``save_dir/<shape>.pt`` (``torch.save``).
    latency : bool
        Also time one forward on 100,000 states (``latency_ms_100k``).
    dtw : bool
        Compute the DTW distance (the slowest metric).
    overwrite : bool
        ``False``: an existing ``save_dir/<shape>.pt`` is an
        :class:`~lsdtorch.exceptions.OutputError`, never replaced.

    Returns
    -------
    ShapeResult
    """
    shape = _check_shapes([shape])[0]
    demos = load_lasa(shape)
    policy, row = train_method(method, demos, seed=seed, overrides=overrides, name=shape)
    if policy is None:
        return row
    t0 = time.perf_counter()
    scores = _score(policy, demos, dtw)
    row.sea_mm2, row.dtwd, row.vrmse, row.sea_per_demo = (
        scores.sea,
        (scores.dtwd if dtw else None),
        scores.vrmse,
        scores.sea_per_demo,
    )
    row.score_seconds = time.perf_counter() - t0
    if not math.isfinite(row.sea_mm2):
        row.failures.append("non-finite reproduction")
    if latency:
        row.latency_ms_100k = _latency_ms(policy)
    if save_dir is not None:
        from ._files import save_torch

        save_torch(policy, Path(save_dir) / f"{shape}.pt", overwrite=overwrite)
    return row


def train_method(
    method: str,
    demos,
    *,
    seed: int = 0,
    overrides: dict | None = None,
    name: str = "",
):
    """Train ``method`` on any demonstrations as the benchmark does: ``(policy, row)``.

    The row (:class:`ShapeResult` named ``name``) holds the training time, the
    verification's verdict and time (lsd-iqp) and any error (``policy`` then ``None``);
    held-out and noisy comparisons (``benchmarks/generalisation.py --method``) train every
    method through it, so they follow the same protocol as ``lsdtorch bench``.
    """
    overrides = _check_overrides(method, overrides)
    row = ShapeResult(name)
    try:
        if method == "seds":
            return _run_seds(demos, row, seed, overrides), row
        if method == "clf-dm":
            return _run_clfdm(demos, row, seed, overrides), row
        return _run_iqp(demos, row, seed, overrides, stability=(method == "lsd-iqp")), row
    except LSDError as e:
        row.error = f"{type(e).__name__}: {e}"
        return None, row


def _score(policy, demos, dtw):
    from .check.metrics import score

    return score(policy, demos, dtw=dtw)


def _run_iqp(demos, row: ShapeResult, seed: int, overrides: dict, *, stability: bool):
    from .learn import FitConfig, fit

    plain = {} if stability else {"refinement.iterations": 0}  # the unconstrained peer: eq. 19 only
    config = FitConfig().with_overrides(
        {"seed": seed, **plain, **overrides, "verbose": False, "stability": stability}
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the row records the verdict and what failed
        result = fit(demos, config)
    e, c = result.energy, result.controller
    row.train_seconds = result.seconds
    row.energy_iterations, row.controller_iterations = e.iterations, c.iterations
    row.energy_constraints, row.controller_constraints = e.constraints, c.constraints
    for prefix, rep in (("energy", e), ("controller", c)):
        for kind in ("qp", "search", "feature", "total"):
            setattr(row, f"{prefix}_{kind}_seconds", getattr(rep, f"{kind}_seconds"))
    row.verified = bool(result.verified)
    row.verification_seconds = result.verification.seconds
    row.failures = list(result.verification.failures())
    if not result.stages_converged:
        row.failures.append(f"stage not converged: {e.message if not e.converged else c.message}")
    row.extra = {
        "energy_cuts_by_kind": dict(e.cuts_by_kind),
        "controller_cuts_by_kind": dict(c.cuts_by_kind),
        "base_descent_violations": result.verification.base_descent_violations,
        "rollouts_converged": f"{result.verification.converged}/{result.verification.rollouts}",
    }
    ref = result.refinement
    if ref is not None:  # refinement.iterations > 0: the refinement's share of train_seconds
        row.extra["refine"] = {
            "loss_before_mm2": ref.loss_before,
            "loss_after_mm2": ref.loss_after,
            "sea_plain_mm2": ref.sea_before,
            "sea_refined_mm2": ref.sea_refined,
            "kept": ref.kept,
            "iterations": ref.iterations,
            "accepted": ref.accepted,
            "energy_accepted": ref.energy_accepted,
            "loss_history_mm2": list(ref.history),
            "sea_checked_mm2": list(ref.sea_checked),
            "seconds": ref.total_seconds,
            "rollout_seconds": ref.rollout_seconds,
            "qp_seconds": ref.qp_seconds,
            "search_seconds": ref.search_seconds,
            "stage_seconds": ref.stage_seconds,
        }
    return result.policy


def _run_seds(demos, row: ShapeResult, seed: int, overrides: dict):
    from .baselines import fit_seds

    opts = {**SEDS_OPTIONS, **overrides}
    step = int(opts.pop("subsample"))
    t0 = time.perf_counter()
    model = fit_seds(
        [p[::step] for p in demos.positions],
        [v[::step] for v in demos.velocities],
        seed=seed,
        **opts,
    )
    row.train_seconds = time.perf_counter() - t0  # includes the subsampling (negligible)
    model.goal = demos.goal.to(model.goal)
    t0 = time.perf_counter()
    lam = model.max_symmetric_eigenvalue()
    row.verification_seconds = time.perf_counter() - t0
    row.verified = bool(lam < 0)
    if not row.verified:
        row.failures.append(f"max eigenvalue of A_k + A_k^T is {lam:.3g} >= 0")
    info = model.fit_info
    row.extra = {
        "max_symmetric_eigenvalue": lam,
        "seds_em_iterations": info.em_iterations,
        "seds_lbfgs_iterations": info.lbfgs_iterations,
        "seds_options": {**SEDS_OPTIONS, **overrides},
        "note": "SEDS has no IQP: energy/controller iterations are 0; verified = quadratic Lyapunov condition",
    }
    return model


def _run_clfdm(demos, row: ShapeResult, seed: int, overrides: dict):
    from .baselines import fit_clfdm

    opts = {**CLFDM_OPTIONS, **overrides}
    t0 = time.perf_counter()
    model = fit_clfdm(list(demos.positions), list(demos.velocities), seed=seed, **opts)
    row.train_seconds = time.perf_counter() - t0
    model.goal = demos.goal.to(model.goal)
    t0 = time.perf_counter()
    lam = model.lyapunov.min_eigenvalue()
    box = model.workspace + demos.goal
    pad = 0.5 * (box[1] - box[0])
    gen = torch.Generator().manual_seed(seed)
    x = (
        box[0]
        - pad
        + (box[1] - box[0] + 2 * pad)
        * torch.rand(10_000, box.shape[1], generator=gen, dtype=box.dtype)
    )
    with torch.no_grad():
        x = x[(x - model.goal).norm(dim=-1) > 1e-9 * float(model.lyapunov.pos_scale)]
        vdot = (model.energy_gradient(x) * model(x)).sum(-1)
    n_bad = int((vdot >= 0).sum())
    row.verification_seconds = time.perf_counter() - t0
    row.verified = bool(lam > 0 and n_bad == 0)
    if lam <= 0:
        row.failures.append(f"min eigenvalue of the WSAQF matrices is {lam:.3g} <= 0")
    if n_bad:
        row.failures.append(f"grad V . v >= 0 at {n_bad} of {len(x)} sampled states")
    info = model.fit_info
    row.extra = {
        "wsaqf_min_eigenvalue": lam,
        "clfdm_energy_iterations": info.energy_iterations,
        "clfdm_energy_loss": [info.energy_loss_init, info.energy_loss_final],
        "clfdm_descent_fraction": info.descent_fraction,
        "clfdm_energy_seconds": info.energy_seconds,
        "clfdm_regression_seconds": info.regression_seconds,
        "clfdm_em_iterations": info.em_iterations,
        "clfdm_options": opts,
        "note": "CLF-DM has no IQP: energy/controller iterations are 0; verified = WSAQF "
        "matrices positive definite and grad V . v < 0 on sampled states",
    }
    return model


def _check_overrides(method: str, overrides: dict | None) -> dict:
    """Validate the configuration overrides of ``method`` up front (a long run fails fast)."""
    if method not in METHODS:
        raise ConfigError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    overrides = dict(overrides or {})
    if method == "seds":
        valid = {*SEDS_OPTIONS, "em_max_iter", "margin"}
        unknown = set(overrides) - valid
        if unknown:
            raise ConfigError(
                f"overrides: unknown SEDS options {sorted(unknown)}; valid: {sorted(valid)}"
            )
        step = overrides.get("subsample", 1)
        if isinstance(step, bool) or not isinstance(step, int) or step < 1:
            raise ConfigError(f"subsample: expected a positive integer, got {step!r}")
        return overrides
    if method == "clf-dm":
        valid = {*CLFDM_OPTIONS, "w_bar", "margin", "speed", "speed_width", "em_max_iter"}
        unknown = set(overrides) - valid
        if unknown:
            raise ConfigError(
                f"overrides: unknown CLF-DM options {sorted(unknown)}; valid: {sorted(valid)}"
            )
        return overrides
    from .learn import FitConfig
    from .learn.config import field_name

    if "stability" in overrides:
        raise ConfigError(
            "overrides: 'stability' is set by the method (lsd-iqp or unconstrained), not by an override"
        )
    overrides = {field_name(k): v for k, v in overrides.items()}  # renamed fields: new names
    FitConfig().with_overrides({k: v for k, v in overrides.items() if k != "verbose"})
    return overrides


def _warm_up() -> None:
    """The refinement's compiled kernels, compiled (first use on a machine) or loaded from
    numba's cache before any timing: a one-time cost, not the fit's."""
    from .models import fused

    fused.warm_up()


def _worker(args: tuple) -> ShapeResult:
    shape, method, kwargs = args
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the row records the verdict and what failed
        return bench_shape(shape, method, **kwargs)


def bench(
    shapes=None,
    method: str = "lsd-iqp",
    *,
    jobs: int = 1,
    backend: str = "process",
    seed: int = 0,
    overrides: dict | None = None,
    save_dir: str | Path | None = None,
    latency: bool = True,
    dtw: bool = True,
    verbose: bool = True,
    threads: int | None = None,
    on_row=None,
    overwrite: bool = True,
) -> BenchResult:
    """Run ``method`` on LASA motions, score and time each, and collect the table.

    Parameters
    ----------
    shapes : list of str or str, optional
        Motion names (or one comma-separated string); default all 30.
    method : {"lsd-iqp", "unconstrained", "seds", "clf-dm"}
    jobs : int
        Motions trained at the same time (``spawn`` processes, or Ray tasks in flight).
        Each job gets ``threads`` torch threads, by default ``max(1, cpu_count // jobs)``,
        so ``jobs`` processes do not oversubscribe the cores.
    backend : {"process", "ray"}
        Where the motions are trained (:func:`lsdtorch._jobs.map_jobs`): local processes
        (``jobs=1``: this process), or Ray tasks (the optional ``ray`` extra; an
        initialised Ray is used as it is, else ``RAY_ADDRESS``'s cluster or a local
        instance).  The rows are the same either way; only the times differ.
    seed : int
    overrides : dict, optional
        Configuration overrides (see :func:`bench_shape`); the same for every motion.
    save_dir : path, optional
        Save each policy as ``save_dir/<Shape>.pt``.
    latency, dtw : bool
        See :func:`bench_shape`.
    verbose : bool
        A tqdm progress bar.
    threads : int, optional
        Torch threads per process (default above; with ``jobs=1`` the current setting).
    on_row : callable, optional
        Called with the :class:`BenchResult` so far after every finished motion (the
        CLI uses it to keep the JSON file current during a long run).
    overwrite : bool
        See :func:`bench_shape`.

    Returns
    -------
    BenchResult

    Examples
    --------
    >>> result = bench(["Line"], verbose=False)   # doctest: +SKIP
    >>> print(result.table())                     # doctest: +SKIP
    """
    overrides = _check_overrides(method, overrides)
    names = _check_shapes(shapes)
    from ._jobs import check_backend, check_jobs, map_jobs

    check_backend(backend)
    jobs = min(check_jobs(jobs), len(names))
    if threads is None:
        threads = torch.get_num_threads() if jobs == 1 else max(1, (os.cpu_count() or 1) // jobs)
    kwargs: dict[str, Any] = {
        "seed": seed,
        "overrides": overrides,
        "save_dir": save_dir,
        "latency": latency,
        "dtw": dtw,
        "overwrite": overwrite,
    }
    from ._progress import progress

    bar = progress(len(names), f"bench {method}", verbose, unit="motion", leave=True)
    rows: dict[str, ShapeResult] = {}
    settings = {
        "seed": seed,
        "jobs": jobs,
        "backend": backend,
        "threads_per_job": threads,
        "overrides": dict(overrides or {}),
        "latency": latency,
        "dtw": dtw,
        "shapes": names,
        "config": _method_config(method, seed, overrides),
    }
    machine = machine_info()
    t0 = time.perf_counter()

    def done(row: ShapeResult) -> None:
        rows[row.shape] = row
        bar.set_postfix_str(
            f"{row.shape}: SEA {row.sea_mm2 if row.sea_mm2 is None else round(row.sea_mm2, 1)}, {'verified' if row.verified else 'NOT verified'}"
        )
        bar.update()
        if on_row is not None:
            on_row(
                BenchResult(
                    method,
                    [rows[n] for n in names if n in rows],
                    time.perf_counter() - t0,
                    settings,
                    machine,
                )
            )

    try:
        work = [(name, method, kwargs) for name in names]
        for _, row in map_jobs(
            _worker, work, backend=backend, jobs=jobs, threads=threads, setup=_warm_up
        ):
            done(row)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    return BenchResult(method, [rows[n] for n in names], wall, settings, machine)


def _method_config(method: str, seed: int, overrides: dict | None) -> dict:
    overrides = dict(overrides or {})
    if method == "seds":
        return {**SEDS_OPTIONS, **overrides, "seed": seed}
    if method == "clf-dm":
        return {**CLFDM_OPTIONS, **overrides, "seed": seed}
    from .learn import FitConfig

    try:
        cfg = FitConfig().with_overrides(
            {"seed": seed, **overrides, "verbose": False, "stability": method == "lsd-iqp"}
        )
    except (TypeError, LSDError):
        return overrides
    return cfg.to_dict()


def per_shape_fields() -> tuple[str, ...]:
    """The per-shape fields the DESIGN.md ``bench`` contract requires."""
    return _PER_SHAPE_FIELDS
