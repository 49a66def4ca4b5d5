"""The stable policy: a velocity field that provably descends a learned energy.

``StablePolicy`` wraps an :class:`~lsdtorch.models.energy.Energy` ``V`` and any base policy
``u`` (the learned :class:`~lsdtorch.models.controller.Controller`, or a network of your own)
and returns, at every state (not only on the training grid),

.. math::

    \\dot x = u - \\frac{\\max(0,\\ \\nabla V \\cdot u + \\sigma \\|\\nabla V\\|^2)}
                      {\\|\\nabla V\\|^2} \\nabla V ,

so that ``grad V . xdot <= -sigma ||grad V||^2`` holds everywhere (a closed-form
projection onto a half-space; the identity wherever ``u`` already descends fast
enough).  With a ``descent_cap`` ``c`` (what :func:`~lsdtorch.fit` sets) the margin is
``sigma ||grad V|| min(||grad V||, c)``: the speed asked along ``-grad V / ||grad V||``
stops growing where ``V`` is steeper than ``c``.  Where ``grad V`` vanishes away from the goal (a saddle or maximum of
``V``) it moves along the Hessian eigenvector of the smallest eigenvalue, the
escape direction of the paper's Lemma 3.2.  With ``V``'s only minimum at the goal,
every trajectory from a non-stationary start converges to the goal.

Optionally (on by default for policies with obstacles) the half-space is tightened
to ``grad V . xdot <= -||grad V|| max(sigma ||grad V||, s(x))``: the speed *along*
``-grad V / ||grad V||`` is at least ``s(x) = min_descent_speed * min(1, ||x - x*|| /
min_descent_radius)``.  That is a stronger descent condition, not a weaker one, and
it keeps the flow from crawling where ``V`` is nearly flat (``docs/obstacles.md``).
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_choice, check_finite, check_last_dim, check_positive
from ..exceptions import ConfigError, ShapeError
from .controller import Controller
from .energy import Energy

__all__ = ["StablePolicy"]

BASE_FRAMES = ("goal", "data")

#: ``min_descent_speed="auto"`` with obstacles: this fraction of ``escape_speed`` (which
#: ``fit`` sets to the median demonstration speed).
AUTO_DESCENT_FRACTION = 0.1

#: Default ``min_descent_radius``: this fraction of the largest side of the workspace.
AUTO_DESCENT_RADIUS_FRACTION = 0.05


def _tracing() -> bool:
    """True under ``torch.compile`` / ``torch.export``: take the branch-free, loop-free path."""
    return torch.compiler.is_compiling() or torch.compiler.is_exporting()


def _keep(z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor) -> torch.Tensor:
    return v.clone()


class StablePolicy(nn.Module):
    """``x -> xdot`` in data coordinates, with the descent of ``V`` enforced at every state.

    Parameters
    ----------
    energy : Energy
        ``V``, goal-relative, ``V(0) = 0``.
    base : nn.Module
        Base velocity field ``(..., n) -> (..., n)`` on goal-relative states.
    goal : array-like, shape (n,)
        The goal ``x*`` in data coordinates (settable later: ``policy.goal = ...``).
    workspace : array-like, shape (2, n)
        Lower and upper corners of the training region, in data coordinates at ``goal``;
        the region moves with the goal.
    sigma : float
        Descent rate: ``grad V . xdot <= -sigma ||grad V||^2``.
    descent_cap : float, optional
        Cap ``c`` on the margin's second ``||grad V||``:
        ``grad V . xdot <= -sigma ||grad V|| min(||grad V||, c)``.  Default: no cap.
    escape_speed : float
        Speed of the Lemma 3.2 escape at stationary points of ``V``.
    stationary_tol : float
        ``||grad V||`` below which a state (not the goal) counts as stationary.
    max_speed : float, optional
        Clip ``||xdot||`` to this (direction kept, so descent is kept).
    min_descent_speed : float, "auto" or None
        ``s_0``: the projection also asks ``grad V . xdot <= -s(z) ||grad V||`` with
        ``s(z) = s_0 min(1, ||z|| / min_descent_radius)`` -- a floor on the speed along
        ``-grad V / ||grad V||`` that vanishes linearly at the goal.  It only tightens the
        descent condition (``grad V . xdot <= -sigma ||grad V||^2`` still holds) and is the
        identity wherever the base already descends that fast.  ``"auto"`` (default):
        ``AUTO_DESCENT_FRACTION * escape_speed`` when ``barrier`` is given (obstacles
        force saddles of ``V`` in the feasible set, where ``sigma ||grad V||^2`` alone lets
        the flow crawl), else ``None`` (off).
    min_descent_radius : float, optional
        Distance to the goal within which the floor ramps down to 0 (data units);
        default ``AUTO_DESCENT_RADIUS_FRACTION`` times the largest side of ``workspace``.
    dt : float
        The time step of the demonstrations (a sensible default for rollouts).
    region : array-like, shape (2, n), optional
        The box on which the fit enforced and verified the conditions (data
        coordinates at ``goal``); default ``workspace``.
    barrier : ObstacleBarrier, optional
        The runtime barrier round goal-relative obstacles
        (:class:`~lsdtorch.obstacles.ObstacleBarrier`), applied last: it keeps
        trajectories out of them.
    project : bool
        Apply the descent projection and the escape (default).  ``False`` gives the
        bare base policy in data coordinates -- *not* stable; used for the
        unconstrained baseline only.
    base_frame : {"goal", "data"}
        What the base sees: goal-relative states ``x - x*`` (default; a
        :class:`~lsdtorch.models.controller.Controller` must) or the data-coordinate states
        ``x`` themselves (a network trained on raw states; see :func:`stabilize`).
    chunk_size : int or None
        Evaluate batches of more than ``chunk_size`` states (flattened) in chunks of
        that many (eager mode only; cache-sized ``(chunk, K)`` temporaries are faster
        than one big pass).  ``None``: one pass.

    Notes
    -----
    Non-finite base outputs: a state whose base velocity has a NaN or inf entry gets
    ``u = 0`` in its place, so its velocity is the pure descent ``-sigma grad V``
    (the fallback is export-safe; :meth:`stabilize` documents it).

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models.basis import GaussianRBF
    >>> from lsdtorch.models.energy import Energy
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))
    >>> up_hill = lambda z: 2 * z  # a base policy that climbs V = ||x||^2
    >>> class Up(torch.nn.Module):
    ...     def forward(self, z):
    ...         return 2 * z
    >>> policy = StablePolicy(V, Up(), goal=[1.0, 1.0], workspace=[[0, 0], [2, 2]], sigma=0.1)
    >>> x = torch.tensor([[2.0, 1.0]], dtype=torch.float64)
    >>> float((V.grad(x - policy.goal) * policy(x)).sum()) < 0
    True
    """

    base_frame: str = "goal"  # class defaults: policies pickled before these options existed
    chunk_size: int | None = 4096
    min_descent_speed: float | None = None
    min_descent_radius: float | None = None
    descent_cap: float | None = None

    def __init__(
        self,
        energy: Energy,
        base: nn.Module,
        goal,
        workspace,
        *,
        sigma: float,
        descent_cap: float | None = None,
        escape_speed: float = 1.0,
        stationary_tol: float = 1e-9,
        max_speed: float | None = None,
        min_descent_speed: float | str | None = "auto",
        min_descent_radius: float | None = None,
        dt: float = 0.01,
        region=None,
        barrier: nn.Module | None = None,
        project: bool = True,
        base_frame: str = "goal",
        chunk_size: int | None = 4096,
    ):
        super().__init__()
        n = energy.n
        goal_t = as_tensor(goal, "goal", dtype=energy.weights.dtype).reshape(-1)
        if goal_t.shape != (n,):
            raise ShapeError(
                f"goal: expected shape ({n},) like the energy, got {tuple(goal_t.shape)}"
            )
        ws = as_tensor(workspace, "workspace", dtype=energy.weights.dtype)
        if ws.shape != (2, n):
            raise ShapeError(f"workspace: expected shape (2, {n}), got {tuple(ws.shape)}")
        check_positive(sigma, "sigma")
        if descent_cap is not None:
            check_positive(descent_cap, "descent_cap")
        check_positive(escape_speed, "escape_speed")
        check_positive(stationary_tol, "stationary_tol")
        if max_speed is not None:
            check_positive(max_speed, "max_speed")
        if isinstance(min_descent_speed, str):
            if min_descent_speed != "auto":
                raise ConfigError(
                    f"min_descent_speed: expected a positive number, 'auto' or None, got {min_descent_speed!r}"
                )
            min_descent_speed = (
                AUTO_DESCENT_FRACTION * float(escape_speed) if barrier is not None else None
            )
        if min_descent_speed is not None:
            check_positive(min_descent_speed, "min_descent_speed")
        if min_descent_radius is None:
            min_descent_radius = AUTO_DESCENT_RADIUS_FRACTION * float((ws[1] - ws[0]).max())
        check_positive(min_descent_radius, "min_descent_radius")
        check_positive(dt, "dt")
        check_choice(base_frame, "base_frame", BASE_FRAMES)
        if chunk_size is not None:
            check_positive(chunk_size, "chunk_size", integer=True)
        if base_frame == "data" and isinstance(base, Controller):
            raise ConfigError(
                "base_frame: a Controller works on goal-relative states, expected 'goal', got 'data'"
            )
        region_t = ws if region is None else as_tensor(region, "region", dtype=ws.dtype)
        if region_t.shape != (2, n):
            raise ShapeError(f"region: expected shape (2, {n}), got {tuple(region_t.shape)}")
        self.energy_model = energy
        self.base = base
        self.register_buffer("_goal", goal_t.clone())
        self.register_buffer("_box", ws - goal_t)  # goal-relative training box
        self.register_buffer("_region", region_t - goal_t)  # goal-relative certified box
        self.sigma = float(sigma)
        self.descent_cap = None if descent_cap is None else float(descent_cap)
        self.escape_speed = float(escape_speed)
        self.stationary_tol = float(stationary_tol)
        self.max_speed = None if max_speed is None else float(max_speed)
        self.min_descent_speed = None if min_descent_speed is None else float(min_descent_speed)
        self.min_descent_radius = float(min_descent_radius)
        self.dt = float(dt)
        self.barrier = barrier
        self.project = bool(project)
        self.base_frame = base_frame
        self.chunk_size = chunk_size
        self._goal_radius(ws)  # cache it now: a Python float, export-safe

    # -- the contract ---------------------------------------------------------------------
    @property
    def obstacles(self):
        """The goal-relative :class:`~lsdtorch.obstacles.Obstacles` of the barrier, or ``None``."""
        return None if self.barrier is None else self.barrier.obstacles

    @property
    def n(self) -> int:
        """State dimension."""
        return self.energy_model.n

    @property
    def goal(self) -> torch.Tensor:
        """The goal ``x*``, shape ``(n,)``, data coordinates.  Assign to move it."""
        return self._goal

    @goal.setter
    def goal(self, value) -> None:
        g = as_tensor(value, "goal", dtype=self._goal.dtype, device=self._goal.device).reshape(-1)
        if g.shape != (self.n,):
            raise ShapeError(f"goal: expected shape ({self.n},), got {tuple(g.shape)}")
        check_finite(g, "goal")
        self._goal.copy_(g)

    @property
    def workspace(self) -> torch.Tensor:
        """``(2, n)``: lower and upper corners of the training region around the current goal."""
        return self._box + self._goal

    @property
    def region(self) -> torch.Tensor:
        """``(2, n)``: the box where the fit enforced and verified the conditions, around the goal."""
        return self._region + self._goal

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x - x*)``: ``(..., n) -> (...)``, zero at the goal."""
        check_last_dim(x, "x", self.n)
        return self.energy_model(x - self._goal.to(x.dtype))

    def energy_grad(self, x: torch.Tensor) -> torch.Tensor:
        """``grad V(x - x*)``: ``(..., n) -> (..., n)``."""
        check_last_dim(x, "x", self.n)
        return self.energy_model.grad(x - self._goal.to(x.dtype))

    # -- the map ----------------------------------------------------------------------------
    def descent_margin(self, z: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The margin ``m`` the policy guarantees, ``grad V . xdot <= -m``: ``(..., n), (..., n) -> (...)``.

        ``m = |g| max(sigma h, s(z))`` with ``g = grad V(z)`` at goal-relative ``z``,
        ``h = min(|g|, descent_cap)`` (``h = |g|`` without a cap) and ``s`` the descent
        floor (0 without one).
        """
        gn = torch.linalg.vector_norm(g, dim=-1)
        h = gn if self.descent_cap is None else gn.clamp_max(self.descent_cap)
        margin = self.sigma * gn * h
        s0 = self.min_descent_speed
        if s0 is not None:  # descent floor: a larger margin, the same half-space projection
            r0 = self.min_descent_radius or AUTO_DESCENT_RADIUS_FRACTION * float(
                (self._box[1] - self._box[0]).max()
            )
            floor = s0 * (torch.linalg.vector_norm(z, dim=-1) / r0).clamp_max(1.0)
            margin = torch.maximum(margin, floor * gn)
        return margin

    def stabilize(
        self, z: torch.Tensor, u: torch.Tensor, g: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Project the base velocity ``u`` so that it descends ``V`` at goal-relative ``z``.

        ``v = u - max(0, g.u + m) / |g|^2 g`` with ``g = grad V(z)`` and ``m = sigma |g| h``,
        ``h = min(|g|, descent_cap)`` (the closest velocity to ``u`` with ``g.v <= -m``), or,
        with a descent floor ``s(z) = min_descent_speed * min(1, |z| / min_descent_radius)``,
        ``m = |g| max(sigma h, s(z))`` (then ``-g.v / |g| >= s(z)``); at a stationary point
        of ``V`` away from the goal (``|g| < stationary_tol``) ``v`` is the Lemma 3.2
        escape; then ``|v|`` is clipped to ``max_speed`` if set.  A row of ``u`` with a
        NaN or inf entry is replaced by 0 first (so ``v = -sigma g`` there).  Branch-free
        apart from the escape, which is a ``torch.cond`` under ``torch.compile`` and
        ``torch.export``; differentiable in ``z`` and ``u``.  ``docs/stabilizer.md``
        derives it.

        Parameters
        ----------
        z, u : torch.Tensor, shape (..., n)
        g : torch.Tensor, shape (..., n), optional
            ``grad V(z)`` when already known.

        Returns
        -------
        torch.Tensor, shape (..., n)
        """
        if g is None:
            g = self.energy_model.grad(z)
        u = torch.where(
            torch.isfinite(u).all(-1, keepdim=True),
            u,
            torch.zeros((), dtype=u.dtype, device=u.device),
        )
        g2 = (g * g).sum(-1, keepdim=True)  # (..., 1)
        margin = self.descent_margin(z, g).unsqueeze(-1)  # (..., 1)
        excess = torch.relu((g * u).sum(-1, keepdim=True) + margin)  # (..., 1)
        tiny = torch.finfo(z.dtype).tiny ** 0.5
        v = u - (excess / g2.clamp_min(tiny)) * g
        r = self._goal_radius(z)
        stationary = (g2 < self.stationary_tol**2) & (
            (z * z).sum(-1, keepdim=True) > r * r
        )  # (..., 1)
        v = self._escape(z, v, stationary)
        if self.max_speed is not None:
            speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
            v = v * (self.max_speed / speed.clamp_min(self.max_speed))
        return v

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``xdot``: ``(..., n)`` data-coordinate states -> ``(..., n)`` velocities."""
        check_last_dim(x, "x", self.n)
        c = self.chunk_size
        if c is not None and not _tracing() and x.numel() > c * self.n:
            flat = x.reshape(-1, self.n)
            v = torch.cat([self._forward(xc) for xc in flat.split(c)])
            return v.reshape(x.shape)
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        z = x - self._goal.to(x.dtype)
        g = self.energy_model.grad(z)
        if isinstance(self.base, Controller):
            u = self.base(z, energy_grad=g)
        else:
            inp = x if self.base_frame == "data" else z
            u = self.base(inp)
            if not isinstance(u, torch.Tensor) or u.shape != inp.shape:
                got = tuple(u.shape) if isinstance(u, torch.Tensor) else type(u).__name__
                raise ShapeError(
                    f"base: expected an output of the input's shape {tuple(inp.shape)}, got {got}"
                )
        v = self.stabilize(z, u, g) if self.project else u
        if self.barrier is not None:
            v = self.barrier.filter(z, v)
        return v

    def _goal_radius(self, z: torch.Tensor) -> float:
        r = self.__dict__.get("_goal_radius_cache")
        if r is None:  # the goal-relative box only changes with .to(); a float is export-safe
            r = 1e-6 * float((self._box[1] - self._box[0]).max())
            self.__dict__["_goal_radius_cache"] = r
        return r

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self.__dict__.pop("_goal_radius_cache", None)  # a new box may have come in
        self._goal_radius(self._box)

    def _escape(self, z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor) -> torch.Tensor:
        """Lemma 3.2: at a stationary point (``stationary``, shape (..., 1)) move along the most
        negative curvature of ``V``.  The Hessian is only computed when some state needs it."""
        if _tracing():
            return torch.cond(stationary.any(), self._escape_dense, _keep, (z, v, stationary))
        if not bool(stationary.any()):
            return v
        mask = stationary.squeeze(-1)
        v = v.clone()
        v[mask] = self._escape_direction(z[mask])
        return v

    def _escape_dense(
        self, z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor
    ) -> torch.Tensor:
        # every state, no boolean indexing: what torch.cond traces
        return torch.where(stationary, self._escape_direction(z), v)

    def _escape_direction(self, z: torch.Tensor) -> torch.Tensor:
        """``escape_speed`` times the Hessian eigenvector of the smallest eigenvalue, ``(..., n)``."""
        H = self.energy_model.hessian(z)  # (..., n, n)
        _, vec = torch.linalg.eigh(H)
        d = vec[..., 0]
        # both signs decrease V to second order; a deterministic one: d . z <= 0.
        d = torch.where((d * z).sum(-1, keepdim=True) > 0, -d, d)
        return self.escape_speed * d

    def extra_repr(self) -> str:
        floor = (
            ""
            if self.min_descent_speed is None
            else f", min_descent_speed={self.min_descent_speed:.3g}"
        )
        cap = "" if self.descent_cap is None else f", descent_cap={self.descent_cap:.3g}"
        return f"n={self.n}, sigma={self.sigma:.3g}{cap}, max_speed={self.max_speed}{floor}"
