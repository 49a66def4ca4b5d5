"""Polygonal obstacles: the infeasible regions of the paper's eqs. (6)-(7), as one ``nn.Module``.

The paper (Sec. III-A) assumes every infeasible region is bounded by a closed polytope
whose normal ``N(x)`` at each boundary point ``x in O`` points into the feasible states.
:class:`Obstacles` holds disjoint polygons (:class:`~lsdtorch.obstacles.geometry.Polygon`)
as buffers and answers batched geometric queries over ``(..., 2)`` points:
:meth:`Obstacles.contains`, :meth:`Obstacles.signed_distance`,
:meth:`Obstacles.closest_boundary_point`, :meth:`Obstacles.outward_normal`,
:meth:`Obstacles.signed_distance_gradient`, :meth:`Obstacles.feasible_mask`; it reads and
writes JSON files ``{"polygons": [[[x, y], ...], ...]}`` (:meth:`Obstacles.to_json`,
:meth:`Obstacles.from_json`, :func:`load_obstacles`).

What uses the geometry lives beside it: boundary samples for the fit
(:mod:`~lsdtorch.obstacles.boundary`), reachability of the goal
(:mod:`~lsdtorch.obstacles.reachability`) and the runtime barrier of a policy
(:mod:`~lsdtorch.obstacles.barrier`).

Conventions
-----------
- Vertices are in data coordinates; use :meth:`Obstacles.relative_to` (or
  :meth:`Obstacles.translated`) to move them to goal-relative coordinates
  ``x = position - x*``.  Orientation and dimension: see
  :mod:`~lsdtorch.obstacles.geometry`.
- Normals ``N`` are unit vectors pointing out of the obstacle, i.e. into the feasible
  states, as the paper requires. On an edge it is the edge normal; at a vertex it is the
  normalised sum of the two adjacent edge normals (the bisector of the exterior angle,
  for convex and reflex vertices alike).
- The boundary counts as *inside* an obstacle (infeasible): :meth:`Obstacles.contains`
  is true up to a distance ``tol`` outside.
- Polygons of one collection must be disjoint (no shared points, none inside another):
  then the signed distance of the union is exact everywhere. Holes are not supported.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import DataError, ShapeError
from .geometry import Polygon, check_disjoint

__all__ = ["DEFAULT_TOL", "Obstacles", "load_obstacles"]

#: Absolute distance (data units) within which a point counts as on the boundary.
DEFAULT_TOL = 1e-9


#: Keys a JSON obstacle file may hold.
_JSON_KEYS = ("description", "polygons", "units")


#: Largest number of (point, edge) pairs evaluated at once (memory bound).
CHUNK_PAIRS = 1 << 22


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
    offsets: torch.Tensor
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
        check_disjoint(polys)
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
        chunk = max(1, CHUNK_PAIRS // max(n_e, 1))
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
            from .._files import write_text

            write_text(path, text + "\n")  # atomic: a failed write keeps the old file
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
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else f"{type(e).__name__}: {e}"
        raise DataError(
            f"path: expected a readable UTF-8 JSON file, {os.fspath(path)!r} cannot be read: {why}"
        ) from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(
            f"path: expected a JSON file, {os.fspath(path)!r} does not parse: {e}"
        ) from e
    return Obstacles.from_dict(data, name=os.fspath(path))
