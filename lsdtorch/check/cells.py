"""The cell certificate: where ``V`` can have critical points, and its minima, between grid nodes.

* :func:`critical_cells` proves, cell by cell, that ``grad V`` cannot vanish inside (a
  Lipschitz bound of ``grad V`` from the RBF weights and widths,
  :func:`local_lipschitz`), splitting the cells it cannot clear;
* :func:`local_minima` runs saddle-free Newton descent from what is left and classifies
  where it stops by the Hessian, so a pit far narrower than the grid spacing is still
  found;
* :func:`spurious_minima` and :func:`energy_defects` do both (the latter also finds
  states flatter than a slope floor).

These are the searches "between the nodes" that the paper's grid-only Algorithm 2 leaves
out (``docs/method.md``).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from ..models.energy import Energy

__all__ = [
    "covering_cells",
    "critical_cells",
    "energy_defects",
    "first_of_each",
    "local_lipschitz",
    "local_minima",
    "spurious_minima",
]


def covering_cells(
    lower: torch.Tensor,
    upper: torch.Tensor,
    radius: float,
    size: float,
    max_cells: int = 1 << 14,
    ball_only: bool = False,
) -> tuple[torch.Tensor, float, int]:
    """Cubes that cover the box ``[lower, upper]`` and the cube ``[-radius, radius]^n`` (goal-relative).

    Beyond :meth:`~lsdtorch.models.Energy.bowl_radius` the bowl dominates and ``V`` has no
    critical point, so cells covering that ball (and the box) make the certificate hold
    on all of ``R^n``.  Cell centres sit on the goal-aligned grid of side ``size * 2**k``
    with the smallest ``k >= 0`` that keeps their number within ``max_cells`` (refine
    them ``k`` more times to reach cells of side ``size``).  ``ball_only`` keeps only the
    cubes that reach into the ball ``|x| <= radius`` (enough where only critical points
    are sought: about a quarter fewer in 2-D).

    Returns
    -------
    centers : torch.Tensor, shape (C, n)
    side : float
        ``size * 2**k``.
    k : int
    """
    r = torch.as_tensor(radius, dtype=lower.dtype)
    lo = torch.minimum(lower, -r)
    hi = torch.maximum(upper, r)
    k = 0
    while float(torch.prod(torch.ceil((hi - lo) / (size * 2**k)) + 1)) > max_cells:
        k += 1
    side = size * 2**k
    axes = [
        side
        * torch.arange(
            math.floor(float(a) / side - 0.5),
            math.ceil(float(b) / side + 0.5) + 1,
            dtype=lower.dtype,
        )
        for a, b in zip(lo, hi, strict=True)
    ]  # node j covers [j side - side / 2, j side + side / 2]: the nodes reach past both ends
    mesh = torch.meshgrid(*axes, indexing="ij")
    centers = torch.stack([m.reshape(-1) for m in mesh], -1)
    if ball_only:  # a cube reaches into the ball when its centre is within radius + half diagonal
        centers = centers[centers.norm(dim=-1) <= float(r) + 0.5 * side * len(axes) ** 0.5]
    return centers, side, k


def local_lipschitz(energy: Energy, centers: torch.Tensor, half: float) -> torch.Tensor:
    """Upper bounds of ``||Hess V||_2`` over the cubes ``centers +- half`` (shape ``(C,)``).

    The cube lies in the ball of radius ``half sqrt(n)``: :meth:`Energy.hessian_bound`.
    """
    return energy.hessian_bound(centers, half * centers.shape[-1] ** 0.5)


def critical_cells(
    energy: Energy,
    centers: torch.Tensor,
    half: float,
    depth: int = 4,
    stats: dict | None = None,
    *,
    floor: float = 0.0,
    floor_radius: float = 0.0,
) -> tuple[torch.Tensor, float]:
    """Cubes ``centers +- half`` that may hold a critical point of ``V``, refined ``depth`` times.

    A cube is cleared when ``||grad V(centre)|| > L * half * sqrt(n)`` with ``L`` the
    :func:`local_lipschitz` bound, or -- second order, sharper where the RBFs' absolute
    bounds are loose -- when ``||grad V(c)|| > ||Hess V(c)|| r + M_3 r^2 / 2`` with
    ``r = half sqrt(n)`` and ``M_3`` a bound on the third derivative over the cube
    (:meth:`~lsdtorch.models.Energy.third_derivative_bound`): then ``grad V`` cannot
    vanish in it.  Uncleared cubes are split into ``2^n`` halves and tested again.

    With ``floor > 0`` a cube wholly outside the ball ``||x|| <= floor_radius`` is
    cleared only when ``||grad V(centre)|| > L * half * sqrt(n) + floor``, i.e. when
    ``||grad V|| > floor`` is proven all over it (a slope floor, see
    :func:`energy_defects`).

    ``stats`` (optional dict) gets ``"cells"`` incremented by the cubes tested.

    Returns
    -------
    centers : torch.Tensor, shape (m, n)
        Centres of the cubes that could not be cleared.
    half : float
        Their half side.
    """
    n = centers.shape[-1]
    corners = torch.stack(
        torch.meshgrid(*[torch.tensor([-1.0, 1.0], dtype=centers.dtype)] * n, indexing="ij"), -1
    ).reshape(-1, n)
    for level in range(depth + 1):
        if len(centers) == 0:
            break
        if stats is not None:
            stats["cells"] = stats.get("cells", 0) + len(centers)
        g = torch.cat([energy.grad(c) for c in centers.split(16384)])
        L = torch.cat([local_lipschitz(energy, c, half) for c in centers.split(4096)])
        reach = half * n**0.5
        extra: Any = 0.0 if floor <= 0 else floor * (centers.norm(dim=-1) - reach > floor_radius)
        gn = g.norm(dim=-1)
        open_ = gn <= L * reach + extra  # the first-order test cannot clear these
        if open_.any():  # the second-order test, where the Hessian at the centre is known
            c = centers[open_]
            H = torch.cat([energy.hessian(k) for k in c.split(4096)])
            Hn = torch.linalg.matrix_norm(H, ord=2)
            M3 = torch.cat([energy.third_derivative_bound(k, reach) for k in c.split(4096)])
            second = Hn * reach + 0.5 * M3 * reach**2
            if floor > 0:
                second = second + extra[open_]
            still = gn[open_] <= second
            open_ = open_.clone()
            open_[open_.nonzero()[:, 0]] = still
        centers = centers[open_]
        if level < depth:
            _check_split(len(centers), n, half, level)
            centers = (centers[:, None, :] + 0.5 * half * corners).reshape(-1, n)
            half *= 0.5
    return centers, half


def spurious_minima(
    energy: Energy,
    grid_points: torch.Tensor,
    eps: float,
    *,
    depth: int = 4,
    goal_radius: float | None = None,
    stats: dict | None = None,
) -> torch.Tensor:
    """Local minima of ``V`` other than the goal anywhere in the cells of an ``eps``-grid.

    The same as ``energy_defects(...)[0]`` without a slope floor.

    Parameters
    ----------
    energy : Energy
    grid_points : torch.Tensor, shape (N, n)
        Cell centres tiling the region (e.g. the nodes of an ``eps``-grid).
    eps : float
        Cell side.
    goal_radius : float, optional
        Minima closer than this to the goal are the goal itself; default ``eps / 4``.
    stats : dict, optional
        Counts the work: ``"cells"`` tested by :func:`critical_cells`, ``"newton"``
        seeds times steps of :func:`local_minima`.

    Returns
    -------
    torch.Tensor, shape (m, n)
        The spurious minima (goal-relative).
    """
    return energy_defects(
        energy, grid_points, eps, depth=depth, goal_radius=goal_radius, stats=stats
    )[0]


def energy_defects(
    energy: Energy,
    grid_points: torch.Tensor,
    eps: float,
    *,
    depth: int = 4,
    goal_radius: float | None = None,
    floor: float = 0.0,
    floor_radius: float | None = None,
    dedupe: int = 0,
    stats: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Spurious minima of ``V``, and states where ``V`` is flatter than ``floor``, in the cells of a grid.

    Parameters
    ----------
    energy : Energy
    grid_points : torch.Tensor, shape (N, n)
        Cell centres tiling the region (goal-relative).
    eps : float
        Cell side.
    depth : int
        Refinements of :func:`critical_cells`.
    goal_radius : float, optional
        Minima closer than this to the goal are the goal itself; default ``eps / 4``.
    floor : float
        Slope floor: outside the ball of ``floor_radius`` the certificate must prove
        ``||grad V|| > floor``.  With it, ``V`` falls at least ``floor`` per unit length
        along its descent direction, so a flow with ``grad V . f <= -sigma ||grad V||^2``
        leaves every state outside the ball within ``V / (sigma floor^2)`` time.
    floor_radius : float, optional
        Default ``goal_radius``.
    dedupe : int
        Flat states are merged to the flattest per cell of side ``eps / 2**dedupe``.
    stats : dict, optional
        Counts the work: ``"cells"`` tested by :func:`critical_cells`, ``"newton"``
        seeds times steps of :func:`local_minima`.

    Returns
    -------
    minima : torch.Tensor, shape (m, n)
        Strict local minima other than the goal.
    flat : torch.Tensor, shape (k, n)
        Centres of the finest uncleared cells outside the ``floor_radius`` ball where
        ``||grad V|| < floor`` (empty when ``floor`` is 0); at most one per cell of
        side ``eps / 2**dedupe``, the flattest.
    """
    n = grid_points.shape[-1]
    radius = eps / 4 if goal_radius is None else goal_radius
    f_radius = radius if floor_radius is None else floor_radius
    cells, half = critical_cells(
        energy, grid_points, eps / 2, depth, stats, floor=floor, floor_radius=f_radius
    )
    empty = grid_points.new_zeros(0, n)
    if len(cells) == 0:
        return empty, empty
    flat = empty
    if floor > 0:
        gn = torch.cat([energy.grad(c) for c in cells.split(16384)]).norm(dim=-1)
        slow = (gn < floor) & (cells.norm(dim=-1) > f_radius)
        flat, gn = cells[slow], gn[slow]
        if len(flat):  # the flattest per eps-cell
            order = gn.argsort()
            flat = flat[order]
            flat = flat[first_of_each(torch.floor(flat / (eps * 2.0**-dedupe)))]
    pts, lam = local_minima(energy, cells, step=max(half, eps / 16), grad_tol=1e-9)
    if stats is not None:
        stats["newton"] = stats.get("newton", 0) + 30 * len(cells)
    return pts[(pts.norm(dim=-1) > radius) & (lam > 0)], flat


def local_minima(
    energy: Energy,
    seeds: torch.Tensor,
    *,
    step: float,
    n_iter: int = 30,
    grad_tol: float = 1e-7,
    chunk: int = 8192,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Local minima of ``V`` near ``seeds``, by saddle-free Newton descent.

    Each step is ``-Q |Lambda|^{-1} Q^T grad V`` (the Newton step with the Hessian's
    eigenvalues made positive), clipped to length ``step``: it descends in every
    direction, so seeds leave saddles and maxima and settle in minima, including
    pits narrower than the grid spacing.

    Parameters
    ----------
    energy : Energy
    seeds : torch.Tensor, shape (S, n)
        Start points, goal-relative.
    step : float
        Trust-region radius (about half the grid spacing).
    n_iter : int
        Newton steps per seed.
    grad_tol : float
        ``||grad V||`` below which a point has converged.

    Returns
    -------
    points : torch.Tensor, shape (m, n)
        Converged points (duplicates merged to ``step / 10``).
    min_eigenvalues : torch.Tensor, shape (m,)
        Smallest Hessian eigenvalue at each: ``> 0`` is a strict minimum.
    """
    found = []
    for x in seeds.split(chunk):
        x = x.clone()
        for it in range(n_iter):
            g = energy.grad(x)  # (S, n)
            done = g.norm(dim=-1) < grad_tol  # converged: a step would not move them
            found.append(x[done])
            x, g = x[~done], g[~done]
            if len(x) == 0:
                break
            lam, vec = torch.linalg.eigh(energy.hessian(x))  # (S, n), (S, n, n)
            coef = (vec.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1) / lam.abs().clamp_min(
                1e-12
            )
            dx = -(vec @ coef.unsqueeze(-1)).squeeze(-1)
            norm = dx.norm(dim=-1, keepdim=True)
            x = x + dx * (step / norm.clamp_min(step))
            if it % 5 == 4:  # seeds that met follow one path from there: keep one of each
                x = x[first_of_each(torch.round(x / (step * 1e-3)))]
        if len(x):
            found.append(x[energy.grad(x).norm(dim=-1) < grad_tol])
    pts = torch.cat(found)
    if len(pts) == 0:
        return pts, pts.new_zeros(0)
    pts = pts[first_of_each(torch.round(pts / (step / 10)))]
    lam_min = torch.linalg.eigvalsh(energy.hessian(pts))[:, 0]
    return pts, lam_min


def first_of_each(keys: torch.Tensor) -> torch.Tensor:
    """Row index of the first occurrence of every distinct row of ``keys`` ``(m, n)``."""
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(keys), dtype=torch.long)
    return first.scatter_reduce(0, inverse, torch.arange(len(keys)), reduce="amin")


def _check_split(cells: int, n: int, half: float, level: int) -> None:
    """Refuse a cell split whose ``cells * 2**n`` children would not fit the memory budget,
    or the work budget (:func:`~lsdtorch._validation.max_nodes` grid nodes; a cell's
    Hessian test costs about ``n^2 / 4`` nodes)."""
    from .._validation import check_memory, check_work

    children = cells * 2**n
    check_work(
        children * n * n / 4,
        f"the cell certificate's split at level {level} ({cells} open cells of half side "
        f"{half:.3g} into {children} children, n={n}; node equivalents)",
        "expected a coarser grid.eps (fewer, larger cells), a larger energy.ridge (a smoother V), "
        "or fewer refinement levels",
    )
    # centres, gradients, Lipschitz bounds and Hessians of the open ones: 8 (3n + n^2 + 2)
    check_memory(
        children * 8 * (3 * n + n * n + 2),
        f"the cell certificate's split at level {level} ({cells} open cells of half side "
        f"{half:.3g} into {children} children, n={n})",
        "expected a coarser grid.eps (fewer, larger cells), a larger energy.ridge (a smoother V), "
        "or fewer refinement levels",
    )
