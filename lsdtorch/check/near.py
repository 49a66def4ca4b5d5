"""A certificate whose cost follows the bases: critical points of ``V`` are searched only near the centres.

``V(z) = w_0 |z|^2 + sum_i w_i phi_i(z)`` with Gaussians ``phi_i`` of centre ``c_i`` and
width ``s_i``.  With ``|grad phi_i(z)| = r exp(-r^2 / 2) / s_i`` at ``r = |z - c_i| / s_i``
and the decreasing envelope ``H(rho) = sup_{r >= rho} r exp(-r^2 / 2)``, every ``z`` of a
box ``B`` satisfies

    z . grad V(z) / |z|  >=  2 w_0 a - sum_i |w_i| H(rho_i) / s_i  =: beta(B),

with ``a = min_{z in B} |z|`` and ``rho_i = dist(B, c_i) / s_i``, every RBF's contribution
bounded (none sampled, none dropped).  Where ``beta(B) > 0``, ``z . grad V > 0`` all over
``B``: no critical point, and ``|grad V| >= beta(B)`` there.  Far from every centre the
RBF terms vanish and the bowl wins, so such boxes clear at once, however large.  Nearer,
:func:`directional_slope` bounds ``u . grad V`` along the gradient's direction at the
box's centre by an interval bound per RBF, which stays sharp for boxes as wide as the
RBFs, where Taylor bounds with global derivative bounds do not.

:func:`near_critical_boxes` starts from one box (the region and the ball of
:meth:`~lsdtorch.models.Energy.bowl_radius`, so the verdict holds on all of ``R^n``)
and bisects it along its longest side.  A box is cleared by the bowl bound above, or by
the Lipschitz tests of :func:`~lsdtorch.check.cells.critical_cells` (first order:
``|grad V(c)| > L r``; second order: ``|grad V(c)| > |Hess V(c)| r + M_3 r^2 / 2``, ``r``
the box's half diagonal); the rest is split until its sides reach ``finest``.  Boxes
are processed depth first in chunks sized to the memory budget (a stack of at most
``2 * chunk`` boxes per level), and the total number of boxes tested is capped by the
work budget (:func:`~lsdtorch._validation.max_nodes`): the search refuses with a
:class:`~lsdtorch.exceptions.ConfigError` before it would exceed either.  Bisection
(2 children) instead of ``2^n``-way splits keeps each step's growth independent of
``n``.

:func:`near_defects` runs saddle-free Newton descent from the boxes left (as
:func:`~lsdtorch.check.cells.energy_defects` does from its cells) and returns the
spurious minima and the states flatter than a slope floor.
"""

from __future__ import annotations

import math

import torch

from .._validation import check_memory, check_positive, max_nodes, memory_budget
from ..exceptions import ConfigError
from ..models.energy import Energy, _grad_envelope
from .cells import first_of_each, local_minima

__all__ = ["bowl_slope", "directional_slope", "goal_ball", "near_critical_boxes", "near_defects"]


def _box_distance(centers: torch.Tensor, half: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Euclidean distance from each box ``centers +- half`` ``(P, n)`` to each point ``(K, n)``: ``(P, K)``.

    Per axis ``(|c_j - p_j| - h_j)_+``, exact for axis-aligned boxes.
    """
    d = (centers[:, None, :] - points[None, :, :]).abs() - half[:, None, :]  # (P, K, n)
    return d.clamp_min(0).norm(dim=-1)


def bowl_slope(energy: Energy, centers: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """``beta(B)`` of the module docstring for the boxes ``centers +- half``: ``(P, n), (P, n) -> (P,)``.

    A lower bound of ``z . grad V(z) / |z|`` over each box (``-inf`` where the box holds
    the goal, ``a = 0`` and nothing is proven): where it is positive, ``V`` has no
    critical point in the box and ``|grad V| >= beta`` there.
    """
    w = energy.weights.detach().to(centers.dtype)
    w0, wi = w[0], w[1:].abs()
    s = energy.rbf.widths.to(centers.dtype)
    c = energy.rbf.centers.to(centers.dtype)
    a = (centers.abs() - half).clamp_min(0).norm(dim=-1)  # (P,): nearest |z| in the box
    rho = _box_distance(centers, half, c) / s  # (P, K)
    beta = 2 * w0 * a - _grad_envelope(rho) @ (wi / s)
    return torch.where(a > 0, beta, torch.full_like(beta, -math.inf))


def directional_slope(
    energy: Energy, centers: torch.Tensor, half: torch.Tensor, u: torch.Tensor
) -> torch.Tensor:
    """A lower bound of ``u . grad V(z)`` over each box ``centers +- half``: ``(P, n) x3 -> (P,)``.

    ``u`` (unit rows) is a direction per box.  The bowl's term ``2 w_0 u . z`` is bounded
    exactly (``u . centre - sum_j h_j |u_j|``); each RBF's
    ``w_i u . grad phi_i(z) = -w_i t phi_i / s_i^2`` with ``t = u . (z - c_i)`` in the box's
    interval ``[t_c - sum_j h_j |u_j|, t_c + sum_j h_j |u_j|]`` and ``phi_i`` between its
    values at the box's largest and smallest distance from ``c_i``: the product is
    bilinear in ``(t, phi_i)``, so its lowest value over that rectangle sits at one of its
    four corners.  Every RBF is bounded on its own (an interval bound, sound however
    large the box); where the bound is positive, ``grad V`` does not vanish in the box
    and ``|grad V| >=`` it there.
    """
    w = energy.weights.detach().to(centers.dtype)
    w0, wi = w[0], w[1:]
    iv = energy.rbf.inv_var.to(centers.dtype)
    c = energy.rbf.centers.to(centers.dtype)
    spread = (half * u.abs()).sum(-1)  # (P,)
    uc = (u * centers).sum(-1)  # (P,)
    bowl = 2 * w0 * (uc - spread)
    t_c = uc[:, None] - u @ c.T  # (P, K): u . (centre - c_i)
    t_lo, t_hi = t_c - spread[:, None], t_c + spread[:, None]
    diff = (centers[:, None, :] - c[None, :, :]).abs()  # (P, K, n)
    d_min2 = ((diff - half[:, None, :]).clamp_min(0) ** 2).sum(-1)
    d_max2 = ((diff + half[:, None, :]) ** 2).sum(-1)
    p_hi = torch.exp(-0.5 * d_min2 * iv)  # (P, K)
    p_lo = torch.exp(-0.5 * d_max2 * iv)
    a = -(wi * iv)  # (K,): the term is a * t * phi
    corners = torch.stack([t_lo * p_lo, t_lo * p_hi, t_hi * p_lo, t_hi * p_hi], -1) * a[:, None]
    return bowl + corners.min(-1).values.sum(-1)


def goal_ball(energy: Energy) -> tuple[float, float, float]:
    """A ball round the goal where ``V`` is strictly convex: ``(rho, mu, g0)``.

    With ``M_3(rho)`` the third-derivative bound over ``|z| <= rho``
    (:meth:`~lsdtorch.models.Energy.third_derivative_bound`), every Hessian in the ball
    has ``lambda_min >= lambda_min(Hess V(0)) - M_3(rho) rho =: mu``; ``rho`` is the
    largest radius (by bisection) where that is at least half of ``lambda_min(Hess V(0))``.
    Then ``grad V(z) = grad V(0) + int_0^1 Hess V(t z) z dt`` gives
    ``z . grad V(z) >= mu |z|^2 - g0 |z|`` with ``g0 = |grad V(0)|`` (0 up to the QP's
    rounding): ``V`` has exactly one critical point in the ball, its minimum, within
    ``g0 / mu`` of the goal, and ``|grad V(z)| >= mu |z| - g0``.  ``(0, 0, g0)`` when the
    goal is not a strict minimum.
    """
    zero = torch.zeros(1, energy.n, dtype=torch.float64)
    lam0 = float(torch.linalg.eigvalsh(energy.hessian(zero[0]))[0])
    g0 = float(energy.grad(zero[0]).norm())
    if lam0 <= 0:
        return 0.0, 0.0, g0

    def mu(rho: float) -> float:
        return lam0 - float(energy.third_derivative_bound(zero, rho)[0]) * rho

    lo, hi = 0.0, 1.0
    while mu(hi) >= lam0 / 2 and hi < 1e6:
        lo, hi = hi, 2 * hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mu(mid) >= lam0 / 2 else (lo, mid)
    return lo, mu(lo), g0


def _chunk(n: int, k: int) -> int:
    """Boxes per chunk: the ``(P, K, n)`` distance temporaries and ``(P, n, n)`` Hessians in
    an eighth of the memory budget, between 64 and 8192."""
    per_box = 8.0 * (3 * k * n + 4 * k + 3 * n * n + 8 * n)
    return int(max(64, min(8192, memory_budget() / 8 / per_box)))


def _tests(
    energy: Energy,
    c: torch.Tensor,
    h: torch.Tensor,
    floor: float,
    floor_radius: float,
    stats: dict | None,
    ball: tuple[float, float, float] = (0.0, 0.0, 0.0),
    goal_radius: float = 0.0,
) -> torch.Tensor:
    """Which boxes ``c +- h`` stay open (may hold a critical point, or a state flatter than ``floor``)."""
    r = h.norm(dim=-1)  # (P,): half diagonals
    a = (c.abs() - h).clamp_min(0).norm(dim=-1)
    b = (c.abs() + h).norm(dim=-1)  # farthest |z| in the box
    need = torch.where(a > floor_radius, torch.full_like(r, floor), torch.zeros_like(r))
    beta = bowl_slope(energy, c, h)
    rho, mu, g0 = ball
    inside = b <= rho  # V strictly convex there (goal_ball): only the goal's minimum
    in_ok = (a * mu - g0 > need) | ((need == 0) & (g0 <= mu * goal_radius))
    by_bowl = beta > need
    open_ = ~(by_bowl | (inside & in_ok))
    if stats is not None:
        stats["bowl_cleared"] = stats.get("bowl_cleared", 0) + int(by_bowl.sum())
        vol = (2 * h[by_bowl]).prod(-1).sum()
        stats["bowl_volume"] = stats.get("bowl_volume", 0.0) + float(vol)
    if not open_.any():
        return open_
    idx = open_.nonzero()[:, 0]
    co, ro, no = c[idx], r[idx], need[idx]
    g = energy.grad(co)
    gn = g.norm(dim=-1)
    u = g / gn.clamp_min(1e-300)[:, None]
    L = energy.hessian_bound(co, ro)
    still = (gn <= L * ro + no) & ~(directional_slope(energy, co, h[idx], u) > no)
    if still.any():  # second order where the first cannot clear
        j = still.nonzero()[:, 0]
        Hn = torch.linalg.matrix_norm(energy.hessian(co[j]), ord=2)
        M3 = energy.third_derivative_bound(co[j], ro[j])
        second = Hn * ro[j] + 0.5 * M3 * ro[j] ** 2 + no[j]
        sub = gn[j] <= second
        still = still.clone()
        still[j] = sub
    out = torch.zeros_like(open_)
    out[idx] = still
    return out


def near_critical_boxes(
    energy: Energy,
    lower: torch.Tensor,
    upper: torch.Tensor,
    finest: float,
    *,
    floor: float = 0.0,
    floor_radius: float = 0.0,
    goal_radius: float = 0.0,
    max_boxes: int | None = None,
    stats: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes of side ``<= finest`` that may hold a critical point of ``V`` in ``[lower, upper]``.

    Everything else of the box ``[lower, upper]`` (goal-relative) is proven free of
    critical points other than the goal's minimum (module docstring; boxes inside the
    :func:`goal_ball` are cleared when its one minimum lies within ``goal_radius`` of
    the goal); with ``floor > 0`` also of states where ``|grad V| <= floor`` outside the
    ball ``|z| <= floor_radius``.

    Parameters
    ----------
    energy : Energy
    lower, upper : torch.Tensor, shape (n,)
        The box searched, goal-relative.
    finest : float
        Boxes are bisected until every side is at most ``finest`` (positive).
    floor, floor_radius : float
        The slope floor (see :func:`~lsdtorch.check.cells.energy_defects`).
    max_boxes : int, optional
        The most boxes tested in all; default the work budget
        (:func:`~lsdtorch._validation.max_nodes` over ``n^2 / 4``, a box's Hessian test).
    stats : dict, optional
        ``"cells"``: boxes tested; ``"bowl_cleared"``: boxes the bowl bound cleared,
        ``"bowl_volume"``: their volume.

    Returns
    -------
    centers : torch.Tensor, shape (m, n)
    half : torch.Tensor, shape (m, n)
        Half sides of the boxes left open.

    Raises
    ------
    ConfigError
        When the search would test more than ``max_boxes`` boxes, or keep more open
        boxes than the memory budget holds -- before it does.
    """
    check_positive(finest, "finest")
    lower = torch.as_tensor(lower, dtype=torch.float64)
    upper = torch.as_tensor(upper, dtype=torch.float64)
    if lower.shape != upper.shape or lower.ndim != 1 or not bool((upper > lower).all()):
        raise ConfigError(
            f"lower, upper: expected (n,) corners with upper > lower, got {lower.tolist()} and {upper.tolist()}"
        )
    n = lower.shape[0]
    if n != energy.n:
        raise ConfigError(f"lower: expected dimension {energy.n} like the energy, got {n}")
    limit = max_boxes if max_boxes is not None else int(max_nodes() / max(1.0, n * n / 4))
    chunk = _chunk(n, len(energy.rbf))
    stack = [((upper + lower)[None] / 2, (upper - lower)[None] / 2)]
    tested = 0
    found_c, found_h, kept = [], [], 0
    ball = goal_ball(energy)
    while stack:
        c, h = stack.pop()
        if len(c) > chunk:  # the rest waits on the stack
            stack.append((c[chunk:], h[chunk:]))
            c, h = c[:chunk], h[:chunk]
        if tested + len(c) > limit:
            raise ConfigError(
                f"the near-centre certificate would test more than {limit:,} boxes "
                f"(work budget LSDTORCH_MAX_NODES / (n^2 / 4), n={n}; {tested:,} tested, "
                f"{sum(len(s[0]) for s in stack) + len(c):,} waiting); expected a coarser finest "
                f"box (grid.eps or grid.coarse), a larger energy.ridge (a smoother V) or fewer centres"
            )
        tested += len(c)
        open_ = _tests(energy, c, h, floor, floor_radius, stats, ball, goal_radius)
        c, h = c[open_], h[open_]
        if not len(c):
            continue
        done = (2 * h).max(-1).values <= finest * (1 + 1e-9)
        if done.any():
            kept += int(done.sum())
            check_memory(
                kept * 16.0 * n,
                f"the near-centre certificate's open boxes ({kept:,} of side <= {finest:.3g}, n={n})",
                "expected a coarser finest box (grid.eps or grid.coarse) or a larger energy.ridge",
            )
            found_c.append(c[done])
            found_h.append(h[done])
        c, h = c[~done], h[~done]
        if not len(c):
            continue
        axis = h.argmax(-1)  # bisect the longest side
        step = torch.zeros_like(h)
        step[torch.arange(len(h)), axis] = h[torch.arange(len(h)), axis] / 2
        h2 = h - step
        stack.append((torch.cat([c - step, c + step]), torch.cat([h2, h2])))
    if stats is not None:
        stats["cells"] = stats.get("cells", 0) + tested
    if not found_c:
        empty = lower.new_zeros(0, n)
        return empty, empty.clone()
    return torch.cat(found_c), torch.cat(found_h)


def near_defects(
    energy: Energy,
    lower: torch.Tensor,
    upper: torch.Tensor,
    finest: float,
    *,
    goal_radius: float,
    floor: float = 0.0,
    floor_radius: float | None = None,
    dedupe_size: float | None = None,
    max_boxes: int | None = None,
    stats: dict | None = None,
    stop_at_flat: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Spurious minima of ``V``, and states flatter than ``floor``, anywhere in ``[lower, upper]``.

    :func:`near_critical_boxes`, then saddle-free Newton descent from the centres of
    the boxes left (:func:`~lsdtorch.check.cells.local_minima`).

    Parameters
    ----------
    energy : Energy
    lower, upper : torch.Tensor, shape (n,)
        Goal-relative box; take it to contain the ball of
        :meth:`~lsdtorch.models.Energy.bowl_radius` for a verdict on all of ``R^n``.
    finest : float
        Side of the finest boxes.
    goal_radius : float
        Minima closer than this to the goal are the goal itself.
    floor, floor_radius : float
        Slope floor outside the ball of ``floor_radius`` (default ``goal_radius``).
    dedupe_size : float, optional
        Flat states are merged to the flattest per cube of this side (default ``finest``).
    max_boxes : int, optional
        See :func:`near_critical_boxes`.
    stats : dict, optional
        Adds ``"newton"`` (seeds times steps) to :func:`near_critical_boxes`'s counts.
    stop_at_flat : bool
        Return as soon as flat states are found, without the Newton descent (no minima):
        for a constraint generation, whose next search after the slope-floor cuts runs
        the whole check again (the Newton descent from every open box is most of a
        search's time when many boxes are open).

    Returns
    -------
    minima : torch.Tensor, shape (m, n)
    flat : torch.Tensor, shape (k, n)
    """
    f_radius = goal_radius if floor_radius is None else floor_radius
    boxes, half = near_critical_boxes(
        energy,
        lower,
        upper,
        finest,
        floor=floor,
        floor_radius=f_radius,
        goal_radius=goal_radius,
        max_boxes=max_boxes,
        stats=stats,
    )
    n = energy.n
    empty = boxes.new_zeros(0, n)
    if len(boxes) == 0:
        return empty, empty
    flat = empty
    if floor > 0:
        gn = energy.grad(boxes).norm(dim=-1)
        slow = (gn < floor) & (boxes.norm(dim=-1) > f_radius)
        flat, gn = boxes[slow], gn[slow]
        if len(flat):
            flat = flat[gn.argsort()]
            flat = flat[first_of_each(torch.floor(flat / (dedupe_size or finest)))]
        if stop_at_flat and len(flat):
            return empty, flat
    pts, lam = local_minima(energy, boxes, step=max(finest / 2, 1e-12), grad_tol=1e-9)
    if stats is not None:
        stats["newton"] = stats.get("newton", 0) + 30 * len(boxes)
    return pts[(pts.norm(dim=-1) > goal_radius) & (lam > 0)], flat
