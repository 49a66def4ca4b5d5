"""The feasible region: a box in data coordinates and the eps-grids laid over it.

Grids are aligned with the goal: every node is ``goal + eps * k`` for an integer vector
``k``, so the goal itself is a node (Algorithm 2 starts its expansion there).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._validation import (
    as_tensor,
    check_finite,
    check_memory,
    check_positive,
    check_work,
    max_nodes,
    memory_budget,
)
from ..exceptions import ShapeError

__all__ = ["Grid", "Workspace"]


@dataclass(frozen=True)
class Grid:
    """A regular grid of nodes ``eps * k`` (goal-relative) inside a box.

    Attributes
    ----------
    points : torch.Tensor, shape (n_nodes, n)
        Node coordinates relative to the goal, in C order over ``shape``.
    shape : tuple of int
        Nodes along each axis.
    eps : float
        Spacing.
    origin_index : int
        Row of ``points`` that is the goal (the origin).
    """

    points: torch.Tensor
    shape: tuple[int, ...]
    eps: float
    origin_index: int

    @property
    def n(self) -> int:
        """State dimension."""
        return self.points.shape[1]

    def __len__(self) -> int:
        return self.points.shape[0]


class Workspace:
    """An axis-aligned box ``[lower, upper]`` in data coordinates that contains the goal.

    Parameters
    ----------
    lower, upper : array-like, shape (n,)
        Corners, ``lower < upper``.
    """

    def __init__(self, lower, upper):
        lo = as_tensor(lower, "lower", dtype=torch.float64).reshape(-1)
        hi = as_tensor(upper, "upper", dtype=torch.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise ShapeError(
                f"upper: expected shape {tuple(lo.shape)} like lower, got {tuple(hi.shape)}"
            )
        check_finite(lo, "lower")
        check_finite(hi, "upper")
        if not (lo < hi).all():
            raise ShapeError(
                f"upper: expected every entry > lower, got lower={lo.tolist()}, upper={hi.tolist()}"
            )
        self.lower, self.upper = lo, hi

    @classmethod
    def around(cls, points: torch.Tensor, padding: float = 0.2) -> Workspace:
        """The bounding box of ``points`` ``(N, n)``, padded by ``padding`` times its size per side."""
        check_positive(padding, "padding", allow_zero=True)
        lo, hi = points.min(0).values, points.max(0).values
        size = (hi - lo).clamp_min(1e-9 * float((hi - lo).abs().max()) + 1e-12)
        # A flat direction (a line demonstration) still gets a box of real extent.
        size = torch.maximum(size, 0.25 * size.max().expand_as(size))
        return cls(lo - padding * size, hi + padding * size)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.lower.shape[0]

    @property
    def size(self) -> torch.Tensor:
        """Side lengths, shape ``(n,)``."""
        return self.upper - self.lower

    def as_tensor(self) -> torch.Tensor:
        """``(2, n)``: lower and upper corners (the saved-policy ``workspace`` contract)."""
        return torch.stack([self.lower, self.upper])

    def padded(self, fraction: float) -> Workspace:
        """The box grown by ``fraction`` of its size on every side."""
        return Workspace(self.lower - fraction * self.size, self.upper + fraction * self.size)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., n)`` data-coordinate points -> ``(...)`` bool."""
        return ((x >= self.lower.to(x)) & (x <= self.upper.to(x))).all(-1)

    def grid(self, goal: torch.Tensor, eps: float, *, unit: float = 1.0) -> Grid:
        """The goal-aligned ``eps``-grid of nodes inside the box.

        Parameters
        ----------
        goal : torch.Tensor, shape (n,)
            Must lie inside the box.
        eps : float
            Spacing (data units), positive.
        unit : float
            Data length of one unit of this box, for messages in the user's units (a
            canonical-frame box passes its frame's length).

        Raises
        ------
        ConfigError
            A grid over the work or memory budget (:func:`~lsdtorch._validation.max_nodes`,
            :func:`~lsdtorch._validation.memory_budget`), before anything is allocated,
            saying which ``eps`` would fit.
        """
        check_positive(eps, "eps")
        goal = goal.to(torch.float64)
        if not self.contains(goal):
            raise ShapeError(
                f"goal: expected a point inside the workspace {self.as_tensor().tolist()}, got {goal.tolist()}"
            )
        lo_f = torch.ceil((self.lower - goal) / eps - 1e-9)
        hi_f = torch.floor((self.upper - goal) / eps + 1e-9)
        nodes = float(torch.prod(hi_f - lo_f + 1))
        n = self.n
        # points, values, gradients, ranks, masks, neighbour pairs: about 8 (6n + 4) bytes a node
        need = nodes * 8 * (6 * n + 4)
        what = f"the eps-grid of {nodes:.3g} nodes (eps={eps * unit:.4g}, n={n})"
        fit_eps = eps * unit * max(need / memory_budget(), nodes / max_nodes()) ** (1.0 / n)
        fits = f"expected eps >= {fit_eps:.4g} (data units), or search='adaptive' (no full grid)"
        check_work(nodes, what, fits)
        check_memory(need, what, fits)
        lo, hi = lo_f.long(), hi_f.long()
        axes = [
            torch.arange(int(a), int(b) + 1, dtype=torch.float64) * eps
            for a, b in zip(lo, hi, strict=True)
        ]
        shape = tuple(len(a) for a in axes)
        mesh = torch.meshgrid(*axes, indexing="ij")
        points = torch.stack([m.reshape(-1) for m in mesh], dim=-1)
        idx = (-lo).tolist()
        origin = 0
        for k, s in zip(idx, shape, strict=True):
            origin = origin * s + k
        return Grid(points=points, shape=shape, eps=float(eps), origin_index=int(origin))

    def sample(self, n_points: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n_points`` uniform random points in the box, shape ``(n_points, n)``, data coordinates."""
        u = torch.rand(n_points, self.n, dtype=torch.float64, generator=generator)
        return self.lower + u * self.size

    def __repr__(self) -> str:
        return f"Workspace(lower={self.lower.tolist()}, upper={self.upper.tolist()})"
