"""``FitConfig``: every choice of a fit, with defaults that serve the LASA benchmark."""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from .._validation import check_bool, check_choice, check_fraction, check_positive
from ..check.grid import SEARCHES
from ..exceptions import ConfigError
from ..models.controller import STRUCTURES

AXES = ("principal", "data")
CENTERS = ("auto", "grid", "data")
CERTIFICATES = ("auto", "cells", "near")

__all__ = [
    "CENTERS",
    "CERTIFICATES",
    "PARTNERS",
    "RENAMED",
    "FitConfig",
    "centers_per_axis",
    "field_name",
    "resolve_centers",
]

PARTNERS = ("auto", "demos", "goal")


def centers_per_axis(n: int, requested: int | None = None, stage: str = "controller") -> int:
    """RBF centres per axis: ``requested``, or by the dimension and stage when ``None`` (see :class:`FitConfig`)."""
    if requested is not None:
        return requested
    if stage == "energy" and n <= 2:
        return 12
    return {1: 10, 2: 10, 3: 6, 4: 4}.get(n, 3)


def resolve_centers(centers: str, n: int) -> str:
    """``"grid"`` or ``"data"`` for a ``centers`` setting; ``"auto"`` is ``"grid"`` for
    ``n <= 2`` and ``"data"`` beyond (see :class:`FitConfig`)."""
    check_choice(centers, "centers", CENTERS)
    if centers != "auto":
        return centers
    return "grid" if n <= 2 else "data"


@dataclass
class FitConfig:
    """All the choices of a fit, with defaults that serve the LASA benchmark.

    Lengths are in data units unless they are fractions.

    Attributes
    ----------
    eps : float or None
        Grid spacing of the violation searches (Algorithms 2 and 3).  ``None``: the
        longest side of the workspace / 30.
    padding : float
        The workspace is the demonstrations' bounding box grown by this fraction of its
        size on every side.
    guard : float
        The constraints hold on the workspace grown by a further ``guard`` fraction
        per side, so the guarantee reaches past where the objective looks.
    centers : {"auto", "grid", "data"}
        Where the RBF centres of both stages sit.  ``"grid"``: a regular grid over the
        workspace (``energy_centers`` / ``controller_centers`` per axis, ``K^n`` in
        all).  ``"data"``: along and around the demonstrations
        (:mod:`lsdtorch.models.centers`: farthest-point samples of the demonstration
        points at ``center_spacing``, a margin shell of ``center_shell`` layers off
        them, widths from the local spacing), so their number grows with the data,
        not with ``K^n``; the objective points (eqs. 11 and 16) are then sampled along
        and around the demonstrations too.  ``"auto"``: ``"grid"`` for ``n <= 2``,
        ``"data"`` beyond.
    center_spacing : float or None
        ``centers="data"``: the distance between neighbouring centres as a fraction of
        the workspace's longest side (the controller's centres at the same spacing).
        ``None``: by the dimension, ``0.1`` for ``n = 3`` and ``0.2`` beyond.
    center_shell : int
        ``centers="data"``: layers of the margin shell (``0``: none).
    energy_cap : float or None
        ``centers="data"``: every energy RBF weight is kept within
        ``|w_i| <= energy_cap * s_i * w_0`` (``s_i``: its width), linear rows of the
        stage-1 QP from the first solve on, so the bowl dominates ``V`` wherever few RBFs
        reach and the near-centre certificate stays cheap beyond 2-D.  ``None``: by
        the dimension, off for ``n <= 2``, ``0.05`` beyond (the recorded 3-D drawer
        demonstrations: 2 energy iterations and 2.3 M evaluations with it, 34 and 12.6 M
        without, the same SEA within 3%); ``inf``: off.
    certificate : {"auto", "cells", "near"}
        How the adaptive search and the verification bracket the critical points of
        ``V`` (``docs/method.md``).  ``"cells"``: cubes covering the region and the ball
        of :meth:`~lsdtorch.models.Energy.bowl_radius`, split ``2^n`` ways.
        ``"near"``: one box bisected along its longest side, each box first tested by
        the bowl bound (:func:`~lsdtorch.check.near.bowl_slope`: far from the centres
        ``z . grad V > 0`` is proven from bounds on every RBF's gradient), so the work
        goes only to the boxes near the centres and the goal, streamed in chunks within
        the memory budget (:mod:`lsdtorch.check.near`).  ``"auto"``: ``"near"`` with
        ``centers="data"``, else ``"cells"``.
    energy_centers, controller_centers : int or None
        ``centers="grid"``: RBF centres per axis (a regular grid over the workspace).  ``None``: by the
        dimension ``n``, 10 for ``n <= 2`` (12 for the energy), 6 for ``n = 3``, 4 for
        ``n = 4``, 3 beyond (about 100-250 centres in all).
    energy_band : float
        The energy also gets RBFs on the twice finer grid (half the width) at the nodes
        within ``energy_band`` coarse spacings of a demonstration point; ``0``: none.
    energy_width, controller_width : float
        RBF standard deviation in units of the centre spacing.
    controller_structure : {"diagonal", "full"}
        How the controller weights act on the basis gradients (see :class:`Controller`).
    alpha, beta : float
        Energy objective: ``alpha J^lp + (1 - alpha) J^ld`` (eq. 14) with the position
        term's target slope ``beta`` (eq. 12).
    alpha_c : float
        Controller objective: ``alpha_c J^cp + (1 - alpha_c) J^cd`` (eq. 19).
    energy_margin : float
        A cut asks ``V(node) - V(partner) >= energy_margin * step`` (a minimum slope).
    hessian_margin : float
        The Hessian of ``V`` at the goal is kept ``>= hessian_margin / L`` (L: the
        longest side of the workspace), so the goal is a strict minimum.
    descent_margin : float
        Eq. (5) with a margin: the controller must satisfy
        ``grad V . f <= -sigma ||grad V|| min(||grad V||, g_cap)`` with ``g_cap`` the
        median ``||grad V||`` on the demonstrations and ``sigma = descent_margin *
        (median demo speed) / g_cap``.  The speed it asks along ``-grad V / ||grad V||``
        is ``sigma ||grad V||``, capped at ``descent_margin * (median demo speed)``: where
        ``V`` is steep (a motion that starts at rest on a hill of ``V``) the margin does not
        push the flow off the demonstration.
    descent_floor : float
        The fitted policy's ``min_descent_speed`` (:class:`StablePolicy`) as a fraction
        of the median demonstration speed: its runtime projection keeps at least that
        speed along ``-grad V / ||grad V||`` (ramping to 0 at the goal), so no flow crawls
        where ``V`` is nearly flat.  ``0``: off (only the ``descent_margin`` descent).
    approach_time : float
        Off the demonstrations the controller's target (eq. 16) moves towards the
        nearest demonstration point no slower than covering the distance in
        ``approach_time`` times the demonstrations' duration (eq. 16 alone uses that
        point's speed, which vanishes near the goal).
    energy_ridge, controller_ridge : float
        Tikhonov weight on each stage's QP variables, relative to the median diagonal
        of its ``P`` (so it is scale-free): the energy's keeps the RBFs with little data
        support near zero (a smooth ``V`` whose certificate is cheap), the controller's
        only regularises PIQP.
    grid_subdivision : int
        After the grid is clean, the loop also checks a grid ``grid_subdivision`` times
        finer and the local minima of ``V`` found by Newton descent between the nodes
        (``grid_refine`` until 24 Dec 2026: still accepted, with a ``DeprecationWarning``).
    max_iter : int
        Cap on the QP solves per stage.
    partners : {"auto", "demos", "goal"}
        Which neighbour an energy cut asks to be lower than a spurious minimum.
        ``"demos"``: the neighbour down the *demonstration potential*
        ``U(x) = s(p) + 0.5 ||x - p||`` (``p``: the nearest demonstration point, ``s``:
        its arc length still to go), so the cuts agree with the demonstrated flow (a
        motion that starts near the goal and loops away keeps its loop).  ``"goal"``:
        one step towards the goal along an axis, which the bowl ``||x||^2`` satisfies,
        so the accumulated QP is feasible whatever the data; a QP that the
        ``"demos"`` cuts make infeasible falls back to these (:attr:`Cuts.fallback`).
        ``"auto"``: ``"demos"`` with the grid search, ``"goal"`` with the adaptive one
        (whose slope floor settles more reliably with them).  Obstacles always use hop
        counts round them (``docs/obstacles.md``).
    search : {"auto", "grid", "adaptive"}
        How violations are searched (``docs/method.md``, "Searching without the full
        grid").  ``"grid"``: the paper's full ``eps``-grid (Algorithms 2 and 3), then
        the ``grid_subdivision``-times finer grid, then the cell certificate between the nodes.
        ``"adaptive"``: no full grid -- the energy's critical points are bracketed by
        the Lipschitz cell certificate started on cells ``2**coarse`` times coarser
        than ``eps`` and refined only where ``grad V`` is small, and the controller's
        descent is checked at a budget of grid nodes, the demonstrations and random
        states.  ``"auto"``: ``"grid"`` for ``n <= 2`` (or with obstacles),
        ``"adaptive"`` beyond.
    coarse : int
        Adaptive search: the first cells are ``2**coarse * eps`` wide (and refined
        ``coarse`` more times, down to the grid search's finest cells).
    point_budget : int
        The most objective points (eqs. 11 and 16: grid nodes in the workspace) and,
        in the adaptive search, controller check points per set; a grid whose nodes
        would exceed it is made coarser.  In 2-D at the default ``eps`` it never binds.
    max_cuts : int
        Descent rows (eq. 5) added per controller iteration: the most violated ones
        (relative to their margin) when more break it.  Keeps the QP to the rows that bind.
    verify_subdivision : int
        The independent verification grid is ``verify_subdivision`` times finer than
        ``eps`` (``verify_refine`` until 24 Dec 2026, still accepted with a warning).
        "refine" now names only the trajectory refinement (``refine``, ``refine_*``).
    verify_starts : int
        Rollouts from random starts in the constraint region for the verification.
    verify_search : {"auto", "grid", "adaptive"}
        The verification's search (:func:`~lsdtorch.verify_policy`); ``"auto"``: the
        one the fit used.
    seed : int
        Seeds the verification's random starts.
    verbose : bool
        Progress bars on stderr while fitting, shown only when stderr is a terminal (or
        in a notebook); default ``False``: a library call prints nothing (the
        ``lsdtorch`` command line turns them on unless ``--quiet``).
    stability : bool
        ``False`` drops every stability constraint and the runtime projection: the
        same bases and objectives fitted by one unconstrained QP.  This is the
        *unconstrained baseline* (accuracy and time reference), never a policy to run
        on a robot; its verification is still run and reported.
    obstacle_margin : float
        With obstacles: eq. (6) is asked as ``grad V . N <= -obstacle_margin`` and
        eq. (7) as ``f . N >= obstacle_margin * (median demo speed)`` at every boundary
        sample (``N``: outward normal, into the feasible states; see
        ``docs/obstacles.md`` for the sign of eq. 6).
    axes : {"principal", "data"}
        Axes of the canonical frame the fit runs in (:mod:`lsdtorch.learn.frame`): the
        principal axes of the demonstrations (the same fit whatever the data's
        orientation) or the data's own axes.  Either way the frame centres the goal and
        scales lengths by the data and times by the demonstrations' duration.
    rate : float
        ``gamma`` of the policy's rate ``dV/dt <= -gamma V`` (:class:`~lsdtorch.models.DescentLaw`),
        per median demonstration duration; 0 turns it off.  Gentle by default: a
        demonstration starts at rest, and a rate it does not show itself would pull the
        flow off it.  :func:`~lsdtorch.stabilize` around a fitted policy asks at least
        :data:`~lsdtorch.models.stabilize.STABILIZE_RATE` of any other base.
    speed_bound : float
        The policy's speed bound, in units of the fastest demonstrated speed (the rate
        never asks more along ``-grad V``).
    memory_budget : float or None
        GB one allocation of the fit (grids, cells, features) may take; a configuration
        that needs more is refused up front with a :class:`~lsdtorch.exceptions.ConfigError`
        saying what would fit.  ``None``: ``LSDTORCH_MEMORY_BUDGET`` (GB) if set, else
        half the machine's memory (``docs/robustness.md``).
    barrier_step : float or None
        With obstacles: the largest RK4 step (Euler: twice it) for which the policy's
        runtime barrier guarantees that no rollout enters an obstacle
        (:class:`~lsdtorch.obstacles.ObstacleBarrier`).  ``None``: twice
        the median demonstration time step.
    refine : int
        Trajectory-level refinement (:mod:`lsdtorch.learn.refine`): SQP iterations on the
        controller weights against the swept error area of differentiable coarse-grid
        rollouts, ``f(0) = 0`` and every stage-2 row kept.  ``0``: off (the plain fit).
        ``20`` with ``refine_energy=1``: LASA mean SEA 121.9 -> 76.7 mm², 1.6 s of
        learning a motion on one core (the rollouts and gradients compiled,
        :mod:`lsdtorch.models.fused`); ``30``: 75.4 mm², 2.4 s (the path moves with
        rounding from version to version; ``docs/benchmarks.md``).  A refined policy
        that fails the verification gives way to the plain fit when that one passes.
    refine_energy : int
        Energy steps of the refinement (before the controller's): QPs on the
        trajectory loss under the stage-1 cut set, with the stage-1 search re-run after
        each, then stage 2 re-solved.  ``0``: off.
    refine_stride : int
        The refinement's rollouts use every ``refine_stride``-th demonstration point
        (the time grid coarsened by that factor; Heun steps on it).
    refine_folds : int
        The refinement's length (its energy steps and how many of its ``refine``
        iterations) is chosen on held-out demonstrations: dealt into this many folds,
        the refinement run on the others' loss and scored on each fold's own
        (:func:`~lsdtorch.learn.refine.held_out_schedule`), the length with the lowest
        mean held-out SEA kept if it lowers it on every fold, else the plain fit; then
        the refinement runs on all demonstrations for that long.  It costs
        ``refine_folds`` refinements on part of the data.  ``0``: no selection, the
        refinement as configured (it fits the demonstrations it sees; on new starts it
        can do worse than the plain fit).
    """

    eps: float | None = None
    padding: float = 0.2
    guard: float = 0.25
    energy_centers: int | None = None
    energy_width: float = 1.0
    energy_band: float = 0.0
    controller_centers: int | None = None
    controller_width: float = 1.0
    controller_structure: str = "diagonal"
    alpha: float = 0.1
    beta: float = 1.0
    alpha_c: float = 0.1
    energy_margin: float = 0.05
    hessian_margin: float = 0.05
    descent_margin: float = 0.05
    descent_floor: float = 0.1
    approach_time: float = 0.1
    energy_ridge: float = 0.05
    controller_ridge: float = 3e-5
    grid_subdivision: int = 2
    max_iter: int = 50
    partners: str = "auto"
    search: str = "auto"
    coarse: int = 2
    point_budget: int = 20000
    max_cuts: int = 1000
    verify_subdivision: int = 4
    verify_starts: int = 256
    verify_search: str = "auto"
    seed: int = 0
    verbose: bool = False
    stability: bool = True
    obstacle_margin: float = 0.05
    axes: str = "principal"
    rate: float = 0.5
    speed_bound: float = 2.0
    barrier_step: float | None = None
    memory_budget: float | None = None
    refine: int = 0
    refine_energy: int = 0
    refine_stride: int = 16
    refine_folds: int = 2
    centers: str = "auto"
    center_spacing: float | None = None
    center_shell: int = 1
    certificate: str = "auto"
    energy_cap: float | None = None

    def __post_init__(self) -> None:
        if self.eps is not None:
            check_positive(self.eps, "eps")
        for name in (
            "padding",
            "guard",
            "energy_ridge",
            "controller_ridge",
            "descent_floor",
            "energy_band",
            "rate",
        ):
            check_positive(getattr(self, name), name, allow_zero=True)
        for name in (
            "energy_width",
            "controller_width",
            "beta",
            "approach_time",
            "energy_margin",
            "hessian_margin",
            "descent_margin",
            "obstacle_margin",
            "speed_bound",
        ):
            check_positive(getattr(self, name), name)
        if self.barrier_step is not None:
            check_positive(self.barrier_step, "barrier_step")
        if self.memory_budget is not None:
            check_positive(self.memory_budget, "memory_budget")
        for name in ("energy_centers", "controller_centers"):
            if getattr(self, name) is not None:
                check_positive(getattr(self, name), name, integer=True)
        for name in (
            "grid_subdivision",
            "max_iter",
            "verify_subdivision",
            "point_budget",
            "max_cuts",
        ):
            check_positive(getattr(self, name), name, integer=True)
        for name in ("coarse", "refine", "refine_energy"):
            check_positive(getattr(self, name), name, integer=True, allow_zero=True)
        check_positive(self.refine_stride, "refine_stride", integer=True)
        check_positive(self.refine_folds, "refine_folds", integer=True, allow_zero=True)
        if self.refine_folds == 1:
            raise ConfigError(
                "refine_folds: expected 0 (no held-out selection) or at least 2 folds, got 1"
            )
        check_choice(self.search, "search", SEARCHES)
        check_choice(self.centers, "centers", CENTERS)
        check_choice(self.certificate, "certificate", CERTIFICATES)
        if self.center_spacing is not None:
            check_fraction(self.center_spacing, "center_spacing", open_low=True)
        check_positive(self.center_shell, "center_shell", integer=True, allow_zero=True)
        if self.energy_cap is not None and self.energy_cap != math.inf:
            check_positive(self.energy_cap, "energy_cap")
        check_choice(self.partners, "partners", PARTNERS)
        check_choice(self.verify_search, "verify_search", SEARCHES)
        check_positive(self.verify_starts, "verify_starts", integer=True, allow_zero=True)
        check_fraction(self.alpha, "alpha")
        check_fraction(self.alpha_c, "alpha_c")
        check_choice(self.controller_structure, "controller_structure", STRUCTURES)
        check_choice(self.axes, "axes", AXES)
        for name in ("verbose", "stability"):
            check_bool(getattr(self, name), name)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ConfigError(f"seed: expected an integer, got {self.seed!r}")

    def resolved_centers(self, n: int) -> str:
        """``"grid"`` or ``"data"``: :attr:`centers` for states of dimension ``n``."""
        return resolve_centers(self.centers, n)

    def resolved_certificate(self, n: int) -> str:
        """``"cells"`` or ``"near"``: :attr:`certificate` for states of dimension ``n``."""
        if self.certificate != "auto":
            return self.certificate
        return "near" if self.resolved_centers(n) == "data" else "cells"

    def resolved_energy_cap(self, n: int) -> float | None:
        """:attr:`energy_cap` for states of dimension ``n`` (``None``: off)."""
        cap = self.energy_cap
        if cap is None:
            cap = math.inf if n <= 2 else 0.05
        return None if math.isinf(cap) else cap

    def spacing(self, n: int) -> float:
        """``centers="data"``: the centre spacing as a fraction of the workspace's longest side."""
        if self.center_spacing is not None:
            return self.center_spacing
        return 0.1 if n <= 3 else 0.2

    def to_dict(self) -> dict:
        """Plain dict (for reports and saved files)."""
        return asdict(self)

    def with_overrides(self, overrides: Mapping[str, Any]) -> FitConfig:
        """A copy with the fields of ``overrides`` replaced: the one override path of
        ``fit(**overrides)``, ``lsdtorch train/bench --set NAME=VALUE`` and the bench.

        Names are checked (:func:`field_name`: an unknown one is a
        :class:`~lsdtorch.exceptions.ConfigError` listing the valid ones, a renamed one
        is accepted with a ``DeprecationWarning``) and values by the constructor.
        """
        changes = {field_name(k, stacklevel=3): v for k, v in overrides.items()}
        return FitConfig(**{**self.to_dict(), **changes})

    @property
    def grid_refine(self) -> int:
        """Deprecated name of :attr:`grid_subdivision`."""
        _warn_renamed("grid_refine", 3)
        return self.grid_subdivision

    @property
    def verify_refine(self) -> int:
        """Deprecated name of :attr:`verify_subdivision`."""
        _warn_renamed("verify_refine", 3)
        return self.verify_subdivision


#: Fields renamed on 24 Dec 2026 (old -> new): the old names are accepted, with a
#: ``DeprecationWarning``, until the next release.
RENAMED = {"grid_refine": "grid_subdivision", "verify_refine": "verify_subdivision"}


def _warn_renamed(old: str, stacklevel: int) -> None:
    warnings.warn(
        f"FitConfig: {old!r} is now {RENAMED[old]!r} ('refine' names only the trajectory "
        f"refinement); the old name goes in the next release",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def field_name(name: str, *, stacklevel: int = 2) -> str:
    """A :class:`FitConfig` field's name from a user's ``name``: itself, or the new name
    of a renamed field (:data:`RENAMED`, with a ``DeprecationWarning``); an unknown name
    is a :class:`~lsdtorch.exceptions.ConfigError` listing the valid ones."""
    if name in RENAMED:
        _warn_renamed(name, stacklevel + 1)
        return RENAMED[name]
    if name not in FitConfig.__dataclass_fields__:
        raise ConfigError(
            f"overrides: unknown FitConfig field {name!r}; valid: "
            f"{', '.join(sorted(FitConfig.__dataclass_fields__))}"
        )
    return name


def _init_with_renamed(init):
    """The dataclass ``__init__``, taking the renamed fields' old names too."""

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        for old, new in RENAMED.items():
            if old in kwargs:
                if new in kwargs:
                    raise ConfigError(f"{old}: expected either {old!r} or {new!r}, got both")
                _warn_renamed(old, 3)
                kwargs[new] = kwargs.pop(old)
        init(self, *args, **kwargs)

    return __init__


FitConfig.__init__ = _init_with_renamed(FitConfig.__init__)  # type: ignore[method-assign]
