"""Violation searches: where the current weights break the stability conditions.

* Energy (paper Algorithm 2, eq. 4): a grid node other than the goal with no
  strictly lower neighbour is a spurious discrete minimum.  The paper finds them one
  at a time with an energy-first expansion from the goal; :func:`grid_local_minima`
  finds *all* of them in one vectorised pass.  The two are equivalent: the expansion
  pops nodes in increasing order of ``V`` along ascending paths from the goal, so it
  meets a lower, unexpanded neighbour exactly when some node has no descending path
  to the goal, i.e. when a spurious discrete minimum exists
  (:func:`energy_first_expansion` is the reference the tests compare with).
* Between the nodes: :func:`critical_cells` proves, cell by cell, that ``grad V``
  cannot vanish inside (a Lipschitz bound of ``grad V`` from the RBF weights and
  widths), splitting the cells it cannot clear; :func:`local_minima` then runs
  saddle-free Newton descent from what is left and classifies where it stops by the
  Hessian, so a pit far narrower than the grid spacing is still found
  (:func:`spurious_minima` does both).
* Controller (Algorithm 3, eq. 5): :func:`descent_violations` flags nodes where
  ``grad V . f > -sigma ||grad V||^2``.
"""

from __future__ import annotations

import heapq

import torch

from ._validation import check_choice
from .energy import Energy
from .workspace import Grid

__all__ = [
    "SEARCHES",
    "critical_cells",
    "energy_defects",
    "first_of_each",
    "descent_partners",
    "descent_violations",
    "energy_first_expansion",
    "feasible_hops",
    "grid_local_minima",
    "local_minima",
    "resolve_search",
    "spurious_minima",
    "unravel",
]

SEARCHES = ("auto", "grid", "adaptive")


def resolve_search(search: str, n: int, obstacles: bool = False) -> str:
    """``"grid"`` or ``"adaptive"`` for a ``search`` setting; ``"auto"`` is ``"grid"`` for
    ``n <= 2`` or with obstacles and ``"adaptive"`` beyond (see :class:`~lsdtorch.FitConfig`)."""
    check_choice(search, "search", SEARCHES)
    if search != "auto":
        return search
    return "grid" if n <= 2 or obstacles else "adaptive"


def unravel(index: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Flat C-order indices ``(k,)`` -> multi-indices ``(k, n)``."""
    out = []
    rem = index.clone()
    for s in reversed(shape):
        out.append(rem % s)
        rem = rem // s
    return torch.stack(out[::-1], dim=-1)


def _strides(shape: tuple[int, ...]) -> list[int]:
    strides, acc = [], 1
    for s in reversed(shape):
        strides.append(acc)
        acc *= s
    return strides[::-1]


def _neighbours(grid: Grid) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour indices ``(N, 2n)`` (axis j: columns 2j (-1) and 2j+1 (+1)) and validity."""
    idx = torch.arange(len(grid))
    multi = unravel(idx, grid.shape)
    cols, valid = [], []
    for j, (s, stride) in enumerate(zip(grid.shape, _strides(grid.shape), strict=True)):
        for step in (-1, 1):
            k = multi[:, j] + step
            ok = (k >= 0) & (k < s)
            cols.append(torch.where(ok, idx + step * stride, idx))
            valid.append(ok)
    return torch.stack(cols, -1), torch.stack(valid, -1)


def grid_local_minima(
    values: torch.Tensor, grid: Grid, feasible: torch.Tensor | None = None, tol: float = 0.0
) -> torch.Tensor:
    """Nodes that break eq. (4) on the grid: no feasible neighbour lower by more than ``tol``.

    Parameters
    ----------
    values : torch.Tensor, shape (n_nodes,)
        ``V`` at the grid nodes.
    grid : Grid
    feasible : torch.Tensor, shape (n_nodes,), bool, optional
        Nodes outside obstacles; infeasible nodes are never violations and never
        count as lower neighbours.
    tol : float
        A neighbour counts as lower when ``V_nb < V - tol``.

    Returns
    -------
    torch.Tensor, shape (n_nodes,), bool
    """
    big = torch.finfo(values.dtype).max
    v = values if feasible is None else torch.where(feasible, values, torch.full_like(values, big))
    vg = v.reshape(grid.shape)
    has_lower = torch.zeros(grid.shape, dtype=torch.bool)
    for j, s in enumerate(grid.shape):
        if s < 2:
            continue
        upper = vg.narrow(j, 1, s - 1)
        lower = vg.narrow(j, 0, s - 1)
        # neighbour at +1 lower than me, and neighbour at -1 lower than me
        has_lower.narrow(j, 0, s - 1).logical_or_(upper < lower - tol)
        has_lower.narrow(j, 1, s - 1).logical_or_(lower < upper - tol)
    bad = ~has_lower.reshape(-1)
    if feasible is not None:
        bad &= feasible
    bad[grid.origin_index] = False
    return bad


def feasible_hops(grid: Grid, feasible: torch.Tensor) -> torch.Tensor:
    """Breadth-first hop count from the goal over the feasible nodes (4-neighbours in 2-D).

    Parameters
    ----------
    grid : Grid
    feasible : torch.Tensor, shape (n_nodes,), bool

    Returns
    -------
    torch.Tensor, shape (n_nodes,), long
        Hops to the goal; ``-1`` for infeasible or unreachable nodes.
    """
    nb, valid = _neighbours(grid)
    ok = valid & feasible[nb] & feasible[:, None]
    hops = torch.full((len(grid),), -1, dtype=torch.long)
    hops[grid.origin_index] = 0
    frontier = torch.zeros(len(grid), dtype=torch.bool)
    frontier[grid.origin_index] = True
    level = 0
    while frontier.any():
        level += 1
        reached = torch.zeros_like(frontier)
        src = frontier.nonzero()[:, 0]
        targets = nb[src][ok[src]]
        reached[targets] = True
        reached &= hops < 0
        hops[reached] = level
        frontier = reached
    return hops


def descent_partners(
    values: torch.Tensor,
    grid: Grid,
    nodes: torch.Tensor,
    feasible: torch.Tensor | None = None,
    rank: torch.Tensor | None = None,
) -> torch.Tensor:
    """For each violating node, the neighbour that must end up lower than it.

    The partner is the lowest of the feasible neighbours one step *towards the goal*
    (``|k_j|`` decreasing along some axis): the bowl ``||x||^2`` satisfies every such
    cut, so the accumulated QP always stays feasible.  Where none of them is feasible
    (an obstacle in the way) the lowest feasible neighbour is used.  With ``rank``
    ``(N,)``, a node order that falls towards the goal, "towards the goal" means a
    neighbour of lower rank instead: the cuts then never form a cycle (the rank itself
    orders them).  Ranks in use are the hop count round obstacles
    (:func:`feasible_hops`, where the ``|k_j|`` rule could cycle round a non-convex
    obstacle; ``-1`` marks unreachable nodes) and the demonstration potential of
    ``FitConfig(partners="demos")``.

    Returns
    -------
    torch.Tensor, shape (len(nodes),), long
        Partner indices; ``-1`` where a node has no feasible neighbour at all.
    """
    nb, valid = _neighbours(grid)
    nb, valid = nb[nodes], valid[nodes]  # (k, 2n)
    origin = unravel(torch.tensor([grid.origin_index]), grid.shape)[0]
    multi = unravel(nodes, grid.shape) - origin  # (k, n), goal-relative integer coordinates
    toward = torch.stack(
        [torch.stack([multi[:, j] > 0, multi[:, j] < 0], -1) for j in range(grid.n)], 1
    )
    toward = toward.reshape(len(nodes), -1)  # column 2j: step -1 (towards goal if k_j > 0)
    if rank is not None:
        toward = (rank[nb] >= 0) & (rank[nb] < rank[nodes][:, None])
    ok = valid if feasible is None else valid & feasible[nb]
    score = values[nb] + torch.where(toward, 0.0, 1e30)
    score = torch.where(ok, score, torch.full_like(score, float("inf")))
    best = score.argmin(-1)
    partner = nb.gather(1, best[:, None])[:, 0]
    return torch.where(ok.any(-1), partner, torch.full_like(partner, -1))


def energy_first_expansion(
    values: torch.Tensor, grid: Grid, feasible: torch.Tensor | None = None
) -> tuple[int, int] | None:
    """Reference Algorithm 2 (lines 7-19): the first violation ``(node, neighbour)`` or ``None``.

    An energy-first (Dijkstra-like) expansion from the goal over the feasible nodes;
    sequential and slow, kept as the oracle for :func:`grid_local_minima`.
    """
    nb, valid = _neighbours(grid)
    ok = valid if feasible is None else valid & feasible[nb]
    v = values.tolist()
    open_heap = [(v[grid.origin_index], grid.origin_index)]
    in_open = {grid.origin_index}
    closed = set()
    while open_heap:
        _, i = heapq.heappop(open_heap)
        if i in closed:
            continue
        closed.add(i)
        for c, good in zip(nb[i].tolist(), ok[i].tolist(), strict=True):
            if not good or c in closed:
                continue
            if v[i] - v[c] >= 0:
                return i, c
            if c not in in_open:
                in_open.add(c)
                heapq.heappush(open_heap, (v[c], c))
    n_feasible = len(grid) if feasible is None else int(feasible.sum())
    if len(closed) < n_feasible:
        # feasible nodes that the expansion never reached (cut off by obstacles)
        unreached = [
            i for i in range(len(grid)) if (feasible is None or feasible[i]) and i not in closed
        ]
        return unreached[0], unreached[0]
    return None


def descent_violations(
    grad: torch.Tensor, velocity: torch.Tensor, sigma: float, grad_tol: float
) -> torch.Tensor:
    """Points that break ``grad V . f <= -sigma ||grad V||^2`` where ``||grad V|| > grad_tol``.

    Parameters
    ----------
    grad, velocity : torch.Tensor, shape (N, n)
        ``grad V(x)`` and ``f(x)``.

    Returns
    -------
    torch.Tensor, shape (N,), bool
    """
    g2 = (grad * grad).sum(-1)
    return ((grad * velocity).sum(-1) > -sigma * g2) & (g2 > grad_tol**2)


def _envelope() -> tuple[torch.Tensor, float]:
    """``G(rho) = sup_{r >= rho} max(1, r^2 - 1) exp(-r^2 / 2)`` on a table (step 1/64).

    ``||Hess phi|| <= G(rho) / s^2`` at distance ``rho * s`` from a Gaussian's centre.
    """
    step = 1.0 / 64
    rho = torch.arange(0, 12 + step, step, dtype=torch.float64)
    g = torch.maximum(torch.ones_like(rho), rho**2 - 1) * torch.exp(-0.5 * rho**2)
    return g.flip(0).cummax(0).values.flip(0), step


_G, _G_STEP = _envelope()


def local_lipschitz(energy: Energy, centers: torch.Tensor, half: float) -> torch.Tensor:
    """Upper bounds of ``||Hess V||_2`` over the cubes ``centers +- half`` (shape ``(C,)``)."""
    w = energy.weights.detach().to(centers.dtype)
    s = energy.rbf.widths.to(centers.dtype)
    r_min = (
        torch.cdist(centers, energy.rbf.centers.to(centers.dtype)) - half * centers.shape[-1] ** 0.5
    ).clamp_min(0)
    idx = (
        (r_min / s / _G_STEP).floor().long().clamp(max=len(_G) - 1)
    )  # rounding down keeps it an upper bound
    bound = _G.to(centers.dtype)[idx] * (w[1:].abs() / s**2)  # (C, K)
    return 2 * w[0].abs() + bound.sum(-1)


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
    :func:`local_lipschitz` bound: then ``grad V`` cannot vanish in it.  Uncleared
    cubes are split into ``2^n`` halves and tested again.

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
        need = L * reach
        if floor > 0:
            need = need + floor * (centers.norm(dim=-1) - reach > floor_radius)
        centers = centers[g.norm(dim=-1) <= need]
        if level < depth:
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
        for _ in range(n_iter):
            g = energy.grad(x)  # (S, n)
            lam, vec = torch.linalg.eigh(energy.hessian(x))  # (S, n), (S, n, n)
            coef = (vec.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1) / lam.abs().clamp_min(
                1e-12
            )
            dx = -(vec @ coef.unsqueeze(-1)).squeeze(-1)
            norm = dx.norm(dim=-1, keepdim=True)
            x = x + dx * (step / norm.clamp_min(step))
        done = energy.grad(x).norm(dim=-1) < grad_tol
        found.append(x[done])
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
