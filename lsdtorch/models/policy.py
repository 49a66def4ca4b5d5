"""The stable policy: a velocity field that provably descends a learned energy, at every state.

``StablePolicy`` maps a data-coordinate state ``x`` to a velocity ``xdot``:

1. the :class:`~lsdtorch.models.frame.Frame` takes ``x`` to canonical coordinates
   ``z = R^T (x - x*) / L`` (goal at the origin, unit data scale and time; identity for a
   policy built by hand);
2. the base policy ``u`` -- the learned :class:`~lsdtorch.models.controller.Controller`,
   or any network (:func:`~lsdtorch.models.stabilize`) -- proposes a velocity;
3. the :class:`~lsdtorch.models.descent.DescentLaw` makes it descend the energy ``V``:
   ``grad V . zdot <= -|grad V| rho(z)`` by a closed-form projection, with the
   stationary-point escape of the paper's Lemma 3.2, a speed bound, a rate
   ``dV/dt <= -gamma V`` and descent in discrete time at the control period ``dt``;
4. the obstacle barrier, if any, keeps the flow out of obstacles;
5. the frame takes the velocity back to data units.

With ``V``'s only minimum at the goal (what :func:`~lsdtorch.fit` certifies, on all of
``R^n``) every trajectory from a non-stationary start converges to the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import nn

from .._validation import (
    as_tensor,
    check_choice,
    check_finite,
    check_last_dim,
    check_positive,
    check_state,
)
from ..exceptions import ConfigError, DataError, ShapeError
from . import fast
from .controller import Controller
from .descent import DescentLaw, LawParameters, _tracing
from .energy import BRANCH_FREE, Energy
from .frame import Frame

__all__ = ["FitRecord", "StablePolicy", "fit_record"]

BASE_FRAMES = ("goal", "data")

#: ``min_descent_speed="auto"`` with obstacles: this fraction of ``escape_speed`` (which
#: ``fit`` sets to the median demonstration speed).
AUTO_DESCENT_FRACTION = 0.1

#: The most a chunk grows with per-axis Gaussians (:meth:`StablePolicy._chunk_factor`):
#: 4 x 4096 states measured fastest for LASA's 12 x 12 energy on a 2-core CPU.
_MAX_CHUNK_FACTOR = 4

#: Default ``min_descent_radius``: this fraction of the largest side of the workspace.
AUTO_DESCENT_RADIUS_FRACTION = 0.05


class _LawValue:
    """A :class:`DescentLaw` buffer seen as a float (``None`` for its "off" value)."""

    def __init__(self, off: float | None = None):
        self.off = off

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, policy, owner=None):
        if policy is None:
            return self
        v = float(getattr(policy.law, self.name))
        return None if self.off is not None and v == self.off else v

    def __set__(self, policy, value) -> None:
        if value is None:
            if self.off is None:
                raise ConfigError(f"{self.name}: expected a positive number, got None")
            value = self.off
        else:
            check_positive(value, self.name, allow_zero=self.name == "rate")
        buf = getattr(policy.law, self.name)
        buf.fill_(float(value))


@dataclass(frozen=True)
class FitRecord:
    """How :func:`~lsdtorch.fit` checked a policy, so that :func:`~lsdtorch.verify_policy`
    and ``lsdtorch verify`` re-check it the same way (``policy.fit_record``).

    Attributes
    ----------
    grid_eps : float
        The fit's grid spacing, data units.
    search : {"grid", "adaptive"}
        The fit's violation search.
    certificate : {"cells", "near"}
        How the fit bracketed the critical points of ``V``.
    """

    grid_eps: float
    search: str
    certificate: str

    def __post_init__(self) -> None:
        check_positive(self.grid_eps, "fit_record.grid_eps")
        check_choice(self.search, "fit_record.search", ("grid", "adaptive"))
        check_choice(self.certificate, "fit_record.certificate", ("cells", "near"))


def fit_record(policy: nn.Module) -> FitRecord | None:
    """``policy``'s :class:`FitRecord`; ``None`` for a policy :func:`~lsdtorch.fit` did not
    make.  Policies saved before 24 Dec 2026 carried the three values as loose attributes
    (``grid_eps``, ``search``, ``certificate``): they are read into a record."""
    record = getattr(policy, "fit_record", None)
    if isinstance(record, FitRecord):
        return record
    legacy = vars(policy)
    if isinstance(legacy.get("grid_eps"), float):
        return FitRecord(
            legacy["grid_eps"], legacy.get("search", "grid"), legacy.get("certificate", "cells")
        )
    return None


class StablePolicy(nn.Module):
    """``x -> xdot`` in data coordinates, with the descent of ``V`` enforced at every state.

    Parameters
    ----------
    energy : Energy
        ``V``, on canonical (goal-relative) states, ``V(0) = 0``.
    base : nn.Module
        Base velocity field ``(..., n) -> (..., n)`` on goal-relative states (see ``base_frame``).
    goal : array-like, shape (n,), optional
        The goal ``x*`` in data coordinates (settable later: ``policy.goal = ...``); the
        canonical frame is then the identity about it.  Give either ``goal`` or ``frame``.
    workspace : array-like, shape (2, n)
        Lower and upper corners of the training box, in data coordinates at ``goal`` (with
        ``frame``: in canonical coordinates); the box moves with the goal.
    sigma : float
        Descent rate: ``grad V . zdot <= -sigma |grad V| min(|grad V|, descent_cap)``;
        required unless ``law`` is given.
    descent_cap : float, optional
        ``c`` of that margin.  Default: no cap.
    escape_speed : float
        Speed of the Lemma 3.2 escape at stationary points of ``V``.
    stationary_tol : float
        ``||grad V||`` below which a state (not the goal) counts as stationary.
    max_speed : float, optional
        Bound on ``|zdot|`` that keeps the descent (:class:`DescentLaw`, step 3).
    min_descent_speed : float, "auto" or None
        ``s_0``: a floor ``s_0 min(1, |z| / min_descent_radius)`` on the speed along
        ``-grad V / |grad V|``.  ``"auto"`` (default): ``AUTO_DESCENT_FRACTION *
        escape_speed`` when ``barrier`` is given (obstacles force saddles of ``V`` in the
        feasible set), else off.
    min_descent_radius : float, optional
        Default ``AUTO_DESCENT_RADIUS_FRACTION`` times the largest side of ``workspace``.
    rate : float
        ``gamma`` of ``dV/dt <= -gamma V`` (0: off), with ``rate_speed`` the most speed it
        may ask along ``-grad V / |grad V|`` (default ``max_speed``).
    rate_speed : float, optional
    dt : float, optional
        The control period (data time units) at which the policy also descends in
        discrete time, ``V(x + dt xdot) < V(x)`` (:class:`DescentLaw`, step 4: the
        Hessian at ``x`` and a third-derivative bound over the ball one step can reach);
        default: continuous time only.
    region : array-like, shape (2, n), optional
        The box where the fit enforced the stage conditions on its grid (same coordinates
        as ``workspace``); default ``workspace``.
    barrier : ObstacleBarrier, optional
        The runtime barrier round canonical obstacles
        (:class:`~lsdtorch.obstacles.ObstacleBarrier`), applied after the law.
    project : bool
        Apply the law (default).  ``False`` gives the bare base policy -- *not* stable;
        used for the unconstrained baseline only.
    base_frame : {"goal", "data"}
        What a base other than a :class:`Controller` sees: goal-relative states
        ``x - x*`` (default) or the data-coordinate states ``x``; its output is a
        data-unit velocity.  A :class:`Controller` sees canonical states.
    chunk_size : int or None
        Evaluate batches of more than ``chunk_size`` states in chunks of that many (eager
        mode only; cache-sized ``(chunk, K)`` temporaries are faster; with per-axis
        Gaussians, :meth:`~lsdtorch.models.GaussianRBF.grid`, whose temporaries are
        ``(chunk, n m)``, chunks up to ``K / (n m)`` (at most 4) times as many).  ``None``:
        one pass.
    frame : Frame, optional
        The canonical frame (``fit`` sets it from the demonstrations); give either it or ``goal``.
    fit_record : FitRecord, optional
        How :func:`~lsdtorch.fit` checked the policy (``fit`` gives it); ``None`` otherwise.
    law : LawParameters, optional
        Every hyperparameter of the descent law at once, canonical units (``dt`` too), in
        place of the keywords ``sigma`` ... ``dt`` (giving both is a
        :class:`~lsdtorch.exceptions.ConfigError`): how :func:`~lsdtorch.stabilize` hands a
        fitted policy's law on (``policy.law.hyperparameters()``).

    Notes
    -----
    Non-finite base outputs: a state whose base velocity has a NaN or inf entry gets
    ``u = 0`` in its place, so its velocity is pure descent.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models import Energy, GaussianRBF
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))
    >>> class Up(torch.nn.Module):  # a base policy that climbs V = ||x||^2
    ...     def forward(self, z):
    ...         return 2 * z
    >>> policy = StablePolicy(V, Up(), goal=[1.0, 1.0], workspace=[[0, 0], [2, 2]], sigma=0.1)
    >>> x = torch.tensor([[2.0, 1.0]], dtype=torch.float64)
    >>> float((V.grad(x - policy.goal) * policy(x)).sum()) < 0
    True
    """

    sigma = _LawValue()
    descent_cap = _LawValue(math.inf)
    escape_speed = _LawValue()
    stationary_tol = _LawValue()
    min_descent_speed = _LawValue(0.0)
    min_descent_radius = _LawValue()
    rate = _LawValue()

    energy_model: Energy
    frame: Frame
    law: DescentLaw
    _box: torch.Tensor
    _region: torch.Tensor
    barrier: Any  # an ObstacleBarrier (lsdtorch.obstacles, a layer above) or None
    fit_record: FitRecord | None = None  # how lsdtorch.fit checked it (None: not fitted)

    def __init__(
        self,
        energy: Energy,
        base: nn.Module,
        goal=None,
        workspace=None,
        *,
        sigma: float | None = None,
        descent_cap: float | None = None,
        escape_speed: float = 1.0,
        stationary_tol: float = 1e-9,
        max_speed: float | None = None,
        min_descent_speed: float | str | None = "auto",
        min_descent_radius: float | None = None,
        rate: float = 0.0,
        rate_speed: float | None = None,
        dt: float | None = None,
        region=None,
        barrier: nn.Module | None = None,
        project: bool = True,
        base_frame: str = "goal",
        chunk_size: int | None = 4096,
        frame: Frame | None = None,
        fit_record: FitRecord | None = None,
        law: LawParameters | None = None,
    ):
        super().__init__()
        n = energy.n
        law_keywords = {
            "sigma": (sigma, None),
            "descent_cap": (descent_cap, None),
            "escape_speed": (escape_speed, 1.0),
            "stationary_tol": (stationary_tol, 1e-9),
            "max_speed": (max_speed, None),
            "min_descent_speed": (min_descent_speed, "auto"),
            "min_descent_radius": (min_descent_radius, None),
            "rate": (rate, 0.0),
            "rate_speed": (rate_speed, None),
            "dt": (dt, None),
        }
        if law is not None:
            if not isinstance(law, LawParameters):
                raise ConfigError(f"law: expected a LawParameters, got {type(law).__name__}")
            both = [k for k, (v, default) in law_keywords.items() if v is not default]
            if both:
                raise ConfigError(
                    f"{both[0]}: expected it in law= or as a keyword, got both (law= holds "
                    "every hyperparameter of the descent law)"
                )
        elif sigma is None:
            raise ConfigError("sigma: expected the descent rate (a positive number), got None")
        if fit_record is not None and not isinstance(fit_record, FitRecord):
            raise ConfigError(
                f"fit_record: expected a FitRecord or None, got {type(fit_record).__name__}"
            )
        frame = _frame(goal, frame, n, energy.weights.dtype)
        if workspace is None:
            raise ShapeError(f"workspace: expected shape (2, {n}), got None")
        ws = as_tensor(workspace, "workspace", dtype=energy.weights.dtype)
        if ws.shape != (2, n):
            raise ShapeError(f"workspace: expected shape (2, {n}), got {tuple(ws.shape)}")
        region_t = ws if region is None else as_tensor(region, "region", dtype=ws.dtype)
        if region_t.shape != (2, n):
            raise ShapeError(f"region: expected shape (2, {n}), got {tuple(region_t.shape)}")
        if goal is not None:  # boxes in data coordinates at the goal
            ws, region_t = ws - frame.origin, region_t - frame.origin
        check_choice(base_frame, "base_frame", BASE_FRAMES)
        if chunk_size is not None:
            check_positive(chunk_size, "chunk_size", integer=True)
        if base_frame == "data" and isinstance(base, Controller):
            raise ConfigError(
                "base_frame: a Controller works on goal-relative states, expected 'goal', got 'data'"
            )
        if law is None and isinstance(min_descent_speed, str):
            if min_descent_speed != "auto":
                raise ConfigError(
                    f"min_descent_speed: expected a positive number, 'auto' or None, got {min_descent_speed!r}"
                )
            check_positive(escape_speed, "escape_speed")
            min_descent_speed = (
                AUTO_DESCENT_FRACTION * float(escape_speed) if barrier is not None else None
            )
        side = float((ws[1] - ws[0]).max())
        if min_descent_radius is None:
            min_descent_radius = AUTO_DESCENT_RADIUS_FRACTION * side
        self.energy_model = energy
        self.base = base
        self.frame = frame
        self.law = (
            DescentLaw(law)
            if law is not None
            else DescentLaw(
                sigma=sigma,
                descent_cap=descent_cap,
                min_descent_speed=min_descent_speed,
                min_descent_radius=min_descent_radius,
                rate=rate,
                rate_speed=rate_speed,
                max_speed=max_speed,
                dt=None if dt is None else _positive(dt, "dt") / float(frame.time),
                escape_speed=escape_speed,
                stationary_tol=stationary_tol,
                goal_radius=1e-6 * side,
            )
        )
        self.register_buffer("_box", ws.clone())  # canonical training box
        self.register_buffer("_region", region_t.clone())  # canonical constraint region
        # data units: where the motion ends relative to a task's target (goal = target + offset)
        self.register_buffer("_target_offset", torch.zeros(n, dtype=ws.dtype))
        self.barrier = barrier
        self.project = bool(project)
        self.base_frame = base_frame
        self.chunk_size = chunk_size
        self.fit_record = fit_record

    # -- the contract ---------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return self.energy_model.n

    @property
    def goal(self) -> torch.Tensor:
        """The goal ``x*``, shape ``(n,)``, data coordinates.  Assign to move it."""
        return self.frame.origin

    @goal.setter
    def goal(self, value) -> None:
        o = self.frame.origin
        g = as_tensor(value, "goal", dtype=o.dtype, device=o.device).reshape(-1)
        if g.shape != (self.n,):
            raise ShapeError(f"goal: expected shape ({self.n},), got {tuple(g.shape)}")
        check_finite(g, "goal")
        o.copy_(g)

    @property
    def target_offset(self) -> torch.Tensor:
        """``(n,)``, data units: where the motion ends relative to a task's target.

        ``policy.target = t`` puts the goal at ``t + target_offset``.  :func:`~lsdtorch.fit`
        sets it from demonstrations recorded with ``targets=``
        (:attr:`~lsdtorch.datasets.Demonstrations.target_offset`); zero otherwise.
        """
        off = self._buffers.get("_target_offset")  # absent in checkpoints of lsdtorch 0.1.0
        return torch.zeros_like(self.frame.origin) if off is None else off

    @target_offset.setter
    def target_offset(self, value) -> None:
        o = self.frame.origin
        t = as_tensor(value, "target_offset", dtype=o.dtype, device=o.device).reshape(-1)
        if t.shape != (self.n,):
            raise ShapeError(f"target_offset: expected shape ({self.n},), got {tuple(t.shape)}")
        check_finite(t, "target_offset")
        buf = self._buffers.get("_target_offset")
        if buf is not None:
            buf.copy_(t)
        else:
            self.register_buffer("_target_offset", t.clone())

    @property
    def target(self) -> torch.Tensor:
        """``(n,)``, data coordinates: the task target the goal is placed from,
        ``goal - target_offset``.  Assign to re-target the policy (an episode's new
        target): the goal moves to ``target + target_offset``.

        Examples
        --------
        >>> import torch
        >>> from lsdtorch.models import Energy, GaussianRBF
        >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))
        >>> policy = StablePolicy(V, torch.nn.Identity(), goal=[0.0, 0.0], workspace=[[-1, -1], [1, 1]], sigma=0.1)
        >>> policy.target_offset = [0.0, 0.05]   # the hand ends 5 cm past the handle
        >>> policy.target = [0.3, 0.7]
        >>> [round(v, 6) for v in policy.goal.tolist()]
        [0.3, 0.75]
        """
        return self.goal - self.target_offset

    @target.setter
    def target(self, value) -> None:
        o = self.frame.origin
        t = as_tensor(value, "target", dtype=o.dtype, device=o.device).reshape(-1)
        if t.shape != (self.n,):
            raise ShapeError(f"target: expected shape ({self.n},), got {tuple(t.shape)}")
        check_finite(t, "target")
        self.goal = t + self.target_offset

    @property
    def workspace(self) -> torch.Tensor:
        """``(2, n)``: the training box around the current goal, data coordinates.

        With a rotated frame, the smallest axis-aligned box that holds it.
        """
        return self.frame.box_to_data(self._box)

    @property
    def region(self) -> torch.Tensor:
        """``(2, n)``: the box where the fit enforced the stage conditions on its grid.

        Data coordinates around the current goal (with a rotated frame, the smallest
        axis-aligned box that holds it).  The stability certificate of
        :func:`~lsdtorch.check.verify_policy` is not limited to it: it covers every
        critical point of ``V`` in ``R^n``.
        """
        return self.frame.box_to_data(self._region)

    @property
    def obstacles(self):
        """The obstacles in data coordinates around the current goal, or ``None``.

        A new :class:`~lsdtorch.obstacles.Obstacles` each time (the barrier keeps them in
        the canonical frame: ``policy.barrier.obstacles``).
        """
        if self.barrier is None:
            return None
        canonical = self.barrier.obstacles
        polys = [self.frame.to_data(p.vertices.to(self.frame.origin)) for p in canonical.polygons]
        return type(canonical)(polys, description=canonical.description)

    @property
    def max_step(self) -> float | None:
        """The largest RK4 step (data time; Euler: twice it) for which the obstacle barrier
        keeps every rollout out of the obstacles, or ``None`` without obstacles."""
        return None if self.barrier is None else self.barrier.max_step * float(self.frame.time)

    @property
    def dt(self) -> float | None:
        """The control period (data time units) of the discrete-time guarantee, or ``None``.

        The law keeps it in canonical time; back in data time the product's last-bit
        rounding is dropped (15 significant digits), so demonstrations sampled every
        0.0125 s give ``policy.dt == 0.0125``."""
        step = float(self.law.dt)
        return None if step == 0 else float(f"{step * float(self.frame.time):.15g}")

    @property
    def max_speed(self) -> float | None:
        """The speed bound in data units, or ``None``."""
        s = float(self.law.max_speed)
        return None if math.isinf(s) else s * float(self.frame.length / self.frame.time)

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``V(z(x))``: ``(..., n) -> (...)``, zero at the goal (dimensionless)."""
        check_last_dim(x, "x", self.n)
        return self.energy_model(self.frame.to_canonical(x))

    def energy_grad(self, x: torch.Tensor) -> torch.Tensor:
        """``grad_x V``, data coordinates: ``(..., n) -> (..., n)``."""
        check_last_dim(x, "x", self.n)
        return self.frame.gradient_to_data(self.energy_model.grad(self.frame.to_canonical(x)))

    # -- the map ----------------------------------------------------------------------------
    def descent_margin(
        self, z: torch.Tensor, g: torch.Tensor, value: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The margin ``m`` the law asks at canonical ``z``: ``grad V . zdot <= -m`` (:class:`DescentLaw`)."""
        if value is None and float(self.law.rate) > 0:
            value = self.energy_model(z)
        return self.law.descent_margin(z, g, value)

    def stabilize(
        self,
        z: torch.Tensor,
        u: torch.Tensor,
        g: torch.Tensor | None = None,
        value: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The law at canonical states: base velocity ``u`` at ``z`` ``(..., n)`` -> ``zdot``.

        ``g = grad V(z)`` ``(..., n)`` and ``value = V(z)`` ``(...)`` may be passed when known
        (both: no pass over the energy's centres here).  Differentiable in ``z`` and ``u``;
        ``docs/stabilizer.md`` derives it.
        """
        H = None
        if g is None or value is None or _tracing():
            value_z, grad, H = self.energy_model.derivatives(z, hessian=_tracing())
            g = grad if g is None else g
            value = value_z if value is None else value
        return self.law(self.energy_model, z, u, value, g, H)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``xdot``: ``(..., n)`` data-coordinate states -> ``(..., n)`` velocities.

        ``x`` must be a floating tensor (else :class:`~lsdtorch.exceptions.DataError`) on
        the policy's device.  It is computed in the policy's dtype (that of its energy's
        weights; float32 in float32: no bound needs float64) and returned in ``x``'s: a
        float16, bfloat16 or float32 state into a float64 policy gives the float64
        answer, rounded once; a float64 state into a float32 policy the float32 one.  Any finite state gives a finite velocity (far
        states included: no square of ``|x|`` is formed where it would overflow).

        One state and small batches take one pass (validation once, no chunk loop, no
        Hessian: the discrete-time step bound reads a cell-wise curvature table and
        computes the exact local bound only on the rows where the table could change the
        velocity, :class:`~lsdtorch.models.DescentLaw`); batches of more than
        ``chunk_size`` states go in chunks of that many.

        NaN policy: rows are independent, a row holding NaN/inf gives a non-finite
        velocity and leaves the other rows' velocities unchanged (no error, so a batch
        of rollouts keeps going; :func:`~lsdtorch.check.converge` flags such rows).
        """
        check_state(x, "x", self.n)
        origin = self.frame.origin
        if x.device != origin.device and not _tracing():
            hint = (
                "the meta device holds no values; evaluate real states"
                if x.device.type == "meta"
                else f"move it with x.to({str(origin.device)!r}) or the policy with policy.to(x.device)"
            )
            raise DataError(
                f"x: expected a tensor on the policy's device {origin.device}, got {x.device} ({hint})"
            )
        out, work = x.dtype, self.energy_model.weights.dtype
        if work != out:
            x = x.to(work)
        if fast.usable(self, x):
            v = fast.velocity(self, x)  # one state, a few: the compiled map (models.fast)
            return v if work == out else v.to(out)
        if x.device.type == "meta":  # shapes only: the branch-free path, no values read
            token = BRANCH_FREE.set(True)
            try:
                v = self._forward(x)
            finally:
                BRANCH_FREE.reset(token)
            return v if work == out else v.to(out)
        c = self.chunk_size
        if c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1):
            raise ConfigError(f"chunk_size: expected a positive integer or None, got {c!r}")
        if c is not None and not _tracing() and x.numel() > c * self.n:
            c *= self._chunk_factor()
        if c is not None and not _tracing() and x.numel() > c * self.n:
            flat = x.reshape(-1, self.n)
            v = torch.cat([self._forward(xc) for xc in flat.split(c)]).reshape(x.shape)
        else:
            v = self._forward(x)
        return v if work == out else v.to(out)

    def realtime(self, enable: bool = True) -> StablePolicy:
        """Take the compiled path for one state and small batches (``enable``); ``self``.

        For control loops: afterwards ``policy(x)`` on at most
        :data:`~lsdtorch.models.fast.FAST_STATES` states runs the policy's map compiled
        (:mod:`lsdtorch.models.fast`: some tens of microseconds per call instead of about
        a millisecond), with the same velocities to rounding.  The first call on a machine
        compiles the kernels (some 15 to 30 s; later processes load them from numba's disk
        cache in well under a second); nothing compiles inside the loop.  Batches that need
        an autograd graph, other dtypes or devices, a network base or an obstacle barrier
        keep the modules' path.  Not saved with the policy.  A
        :class:`~lsdtorch.exceptions.ConfigError` where numba is not installed.

        Example
        -------
        >>> import torch, lsdtorch
        >>> policy = lsdtorch.fit(lsdtorch.load_lasa("Angle"), eps=8.0).policy.realtime()
        >>> with torch.no_grad():
        ...     v = policy(torch.tensor([-20.0, 10.0], dtype=torch.float64))
        >>> v.shape
        torch.Size([2])
        """
        if not fast.enable(self, bool(enable)):
            raise ConfigError(
                "realtime: the compiled path needs numba, which is not installed "
                "(pip install numba); the policy keeps the modules' path"
            )
        return self

    def _chunk_factor(self) -> int:
        """How many times ``chunk_size`` states a chunk holds: ``K / (n m)`` (at most
        :data:`_MAX_CHUNK_FACTOR`) where both the
        energy and a Controller base take per-axis Gaussians (:meth:`GaussianRBF.grid`:
        ``(chunk, n m)`` temporaries, not ``(chunk, K)``), else 1."""
        bases = [self.energy_model.rbf]
        if isinstance(self.base, Controller):
            bases.append(self.base.rbf)
        factor = None
        for rbf in bases:
            grid = rbf.grid()
            if grid is None:
                return 1
            f = max(1, min(_MAX_CHUNK_FACTOR, len(rbf) // (rbf.n * grid.m)))
            factor = f if factor is None else min(factor, f)
        return factor or 1

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.frame.velocity_to_data(self.canonical_velocity(self.frame.to_canonical(x), x=x))

    def canonical_velocity(
        self,
        z: torch.Tensor,
        *,
        x: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        energy_weights: torch.Tensor | None = None,
        exact_hessian: bool = False,
    ) -> torch.Tensor:
        """``z -> zdot`` in the canonical frame: ``V``'s derivatives, the base, the descent
        law and the barrier -- the one definition of the map, run by :meth:`forward` and by
        the trajectory refinement's rollouts and gradients
        (:func:`lsdtorch.learn.refine.velocity`).

        Parameters
        ----------
        z : Tensor, shape (..., n)
            Canonical states (with ``weights``: ``(C, B, n)``, one batch per weight vector).
        x : Tensor, optional
            The same states in data coordinates, for a base that reads them
            (``base_frame="data"``, or a base that is not a :class:`Controller`).
        weights, energy_weights : Tensor, optional
            The controller's ``(C, n_vars)`` and the energy's ``(C, K + 1)`` weights in
            place of the modules' own (both are linear in them; differentiable).
        exact_hessian : bool
            Read the exact ``Hess V`` wherever the law needs one (the refinement, which
            differentiates through it); else only when traced, the eager law bounding the
            step by cells and exact rows (:class:`~lsdtorch.models.DescentLaw`).
        """
        need = self.law.needs_hessian if exact_hessian else _tracing()
        value, g, H = self.energy_model.derivatives(
            z, energy_weights, hessian=self.project and need
        )
        if weights is not None:
            u = cast(Controller, self.base)(z, g, weights=weights)
        else:
            u = self.base_velocity(self.frame.to_data(z) if x is None else x, z, g)
        v = self.law(self.energy_model, z, u, value, g, H) if self.project else u
        if self.barrier is not None:
            v = self.barrier.filter(z, v)
        return v

    def base_velocity(
        self, x: torch.Tensor, z: torch.Tensor, g: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The base's velocity at ``x`` (data) / ``z`` (canonical), in canonical units."""
        if isinstance(self.base, Controller):
            return self.base(z, energy_grad=g)
        inp = x if self.base_frame == "data" else x - self.frame.origin.to(x.dtype)
        u = self.base(inp)
        if not isinstance(u, torch.Tensor) or u.shape != inp.shape:
            got = tuple(u.shape) if isinstance(u, torch.Tensor) else type(u).__name__
            raise ShapeError(
                f"base: expected an output of the input's shape {tuple(inp.shape)}, got {got}"
            )
        return self.frame.velocity_to_canonical(u)

    def extra_repr(self) -> str:
        return f"n={self.n}, project={self.project}, base_frame={self.base_frame!r}"


def _positive(value, name: str) -> float:
    check_positive(value, name)
    return float(value)


def _frame(goal, frame: Frame | None, n: int, dtype: torch.dtype) -> Frame:
    """The policy's frame: the one given, or the identity about ``goal``."""
    if frame is not None:
        if goal is not None:
            raise ConfigError("goal: expected either goal or frame, got both")
        if not isinstance(frame, Frame) or frame.n != n:
            raise ConfigError(f"frame: expected a Frame of dimension {n}, got {frame!r}")
        return frame
    if goal is None:
        raise ConfigError("goal: expected the goal (n,) or a frame, got neither")
    g = as_tensor(goal, "goal", dtype=dtype).reshape(-1)
    if g.shape != (n,):
        raise ShapeError(f"goal: expected shape ({n},) like the energy, got {tuple(g.shape)}")
    check_finite(g, "goal")
    return Frame(g)
