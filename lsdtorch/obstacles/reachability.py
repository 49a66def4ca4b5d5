"""Reachability of the goal round obstacles: which feasible grid nodes a flow could bring to it.

A fit refuses obstacles that cut part of its constraint region off from the goal
(:meth:`Reachability.check`): no continuous flow can bring those states to the goal.
:func:`segments_cross` also serves the fit's "nearest visible demonstration point".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import ConfigError, DataError, ShapeError
from .collection import CHUNK_PAIRS, DEFAULT_TOL, Obstacles
from .geometry import fmt_point, segments_intersect

__all__ = ["Reachability", "goal_reachable", "segments_cross"]

#: Largest grid :func:`goal_reachable` builds.
_MAX_GRID_NODES = 10_000_000


@dataclass(frozen=True)
class Reachability:
    """Result of :func:`goal_reachable`: which feasible grid nodes reach the goal.

    The grid is the goal-aligned one of :meth:`lsdtorch.check.workspace.Workspace.grid`: nodes
    ``goal + spacing * k`` inside the box; ``mask.reshape(-1)`` follows its C order.

    Attributes
    ----------
    points : torch.Tensor, shape (n_x, n_y, 2)
        Node positions, data coordinates, float64.
    feasible : torch.Tensor of bool, shape (n_x, n_y)
        Node outside every obstacle (farther than ``margin``).
    link_x : torch.Tensor of bool, shape (n_x - 1, n_y)
        Nodes ``[i, j]`` and ``[i + 1, j]`` both feasible and the segment between them
        crosses no obstacle (so a wall thinner than ``spacing`` still separates them).
    link_y : torch.Tensor of bool, shape (n_x, n_y - 1)
        The same for ``[i, j]`` and ``[i, j + 1]``.
    reachable : torch.Tensor of bool, shape (n_x, n_y)
        Feasible node connected to the goal through links.
    goal_index : tuple of int
        ``(i, j)`` of the goal node.
    spacing : float
        Grid spacing.
    """

    points: torch.Tensor
    feasible: torch.Tensor
    link_x: torch.Tensor
    link_y: torch.Tensor
    reachable: torch.Tensor
    goal_index: tuple[int, int]
    spacing: float

    @property
    def unreachable(self) -> torch.Tensor:
        """torch.Tensor of bool, shape (n_x, n_y): feasible nodes cut off from the goal."""
        return self.feasible & ~self.reachable

    @property
    def n_feasible(self) -> int:
        """Number of feasible nodes."""
        return int(self.feasible.sum())

    @property
    def n_reachable(self) -> int:
        """Number of feasible nodes connected to the goal."""
        return int(self.reachable.sum())

    @property
    def fraction(self) -> float:
        """Reachable share of the feasible nodes, in [0, 1]."""
        return self.n_reachable / max(self.n_feasible, 1)

    @property
    def all_reachable(self) -> bool:
        """True when every feasible node is connected to the goal."""
        return self.n_reachable == self.n_feasible

    def check(self) -> None:
        """Raise :class:`DataError` unless every feasible node reaches the goal."""
        if self.all_reachable:
            return
        bad = self.unreachable.nonzero()
        first = self.points[tuple(bad[0].tolist())]
        n_bad = self.n_feasible - self.n_reachable
        raise DataError(
            f"obstacles: expected every feasible grid node (spacing {self.spacing:g}) to be "
            f"connected to the goal, got {n_bad} of {self.n_feasible} "
            f"({100 * n_bad / self.n_feasible:.1f}%) cut off, e.g. at {fmt_point(first)}"
        )


def goal_reachable(
    obstacles: Obstacles,
    goal,
    workspace_lower,
    workspace_upper,
    spacing: float,
    *,
    margin: float = 0.0,
) -> Reachability:
    """Flood-fill the feasible goal-aligned grid from the goal.

    Nodes are ``goal + spacing * k`` inside ``[workspace_lower, workspace_upper]``
    (the grid of Algorithm 2 and of ``Workspace.grid``). Two 4-neighbours are linked
    when both are feasible (:meth:`Obstacles.feasible_mask` with ``margin``) and the segment
    between them crosses no obstacle. A fit should refuse obstacles that leave
    feasible nodes unreachable (``result.check()``): no continuous flow can bring
    them to the goal.

    Parameters
    ----------
    obstacles : Obstacles
    goal : array-like, shape (2,)
        Goal, in the coordinates of the vertices; inside the box.
    workspace_lower, workspace_upper : array-like, shape (2,)
        Corners of the box.
    spacing : float
        Grid spacing ``eps``, positive.
    margin : float
        Clearance for feasibility, non-negative.

    Returns
    -------
    Reachability

    Raises
    ------
    DataError
        The goal lies inside or on an obstacle (within ``margin``), or outside the box.
    ShapeError, ConfigError
        Bad shapes, or a non-positive spacing / a grid of more than 1e7 nodes.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    check_positive(spacing, "spacing")
    check_positive(margin, "margin", allow_zero=True)
    g = _as_point(goal, "goal")
    lo = _as_point(workspace_lower, "workspace_lower")
    hi = _as_point(workspace_upper, "workspace_upper")
    if not (lo < hi).all():
        raise ShapeError(
            f"workspace_upper: expected every entry > workspace_lower, got "
            f"workspace_lower={lo.tolist()}, workspace_upper={hi.tolist()}"
        )
    if not ((g >= lo) & (g <= hi)).all():
        raise DataError(
            f"goal: expected a point inside the workspace [{lo.tolist()}, {hi.tolist()}], got {g.tolist()}"
        )
    if obstacles.n_polygons:
        d, ins, e, _, _ = obstacles._query(g[None])
        if bool(ins[0]) or float(d[0]) <= margin + DEFAULT_TOL:
            k = int(obstacles.polygon_index.cpu()[int(e[0])])
            where = "inside" if bool(ins[0]) else "on (or within margin of)"
            raise DataError(
                f"goal: expected a point outside every obstacle, got {fmt_point(g)}, which lies "
                f"{where} polygons[{k}] (distance {float(d[0]):.6g} to its boundary)"
            )
    k_lo = torch.ceil((lo - g) / spacing - 1e-9).long()
    k_hi = torch.floor((hi - g) / spacing + 1e-9).long()
    shape = tuple(int(b - a + 1) for a, b in zip(k_lo, k_hi, strict=True))
    if shape[0] * shape[1] > _MAX_GRID_NODES:
        raise ConfigError(
            f"spacing: expected a grid of at most {_MAX_GRID_NODES} nodes, got {shape} "
            f"for spacing {spacing!r}"
        )
    axes = [
        g[i] + torch.arange(int(k_lo[i]), int(k_hi[i]) + 1, dtype=torch.float64) * spacing
        for i in range(2)
    ]
    gx, gy = torch.meshgrid(*axes, indexing="ij")
    pts = torch.stack([gx, gy], -1)  # (n_x, n_y, 2)
    goal_index = (int(-k_lo[0]), int(-k_lo[1]))
    pts[goal_index] = g  # exact goal node
    feas = obstacles.feasible_mask(pts, margin).cpu()  # (n_x, n_y)
    link_x = feas[:-1, :] & feas[1:, :]  # (n_x - 1, n_y)
    link_y = feas[:, :-1] & feas[:, 1:]  # (n_x, n_y - 1)
    if obstacles.n_polygons:
        link_x = link_x & ~segments_cross(obstacles, pts[:-1, :], pts[1:, :], link_x)
        link_y = link_y & ~segments_cross(obstacles, pts[:, :-1], pts[:, 1:], link_y)
    idx = np.arange(shape[0] * shape[1]).reshape(shape)
    lx, ly = link_x.numpy(), link_y.numpy()
    rows = np.concatenate([idx[:-1, :][lx], idx[:, :-1][ly]])
    cols = np.concatenate([idx[1:, :][lx], idx[:, 1:][ly]])
    n_nodes = shape[0] * shape[1]
    graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_nodes, n_nodes))
    _, labels = connected_components(graph, directed=False)
    labels = labels.reshape(shape)
    reach = torch.from_numpy(labels == labels[goal_index]) & feas
    return Reachability(
        points=pts,
        feasible=feas,
        link_x=link_x,
        link_y=link_y,
        reachable=reach,
        goal_index=goal_index,
        spacing=float(spacing),
    )


def segments_cross(
    obstacles: Obstacles, p: torch.Tensor, q: torch.Tensor, active: torch.Tensor
) -> torch.Tensor:
    """Whether segments ``[p, q]`` ``(..., 2)`` touch any obstacle edge, where ``active``."""
    out = torch.zeros(active.shape, dtype=torch.bool)
    sel = active.nonzero(as_tuple=True)
    if not sel[0].numel():
        return out
    p1 = p[sel].numpy()  # (L, 2)
    p2 = q[sel].numpy()
    a = obstacles.vertices.detach().cpu().double().numpy()  # (E, 2)
    b = a[obstacles.next_index.cpu().numpy()]
    hit = np.zeros(p1.shape[0], dtype=bool)
    chunk = max(1, CHUNK_PAIRS // (4 * a.shape[0]))
    for s in range(0, p1.shape[0], chunk):
        h, _ = segments_intersect(
            p1[s : s + chunk, None], p2[s : s + chunk, None], a[None], b[None]
        )
        hit[s : s + chunk] = h.any(-1)
    out[sel] = torch.from_numpy(hit)
    return out


def _as_point(value, name: str) -> torch.Tensor:
    """``value`` as a finite float64 ``(2,)`` tensor."""
    t = as_tensor(value, name, dtype=torch.float64)
    if t.shape != (2,):
        raise ShapeError(f"{name}: expected shape (2,), got shape {tuple(t.shape)}")
    check_finite(t, name)
    return t
