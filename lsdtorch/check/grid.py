"""Searches on a regular grid: the paper's Algorithm 2 (eq. 4) vectorised, and grid graphs.

A grid node other than the goal with no strictly lower neighbour is a spurious discrete
minimum.  The paper finds them one at a time with an energy-first expansion from the
goal; :func:`grid_local_minima` finds *all* of them in one vectorised pass.  The two are
equivalent: the expansion pops nodes in increasing order of ``V`` along ascending paths
from the goal, so it meets a lower, unexpanded neighbour exactly when some node has no
descending path to the goal, i.e. when a spurious discrete minimum exists
(:func:`energy_first_expansion` is the reference the tests compare with).
:func:`feasible_hops` counts grid steps to the goal round obstacles.
"""

from __future__ import annotations

import heapq

import torch

from .._validation import check_choice
from .workspace import Grid

__all__ = [
    "SEARCHES",
    "energy_first_expansion",
    "feasible_hops",
    "grid_local_minima",
    "neighbours",
    "resolve_search",
    "unravel",
]

SEARCHES = ("auto", "grid", "adaptive")


def resolve_search(search: str, n: int, obstacles: bool = False) -> str:
    """``"grid"`` or ``"adaptive"`` for a ``search`` setting; ``"auto"`` is ``"grid"`` for
    ``n <= 2`` or with obstacles and ``"adaptive"`` beyond (see :class:`~lsdtorch.learn.FitConfig`)."""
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


def neighbours(grid: Grid) -> tuple[torch.Tensor, torch.Tensor]:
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
    nb, valid = neighbours(grid)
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


def energy_first_expansion(
    values: torch.Tensor, grid: Grid, feasible: torch.Tensor | None = None
) -> tuple[int, int] | None:
    """Reference Algorithm 2 (lines 7-19): the first violation ``(node, neighbour)`` or ``None``.

    An energy-first (Dijkstra-like) expansion from the goal over the feasible nodes;
    sequential and slow, kept as the oracle for :func:`grid_local_minima`.
    """
    nb, valid = neighbours(grid)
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
