"""Polygon geometry in the plane: validation of one simple polygon, segment intersection.

Conventions (shared by the whole :mod:`lsdtorch.obstacles` package)
------------------------------------------------------------------
- Vertices are in the coordinates of the data (the same units as the demonstrations).
- Orientation: both orientations are accepted; vertices are *stored counter-clockwise*
  (interior on the left of each edge). A clockwise input is reversed, which keeps its
  first vertex first: ``v0, v1, ..., v_{k-1}`` becomes ``v0, v_{k-1}, ..., v1``.
  :attr:`Polygon.was_clockwise` records it. Edge ``i`` joins stored vertices ``i`` and
  ``i + 1`` (mod ``k``); error messages about self-intersections number edges in the
  order the vertices were *given*.
- Only the plane is supported: polytopes in ``n > 2`` dimensions are not yet implemented,
  and 3-D vertices raise :class:`~lsdtorch.exceptions.ShapeError`.
"""

from __future__ import annotations

import numpy as np
import torch

from .._validation import as_tensor, check_finite
from ..exceptions import DataError, ShapeError

__all__ = ["Polygon", "check_disjoint", "fmt_point", "segments_intersect"]


def fmt_point(p) -> str:
    """``(x, y)`` with 6 significant digits."""
    return "(" + ", ".join(f"{float(c):.6g}" for c in p) + ")"


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2-D cross product ``a_x b_y - a_y b_x`` over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def segments_intersect(p1, p2, q1, q2, rtol: float = 1e-12):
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
            f"{name}: expected distinct vertices, got vertices {i} and {j} both at {fmt_point(p[i])}{hint}"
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
            f"itself at vertex {i}, {fmt_point(p[i])}); expected a simple polygon"
        )
    # Non-adjacent edges must not touch at all.
    ii, jj = np.triu_indices(k, 2)
    keep = ~((ii == 0) & (jj == k - 1))
    ii, jj = ii[keep], jj[keep]
    if ii.size:
        hit, point = segments_intersect(a[ii], b[ii], a[jj], b[jj])
        if hit.any():
            m = int(np.flatnonzero(hit)[0])
            raise DataError(
                f"{name}: edges {int(ii[m])} and {int(jj[m])} intersect at {fmt_point(point[m])}; "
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


def check_disjoint(polys: list[Polygon]) -> None:
    """Raise :class:`DataError` if two polygons touch, overlap or nest."""
    arrays = [p.vertices.numpy() for p in polys]
    for i in range(len(arrays)):
        for j in range(i + 1, len(arrays)):
            a, b = arrays[i], arrays[j]
            hit, point = segments_intersect(
                a[:, None], np.roll(a, -1, 0)[:, None], b[None], np.roll(b, -1, 0)[None]
            )
            if hit.any():
                ei, ej = (int(k) for k in np.argwhere(hit)[0])
                raise DataError(
                    f"polygons[{i}]: edge {ei} meets polygons[{j}] edge {ej} at "
                    f"{fmt_point(point[ei, ej])}; expected disjoint obstacles (merge them into one polygon)"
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
