"""RBF centres that follow the demonstrations instead of filling the box.

A regular grid of ``K`` centres per axis (:func:`~lsdtorch.models.basis.grid_centers`)
has ``K^n`` of them: 100 in 2-D, 2,187 for ``K = 3`` in 7-D, most of them far from any
demonstration, where they buy nothing but QP variables and certificate work.  Here the
centres are placed along and around the demonstrations:

1. **along** -- farthest-point sampling (:func:`farthest_point_sampling`) of the
   demonstration points at a ``spacing``: every demonstration point is within
   ``spacing`` of a centre, and no two centres are closer than ``spacing``;
2. **around** -- a margin shell: from each of those, ``shell`` steps of ``spacing``
   along the ``+-`` axes, kept where they lie off the demonstrations (farther than
   ``spacing / 2`` from every demonstration point) and thinned by the same sampling, so
   the energy can rise and the controller can turn back towards the motion next to it;
3. **widths** from the local spacing: ``width * `` the mean distance of a centre to its
   ``min(n, K - 1)`` nearest neighbours, clipped to ``[spacing / 2, 2 spacing]``
   (:func:`local_widths`).

Their number grows with the length of the demonstrations over ``spacing`` (times about
``2 n`` for the shell), not with ``K^n``.  Everything is goal-relative.
"""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import ShapeError

__all__ = ["data_centers", "farthest_point_sampling", "local_widths", "tube_points"]


def _check_points(points, name: str) -> torch.Tensor:
    pts = as_tensor(points, name, dtype=torch.float64)
    if pts.ndim != 2 or pts.shape[0] < 1 or pts.shape[1] < 1:
        raise ShapeError(
            f"{name}: expected shape (N, n) with N >= 1 and n >= 1, got shape {tuple(pts.shape)}"
        )
    check_finite(pts, name)
    return pts


def farthest_point_sampling(
    points: torch.Tensor, spacing: float, seeds: torch.Tensor | None = None
) -> torch.Tensor:
    """Indices of a greedy farthest-point subset of ``points`` at ``spacing``.

    Starting from ``seeds`` (already chosen points; default: ``points[0]``), the point
    farthest from everything chosen is added until every point is within ``spacing``
    of a chosen one.  Chosen points are pairwise at least ``spacing`` apart (those of
    ``points``; a seed may be closer to them only if nothing else was left).

    Parameters
    ----------
    points : torch.Tensor, shape (N, n)
    spacing : float
        Positive.
    seeds : torch.Tensor, shape (S, n), optional
        Points that count as chosen from the start (not returned).

    Returns
    -------
    torch.Tensor, shape (M,), long
        Rows of ``points``, in the order they were chosen.
    """
    pts = _check_points(points, "points")
    check_positive(spacing, "spacing")
    if seeds is not None and len(seeds):
        s = _check_points(seeds, "seeds")
        if s.shape[1] != pts.shape[1]:
            raise ShapeError(
                f"seeds: expected shape (S, {pts.shape[1]}) like points, got shape {tuple(s.shape)}"
            )
        dist = torch.cdist(pts, s).min(-1).values  # (N,)
        chosen: list[int] = []
    else:
        dist = (pts - pts[0]).norm(dim=-1)
        chosen = [0]
    while True:
        far = int(dist.argmax())
        if float(dist[far]) < spacing:
            break
        chosen.append(far)
        dist = torch.minimum(dist, (pts - pts[far]).norm(dim=-1))
    return torch.tensor(chosen, dtype=torch.long)


def local_widths(
    centers: torch.Tensor, spacing: float, width: float = 1.0, lo: float = 0.5, hi: float = 2.0
) -> torch.Tensor:
    """RBF widths from the local spacing of ``centers``: ``(K, n) -> (K,)``.

    ``width`` times the mean distance of each centre to its ``min(n, K - 1)`` nearest
    neighbours, clipped to ``[lo spacing, hi spacing]`` (``width * spacing`` for one centre).
    """
    c = _check_points(centers, "centers")
    check_positive(spacing, "spacing")
    check_positive(width, "width")
    K, n = c.shape
    if K == 1:
        return torch.full((1,), width * spacing, dtype=torch.float64)
    k = min(n, K - 1)
    d = torch.cdist(c, c)
    d.fill_diagonal_(float("inf"))
    near = d.topk(k, largest=False).values.mean(-1)  # (K,)
    return width * near.clamp(lo * spacing, hi * spacing)


def _axis_steps(n: int, dtype: torch.dtype) -> torch.Tensor:
    """The ``2 n`` unit steps ``+-e_j``: ``(2 n, n)``."""
    eye = torch.eye(n, dtype=dtype)
    return torch.cat([eye, -eye])


def data_centers(
    demo_points: torch.Tensor,
    spacing: float,
    *,
    shell: int = 1,
    width: float = 1.0,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RBF centres along and around the demonstrations, and their widths (module docstring).

    Parameters
    ----------
    demo_points : torch.Tensor, shape (N, n)
        Demonstration points, goal-relative.
    spacing : float
        Distance between neighbouring centres (positive).
    shell : int
        Layers of the margin shell (``0``: centres on the demonstrations only).
    width : float
        RBF standard deviation in units of the local spacing.
    lower, upper : torch.Tensor, shape (n,), optional
        A box (goal-relative) the shell centres must lie in.

    Returns
    -------
    centers : torch.Tensor, shape (K, n)
    widths : torch.Tensor, shape (K,)
    """
    pts = _check_points(demo_points, "demo_points")
    check_positive(spacing, "spacing")
    check_positive(shell, "shell", integer=True, allow_zero=True)
    n = pts.shape[1]
    along = pts[farthest_point_sampling(pts, spacing)]
    centers = along
    if shell > 0:
        steps = _axis_steps(n, pts.dtype)
        rings = torch.cat(
            [(along[:, None, :] + r * spacing * steps).reshape(-1, n) for r in range(1, shell + 1)]
        )
        off = torch.cdist(rings, pts).min(-1).values > 0.5 * spacing
        if lower is not None and upper is not None:
            off &= ((rings >= lower) & (rings <= upper)).all(-1)
        rings = rings[off]
        if len(rings):
            centers = torch.cat([along, rings[farthest_point_sampling(rings, spacing, along)]])
    return centers, local_widths(centers, spacing, width)


def tube_points(
    demo_points: torch.Tensor,
    spacing: float,
    radii: tuple[float, ...] = (0.5, 1.0, 2.0),
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """Points along and around the demonstrations: the objectives' sample in high ``n``.

    Farthest-point samples at ``spacing`` of the demonstration points and of their
    ``+-`` axis offsets at ``radius * spacing`` for each of ``radii`` (inside the box
    ``[lower, upper]`` when given), so the objective (eqs. 12 and 16) looks at the
    states next to the motion, not at a grid whose nodes would be ``K^n``.

    Returns
    -------
    torch.Tensor, shape (P, n)
    """
    pts = _check_points(demo_points, "demo_points")
    check_positive(spacing, "spacing")
    n = pts.shape[1]
    along = pts[farthest_point_sampling(pts, spacing)]
    steps = _axis_steps(n, pts.dtype)
    rings = torch.cat([(along[:, None, :] + r * spacing * steps).reshape(-1, n) for r in radii])
    if lower is not None and upper is not None:
        rings = rings[((rings >= lower) & (rings <= upper)).all(-1)]
    if len(rings) == 0:
        return along
    return torch.cat([along, rings[farthest_point_sampling(rings, spacing, along)]])
