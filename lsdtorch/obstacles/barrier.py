"""The runtime barrier: a closed-form velocity filter that keeps every rollout out of obstacles.

A policy with obstacles applies it last (:class:`~lsdtorch.models.policy.StablePolicy`,
``policy.barrier``); ``docs/obstacles.md`` derives the step bounds.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from .._validation import check_positive
from ..exceptions import DataError, ShapeError
from .collection import DEFAULT_TOL, Obstacles
from .geometry import fmt_point

__all__ = ["ObstacleBarrier", "ObstacleWarning"]


class ObstacleWarning(UserWarning):
    """States handed to :meth:`ObstacleBarrier.filter` lie inside (or on) an obstacle."""


class ObstacleBarrier(nn.Module):
    """Correct velocities near obstacles so that no rollout enters them.

    Parameters
    ----------
    obstacles : Obstacles
        The obstacles, in the coordinates the filter will see (goal-relative in a policy).
    max_step : float
        Largest integration step (time units of the velocities) for which no rollout
        can reach the obstacles: classic RK4 with ``dt <= max_step``, explicit Euler with
        ``dt < 2 max_step``.  Sets ``beta = 1 / (2 max_step)``.
    rate : float, optional
        ``alpha`` of the barrier ``d/dt (d - d_min) >= -alpha (d - d_min)``; default ``beta``.
    clearance : float, optional
        ``d_min``, the distance the states keep from the obstacles (data units, >= 0).
        Default ``1e-6`` times the largest side of the obstacles' bounding box: a flow
        that pushes into an obstacle makes ``d - d_min`` decay geometrically, and
        ``d_min`` keeps such states clear of the boundary tolerance
        :data:`~lsdtorch.obstacles.DEFAULT_TOL`.
    warn_inside : bool
        Warn (:class:`ObstacleWarning`) when a state handed to :meth:`filter` lies inside.

    Examples
    --------
    >>> import torch
    >>> barrier = ObstacleBarrier(Obstacles([[[0, 0], [2, 0], [2, 2], [0, 2]]]), max_step=0.1)
    >>> x = torch.tensor([[3.0, 1.0]], dtype=torch.float64)
    >>> v = torch.tensor([[-100.0, 0.0]], dtype=torch.float64)   # straight at the square
    >>> bool(barrier.filter(x, v)[0, 0] > -5.0 / 0.2)            # at most d / (2 max_step)
    True
    """

    _max_step: torch.Tensor
    _rate: torch.Tensor
    _clearance: torch.Tensor

    def __init__(
        self,
        obstacles: Obstacles,
        max_step: float,
        *,
        rate: float | None = None,
        clearance: float | None = None,
        warn_inside: bool = True,
    ):
        super().__init__()
        if not isinstance(obstacles, Obstacles):
            raise DataError(
                f"obstacles: expected lsdtorch.obstacles.Obstacles, got {type(obstacles).__name__}"
            )
        check_positive(max_step, "max_step")
        if rate is not None:
            check_positive(rate, "rate")
        if clearance is None:
            size = obstacles.bounds()[1] - obstacles.bounds()[0] if obstacles.n_polygons else None
            clearance = 0.0 if size is None else 1e-6 * float(size.max())
        check_positive(clearance, "clearance", allow_zero=True)
        self.obstacles = obstacles
        like = obstacles.vertices
        # buffers, so that state_dict() holds what decides the output (rate NaN: beta)
        for name, value in (
            ("_max_step", float(max_step)),
            ("_rate", math.nan if rate is None else float(rate)),
            ("_clearance", float(clearance)),
        ):
            self.register_buffer(name, torch.tensor(value, dtype=torch.float64, device=like.device))
        self.warn_inside = bool(warn_inside)

    @property
    def max_step(self) -> float:
        """The largest integration step the no-entry guarantee covers (time units)."""
        return float(self._max_step)

    @property
    def rate(self) -> float | None:
        """``alpha`` of the barrier, or ``None`` for the default ``beta = 1 / (2 max_step)``."""
        r = float(self._rate)
        return None if math.isnan(r) else r

    @property
    def clearance(self) -> float:
        """``d_min``, the distance the states keep from the obstacles (data units)."""
        return float(self._clearance)

    def __setstate__(self, state):
        super().__setstate__(state)
        if "_max_step" not in self._buffers:  # pickled when these were plain attributes
            rate = self.__dict__.pop("rate", None)
            for name, value in (
                ("_max_step", self.__dict__.pop("max_step")),
                ("_rate", math.nan if rate is None else rate),
                ("_clearance", self.__dict__.pop("clearance")),
            ):
                self._buffers[name] = torch.tensor(float(value), dtype=torch.float64)

    def extra_repr(self) -> str:
        return f"max_step={self.max_step:.4g}, clearance={self.clearance:.3g}"

    def translated(self, offset) -> ObstacleBarrier:
        """The same barrier round the obstacles moved by ``offset`` ``(2,)``."""
        return ObstacleBarrier(
            self.obstacles.translated(offset),
            self.max_step,
            rate=self.rate,
            clearance=self.clearance,
            warn_inside=self.warn_inside,
        )

    def check_outside(self, x, name: str = "x") -> None:
        """Raise :class:`DataError` when any point lies inside an obstacle or within the clearance.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)
            Points, in the coordinates of the obstacles.
        name : str
            How the message names the argument.
        """
        obs = self.obstacles
        p, _ = obs._prepare(x, name)
        if obs.n_polygons == 0:
            return
        bad = obs.contains(p, tol=self.clearance + DEFAULT_TOL)
        if bad.any():
            first = p[bad.nonzero()[0, 0]].detach().cpu()
            raise DataError(
                f"{name}: expected states outside every obstacle (clearance {self.clearance:g}), "
                f"got {int(bad.sum())} of {p.shape[0]} inside or on one, e.g. {fmt_point(first)}"
            )

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The same as :meth:`filter`."""
        return self.filter(x, v)

    def filter(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Correct velocities ``v`` at ``x`` so no rollout enters an obstacle.

        With ``d`` the signed distance, ``n = grad d`` (unit, pointing out of the
        nearest obstacle), ``s = d - d_min``, ``beta = 1 / (2 max_step)`` and
        ``alpha`` = ``rate`` (default ``beta``):

        1. barrier: ``w = v + max(0, -n . v - alpha s) n``, so ``n . w >= -alpha s``:
           the approach speed is at most ``alpha s`` (in continuous time
           ``s(t) >= s(0) exp(-alpha t) > 0``);
        2. step cap: ``w <- w min(1, beta s / |w|)`` where ``s > 0``, so one step
           ``dt <= max_step`` moves at most ``s / 2``; ``d`` is 1-Lipschitz, so the
           ball of that radius around ``x`` -- the whole step, and every RK4 stage --
           stays at distance ``> d_min`` (see ``docs/obstacles.md`` for the RK4 bound).

        Both are the identity far from the obstacles (``s > |v| / beta`` and
        ``-n . v <= alpha s``), closed-form and differentiable almost everywhere.
        The barrier adds ``lambda n`` with ``lambda >= 0`` and the cap scales by a
        positive factor, so ``grad V . w < 0`` is kept wherever ``grad V . n <= 0``
        (eq. 6 makes that so on the boundary).  States with ``s <= 0`` (a start
        inside an obstacle) get no cap: ``n . w >= alpha |s|`` moves them out by the
        shortest way, and an :class:`ObstacleWarning` says so (``warn_inside = False``
        silences it; :meth:`check_outside` refuses them instead).

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)
            States in the coordinates of the obstacles.
        v : torch.Tensor, shape (..., 2)
            Velocities at ``x``.

        Returns
        -------
        torch.Tensor, shape (..., 2)
        """
        obs = self.obstacles
        if obs.n_polygons == 0:
            return v
        p, lead = obs._prepare(x, "x")
        if v.shape != x.shape:
            raise ShapeError(f"v: expected shape {tuple(x.shape)} like x, got {tuple(v.shape)}")
        u = v.reshape(-1, 2)
        beta = (0.5 / self._max_step).to(u)  # () tensors: no host sync on a GPU
        rate = self._rate.to(u)
        alpha = torch.where(torch.isnan(rate), beta, rate)
        d, ins, e, t, c = obs._query(p)
        d = torch.where(ins, -d, d)  # (B,) signed distance, differentiable in p
        with torch.no_grad():
            n = obs._normals(e, t, p)  # (B, 2) on the boundary
        # c moves with p, so grad n is exact
        r = (p - c) * torch.where(ins, -1.0, 1.0).to(p)[:, None]  # (B, 2)
        n = torch.where(
            (d.abs() <= DEFAULT_TOL)[:, None], n, r / d.abs().clamp_min(DEFAULT_TOL)[:, None]
        )
        s = d - self._clearance.to(d)  # (B,)
        lam = torch.relu(-(n * u).sum(-1) - alpha * s)  # (B,)
        w = u + lam[:, None] * n  # (B, 2)
        outside = s > 0
        speed = torch.linalg.vector_norm(w, dim=-1)  # (B,)
        limit = beta * s.clamp_min(0.0)
        factor = torch.where(
            outside & (speed > limit),
            limit / speed.clamp_min(torch.finfo(w.dtype).tiny),
            torch.ones_like(speed),
        )
        w = w * factor[:, None]
        if self.warn_inside and not bool(outside.all()):
            warnings.warn(
                "ObstacleBarrier.filter: some states lie inside (or within the clearance of) an obstacle; "
                "the barrier pushes them out, but the no-entry guarantee covers starts outside only",
                ObstacleWarning,
                stacklevel=3,
            )
        return w.reshape(*lead, 2)
