"""The stable policy: a velocity field that provably descends a learned energy.

``StablePolicy`` wraps an :class:`~lsdtorch.energy.Energy` ``V`` and any base policy
``u`` (the learned :class:`~lsdtorch.controller.Controller`, or a network of your own)
and returns, at every state (not only on the training grid),

.. math::

    \\dot x = u - \\frac{\\max(0,\\ \\nabla V \\cdot u + \\sigma \\|\\nabla V\\|^2)}
                      {\\|\\nabla V\\|^2} \\nabla V ,

so that ``grad V . xdot <= -sigma ||grad V||^2`` holds everywhere (a closed-form
projection onto a half-space; the identity wherever ``u`` already descends fast
enough).  Where ``grad V`` vanishes away from the goal (a saddle or maximum of
``V``) it moves along the Hessian eigenvector of the smallest eigenvalue, the
escape direction of the paper's Lemma 3.2.  With ``V``'s only minimum at the goal,
every trajectory from a non-stationary start converges to the goal.
"""

from __future__ import annotations

import torch
from torch import nn

from ._validation import as_tensor, check_finite, check_last_dim, check_positive
from .controller import Controller
from .energy import Energy
from .exceptions import ShapeError

__all__ = ["StablePolicy"]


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
    escape_speed : float
        Speed of the Lemma 3.2 escape at stationary points of ``V``.
    stationary_tol : float
        ``||grad V||`` below which a state (not the goal) counts as stationary.
    max_speed : float, optional
        Clip ``||xdot||`` to this (direction kept, so descent is kept).
    dt : float
        The time step of the demonstrations (a sensible default for rollouts).
    region : array-like, shape (2, n), optional
        The box on which the fit enforced and verified the conditions (data
        coordinates at ``goal``); default ``workspace``.
    obstacles : nn.Module, optional
        Goal-relative obstacles with a ``filter(z, v) -> v`` method, applied last (a
        runtime barrier that keeps trajectories out of them).
    project : bool
        Apply the descent projection and the escape (default).  ``False`` gives the
        bare base policy in data coordinates -- *not* stable; used for the
        unconstrained baseline only.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.basis import GaussianRBF
    >>> from lsdtorch.energy import Energy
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

    def __init__(
        self,
        energy: Energy,
        base: nn.Module,
        goal,
        workspace,
        *,
        sigma: float,
        escape_speed: float = 1.0,
        stationary_tol: float = 1e-9,
        max_speed: float | None = None,
        dt: float = 0.01,
        region=None,
        obstacles: nn.Module | None = None,
        project: bool = True,
    ):
        super().__init__()
        n = energy.n
        goal_t = as_tensor(goal, "goal", dtype=energy.weights.dtype).reshape(-1)
        if goal_t.shape != (n,):
            raise ShapeError(f"goal: expected shape ({n},) like the energy, got {tuple(goal_t.shape)}")
        ws = as_tensor(workspace, "workspace", dtype=energy.weights.dtype)
        if ws.shape != (2, n):
            raise ShapeError(f"workspace: expected shape (2, {n}), got {tuple(ws.shape)}")
        check_positive(sigma, "sigma")
        check_positive(escape_speed, "escape_speed")
        check_positive(stationary_tol, "stationary_tol")
        if max_speed is not None:
            check_positive(max_speed, "max_speed")
        check_positive(dt, "dt")
        region_t = ws if region is None else as_tensor(region, "region", dtype=ws.dtype)
        if region_t.shape != (2, n):
            raise ShapeError(f"region: expected shape (2, {n}), got {tuple(region_t.shape)}")
        self.energy_model = energy
        self.base = base
        self.register_buffer("_goal", goal_t.clone())
        self.register_buffer("_box", ws - goal_t)  # goal-relative training box
        self.register_buffer("_region", region_t - goal_t)  # goal-relative certified box
        self.sigma = float(sigma)
        self.escape_speed = float(escape_speed)
        self.stationary_tol = float(stationary_tol)
        self.max_speed = None if max_speed is None else float(max_speed)
        self.dt = float(dt)
        self.obstacles = obstacles
        self.project = bool(project)

    # -- the contract ---------------------------------------------------------------------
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
    def stabilize(self, z: torch.Tensor, u: torch.Tensor, g: torch.Tensor | None = None) -> torch.Tensor:
        """Project the base velocity ``u`` so that it descends ``V`` at goal-relative ``z``.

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
        g2 = (g * g).sum(-1, keepdim=True)
        excess = torch.relu((g * u).sum(-1, keepdim=True) + self.sigma * g2)
        tiny = torch.finfo(z.dtype).tiny ** 0.5
        v = u - excess * g / g2.clamp_min(tiny)
        stationary = (g2.squeeze(-1) < self.stationary_tol**2) & (z.norm(dim=-1) > self._goal_radius(z))
        if stationary.any():
            v = self._escape(z, v, stationary)
        if self.max_speed is not None:
            speed = v.norm(dim=-1, keepdim=True)
            v = v * (self.max_speed / speed.clamp_min(self.max_speed))
        return v

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``xdot``: ``(..., n)`` data-coordinate states -> ``(..., n)`` velocities."""
        check_last_dim(x, "x", self.n)
        z = x - self._goal.to(x.dtype)
        g = self.energy_model.grad(z)
        u = self.base(z, energy_grad=g) if isinstance(self.base, Controller) else self.base(z)
        v = self.stabilize(z, u, g) if self.project else u
        if self.obstacles is not None:
            v = self.obstacles.filter(z, v)
        return v

    def _goal_radius(self, z: torch.Tensor) -> float:
        return 1e-6 * float((self._box[1] - self._box[0]).max())

    def _escape(self, z: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Lemma 3.2: at a stationary point move along the most negative curvature."""
        H = self.energy_model.hessian(z[mask])
        _, vec = torch.linalg.eigh(H)
        d = vec[..., 0]
        # a deterministic sign: point away from the goal's side half-space is arbitrary,
        # both signs decrease V to second order; take the one with d . z <= 0.
        d = torch.where(((d * z[mask]).sum(-1, keepdim=True) > 0), -d, d)
        v = v.clone()
        v[mask] = self.escape_speed * d
        return v

    def extra_repr(self) -> str:
        return f"n={self.n}, sigma={self.sigma:.3g}, max_speed={self.max_speed}"
