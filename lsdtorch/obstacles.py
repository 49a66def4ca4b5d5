"""Polygonal obstacles: the infeasible regions of the paper's eqs. (6)-(7).

The paper (Sec. III-A) assumes every infeasible region is bounded by a closed polytope
whose normal ``N(x)`` at each boundary point ``x in O`` points into the feasible states.
This module supplies that geometry in 2-D:

- :class:`Polygon`, one simple (possibly non-convex) polygon, validated at construction;
- :class:`Obstacles`, a collection of disjoint polygons held as buffers of an
  ``nn.Module``, with batched queries over ``(..., 2)`` points: :meth:`Obstacles.contains`,
  :meth:`Obstacles.signed_distance`, :meth:`Obstacles.closest_boundary_point`,
  :meth:`Obstacles.outward_normal`, :meth:`Obstacles.signed_distance_gradient`,
  :meth:`Obstacles.feasible_mask`; the boundary samples ``O`` with their outward normals
  ``N`` (:meth:`Obstacles.sample_boundary`, used by Algorithm 2 lines 4-6 and Algorithm 3
  lines 2-4); and a flood fill (:meth:`Obstacles.goal_reachable`) that tells whether every
  feasible grid node is connected to the goal;
- JSON files ``{"polygons": [[[x, y], ...], ...]}`` (:meth:`Obstacles.to_json`,
  :meth:`Obstacles.from_json`, :func:`load_obstacles`).

Conventions
-----------
- Vertices are in data coordinates (the same units as the demonstrations); use
  :meth:`Obstacles.relative_to` (or :meth:`Obstacles.translated`) to move them to
  goal-relative coordinates ``x = position - x*``.
- Orientation: both orientations are accepted; vertices are *stored counter-clockwise*
  (interior on the left of each edge). A clockwise input is reversed, which keeps its
  first vertex first: ``v0, v1, ..., v_{k-1}`` becomes ``v0, v_{k-1}, ..., v1``.
  :attr:`Polygon.was_clockwise` records it. Edge ``i`` joins stored vertices ``i`` and
  ``i + 1`` (mod ``k``); error messages about self-intersections number edges in the
  order the vertices were *given*.
- Normals ``N`` are unit vectors pointing out of the obstacle, i.e. into the feasible
  states, as the paper requires. On an edge it is the edge normal; at a vertex it is the
  normalised sum of the two adjacent edge normals (the bisector of the exterior angle,
  for convex and reflex vertices alike).
- The boundary counts as *inside* an obstacle (infeasible): :meth:`Obstacles.contains`
  is true up to a distance ``tol`` outside.
- Polygons of one collection must be disjoint (no shared points, none inside another):
  then the signed distance of the union is exact everywhere. Holes are not supported.
- Only the plane is supported: polytopes in ``n > 2`` dimensions are not yet implemented,
  and 3-D vertices raise :class:`~lsdtorch.exceptions.ShapeError`.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ._validation import as_tensor, check_finite, check_positive
from .exceptions import ConfigError, DataError, ShapeError

__all__ = [
    "DEFAULT_TOL",
    "ObstacleWarning",
    "Obstacles",
    "Polygon",
    "Reachability",
    "load_obstacles",
]

#: Absolute distance (data units) within which a point counts as on the boundary.
DEFAULT_TOL = 1e-9

#: Keys a JSON obstacle file may hold.
_JSON_KEYS = ("description", "polygons", "units")

#: Largest number of (point, edge) pairs evaluated at once (memory bound).
_CHUNK_PAIRS = 1 << 22

#: Largest grid :meth:`Obstacles.goal_reachable` builds.
_MAX_GRID_NODES = 10_000_000


class ObstacleWarning(UserWarning):
    """States handed to :meth:`Obstacles.filter` lie inside (or on) an obstacle."""


def _fmt(p) -> str:
    """``(x, y)`` with 6 significant digits."""
    return "(" + ", ".join(f"{float(c):.6g}" for c in p) + ")"


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2-D cross product ``a_x b_y - a_y b_x`` over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segments_intersect(p1, p2, q1, q2, rtol: float = 1e-12):
    """Whether closed segments ``[p1, p2]`` and ``[q1, q2]`` share a point (numpy, broadcast).

    Parameters
    ----------
    p1, p2, q1, q2 : numpy.ndarray, shape (..., 2)
        Segment end points; leading dimensions broadcast.
    rtol : float
        Relative tolerance: touching within ``rtol`` of the segment lengths counts.

    Returns
    -------
    hit : numpy.ndarray of bool, shape (...)
    point : numpy.ndarray, shape (..., 2)
        A common point where ``hit`` (the first one along ``p`` for overlaps), else NaN.
    """
    d1 = p2 - p1
    d2 = q2 - q1
    r = q1 - p1
    l1 = np.linalg.norm(d1, axis=-1)
    l2 = np.linalg.norm(d2, axis=-1)
    den = _cross(d1, d2)
    parallel = np.abs(den) <= rtol * l1 * l2
    safe = np.where(parallel, 1.0, den)
    t = _cross(r, d2) / safe
    u = _cross(r, d1) / safe
    hit_cross = ~parallel & (t >= -rtol) & (t <= 1 + rtol) & (u >= -rtol) & (u <= 1 + rtol)
    # Parallel: intersect only when collinear and the parameter intervals overlap.
    scale = np.maximum(l1, l2)
    collinear = parallel & (np.abs(_cross(r, d1)) <= rtol * scale * np.maximum(l1, 1e-300))
    l1sq = np.where(l1 > 0, l1 * l1, 1.0)
    s0 = (r * d1).sum(-1) / l1sq
    s1 = ((q2 - p1) * d1).sum(-1) / l1sq
    lo = np.maximum(np.minimum(s0, s1), 0.0)
    hi = np.minimum(np.maximum(s0, s1), 1.0)
    hit_par = collinear & (lo <= hi + rtol)
    hit = hit_cross | hit_par
    tt = np.where(hit_cross, t, np.where(hit_par, lo, np.nan))
    point = p1 + tt[..., None] * d1
    return hit, point


def _validate_polygon(vertices, name: str) -> tuple[np.ndarray, bool]:
    """Check one polygon; return ``(ccw_vertices (k, 2) float64, was_clockwise)``."""
    if isinstance(vertices, Polygon):
        return vertices.vertices.numpy().copy(), vertices.was_clockwise
    v = as_tensor(vertices, name, dtype=torch.float64)
    if v.ndim == 2 and v.shape[1] > 2:
        raise ShapeError(
            f"{name}: expected vertices of shape (k, 2); polytope obstacles in n > 2 "
            f"dimensions are not yet supported, got shape {tuple(v.shape)}"
        )
    if v.ndim != 2 or v.shape[1] != 2:
        raise ShapeError(f"{name}: expected vertices of shape (k, 2), got shape {tuple(v.shape)}")
    if v.shape[0] < 3:
        raise ShapeError(f"{name}: expected at least 3 vertices, got {v.shape[0]}")
    check_finite(v, name)
    p = v.detach().cpu().numpy()
    k = p.shape[0]
    scale = float(np.abs(p - p.mean(0)).max())
    # Repeated vertices (any pair, including a closing copy of the first vertex).
    diff = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)  # (k, k)
    iu, ju = np.triu_indices(k, 1)
    rep = diff[iu, ju] <= 1e-9 * max(scale, 1e-300)
    if rep.any():
        i, j = int(iu[rep][0]), int(ju[rep][0])
        hint = (
            " (do not repeat the first vertex at the end: polygons are closed implicitly)"
            if (i, j) == (0, k - 1)
            else ""
        )
        raise DataError(
            f"{name}: expected distinct vertices, got vertices {i} and {j} both at {_fmt(p[i])}{hint}"
        )
    a = p
    b = np.roll(p, -1, axis=0)  # edge i: vertex i -> i + 1
    # Adjacent edges may only share their common vertex: no folding back along a line.
    e_in = a - np.roll(a, 1, axis=0)  # edge i-1 direction, arriving at vertex i
    e_out = b - a  # edge i direction, leaving vertex i
    l_in = np.linalg.norm(e_in, axis=-1)
    l_out = np.linalg.norm(e_out, axis=-1)
    fold = (np.abs(_cross(e_in, e_out)) <= 1e-12 * l_in * l_out) & ((e_in * e_out).sum(-1) < 0)
    if fold.any():
        i = int(np.flatnonzero(fold)[0])
        raise DataError(
            f"{name}: edges {(i - 1) % k} and {i} overlap (the boundary folds back on "
            f"itself at vertex {i}, {_fmt(p[i])}); expected a simple polygon"
        )
    # Non-adjacent edges must not touch at all.
    ii, jj = np.triu_indices(k, 2)
    keep = ~((ii == 0) & (jj == k - 1))
    ii, jj = ii[keep], jj[keep]
    if ii.size:
        hit, point = _segments_intersect(a[ii], b[ii], a[jj], b[jj])
        if hit.any():
            m = int(np.flatnonzero(hit)[0])
            raise DataError(
                f"{name}: edges {int(ii[m])} and {int(jj[m])} intersect at {_fmt(point[m])}; "
                f"expected a simple (non-self-intersecting) polygon"
            )
    area2 = float(_cross(a, b).sum())  # twice the signed area
    if abs(area2) <= 1e-12 * max(scale, 1e-300) ** 2:
        raise DataError(f"{name}: expected a polygon of non-zero area, got all vertices collinear")
    clockwise = area2 < 0
    if clockwise:
        p = np.concatenate([p[:1], p[:0:-1]], axis=0)
    return np.ascontiguousarray(p), clockwise


class Polygon:
    """A simple polygon in the plane, convex or not, validated at construction.

    Parameters
    ----------
    vertices : array-like, shape (k, 2)
        Vertices in order (either orientation), ``k >= 3``, without repeating the first
        vertex at the end. Stored counter-clockwise (see the module docstring).
    name : str
        How error messages refer to the argument.

    Raises
    ------
    ShapeError
        Not ``(k, 2)``, fewer than 3 vertices, or 3-D vertices (not yet supported).
    DataError
        NaN/inf, a repeated vertex, a self-intersection, or zero area.

    Examples
    --------
    >>> square_cw = Polygon([[0, 0], [0, 1], [1, 1], [1, 0]])
    >>> square_cw.was_clockwise, square_cw.area
    (True, 1.0)
    >>> square_cw.vertices.tolist()
    [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    """

    def __init__(self, vertices, *, name: str = "vertices"):
        p, cw = _validate_polygon(vertices, name)
        self._vertices = torch.from_numpy(p)
        self.was_clockwise: bool = bool(cw)

    @property
    def vertices(self) -> torch.Tensor:
        """torch.Tensor, shape (k, 2): float64 vertices, counter-clockwise (a copy)."""
        return self._vertices.clone()

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``k``."""
        return int(self._vertices.shape[0])

    @property
    def area(self) -> float:
        """Enclosed area (positive), data units squared."""
        p = self._vertices.numpy()
        return 0.5 * float(_cross(p, np.roll(p, -1, axis=0)).sum())

    def __repr__(self) -> str:
        return f"Polygon(n_vertices={self.n_vertices}, area={self.area:.6g})"


@dataclass(frozen=True)
class Reachability:
    """Result of :meth:`Obstacles.goal_reachable`: which feasible grid nodes reach the goal.

    The grid is the goal-aligned one of :meth:`lsdtorch.workspace.Workspace.grid`: nodes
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
            f"({100 * n_bad / self.n_feasible:.1f}%) cut off, e.g. at {_fmt(first)}"
        )


class Obstacles(nn.Module):
    """A collection of disjoint polygonal obstacles with batched geometric queries.

    The vertices live in float64 buffers, so the module pickles, ``torch.save``\\ s and
    follows ``.to(device)``. Queries run on the device and in the floating dtype of their
    input ``x``.

    Parameters
    ----------
    polygons : sequence of Polygon or array-like, each of shape (k_i, 2)
        The obstacles, in data coordinates; may be empty (no obstacle). Each is validated
        as by :class:`Polygon` and named ``polygons[i]`` in error messages.
    units : str, optional
        Free-form unit label kept in JSON files (e.g. ``"mm"``).
    description : str, optional
        Free-form description kept in JSON files.

    Raises
    ------
    ShapeError, DataError
        An invalid polygon (see :class:`Polygon`), or two polygons that intersect or
        nest.

    Attributes
    ----------
    vertices : torch.Tensor, shape (n_vertices, 2)
        All vertices, polygon after polygon, each counter-clockwise.
    polygon_index : torch.Tensor of int64, shape (n_vertices,)
        Polygon of each vertex (and of the edge that starts there).
    next_index : torch.Tensor of int64, shape (n_vertices,)
        Row of the vertex that follows each one on its polygon; edge ``e`` joins
        ``vertices[e]`` and ``vertices[next_index[e]]``.
    edge_normals : torch.Tensor, shape (n_vertices, 2)
        Outward unit normal of each edge.
    vertex_normals : torch.Tensor, shape (n_vertices, 2)
        Outward unit normal at each vertex (normalised sum of its edges' normals).

    Examples
    --------
    >>> import torch
    >>> obs = Obstacles([[[0, 0], [2, 0], [2, 2], [0, 2]]])
    >>> x = torch.tensor([[1.0, 1.0], [3.0, 1.0], [2.0, 0.5]])
    >>> obs.contains(x)
    tensor([ True, False,  True])
    >>> obs.signed_distance(x)
    tensor([-1.,  1.,  0.])
    >>> obs.outward_normal(x)[1]
    tensor([1., 0.])
    """

    vertices: torch.Tensor
    polygon_index: torch.Tensor
    next_index: torch.Tensor
    edge_normals: torch.Tensor
    vertex_normals: torch.Tensor

    def __init__(
        self,
        polygons: Sequence,
        *,
        units: str | None = None,
        description: str | None = None,
    ):
        super().__init__()
        if isinstance(polygons, Polygon):
            raise ShapeError(
                "polygons: expected a sequence of polygons, got a single Polygon; wrap it in a list"
            )
        if isinstance(polygons, np.ndarray | torch.Tensor) and polygons.ndim == 2:
            raise ShapeError(
                f"polygons: expected a sequence of polygons, each (k, 2), got a single array of "
                f"shape {tuple(polygons.shape)}; wrap it in a list"
            )
        if isinstance(polygons, str) or not isinstance(
            polygons, Sequence | np.ndarray | torch.Tensor
        ):
            raise DataError(
                f"polygons: expected a sequence of polygons, got {type(polygons).__name__}"
            )
        polys = [Polygon(p, name=f"polygons[{i}]") for i, p in enumerate(polygons)]
        _check_disjoint(polys)
        self.units = units
        self.description = description
        self.n_polygons = len(polys)
        sizes = [p.n_vertices for p in polys]
        if polys:
            verts = torch.cat([p.vertices for p in polys])  # (V, 2)
        else:
            verts = torch.zeros(0, 2, dtype=torch.float64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        poly_idx = np.repeat(np.arange(len(polys)), sizes).astype(np.int64)
        nxt = np.arange(len(verts), dtype=np.int64) + 1
        prv = np.arange(len(verts), dtype=np.int64) - 1
        for i in range(len(polys)):
            nxt[offsets[i + 1] - 1] = offsets[i]
            prv[offsets[i]] = offsets[i + 1] - 1
        nxt_t = torch.from_numpy(nxt)
        d = verts[nxt_t] - verts  # (V, 2) edge directions
        en = torch.stack([d[:, 1], -d[:, 0]], -1) + 0.0  # + 0.0: no negative zeros
        en = en / torch.linalg.vector_norm(en, dim=-1, keepdim=True)  # (V, 2) outward
        vn = en + en[torch.from_numpy(prv)]  # vertex i: edge i and edge i-1
        vn = vn / torch.linalg.vector_norm(vn, dim=-1, keepdim=True) + 0.0
        self.register_buffer("vertices", verts)
        self.register_buffer("polygon_index", torch.from_numpy(poly_idx))
        self.register_buffer("next_index", nxt_t)
        self.register_buffer("offsets", torch.from_numpy(offsets))
        self.register_buffer("edge_normals", en)
        self.register_buffer("vertex_normals", vn)
        # runtime barrier (see :meth:`configure_barrier` and :meth:`filter`)
        self.max_step: float | None = None
        self.rate: float | None = None
        self.clearance: float = 0.0
        self.warn_inside: bool = True

    # ------------------------------------------------------------------ structure

    @property
    def polygons(self) -> list[Polygon]:
        """list of Polygon: the obstacles, counter-clockwise, on the CPU in float64."""
        v = self.vertices.detach().to("cpu", torch.float64)
        o = self.offsets.tolist()
        return [Polygon(v[o[i] : o[i + 1]], name=f"polygons[{i}]") for i in range(self.n_polygons)]

    def __len__(self) -> int:
        return self.n_polygons

    def extra_repr(self) -> str:
        return f"n_polygons={self.n_polygons}, n_vertices={self.vertices.shape[0]}"

    def bounds(self) -> torch.Tensor:
        """Bounding box of all obstacles.

        Returns
        -------
        torch.Tensor, shape (2, 2)
            ``[[x_min, y_min], [x_max, y_max]]`` (the ``(2, n)`` lower/upper layout of
            ``policy.workspace``).

        Raises
        ------
        DataError
            If there is no obstacle.
        """
        if self.n_polygons == 0:
            raise DataError("obstacles: bounds() needs at least one polygon, got none")
        return torch.stack([self.vertices.min(0).values, self.vertices.max(0).values])

    def translated(self, offset) -> Obstacles:
        """A copy with every vertex moved by ``offset``.

        Parameters
        ----------
        offset : array-like, shape (2,)

        Returns
        -------
        Obstacles
            On the device of this one, vertices ``vertices + offset``.
        """
        off = as_tensor(offset, "offset", dtype=torch.float64).reshape(-1)
        if off.shape != (2,):
            raise ShapeError(
                f"offset: expected shape (2,), got shape {tuple(as_tensor(offset, 'offset').shape)}"
            )
        check_finite(off, "offset")
        polys = [p.vertices + off for p in self.polygons]
        out = Obstacles(polys, units=self.units, description=self.description)
        out.max_step, out.rate, out.clearance = self.max_step, self.rate, self.clearance
        out.warn_inside = self.warn_inside
        return out.to(self.vertices.device)

    def relative_to(self, goal) -> Obstacles:
        """The obstacles in goal-relative coordinates ``x = position - goal``.

        Parameters
        ----------
        goal : array-like, shape (2,)
            The goal ``x*`` in data coordinates.
        """
        g = as_tensor(goal, "goal", dtype=torch.float64)
        return self.translated(-g)

    # ------------------------------------------------------------------ queries

    def _prepare(self, x, name: str) -> tuple[torch.Tensor, tuple[int, ...]]:
        """``x`` as a float tensor ``(B, 2)`` and the leading shape."""
        t = as_tensor(x, name)
        if t.ndim >= 1 and t.shape[-1] != 2:
            raise ShapeError(
                f"{name}: expected points of shape (..., 2) (obstacles are 2-D; n > 2 is not yet "
                f"supported), got shape {tuple(t.shape)}"
            )
        if t.ndim < 1:
            raise ShapeError(f"{name}: expected points of shape (..., 2), got a scalar")
        return t.reshape(-1, 2), tuple(t.shape[:-1])

    def _query(self, p: torch.Tensor):
        """Nearest boundary data for flat points ``p`` ``(B, 2)``.

        Returns distance ``(B,)`` (differentiable in ``p``), inside ``(B,)`` bool, nearest
        edge ``(B,)`` int64, its parameter ``t`` in [0, 1] ``(B,)`` and the nearest point
        ``(B, 2)``.
        """
        dtype, device = p.dtype, p.device
        if p.shape[0] == 0:
            z = p.new_zeros(0)
            return z, z.bool(), z.long(), z, p.new_zeros(0, 2)
        a = self.vertices.to(device=device, dtype=dtype)  # (E, 2)
        b = a[self.next_index.to(device)]  # (E, 2)
        ab = b - a  # (E, 2)
        len2 = (ab * ab).sum(-1)  # (E,)
        poly = self.polygon_index.to(device)
        n_e = a.shape[0]
        n_b = p.shape[0]
        chunk = max(1, _CHUNK_PAIRS // max(n_e, 1))
        dist, inside, edge, tpar, near = [], [], [], [], []
        safe_dy = torch.where(ab[:, 1] == 0, torch.ones_like(ab[:, 1]), ab[:, 1])  # (E,)
        for s in range(0, n_b, chunk):
            q = p[s : s + chunk]  # (b, 2)
            ap = q[:, None, :] - a  # (b, E, 2)
            t = ((ap * ab).sum(-1) / len2).clamp(0.0, 1.0)  # (b, E)
            c = a + t[..., None] * ab  # (b, E, 2)
            d2 = ((q[:, None, :] - c) ** 2).sum(-1)  # (b, E)
            d2min, e = d2.min(-1)  # (b,)
            # Crossing number per polygon (half-open rule in y).
            qy = q[:, 1:2]  # (b, 1)
            straddle = (a[:, 1] > qy) != (b[:, 1] > qy)  # (b, E)
            x_int = a[:, 0] + (qy - a[:, 1]) * ab[:, 0] / safe_dy  # (b, E)
            crossing = (straddle & (q[:, 0:1] < x_int)).to(torch.int32)  # (b, E)
            counts = torch.zeros(q.shape[0], self.n_polygons, dtype=torch.int32, device=device)
            counts.index_add_(1, poly, crossing)  # (b, P)
            ins = (counts % 2 == 1).any(-1)  # (b,)
            # sqrt with a finite (zero) gradient where the point is on the boundary.
            root = torch.sqrt(d2min.clamp_min(torch.finfo(dtype).tiny))
            dist.append(torch.where(d2min > 0, root, torch.zeros_like(root)))
            inside.append(ins)
            edge.append(e)
            tpar.append(t.gather(1, e[:, None])[:, 0])
            near.append(c.gather(1, e[:, None, None].expand(-1, 1, 2))[:, 0])
        return torch.cat(dist), torch.cat(inside), torch.cat(edge), torch.cat(tpar), torch.cat(near)

    def _empty_check(self, what: str) -> None:
        if self.n_polygons == 0:
            raise DataError(f"obstacles: {what} needs at least one polygon, got none")

    def contains(self, x, tol: float = DEFAULT_TOL) -> torch.Tensor:
        """Whether points lie in an obstacle, its boundary included.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)
            Points, in the coordinates of the vertices.
        tol : float
            Points up to this distance outside the boundary count as inside (data units,
            non-negative).

        Returns
        -------
        torch.Tensor of bool, shape (...)
        """
        check_positive(tol, "tol", allow_zero=True)
        p, lead = self._prepare(x, "x")
        if self.n_polygons == 0:
            return torch.zeros(lead, dtype=torch.bool, device=p.device)
        with torch.no_grad():
            d, ins, *_ = self._query(p)
        return (ins | (d <= tol)).reshape(lead)

    def signed_distance(self, x) -> torch.Tensor:
        """Exact Euclidean distance to the nearest obstacle boundary, negative inside.

        Differentiable in ``x`` by autograd away from the boundary and from points
        equidistant to two edges; :meth:`signed_distance_gradient` gives the gradient in
        closed form.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)

        Returns
        -------
        torch.Tensor, shape (...)
            ``+inf`` everywhere when there is no obstacle.
        """
        p, lead = self._prepare(x, "x")
        if self.n_polygons == 0:
            return torch.full(lead, math.inf, dtype=p.dtype, device=p.device)
        d, ins, *_ = self._query(p)
        return (torch.where(ins, -d, d) + 0.0).reshape(lead)

    def closest_boundary_point(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """The nearest point on any obstacle boundary and the outward normal there.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)

        Returns
        -------
        points : torch.Tensor, shape (..., 2)
            Nearest boundary points.
        normals : torch.Tensor, shape (..., 2)
            Outward unit normals ``N`` at those points: the edge normal, or the vertex
            normal where the nearest point is a vertex.
        """
        self._empty_check("closest_boundary_point()")
        p, lead = self._prepare(x, "x")
        _, _, e, t, c = self._query(p)
        n = self._normals(e, t, p)
        return c.reshape(*lead, 2), n.reshape(*lead, 2)

    def _normals(self, e: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Outward normals ``(B, 2)`` at parameter ``t`` ``(B,)`` of edges ``e`` ``(B,)``."""
        en = self.edge_normals.to(like)[e]  # (B, 2)
        vn = self.vertex_normals.to(like)  # (E, 2)
        nxt = self.next_index.to(like.device)[e]  # (B,)
        at_start = (t <= 0.0)[:, None]
        at_end = (t >= 1.0)[:, None]
        return torch.where(at_start, vn[e], torch.where(at_end, vn[nxt], en))

    def outward_normal(self, x) -> torch.Tensor:
        """The outward unit normal ``N`` at the boundary point nearest to each ``x``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)

        Returns
        -------
        torch.Tensor, shape (..., 2)
        """
        return self.closest_boundary_point(x)[1]

    def signed_distance_gradient(self, x) -> torch.Tensor:
        """Closed-form gradient of :meth:`signed_distance`, a unit vector pointing outward.

        ``(x - c) / |x - c|`` outside and ``(c - x) / |x - c|`` inside, with ``c`` the
        nearest boundary point; on the boundary (closer than :data:`DEFAULT_TOL`) the
        outward normal of :meth:`outward_normal`. Away from the medial axis it is the
        exact gradient; on it, one of the one-sided gradients.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)

        Returns
        -------
        torch.Tensor, shape (..., 2)
        """
        self._empty_check("signed_distance_gradient()")
        p, lead = self._prepare(x, "x")
        with torch.no_grad():
            d, ins, e, t, c = self._query(p)
        n = self._normals(e, t, p)
        sign = torch.where(ins, -1.0, 1.0).to(p)  # (B,)
        g = sign[:, None] * (p - c) / d[:, None]  # (B, 2)
        g = torch.where((d <= DEFAULT_TOL)[:, None], n, g)
        return g.reshape(*lead, 2)

    def feasible_mask(self, grid_points, margin: float = 0.0) -> torch.Tensor:
        """True for points outside every obstacle (and farther than ``margin`` from it).

        Boundary points are infeasible (``contains`` with ``tol = margin + DEFAULT_TOL``).

        Parameters
        ----------
        grid_points : torch.Tensor, shape (..., 2)
        margin : float
            Clearance required, data units, non-negative.

        Returns
        -------
        torch.Tensor of bool, shape (...)
        """
        check_positive(margin, "margin", allow_zero=True)
        self._prepare(grid_points, "grid_points")
        return ~self.contains(grid_points, tol=margin + DEFAULT_TOL)

    def check_outside(self, x, name: str = "x") -> None:
        """Raise :class:`DataError` when any point lies inside or on an obstacle.

        Parameters
        ----------
        x : torch.Tensor, shape (..., 2)
            Points, in the coordinates of the vertices (goal-relative for
            ``policy.obstacles``).
        name : str
            How the message names the argument.
        """
        p, _ = self._prepare(x, name)
        if self.n_polygons == 0:
            return
        bad = self.contains(p, tol=self.clearance + DEFAULT_TOL)
        if bad.any():
            first = p[bad.nonzero()[0, 0]].detach().cpu()
            raise DataError(
                f"{name}: expected states outside every obstacle (clearance {self.clearance:g}), "
                f"got {int(bad.sum())} of {p.shape[0]} inside or on one, e.g. {_fmt(first)}"
            )

    # ------------------------------------------------------------------ runtime barrier

    def configure_barrier(
        self, max_step: float, *, rate: float | None = None, clearance: float | None = None
    ) -> Obstacles:
        """Set the parameters of :meth:`filter` (in place; returns ``self``).

        Parameters
        ----------
        max_step : float
            Largest integration step (time units of the velocities) for which no
            rollout can reach the obstacles: classic RK4 with ``dt <= max_step``,
            explicit Euler with ``dt < 2 max_step``.  Sets ``beta = 1 / (2 max_step)``.
        rate : float, optional
            ``alpha`` of the barrier ``d/dt (d - d_min) >= -alpha (d - d_min)``;
            default ``beta``.
        clearance : float, optional
            ``d_min``, the distance the states keep from the obstacles (data units, >= 0).
            Default ``1e-6`` times the largest side of the obstacles' bounding box: a flow
            that pushes into an obstacle makes ``d - d_min`` decay geometrically, and
            ``d_min`` keeps such states clear of the boundary tolerance :data:`DEFAULT_TOL`.
        """
        check_positive(max_step, "max_step")
        if rate is not None:
            check_positive(rate, "rate")
        if clearance is None:
            clearance = (
                1e-6 * float((self.bounds()[1] - self.bounds()[0]).max())
                if self.n_polygons
                else 0.0
            )
        check_positive(clearance, "clearance", allow_zero=True)
        self.max_step = float(max_step)
        self.rate = None if rate is None else float(rate)
        self.clearance = float(clearance)
        return self

    def filter(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The runtime barrier: correct velocities ``v`` at ``x`` so no rollout enters an obstacle.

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
            States in the coordinates of the vertices.
        v : torch.Tensor, shape (..., 2)
            Velocities at ``x``.

        Returns
        -------
        torch.Tensor, shape (..., 2)
        """
        if self.n_polygons == 0:
            return v
        if self.max_step is None:
            raise DataError(
                "obstacles: filter() needs configure_barrier(max_step=...) first, got no max_step"
            )
        p, lead = self._prepare(x, "x")
        if v.shape != x.shape:
            raise ShapeError(f"v: expected shape {tuple(x.shape)} like x, got {tuple(v.shape)}")
        u = v.reshape(-1, 2)
        beta = 1.0 / (2.0 * self.max_step)
        alpha = beta if self.rate is None else self.rate
        d, ins, e, t, c = self._query(p)
        d = torch.where(ins, -d, d)  # (B,) signed distance, differentiable in p
        with torch.no_grad():
            n = self._normals(e, t, p)  # (B, 2) on the boundary
        r = (p - c) * torch.where(ins, -1.0, 1.0).to(p)[
            :, None
        ]  # (B, 2); c moves with p, so grad n is exact
        n = torch.where(
            (d.abs() <= DEFAULT_TOL)[:, None], n, r / d.abs().clamp_min(DEFAULT_TOL)[:, None]
        )
        s = d - self.clearance  # (B,)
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
                "Obstacles.filter: some states lie inside (or within the clearance of) an obstacle; "
                "the barrier pushes them out, but the no-entry guarantee covers starts outside only",
                ObstacleWarning,
                stacklevel=3,
            )
        return w.reshape(*lead, 2)

    # ------------------------------------------------------------------ boundary samples

    def sample_boundary(self, spacing: float, *, include_vertices: bool = True):
        """Points ``O`` on every obstacle boundary with their outward normals ``N``.

        Each edge of length ``L`` is cut into ``m = ceil(L / spacing)`` equal pieces, so
        neighbouring samples are at most ``spacing`` apart. With ``include_vertices``
        (default) the samples are the vertices (with the vertex normal, the normalised
        sum of the two edge normals) and the ``m - 1`` interior cut points (edge normal).
        Without it they are the ``m`` piece midpoints, all with the edge normal: samples
        sit just off the vertices, where ``N`` is not defined.

        Parameters
        ----------
        spacing : float
            Largest distance between neighbouring samples along an edge, positive.
        include_vertices : bool

        Returns
        -------
        points : torch.Tensor, shape (M, 2)
            Float64 (the buffers' dtype), on the module's device, polygon after polygon,
            counter-clockwise.
        normals : torch.Tensor, shape (M, 2)
            Outward unit normals.
        """
        check_positive(spacing, "spacing")
        a = self.vertices
        b = a[self.next_index]
        ab = b - a  # (E, 2)
        length = torch.linalg.vector_norm(ab, dim=-1)  # (E,)
        m = torch.ceil(length / spacing - 1e-9).clamp_min(1).long()  # (E,)
        edge = torch.repeat_interleave(torch.arange(a.shape[0], device=a.device), m)  # (M,)
        start = torch.cumsum(m, 0) - m  # (E,)
        j = torch.arange(edge.shape[0], device=a.device) - start[edge]  # (M,) piece index
        frac = j.to(a.dtype) if include_vertices else j.to(a.dtype) + 0.5
        t = frac / m[edge].to(a.dtype)  # (M,)
        pts = a[edge] + t[:, None] * ab[edge]  # (M, 2)
        nrm = self.edge_normals[edge]  # (M, 2)
        if include_vertices:
            nrm = torch.where((j == 0)[:, None], self.vertex_normals[edge], nrm)
        return pts, nrm

    # ------------------------------------------------------------------ reachability

    def goal_reachable(
        self,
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
        when both are feasible (:meth:`feasible_mask` with ``margin``) and the segment
        between them crosses no obstacle. A fit should refuse obstacles that leave
        feasible nodes unreachable (``result.check()``): no continuous flow can bring
        them to the goal.

        Parameters
        ----------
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
        if self.n_polygons:
            d, ins, e, _, _ = self._query(g[None])
            if bool(ins[0]) or float(d[0]) <= margin + DEFAULT_TOL:
                k = int(self.polygon_index.cpu()[int(e[0])])
                where = "inside" if bool(ins[0]) else "on (or within margin of)"
                raise DataError(
                    f"goal: expected a point outside every obstacle, got {_fmt(g)}, which lies "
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
        feas = self.feasible_mask(pts, margin).cpu()  # (n_x, n_y)
        link_x = feas[:-1, :] & feas[1:, :]  # (n_x - 1, n_y)
        link_y = feas[:, :-1] & feas[:, 1:]  # (n_x, n_y - 1)
        if self.n_polygons:
            link_x = link_x & ~self._crosses(pts[:-1, :], pts[1:, :], link_x)
            link_y = link_y & ~self._crosses(pts[:, :-1], pts[:, 1:], link_y)
        idx = np.arange(shape[0] * shape[1]).reshape(shape)
        lx, ly = link_x.numpy(), link_y.numpy()
        rows = np.concatenate([idx[:-1, :][lx], idx[:, :-1][ly]])
        cols = np.concatenate([idx[1:, :][lx], idx[:, 1:][ly]])
        n_nodes = shape[0] * shape[1]
        graph = coo_matrix(
            (np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_nodes, n_nodes)
        )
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

    def _crosses(self, p: torch.Tensor, q: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Whether segments ``[p, q]`` ``(..., 2)`` touch any obstacle edge, where ``active``."""
        out = torch.zeros(active.shape, dtype=torch.bool)
        sel = active.nonzero(as_tuple=True)
        if not sel[0].numel():
            return out
        p1 = p[sel].numpy()  # (L, 2)
        p2 = q[sel].numpy()
        a = self.vertices.detach().cpu().double().numpy()  # (E, 2)
        b = a[self.next_index.cpu().numpy()]
        hit = np.zeros(p1.shape[0], dtype=bool)
        chunk = max(1, _CHUNK_PAIRS // (4 * a.shape[0]))
        for s in range(0, p1.shape[0], chunk):
            h, _ = _segments_intersect(
                p1[s : s + chunk, None], p2[s : s + chunk, None], a[None], b[None]
            )
            hit[s : s + chunk] = h.any(-1)
        out[sel] = torch.from_numpy(hit)
        return out

    # ------------------------------------------------------------------ JSON

    def to_dict(self) -> dict:
        """``{"polygons": [[[x, y], ...], ...]}`` (plus ``units``/``description`` when set)."""
        out: dict = {}
        if self.description is not None:
            out["description"] = self.description
        if self.units is not None:
            out["units"] = self.units
        out["polygons"] = [p.vertices.tolist() for p in self.polygons]
        return out

    def to_json(self, path: str | os.PathLike | None = None, *, indent: int | None = 1) -> str:
        """The obstacles as JSON text; written to ``path`` too when given.

        Parameters
        ----------
        path : str or os.PathLike, optional
        indent : int, optional
            Passed to :func:`json.dumps`.

        Returns
        -------
        str
        """
        text = json.dumps(self.to_dict(), indent=indent)
        if indent is not None:  # one vertex per line: [x, y]
            text = re.sub(r"\[\s*([^\[\],\s]+),\s*([^\[\],\s]+)\s*\]", r"[\1, \2]", text)
        if path is not None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(text + "\n")
        return text

    @classmethod
    def from_dict(cls, data: dict, *, name: str = "data") -> Obstacles:
        """Build from ``{"polygons": [[[x, y], ...], ...]}`` (see :meth:`to_dict`)."""
        if not isinstance(data, dict):
            raise DataError(
                f"{name}: expected a JSON object with key 'polygons', got {type(data).__name__}"
            )
        unknown = sorted(set(data) - set(_JSON_KEYS))
        if unknown:
            raise DataError(f"{name}: unknown keys {unknown}; valid keys are {list(_JSON_KEYS)}")
        if "polygons" not in data:
            raise DataError(f"{name}: expected key 'polygons', got keys {sorted(data)}")
        polys = data["polygons"]
        if not isinstance(polys, list):
            raise DataError(
                f"{name}['polygons']: expected a list of polygons, got {type(polys).__name__}"
            )
        return cls(polys, units=data.get("units"), description=data.get("description"))

    @classmethod
    def from_json(cls, text: str) -> Obstacles:
        """Build from JSON text (see :meth:`to_json`); use :func:`load_obstacles` for a file."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise DataError(f"text: expected JSON, got a parse error: {e}") from e
        return cls.from_dict(data, name="text")


def _as_point(value, name: str) -> torch.Tensor:
    """``value`` as a finite float64 ``(2,)`` tensor."""
    t = as_tensor(value, name, dtype=torch.float64)
    if t.shape != (2,):
        raise ShapeError(f"{name}: expected shape (2,), got shape {tuple(t.shape)}")
    check_finite(t, name)
    return t


def _check_disjoint(polys: list[Polygon]) -> None:
    """Raise :class:`DataError` if two polygons touch, overlap or nest."""
    arrays = [p.vertices.numpy() for p in polys]
    for i in range(len(arrays)):
        for j in range(i + 1, len(arrays)):
            a, b = arrays[i], arrays[j]
            hit, point = _segments_intersect(
                a[:, None], np.roll(a, -1, 0)[:, None], b[None], np.roll(b, -1, 0)[None]
            )
            if hit.any():
                ei, ej = (int(k) for k in np.argwhere(hit)[0])
                raise DataError(
                    f"polygons[{i}]: edge {ei} meets polygons[{j}] edge {ej} at "
                    f"{_fmt(point[ei, ej])}; expected disjoint obstacles (merge them into one polygon)"
                )
            for outer, inner, po, pi in ((i, j, a, b), (j, i, b, a)):
                if _point_in_polygon(pi[0], po):
                    raise DataError(
                        f"polygons[{inner}]: lies inside polygons[{outer}]; expected disjoint "
                        f"obstacles (holes are not supported)"
                    )


def _point_in_polygon(pt: np.ndarray, poly: np.ndarray) -> bool:
    """Crossing-number test of one point against one polygon (numpy)."""
    a, b = poly, np.roll(poly, -1, 0)
    straddle = (a[:, 1] > pt[1]) != (b[:, 1] > pt[1])
    dy = np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])
    x_int = a[:, 0] + (pt[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
    return bool((straddle & (pt[0] < x_int)).sum() % 2)


def load_obstacles(path: str | os.PathLike) -> Obstacles:
    """Read an obstacle file ``{"polygons": [[[x, y], ...], ...]}``.

    Parameters
    ----------
    path : str or os.PathLike
        JSON file; vertices in order, data coordinates.

    Returns
    -------
    Obstacles
    """
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(
            f"path: expected a JSON file, {os.fspath(path)!r} does not parse: {e}"
        ) from e
    return Obstacles.from_dict(data, name=os.fspath(path))
