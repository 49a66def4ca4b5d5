"""``FitConfig``: every choice of a fit, in sections, with defaults that serve the LASA benchmark.

A fit's choices come in frozen sections, one per concern, each read only by the part of the
fit it concerns:

========================  ==================================================================
``grid``                  where the constraints hold and how violations are searched
``bases``                 where the RBF centres of both stages sit
``energy``                stage 1: ``V``'s basis, objective and constraints (eqs. 10-14)
``controller``            stage 2: the controller's basis, objective and descent (eqs. 15-19)
``law``                   the fitted policy's runtime descent law (rate, floor, speed bound)
``verification``          the independent check of the fitted policy
``refinement``            the trajectory-level refinement (on in the plane without obstacles)
========================  ==================================================================

plus a few choices of the whole fit (``axes``, ``stability``, ``obstacle_margin``,
``max_iter``, ``seed``, ``verbose``, ``memory_budget``).  A setting is named
``section.key`` everywhere: ``FitConfig().with_overrides({"grid.eps": 2.0})``,
``fit(demos, grid={"eps": 2.0})`` and ``lsdtorch train ... --set grid.eps=2.0`` are the
same override.  The flat names of earlier releases (``eps``, ``refine``, ...,
:data:`RENAMED`) still work for one release, with a ``DeprecationWarning``.

Lengths are in data units unless they are fractions.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

from .._validation import check_bool, check_choice, check_fraction, check_positive
from ..check.grid import SEARCHES
from ..exceptions import ConfigError
from ..models.controller import STRUCTURES

AXES = ("principal", "data")
CENTERS = ("auto", "grid", "data")
CERTIFICATES = ("auto", "cells", "near")
PARTNERS = ("auto", "demos", "goal")

__all__ = [
    "CENTERS",
    "CERTIFICATES",
    "PARTNERS",
    "RENAMED",
    "SECTIONS",
    "BasesConfig",
    "ControllerConfig",
    "EnergyConfig",
    "FitConfig",
    "GridConfig",
    "LawConfig",
    "RefinementConfig",
    "VerificationConfig",
    "centers_per_axis",
    "field_name",
    "resolve_centers",
]


def centers_per_axis(n: int, requested: int | None = None, stage: str = "controller") -> int:
    """RBF centres per axis: ``requested``, or by the dimension and stage when ``None``
    (``EnergyConfig.centers`` / ``ControllerConfig.centers``)."""
    if requested is not None:
        return requested
    if stage == "energy" and n <= 2:
        return 12
    return {1: 10, 2: 10, 3: 6, 4: 4}.get(n, 3)


def resolve_centers(centers: str, n: int) -> str:
    """``"grid"`` or ``"data"`` for a ``bases.placement`` setting; ``"auto"`` is ``"grid"``
    for ``n <= 2`` and ``"data"`` beyond (:class:`BasesConfig`)."""
    check_choice(centers, "bases.placement", CENTERS)
    if centers != "auto":
        return centers
    return "grid" if n <= 2 else "data"


class _Section:
    """A frozen section of :class:`FitConfig`: its values are checked at construction,
    and each message names the setting as ``section.key``."""

    NAME: ClassVar[str]

    def _positive(self, *names: str, **kw) -> None:
        for k in names:
            v = getattr(self, k)
            if v is not None:
                check_positive(v, f"{self.NAME}.{k}", **kw)

    def _choice(self, k: str, choices) -> None:
        check_choice(getattr(self, k), f"{self.NAME}.{k}", choices)

    def _fraction(self, k: str, **kw) -> None:
        check_fraction(getattr(self, k), f"{self.NAME}.{k}", **kw)


@dataclass(frozen=True)
class GridConfig(_Section):
    """Where the constraints hold and how violations are searched (Algorithms 2 and 3).

    Attributes
    ----------
    eps : float or None
        Grid spacing of the violation searches, in data units.  ``None``: the longest
        side of the workspace / 30.
    padding : float
        The workspace is the demonstrations' bounding box grown by this fraction of its
        size on every side.
    guard : float
        The constraints hold on the workspace grown by a further ``guard`` fraction per
        side, so the guarantee reaches past where the objective looks.
    search : {"auto", "grid", "adaptive"}
        How violations are searched (``docs/method.md``, "Searching without the full
        grid").  ``"grid"``: the paper's full ``eps``-grid, then the
        ``subdivision``-times finer grid, then the cell certificate between the nodes.
        ``"adaptive"``: no full grid -- the energy's critical points are bracketed by the
        Lipschitz cell certificate started on cells ``2**coarse`` times coarser than
        ``eps`` and refined only where ``grad V`` is small, and the controller's descent
        is checked at a budget of grid nodes, the demonstrations and random states.
        ``"auto"``: ``"grid"`` for ``n <= 2`` (or with obstacles), ``"adaptive"`` beyond.
    coarse : int
        Adaptive search: the first cells are ``2**coarse * eps`` wide (and refined
        ``coarse`` more times, down to the grid search's finest cells).
    subdivision : int
        After the grid is clean, the loop also checks a grid ``subdivision`` times finer
        and the local minima of ``V`` found by Newton descent between the nodes.
    point_budget : int
        The most objective points (eqs. 11 and 16: grid nodes in the workspace) and, in
        the adaptive search, controller check points per set; a grid whose nodes would
        exceed it is made coarser.  In 2-D at the default ``eps`` it never binds.
    certificate : {"auto", "cells", "near"}
        How the adaptive search and the verification bracket the critical points of ``V``
        (``docs/method.md``).  ``"cells"``: cubes covering the region and the ball of
        :meth:`~lsdtorch.models.Energy.bowl_radius`, split ``2^n`` ways.  ``"near"``: one
        box bisected along its longest side, each box first tested by the bowl bound
        (:func:`~lsdtorch.check.near.bowl_slope`), so the work goes only to the boxes near
        the centres and the goal (:mod:`lsdtorch.check.near`).  ``"auto"``: ``"near"``
        with centres along the data (``bases.placement``), else ``"cells"``.
    """

    NAME: ClassVar[str] = "grid"
    eps: float | None = None
    padding: float = 0.2
    guard: float = 0.25
    search: str = "auto"
    coarse: int = 2
    subdivision: int = 2
    point_budget: int = 20000
    certificate: str = "auto"

    def __post_init__(self) -> None:
        self._positive("eps")
        self._positive("padding", "guard", allow_zero=True)
        self._positive("coarse", integer=True, allow_zero=True)
        self._positive("subdivision", "point_budget", integer=True)
        self._choice("search", SEARCHES)
        self._choice("certificate", CERTIFICATES)


@dataclass(frozen=True)
class BasesConfig(_Section):
    """Where the RBF centres of both stages sit.

    Attributes
    ----------
    placement : {"auto", "grid", "data"}
        ``"grid"``: a regular grid over the workspace (``energy.centers`` /
        ``controller.centers`` per axis, ``K^n`` in all).  ``"data"``: along and around the
        demonstrations (:mod:`lsdtorch.models.centers`: farthest-point samples of the
        demonstration points at ``spacing``, a margin shell of ``shell`` layers off them,
        widths from the local spacing), so their number grows with the data, not with
        ``K^n``; the objective points (eqs. 11 and 16) are then sampled along and around
        the demonstrations too.  ``"auto"``: ``"grid"`` for ``n <= 2``, ``"data"`` beyond.
    spacing : float or None
        ``placement="data"``: the distance between neighbouring centres as a fraction of
        the workspace's longest side (the controller's centres at the same spacing).
        ``None``: by the dimension, ``0.1`` for ``n <= 3`` and ``0.2`` beyond.
    shell : int
        ``placement="data"``: layers of the margin shell (``0``: none).
    """

    NAME: ClassVar[str] = "bases"
    placement: str = "auto"
    spacing: float | None = None
    shell: int = 1

    def __post_init__(self) -> None:
        self._choice("placement", CENTERS)
        if self.spacing is not None:
            self._fraction("spacing", open_low=True)
        self._positive("shell", integer=True, allow_zero=True)

    def resolved(self, n: int) -> str:
        """``"grid"`` or ``"data"``: :attr:`placement` for states of dimension ``n``."""
        return resolve_centers(self.placement, n)

    def spacing_for(self, n: int) -> float:
        """``placement="data"``: the centre spacing as a fraction of the workspace's longest side."""
        if self.spacing is not None:
            return self.spacing
        return 0.1 if n <= 3 else 0.2


@dataclass(frozen=True)
class EnergyConfig(_Section):
    """Stage 1, the energy ``V`` (eqs. 10-14).

    Attributes
    ----------
    centers : int or None
        ``bases.placement="grid"``: RBF centres per axis.  ``None``: 12 for ``n <= 2``,
        6 for ``n = 3``, 4 for ``n = 4``, 3 beyond.
    width : float
        RBF standard deviation in units of the centre spacing.
    band : float
        The energy also gets RBFs on the twice finer grid (half the width) at the nodes
        within ``band`` coarse spacings of a demonstration point; ``0``: none.
    alpha, beta : float
        The objective ``alpha J^lp + (1 - alpha) J^ld`` (eq. 14) with the position term's
        target slope ``beta`` (eq. 12).
    margin : float
        A cut asks ``V(node) - V(partner) >= margin * step`` (a minimum slope).
    hessian_margin : float
        The Hessian of ``V`` at the goal is kept ``>= hessian_margin / L`` (L: the longest
        side of the workspace), so the goal is a strict minimum.
    ridge : float
        Tikhonov weight on the QP variables, relative to the median diagonal of ``P`` (so
        it is scale-free): it keeps the RBFs with little data support near zero (a smooth
        ``V`` whose certificate is cheap).
    flow : float or None
        Weight of the flow term ``J^lf`` (not in the paper), relative to ``J^ld``'s: at
        the objective points around the demonstrations, ``V`` falls along the nearest
        demonstration's direction, so that a start beside them follows them
        (:func:`lsdtorch.learn.energy_stage.flow_rows`).  ``0``: the paper's objective
        (eq. 14).  ``None``: by the dimension, ``1`` for ``n <= 2`` (LASA-30 with one
        demonstration held out: 0.83x the held-out SEA of ``flow=0``,
        ``docs/benchmarks.md``), ``0`` beyond (the recorded 3-D drawer demonstrations:
        with ``1`` the near-centre certificate passes its work budget, with ``0.3`` the
        learning takes 5x as long for the same held-out path distance).
    flow_radius : float
        The flow term's reach: each objective point's weight is
        ``exp(-d^2 / (2 r^2))``, ``d`` its distance to the nearest demonstration point
        and ``r`` this fraction of the workspace's longest side.
    cap : float or None
        ``bases.placement="data"``: every RBF weight is kept within
        ``|w_i| <= cap * s_i * w_0`` (``s_i``: its width), linear rows of the QP from the
        first solve on, so the bowl dominates ``V`` wherever few RBFs reach and the
        near-centre certificate stays cheap beyond 2-D.  ``None``: by the dimension, off
        for ``n <= 2``, ``0.05`` beyond (the recorded 3-D drawer demonstrations: 2 energy
        iterations and 2.3 M evaluations with it, 34 and 12.6 M without, the same SEA
        within 3%); ``inf``: off.
    partners : {"auto", "demos", "goal"}
        Which neighbour a cut asks to be lower than a spurious minimum.  ``"demos"``: the
        neighbour down the *demonstration potential* ``U(x) = s(p) + 0.5 ||x - p||``
        (``p``: the nearest demonstration point, ``s``: its arc length still to go), so
        the cuts agree with the demonstrated flow.  ``"goal"``: one step towards the goal
        along an axis, which the bowl ``||x||^2`` satisfies, so the accumulated QP is
        feasible whatever the data; a QP that the ``"demos"`` cuts make infeasible falls
        back to these (:attr:`Cuts.fallback`).  ``"auto"``: ``"demos"`` with the grid
        search, ``"goal"`` with the adaptive one.  Obstacles always use hop counts round
        them (``docs/obstacles.md``).
    """

    NAME: ClassVar[str] = "energy"
    centers: int | None = None
    width: float = 1.0
    band: float = 0.0
    alpha: float = 0.1
    beta: float = 1.0
    margin: float = 0.05
    hessian_margin: float = 0.05
    ridge: float = 0.05
    flow: float | None = None
    flow_radius: float = 0.1
    cap: float | None = None
    partners: str = "auto"

    def __post_init__(self) -> None:
        self._positive("centers", integer=True)
        self._positive("band", "ridge", allow_zero=True)
        if self.flow is not None:
            self._positive("flow", allow_zero=True)
        self._positive("width", "beta", "margin", "hessian_margin", "flow_radius")
        self._fraction("alpha")
        if self.cap is not None and self.cap != math.inf:
            self._positive("cap")
        self._choice("partners", PARTNERS)

    def resolved_flow(self, n: int) -> float:
        """:attr:`flow` for states of dimension ``n``."""
        if self.flow is not None:
            return self.flow
        return 1.0 if n <= 2 else 0.0

    def resolved_cap(self, n: int) -> float | None:
        """:attr:`cap` for states of dimension ``n`` (``None``: off)."""
        cap = self.cap
        if cap is None:
            cap = math.inf if n <= 2 else 0.05
        return None if math.isinf(cap) else cap


@dataclass(frozen=True)
class ControllerConfig(_Section):
    """Stage 2, the controller ``f`` (eqs. 15-19).

    Attributes
    ----------
    centers : int or None
        ``bases.placement="grid"``: RBF centres per axis.  ``None``: 10 for ``n <= 2``,
        6 for ``n = 3``, 4 for ``n = 4``, 3 beyond.
    width : float
        RBF standard deviation in units of the centre spacing.
    structure : {"diagonal", "full"}
        How the weights act on the basis gradients (see :class:`Controller`).
    alpha : float
        The objective ``alpha J^cp + (1 - alpha) J^cd`` (eq. 19).
    descent_margin : float
        Eq. (5) with a margin: ``grad V . f <= -sigma ||grad V|| min(||grad V||, g_cap)``
        with ``g_cap`` the median ``||grad V||`` on the demonstrations and ``sigma =
        descent_margin * (median demo speed) / g_cap``.  The speed it asks along
        ``-grad V / ||grad V||`` is ``sigma ||grad V||``, capped at ``descent_margin *
        (median demo speed)``: where ``V`` is steep the margin does not push the flow off
        the demonstration.
    approach_time : float
        Off the demonstrations the target (eq. 16) moves towards the nearest demonstration
        point no slower than covering the distance in ``approach_time`` times the
        demonstrations' duration (eq. 16 alone uses that point's speed, which vanishes
        near the goal).
    ridge : float
        Tikhonov weight on the QP variables, relative to the median diagonal of ``P``;
        it only regularises PIQP.
    max_cuts : int
        Descent rows (eq. 5) added per iteration: the most violated ones (relative to
        their margin) when more break it.
    """

    NAME: ClassVar[str] = "controller"
    centers: int | None = None
    width: float = 1.0
    structure: str = "diagonal"
    alpha: float = 0.1
    descent_margin: float = 0.05
    approach_time: float = 0.1
    ridge: float = 3e-5
    max_cuts: int = 1000

    def __post_init__(self) -> None:
        self._positive("centers", "max_cuts", integer=True)
        self._positive("ridge", allow_zero=True)
        self._positive("width", "descent_margin", "approach_time")
        self._fraction("alpha")
        self._choice("structure", STRUCTURES)


@dataclass(frozen=True)
class LawConfig(_Section):
    """The fitted policy's runtime descent law (:class:`~lsdtorch.models.DescentLaw`), in
    the demonstrations' own scales.

    Attributes
    ----------
    descent_floor : float
        The policy's ``min_descent_speed`` as a fraction of the median demonstration
        speed: its runtime projection keeps at least that speed along
        ``-grad V / ||grad V||`` (ramping to 0 at the goal), so no flow crawls where ``V``
        is nearly flat.  ``0``: off.
    rate : float
        ``gamma`` of the rate ``dV/dt <= -gamma V`` per median demonstration duration; 0
        turns it off.  Gentle by default: a demonstration starts at rest, and a rate it
        does not show itself would pull the flow off it.  :func:`~lsdtorch.stabilize`
        around a fitted policy asks at least
        :data:`~lsdtorch.models.stabilize.STABILIZE_RATE` of any other base.
    speed_bound : float
        The speed bound, in units of the fastest demonstrated speed.
    barrier_step : float or None
        With obstacles: the largest RK4 step (Euler: twice it), in data time units, for
        which the runtime barrier guarantees that no rollout enters an obstacle
        (:class:`~lsdtorch.obstacles.ObstacleBarrier`).  ``None``: twice the median
        demonstration time step.
    """

    NAME: ClassVar[str] = "law"
    descent_floor: float = 0.1
    rate: float = 0.5
    speed_bound: float = 2.0
    barrier_step: float | None = None

    def __post_init__(self) -> None:
        self._positive("descent_floor", "rate", allow_zero=True)
        self._positive("speed_bound", "barrier_step")


@dataclass(frozen=True)
class VerificationConfig(_Section):
    """The independent verification of the fitted policy (:func:`~lsdtorch.verify_policy`).

    Attributes
    ----------
    subdivision : int
        The check grid is ``subdivision`` times finer than ``grid.eps``.
    starts : int
        Rollouts from random starts in the constraint region.
    search : {"auto", "grid", "adaptive"}
        The verification's search; ``"auto"``: the one the fit used.
    """

    NAME: ClassVar[str] = "verification"
    subdivision: int = 4
    starts: int = 256
    search: str = "auto"

    def __post_init__(self) -> None:
        self._positive("subdivision", integer=True)
        self._positive("starts", integer=True, allow_zero=True)
        self._choice("search", SEARCHES)


@dataclass(frozen=True)
class RefinementConfig(_Section):
    """The trajectory-level refinement (:mod:`lsdtorch.learn.refine`); by default on in
    the plane without obstacles (:meth:`resolved_iterations`).

    Attributes
    ----------
    iterations : int or None
        SQP iterations on the controller weights against the swept error area of
        differentiable coarse-grid rollouts, ``f(0) = 0`` and every stage-2 row kept.
        ``0``: off, the plain fit (the fast option: a fifth of the learning time, and no
        compile at the first fit on a machine).  ``None`` (default): 10 for states of
        dimension ``n <= 2`` without obstacles, else 0 (:meth:`resolved_iterations`).
        ``10`` (with the held-out selection and the offset starts below): LASA mean SEA
        119.0 -> 113.9 mm², held out 189.1 -> 179.4 (``docs/benchmarks.md``, "A refinement
        that generalises"); a refined policy that fails the verification gives way to the
        plain fit when that one passes.
    energy_steps : int
        Energy steps before the controller's: QPs on the trajectory loss under the
        stage-1 cut set, with the stage-1 search re-run after each, then stage 2
        re-solved.  ``0``: off.
    stride : int
        The rollouts use every ``stride``-th demonstration point (the time grid coarsened
        by that factor; Heun steps on it).
    folds : int
        The refinement's length (its energy steps and how many of its iterations) is
        chosen on held-out demonstrations: dealt into this many folds, the refinement run
        on the others' loss and scored on each fold's own
        (:func:`~lsdtorch.learn.refine.held_out_schedule`), the length with the lowest
        mean held-out SEA ratio kept if that mean is below 1 and no held-out
        demonstration's ratio exceeds ``tolerance``, else the plain fit; then the
        refinement runs on all demonstrations for that long.  ``0``: no selection (it fits
        the demonstrations it sees; on new starts it can do worse than the plain fit).
    tolerance : float
        The held-out selection's bound on any one held-out demonstration's SEA ratio
        (refined over plain; the mean must be below 1 whatever this is).  ``1``: no
        held-out demonstration may lose at all (the rule before 24 Dec 2026; with
        ``start_offset=0.5`` it keeps the plain fit in 88 of 90 LASA held-out folds).
    start_offset : float
        The loss also rolls out from each demonstration's start moved this fraction of
        the way towards, and as far away from, the nearest other demonstration's start,
        scored against that demonstration's points: the refined field must bring starts
        beside the demonstrated ones onto the demonstrated path, not only retrace the
        demonstrations from their own starts.  ``0``: the demonstrations' starts only
        (the loss before 24 Dec 2026; held out on LASA it over-fits: Saeghe 3.8x the
        plain fit's SEA over three folds).
    """

    NAME: ClassVar[str] = "refinement"
    iterations: int | None = None
    energy_steps: int = 0
    stride: int = 16
    folds: int = 2
    tolerance: float = 1.2
    start_offset: float = 0.5

    def __post_init__(self) -> None:
        self._positive("iterations", "energy_steps", "folds", integer=True, allow_zero=True)
        self._positive("stride", integer=True)
        self._positive("start_offset", allow_zero=True)
        self._positive("tolerance")  # a finite number
        if self.tolerance < 1.0:
            raise ConfigError(
                f"refinement.tolerance: expected a number >= 1, got {self.tolerance!r}"
            )
        if self.folds == 1:
            raise ConfigError(
                "refinement.folds: expected 0 (no held-out selection) or at least 2 folds, got 1"
            )

    def resolved_iterations(self, n: int, obstacles: bool = False) -> int:
        """:attr:`iterations` for states of dimension ``n`` (with ``obstacles`` or not).

        The default refines where it was measured to generalise: the plane, no
        obstacles (the barrier's policies take the modules' slow path)."""
        if self.iterations is not None:
            return self.iterations
        return 10 if n <= 2 and not obstacles else 0

    def on(self, n: int, obstacles: bool = False) -> bool:
        """Whether the refinement runs at all for states of dimension ``n``."""
        return bool(self.resolved_iterations(n, obstacles) or self.energy_steps)


#: The sections of :class:`FitConfig`, by name.
SECTIONS: dict[str, Any] = {
    s.NAME: s
    for s in (
        GridConfig,
        BasesConfig,
        EnergyConfig,
        ControllerConfig,
        LawConfig,
        VerificationConfig,
        RefinementConfig,
    )
}


#: The flat names of the releases before 24 Dec 2026 (old -> ``section.key``): accepted, with a
#: ``DeprecationWarning``, until the next release, in ``FitConfig(...)``, ``fit(**overrides)``,
#: :meth:`FitConfig.with_overrides`, ``--set`` and as attributes (``config.eps``).
RENAMED: dict[str, str] = {
    "eps": "grid.eps",
    "padding": "grid.padding",
    "guard": "grid.guard",
    "search": "grid.search",
    "coarse": "grid.coarse",
    "grid_subdivision": "grid.subdivision",
    "grid_refine": "grid.subdivision",
    "point_budget": "grid.point_budget",
    "certificate": "grid.certificate",
    "centers": "bases.placement",
    "center_spacing": "bases.spacing",
    "center_shell": "bases.shell",
    "energy_centers": "energy.centers",
    "energy_width": "energy.width",
    "energy_band": "energy.band",
    "alpha": "energy.alpha",
    "beta": "energy.beta",
    "energy_margin": "energy.margin",
    "hessian_margin": "energy.hessian_margin",
    "energy_ridge": "energy.ridge",
    "energy_cap": "energy.cap",
    "partners": "energy.partners",
    "controller_centers": "controller.centers",
    "controller_width": "controller.width",
    "controller_structure": "controller.structure",
    "alpha_c": "controller.alpha",
    "descent_margin": "controller.descent_margin",
    "approach_time": "controller.approach_time",
    "controller_ridge": "controller.ridge",
    "max_cuts": "controller.max_cuts",
    "descent_floor": "law.descent_floor",
    "rate": "law.rate",
    "speed_bound": "law.speed_bound",
    "barrier_step": "law.barrier_step",
    "verify_subdivision": "verification.subdivision",
    "verify_refine": "verification.subdivision",
    "verify_starts": "verification.starts",
    "verify_search": "verification.search",
    "refine": "refinement.iterations",
    "refine_energy": "refinement.energy_steps",
    "refine_stride": "refinement.stride",
    "refine_folds": "refinement.folds",
}


def _warn_renamed(old: str, stacklevel: int) -> None:
    warnings.warn(
        f"FitConfig: {old!r} is now {RENAMED[old]!r} (settings are named section.key); the old "
        f"name goes in the next release",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


@dataclass(frozen=True)
class FitConfig:
    """All the choices of a fit, in frozen sections (module docstring), with defaults that
    serve the LASA benchmark.

    Build one with sections (``FitConfig(grid=GridConfig(eps=2.0))``, a section may also be
    given as a dict of its fields: ``FitConfig(grid={"eps": 2.0})``) or change settings by
    name with :meth:`with_overrides` (``{"grid.eps": 2.0}``).  Every value is checked at
    construction; a config never changes afterwards.

    Attributes
    ----------
    grid : GridConfig
    bases : BasesConfig
    energy : EnergyConfig
    controller : ControllerConfig
    law : LawConfig
    verification : VerificationConfig
    refinement : RefinementConfig
    axes : {"principal", "data"}
        Axes of the canonical frame the fit runs in (:mod:`lsdtorch.learn.frame`): the
        principal axes of the demonstrations (the same fit whatever the data's
        orientation) or the data's own axes.  Either way the frame centres the goal and
        scales lengths by the data and times by the demonstrations' duration.
    stability : bool
        ``False`` drops every stability constraint and the runtime projection: the same
        bases and objectives fitted by one unconstrained QP.  This is the *unconstrained
        baseline* (accuracy and time reference), never a policy to run on a robot; its
        verification is still run and reported.
    obstacle_margin : float
        With obstacles: eq. (6) is asked as ``grad V . N <= -obstacle_margin`` and eq. (7)
        as ``f . N >= obstacle_margin * (median demo speed)`` at every boundary sample
        (``N``: outward normal, into the feasible states; ``docs/obstacles.md``).
    max_iter : int
        Cap on the QP solves per stage (and per refinement re-solve).
    seed : int
        Seeds the controller search's and the verification's random states.
    verbose : bool
        Progress bars on stderr while fitting, shown only when stderr is a terminal (or in
        a notebook); default ``False``: a library call prints nothing (the ``lsdtorch``
        command line turns them on unless ``--quiet``).
    memory_budget : float or None
        GB one allocation of the fit (grids, cells, features) may take; a configuration
        that needs more is refused up front with a :class:`~lsdtorch.exceptions.ConfigError`
        saying what would fit.  ``None``: ``LSDTORCH_MEMORY_BUDGET`` (GB) if set, else half
        the machine's memory (``docs/robustness.md``).

    Examples
    --------
    >>> from lsdtorch import FitConfig
    >>> cfg = FitConfig().with_overrides({"grid.eps": 2.0, "refinement.iterations": 20})
    >>> cfg.grid.eps, cfg.refinement.iterations, cfg.energy.alpha
    (2.0, 20, 0.1)
    >>> cfg.to_dict()["grid"]["eps"]
    2.0
    """

    grid: GridConfig = field(default_factory=GridConfig)
    bases: BasesConfig = field(default_factory=BasesConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    law: LawConfig = field(default_factory=LawConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    axes: str = "principal"
    stability: bool = True
    obstacle_margin: float = 0.05
    max_iter: int = 50
    seed: int = 0
    verbose: bool = False
    memory_budget: float | None = None

    def __post_init__(self) -> None:
        for name, kind in SECTIONS.items():
            value = getattr(self, name)
            if isinstance(value, Mapping):
                value = _section(kind, value)
                object.__setattr__(self, name, value)
            elif type(value) is not kind:
                raise ConfigError(
                    f"{name}: expected a {kind.__name__} or a dict of its fields, got "
                    f"{type(value).__name__}"
                )
        check_choice(self.axes, "axes", AXES)
        for name in ("verbose", "stability"):
            check_bool(getattr(self, name), name)
        check_positive(self.obstacle_margin, "obstacle_margin")
        check_positive(self.max_iter, "max_iter", integer=True)
        if self.memory_budget is not None:
            check_positive(self.memory_budget, "memory_budget")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ConfigError(f"seed: expected an integer, got {self.seed!r}")

    def resolved_certificate(self, n: int) -> str:
        """``"cells"`` or ``"near"``: ``grid.certificate`` for states of dimension ``n``."""
        if self.grid.certificate != "auto":
            return self.grid.certificate
        return "near" if self.bases.resolved(n) == "data" else "cells"

    # -- named settings -----------------------------------------------------------------

    @classmethod
    def settings(cls) -> dict[str, str]:
        """Every setting's name (``section.key`` or a top-level name) -> its type, as text
        (what ``--set`` parses a value as)."""
        out: dict[str, str] = {}
        for f in dataclasses.fields(cls):
            if f.name in SECTIONS:
                out.update(
                    {
                        f"{f.name}.{g.name}": str(g.type)
                        for g in dataclasses.fields(SECTIONS[f.name])
                    }
                )
            else:
                out[f.name] = str(f.type)
        return out

    @classmethod
    def describe(cls) -> list[tuple[str, str, Any, str]]:
        """Every setting as ``(name, type, default, what it does)``, the last the first
        sentence of its entry in the section's (or :class:`FitConfig`'s) docstring: what
        ``lsdtorch settings`` prints."""
        default = cls()
        out = []
        for name, kind in cls.settings().items():
            section, _, key = name.rpartition(".")
            owner = SECTIONS[section] if section else cls
            value = getattr(getattr(default, section), key) if section else getattr(default, key)
            out.append((name, kind, value, _first_sentence(owner.__doc__ or "", key)))
        return out

    def with_overrides(self, overrides: Mapping[str, Any]) -> FitConfig:
        """A copy with the settings of ``overrides`` replaced: the one override path of
        ``fit(**overrides)``, ``lsdtorch train/bench --set NAME=VALUE`` and the bench.

        Keys are ``section.key`` (``"grid.eps"``), a top-level name (``"seed"``), a section
        name with a dict of its fields or a section (``"grid": {"eps": 2.0}``), or a flat
        name of earlier releases (:data:`RENAMED`, with a ``DeprecationWarning``).  An
        unknown name is a :class:`~lsdtorch.exceptions.ConfigError` listing the valid ones;
        values are checked by the sections' constructors.
        """
        top: dict[str, Any] = {}
        parts: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            name = field_name(key, stacklevel=3)
            if name in SECTIONS:
                if isinstance(value, SECTIONS[name]):
                    value = asdict(value)
                elif not isinstance(value, Mapping):
                    raise ConfigError(
                        f"{name}: expected a {SECTIONS[name].__name__} or a dict of its fields, "
                        f"got {type(value).__name__}"
                    )
                for k, v in value.items():
                    parts.setdefault(name, {})[field_name(f"{name}.{k}").split(".")[1]] = v
            elif "." in name:
                section, k = name.split(".")
                parts.setdefault(section, {})[k] = value
            else:
                top[name] = value
        for section, changes in parts.items():
            top[section] = _section(
                SECTIONS[section], {**asdict(getattr(self, section)), **changes}
            )
        return dataclasses.replace(self, **top)

    def to_dict(self) -> dict:
        """Plain nested dict (for reports and saved files); :meth:`from_dict` reads it back."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FitConfig:
        """The config of :meth:`to_dict`'s dict; a flat dict of an earlier release (a saved
        report) is read too, without a warning."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return cls().with_overrides(data)

    def __getattr__(self, name: str):
        # only reached when normal lookup fails: the flat names of earlier releases
        if name in RENAMED:
            _warn_renamed(name, 3)
            section, key = RENAMED[name].split(".")
            return getattr(getattr(self, section), key)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


def _first_sentence(doc: str, key: str) -> str:
    """The first sentence of ``key``'s entry in a numpy-style ``Attributes`` list (an
    entry may name several, ``alpha, beta : float``)."""
    import re
    import textwrap

    lines = textwrap.dedent("\n".join(doc.splitlines()[1:])).splitlines()
    for i, line in enumerate(lines):
        names = line.split(" : ")[0].split(",")
        if " : " in line and key in (n.strip() for n in names) and not line.startswith(" "):
            body = []
            for nxt in lines[i + 1 :]:
                if nxt and not nxt.startswith(" "):
                    break
                body.append(nxt.strip())
            text = " ".join(b for b in body if b)
            text = re.sub(r":\w+:`~?(?:[\w.]+\.)?([\w]+)`", r"\1", text).replace("``", "")
            # a sentence ends at a period right after a word (not "V . N", not "eq. 5")
            first = re.split(r"(?<=[\w)\"'\]]\.)\s+(?=[A-Z\"])", text, maxsplit=1)[0].rstrip(".")
            return first if len(first) <= 110 else first[:109].rstrip() + "…"
    return ""


def _section(kind: Any, values: Mapping[str, Any]):
    """A section from a dict of its fields; an unknown field is a ConfigError."""
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(
            f"{kind.NAME}: unknown field {unknown[0]!r}; valid: {', '.join(sorted(names))}"
        )
    return kind(**values)


def field_name(name: str, *, stacklevel: int = 2) -> str:
    """A setting's name from a user's ``name``: itself (``section.key``, a top-level name or a
    section's name), or the new name of a flat one of earlier releases (:data:`RENAMED`,
    with a ``DeprecationWarning``); an unknown name is a
    :class:`~lsdtorch.exceptions.ConfigError` listing the valid ones."""
    if not isinstance(name, str):
        raise ConfigError(f"overrides: expected setting names as text, got {name!r}")
    if name in RENAMED:
        _warn_renamed(name, stacklevel + 1)
        return RENAMED[name]
    if name in SECTIONS or name in FitConfig.settings():
        return name
    raise ConfigError(
        f"overrides: unknown FitConfig setting {name!r}; valid: "
        f"{', '.join(sorted(FitConfig.settings()))} (or a section's name with a dict)"
    )


def _init_with_renamed(init):
    """The dataclass ``__init__``, taking ``section.key`` names (``FitConfig(**{"grid.eps": 2.0})``)
    and the flat names of earlier releases too."""
    import functools

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        named = {k: kwargs.pop(k) for k in list(kwargs) if k in RENAMED or "." in k}
        init(self, *args, **kwargs)
        if not named:
            return
        changes: dict[str, Any] = {}
        for k, v in named.items():
            new = field_name(k, stacklevel=3)
            if new in changes:
                raise ConfigError(f"{k}: expected one name for {new!r}, got two")
            section, key = new.split(".")
            given = kwargs.get(section)
            if given is not None and key in (
                asdict(given) if dataclasses.is_dataclass(given) else given
            ):
                raise ConfigError(
                    f"{new}: expected it once, got it in {section!r} and by the name {k!r}"
                )
            changes[new] = v
        done = self.with_overrides(changes)  # the one override path
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, getattr(done, f.name))

    return __init__


FitConfig.__init__ = _init_with_renamed(FitConfig.__init__)  # type: ignore[method-assign]
