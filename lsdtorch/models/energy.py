"""The energy ``V(x) = w_0 ||x||^2 + sum_i w_i phi_i(x)`` (paper eq. 10).

``V`` is linear in its weights ``theta = (w_0, w_1, ..., w_K)``.  The fit
(:func:`lsdtorch.fit_energy`) chooses them so that ``V(0) = 0``, ``grad V(0) = 0``,
``w_0 > 0`` and the goal is the only minimum (eqs. 2-4); saddles and maxima stay
allowed.
"""

from __future__ import annotations

import contextvars
import functools
import math
from typing import NamedTuple

import torch
from torch import nn

from .._validation import check_last_dim
from ..exceptions import ShapeError
from .basis import (
    GRID_MIN_STATES,
    GaussianRBF,
    _forget,
    cached,
    grid_contract,
    grid_factors,
    quadratic_bowl,
    without_grad,
)

__all__ = ["CurvatureTable", "Energy", "frobenius_envelope", "hessian_envelope"]


def grid_for(rbf, weights: torch.Tensor, x: torch.Tensor):
    """The per-axis factors of ``rbf`` (:meth:`GaussianRBF.grid`) for evaluating a batch
    ``x``, or ``None``: under tracing (checked first: no guard on a traced batch size),
    for fewer than ``GRID_MIN_STATES`` states, when ``weights`` carry a gradient, or
    when the bases are no grid."""
    if (
        _tracing()
        or x.numel() < GRID_MIN_STATES * rbf.n
        or (weights.requires_grad and torch.is_grad_enabled())
    ):
        return None
    return rbf.grid()


def _compiling() -> bool:
    """Under ``torch.compile`` / ``torch.export``."""
    return torch.compiler.is_compiling() or torch.compiler.is_exporting()


#: Set while a policy evaluates meta-device states (shapes only: no value to branch on).
BRANCH_FREE: contextvars.ContextVar[bool] = contextvars.ContextVar("branch_free", default=False)


def _tracing() -> bool:
    """Under ``torch.compile`` / ``torch.export``, inside a ``torch.func`` transform
    (``vmap``, ``jacrev``, ``grad``, ...) or on the meta device (:data:`BRANCH_FREE`): the
    plain, branch-free, cache-free paths (no ``.item()``, no branch on a tensor's values)."""
    return (
        _compiling()
        or BRANCH_FREE.get()
        or torch._C._functorch.peek_interpreter_stack() is not None
    )


#: A distance (in widths) beyond which every envelope below is 0 in float64 (``exp(-800)``
#: underflows): taken as 0 there, so that a far state gives 0 rather than ``inf * 0``.
_NEGLIGIBLE = 40.0

#: ``G`` peaks at ``rho = sqrt(3)`` with ``2 exp(-3/2)``; ``exp(-rho^2 / 2)`` reaches that value here.
_G_PEAK = 2 * math.exp(-1.5)
_G_KNEE = math.sqrt(-2 * math.log(_G_PEAK))


def hessian_envelope(rho: torch.Tensor) -> torch.Tensor:
    """``G(rho) = sup_{r >= rho} max(1, r^2 - 1) exp(-r^2 / 2)``, in closed form, elementwise.

    ``||Hess phi(x)|| = max(1, r^2 - 1) exp(-r^2 / 2) / s^2`` for a Gaussian at distance
    ``r s`` from its centre, so ``G(rho) / s^2`` bounds it at every distance ``>= rho s``:
    ``exp(-rho^2/2)`` up to ``rho = 1.27``, then the peak value ``2 exp(-3/2)`` of
    ``(r^2 - 1) exp(-r^2/2)`` (at ``r = sqrt 3``), then that function itself.
    """
    near = torch.exp(-0.5 * rho * rho)
    # beyond _NEGLIGIBLE the envelope underflows to 0 anyway: 0 there, not inf * 0
    far = torch.where(rho < _NEGLIGIBLE, (rho * rho - 1) * near, 0.0)
    mid = torch.full_like(rho, _G_PEAK)
    return torch.where(rho <= _G_KNEE, near, torch.where(rho <= math.sqrt(3.0), mid, far))


_G3_KNEE = 3.0**0.25  # where (r^3 + 3 r) exp(-r^2 / 2) peaks


_G3_PEAK = (_G3_KNEE**3 + 3 * _G3_KNEE) * math.exp(-0.5 * _G3_KNEE**2)  # G_3(0)


def _third_envelope(rho: torch.Tensor) -> torch.Tensor:
    """``G_3(rho) = sup_{r >= rho} (r^3 + 3 r) exp(-r^2 / 2)``, elementwise."""
    far = torch.where(rho < _NEGLIGIBLE, (rho**3 + 3 * rho) * torch.exp(-0.5 * rho * rho), 0.0)
    return torch.where(rho <= _G3_KNEE, torch.full_like(rho, _G3_PEAK), far)


#: The tabulated envelope's resolution (entries per unit of rho) and range (beyond: 0).
_TABLE_STEPS = 64
_TABLE_RANGE = 12


@functools.cache
def _envelope_table(dtype: torch.dtype, device) -> torch.Tensor:
    """``G`` at ``rho = k / _TABLE_STEPS``, ``k = 0 .. _TABLE_RANGE * _TABLE_STEPS``; 0 beyond
    (``G(12) < 1e-29``)."""
    rho = torch.arange(_TABLE_RANGE * _TABLE_STEPS + 1, dtype=torch.float64) / _TABLE_STEPS
    return torch.cat([hessian_envelope(rho), rho.new_zeros(1)]).to(dtype=dtype, device=device)


def frobenius_envelope(rho: torch.Tensor, n: int) -> torch.Tensor:
    """``F(rho) >= sup_{r >= rho} ||Hess phi||_F s^2``, elementwise, for a Gaussian in ``n`` dimensions.

    ``||Hess phi||_F = sqrt((r^2 - 1)^2 + n - 1) exp(-r^2 / 2) / s^2`` at distance ``r s``
    (eigenvalues ``(r^2 - 1) phi / s^2`` once and ``-phi / s^2`` ``n - 1`` times), at most
    both ``sqrt(n) G(r)`` and ``G(r) + sqrt(n - 1) exp(-r^2 / 2)``
    (:func:`hessian_envelope` ``G``, ``|r^2 - 1| <= max(1, r^2 - 1)``); both decrease in ``r``.
    """
    G = hessian_envelope(rho)
    return torch.minimum(math.sqrt(n) * G, G + math.sqrt(n - 1) * torch.exp(-0.5 * rho * rho))


@functools.cache
def _frobenius_table(n: int) -> torch.Tensor:
    """:func:`frobenius_envelope` at ``rho = k / _TABLE_STEPS`` (float64); 0 past ``_TABLE_RANGE``."""
    rho = torch.arange(_TABLE_RANGE * _TABLE_STEPS + 1, dtype=torch.float64) / _TABLE_STEPS
    return torch.cat([frobenius_envelope(rho, n), rho.new_zeros(1)])


#: The curvature table (:meth:`Energy.curvature_bound`): about this many cells, a margin of
#: this many widths round the centres (beyond it one bound holds), cells enlarged by this
#: fraction against rounding at their faces, and bounds by this factor against the rounding
#: of the Hessian they stand in for.
_TABLE_CELLS = 4096
_TABLE_MARGIN = 5.0
_TABLE_FACE = 1e-2
_TABLE_SAFETY = 1e-4


class CurvatureTable(NamedTuple):
    """Cell-wise bounds of ``||Hess V||_F`` (:meth:`Energy.curvature_table`)."""

    offset: torch.Tensor  # (n,): 1 - lo / h, so that z / h + offset is the bordered cell index
    inv_h: torch.Tensor  # (n,): 1 / cell side
    limit: float  # N + 1: the last (border) cell index along an axis
    strides: torch.Tensor  # (n,): flat strides of the (N + 2)^n table
    bounds: torch.Tensor  # ((N + 2)^n,)


def _curvature_table(energy: Energy) -> CurvatureTable:
    """Build :class:`CurvatureTable` (float64): inner cells over the centres' box grown by
    ``_TABLE_MARGIN`` widths, one border cell on each side for everything beyond."""
    w = energy.weights.detach().double()
    c = energy.rbf.centers.detach().double()
    s = energy.rbf.widths.detach().double()
    n = c.shape[1]
    coeff = w[1:].abs() / s**2  # (K,)
    bowl = 2 * float(w[0].abs()) * math.sqrt(n)
    margin = _TABLE_MARGIN * float(s.max())
    lo, hi = c.amin(0) - margin, c.amax(0) + margin
    N = max(1, int(_TABLE_CELLS ** (1 / n)))
    h = (hi - lo) / N
    axes = [lo[j] + (torch.arange(N, dtype=torch.float64) + 0.5) * h[j] for j in range(n)]
    centres = torch.stack([a.reshape(-1) for a in torch.meshgrid(*axes, indexing="ij")], -1)
    half = 0.5 * float(h.norm()) * (1 + _TABLE_FACE)  # a cell (a little enlarged) in this ball
    # F tabulated at rho rounded down (it decreases, so this bounds it): a gather per entry
    env = _frobenius_table(n)
    inner = torch.cat(
        [
            env[
                (torch.cdist(p, c).sub_(half).clamp_min_(0) / s)
                .mul_(_TABLE_STEPS)
                .clamp_max_(len(env) - 1)
                .long()
            ]
            @ coeff
            for p in centres.split(4096)
        ]
    )
    # beyond the box every centre is at least `margin` away (less a rounding of the index)
    far = float(frobenius_envelope((1 - _TABLE_FACE) * margin / s, n) @ coeff)
    table = torch.full((N + 2,) * n, far, dtype=torch.float64)
    table[(slice(1, N + 1),) * n] = inner.reshape((N,) * n)
    # what the tabulated envelope drops past _TABLE_RANGE widths (below 1e-28 per unit weight)
    tail = float(frobenius_envelope(torch.tensor(float(_TABLE_RANGE), dtype=torch.float64), n))
    bounds = (bowl + tail * float(coeff.sum()) + table.reshape(-1)) * (1 + _TABLE_SAFETY)
    strides = torch.tensor([(N + 2) ** (n - 1 - j) for j in range(n)], dtype=torch.float64)
    return CurvatureTable(1 - lo / h, 1 / h, float(N + 1), strides, bounds)


def _up(bounds: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``bounds`` in ``like``'s dtype and device, rounded up (never below the float64 value)."""
    b = bounds.to(like)
    low = b.double() < bounds.to(like.device)
    return torch.where(low, torch.nextafter(b, torch.full_like(b, math.inf)), b)


def _grad_envelope(rho: torch.Tensor) -> torch.Tensor:
    """``H(rho) = sup_{r >= rho} r exp(-r^2 / 2)``: ``|grad phi| <= H(|x - c| / s) / s``."""
    return torch.where(
        rho <= 1, torch.full_like(rho, math.exp(-0.5)), rho * torch.exp(-0.5 * rho * rho)
    )


class Energy(nn.Module):
    """Learned energy ``V(x)``, relative to the goal (the goal is ``x = 0``).

    Parameters
    ----------
    rbf : GaussianRBF
        The radial bases ``phi_1..phi_K``.
    weights : torch.Tensor, shape (K + 1,), optional
        ``theta = (w_0, w_1..w_K)``; ``w_0`` weighs the bowl.  Default: the pure bowl
        ``V(x) = ||x||^2``.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models.basis import GaussianRBF
    >>> rbf = GaussianRBF(torch.tensor([[1.0, 0.0]], dtype=torch.float64), 0.5)
    >>> V = Energy(rbf)
    >>> float(V(torch.tensor([3.0, 4.0], dtype=torch.float64)))
    25.0
    """

    def __init__(self, rbf: GaussianRBF, weights: torch.Tensor | None = None):
        super().__init__()
        self.rbf = rbf
        k = len(rbf) + 1
        if weights is None:
            weights = torch.zeros(k, dtype=rbf.centers.dtype)
            weights[0] = 1.0
        weights = torch.as_tensor(weights, dtype=rbf.centers.dtype)
        if weights.shape != (k,):
            raise ShapeError(
                f"weights: expected shape ({k},) = 1 bowl + {k - 1} RBFs, got shape {tuple(weights.shape)}"
            )
        self.weights = nn.Parameter(weights.clone(), requires_grad=False)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.rbf.n

    @property
    def n_vars(self) -> int:
        """Number of weights ``K + 1``."""
        return self.weights.shape[0]

    def _w(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.weights.to(x.dtype)
        return w[0], w[1:]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x)``: ``(..., n) -> (...)``."""
        check_last_dim(x, "x", self.n)
        w0, w = self._w(x)
        return w0 * (x * x).sum(-1) + self.rbf.weighted_value(x, w)

    def grad(self, x: torch.Tensor) -> torch.Tensor:
        """``grad V(x)``, analytic: ``(..., n) -> (..., n)``."""
        return self.derivatives(x)[1]

    def hessian(self, x: torch.Tensor) -> torch.Tensor:
        """``Hess V(x)``, analytic: ``(..., n) -> (..., n, n)``."""
        H = self.derivatives(x, hessian=True)[2]
        assert H is not None
        return H

    def derivatives(
        self, x: torch.Tensor, weights: torch.Tensor | None = None, hessian: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``V``, ``grad V`` and (optionally) ``Hess V`` from one pass over the RBFs
        (:meth:`GaussianRBF.weighted`).

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
        weights : torch.Tensor, shape (K + 1,) or (C, K + 1), optional
            Weights to use instead of the module's (``V`` is linear in them); ``C`` of
            them need ``x`` of shape ``(C, ..., n)``.  Differentiable.
        hessian : bool
            Also return the Hessian (else ``None``).

        Returns
        -------
        value (...), grad (..., n), hessian (..., n, n) or None
        """
        check_last_dim(x, "x", self.n)
        if weights is None and not hessian:
            fast = self._grid_derivatives(x)
            if fast is not None:
                return fast
        w = self.weights.to(x.dtype) if weights is None else weights.to(x.dtype)
        w0 = w[..., 0]
        if w.ndim > 1:  # (C,) -> (C, 1, ..., 1) against the states' batch axes
            w0 = w0.reshape(w.shape[0], *([1] * (x.ndim - 2)))
        value, grad, H = self.rbf.weighted(x, w[..., 1:], hessian)
        value = w0 * (x * x).sum(-1) + value
        w0 = w0.unsqueeze(-1) if w.ndim > 1 else w0
        grad = 2.0 * w0 * x + grad
        if H is not None:
            eye = torch.eye(self.n, dtype=x.dtype, device=x.device)
            H = H + 2.0 * w0.unsqueeze(-1) * eye if w.ndim > 1 else H + 2.0 * w0 * eye
        return value, grad, H

    def _grid_derivatives(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None] | None:
        """``V`` and ``grad V`` from per-axis factors (:meth:`GaussianRBF.grid`): ``n m``
        exponentials per state instead of ``K`` and no ``(..., K)`` temporary; ``None``
        when the bases are no grid, for fewer than ``GRID_MIN_STATES`` states, under tracing,
        or when the weights carry a gradient.

        The same numbers as :meth:`GaussianRBF.weighted` up to rounding (each ``phi_i`` a
        product of exponentials rather than one), and finite at any finite ``x``.
        """
        rbf = self.rbf
        grid = grid_for(rbf, self.weights, x)
        if grid is None:
            return None
        w = self.weights
        held, Wt, w0 = cached(  # the grid (same object while the centres hold) and weights
            self,
            "grid_weights",
            (w,),
            lambda: (grid, rbf.grid_weights(grid, w.detach()[1:, None]), float(w[0])),
        )
        if held is not grid:
            _forget(self, "grid_weights")
            return self._grid_derivatives(x)
        n = self.n
        flat = x.reshape(-1, n)
        out = grid_contract(grid, grid_factors(grid, flat), Wt.to(x.dtype), 1)  # (B, 1, n + 1)
        value = w0 * (flat * flat).sum(-1) + out[:, 0, 0]
        grad = 2.0 * w0 * flat + out[:, 0, 1:]
        return value.reshape(x.shape[:-1]), grad.reshape(x.shape), None

    # -- features: V, grad V and Hess V are linear in theta ------------------------------
    def value_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d V / d theta``: ``(..., n) -> (..., K + 1)``."""
        return torch.cat([quadratic_bowl(x)[0].unsqueeze(-1), self.rbf.values(x)], dim=-1)

    def grad_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d grad V / d theta``: ``(..., n) -> (..., n, K + 1)``."""
        g = torch.cat([quadratic_bowl(x)[1].unsqueeze(-2), self.rbf.gradients(x)], dim=-2)
        return g.transpose(-1, -2)

    def grad_features_along(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``u . d grad V / d theta`` (``u^T`` :meth:`grad_features`) without ``(..., n, K + 1)``
        temporaries: ``x, u (..., n) -> (..., K + 1)``.

        ``u . grad phi_i = -(u . x - u . c_i) phi_i / s_i^2``; the bowl's entry is ``2 u . x``.
        """
        check_last_dim(x, "x", self.n)
        c = self.rbf.centers.to(x.dtype)
        iv = self.rbf.inv_var.to(x.dtype)
        ux = (u * x).sum(-1, keepdim=True)  # (..., 1)
        phi = self.rbf.values(x)  # (..., K)
        if without_grad(x, u):  # in place: no further (..., K) buffers
            rows = (u @ c.T).sub_(ux).mul_(phi).mul_(iv)
        else:
            rows = phi * iv * (u @ c.T - ux)
        return torch.cat([2.0 * ux, rows], dim=-1)

    def hessian_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d Hess V / d theta``: ``(..., n) -> (..., K + 1, n, n)``."""
        return torch.cat([quadratic_bowl(x)[2].unsqueeze(-3), self.rbf.hessians(x)], dim=-3)

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``V(x)`` and ``grad V(x)`` from one pass over the RBFs: ``(..., n) -> (...), (..., n)``."""
        value, grad, _ = self.derivatives(x)
        return value, grad

    def hessian_bound(self, points: torch.Tensor, radius) -> torch.Tensor:
        """Upper bounds of ``||Hess V||_2`` over the balls ``|y - points| <= radius``: ``(P, n) -> (P,)``.

        ``||Hess phi_i(y)|| <= G(|y - c_i| / s_i) / s_i^2`` with the decreasing envelope
        :func:`hessian_envelope`, so over a ball ``G`` is taken at the nearest distance
        ``(|x - c_i| - radius)_+``; ``radius`` is a float or a ``(P,)`` tensor.
        """
        w = self.weights.detach().to(points.dtype)
        s = self.rbf.widths.to(points.dtype)
        d = torch.cdist(points, self.rbf.centers.to(points.dtype))  # (P, K)
        r = torch.as_tensor(radius, dtype=points.dtype)
        r = r[:, None] if r.ndim == 1 else r
        rho = d.sub_(r).clamp_min_(0).div_(s)  # in place (no gradient flows through a bound)
        # the envelope tabulated at rho rounded down (it decreases, so this bounds it): a
        # gather; rho >= 0, so truncation is the floor
        table = _envelope_table(points.dtype, points.device)
        idx = rho.mul_(_TABLE_STEPS).long().clamp_max_(len(table) - 1)
        return 2 * w[0].abs() + table[idx] @ (w[1:].abs() / s**2)

    def third_derivative_bound(self, points: torch.Tensor, radius) -> torch.Tensor:
        """Upper bounds of the third derivative's norm over the balls ``|y - points| <= radius``.

        The bowl's third derivative vanishes; a Gaussian's is at most
        ``G_3(|y - c_i| / s_i) / s_i^3`` with ``G_3(rho) = sup_{r >= rho} (r^3 + 3 r) exp(-r^2 / 2)``.
        ``radius`` is a float or a ``(P,)`` tensor; ``(P, n) -> (P,)``.
        """
        w = self.weights.detach().to(points.dtype)
        s = self.rbf.widths.to(points.dtype)
        c = self.rbf.centers.to(points.dtype)
        # |y - c|^2 expanded (no (P, K, n) temporary; cdist's shape-dependent paths would
        # put guards on the batch size under torch.export), y . c coordinate by coordinate
        # rather than as one matrix product, so that a row's bound does not depend on the
        # other rows (BLAS blocks by the batch size; the descent law's fast path evaluates
        # a subset of the rows its traced path does)
        xc = points[:, :1] * c[:, 0]
        for j in range(1, c.shape[1]):
            xc = xc + points[:, j : j + 1] * c[:, j]
        d2 = (points * points).sum(-1, keepdim=True) - 2 * xc + (c * c).sum(-1)
        d = d2.clamp_min(0).sqrt()  # (P, K)
        r = torch.as_tensor(radius, dtype=points.dtype, device=points.device)
        r = r[:, None] if r.ndim == 1 else r
        rho = (d - r).clamp_min(0) / s
        return (_third_envelope(rho) * (w[1:].abs() / s**3)).sum(-1)

    def third_derivative_sup(self) -> torch.Tensor:
        """A bound of the third derivative's norm on all of R^n: :meth:`third_derivative_bound`
        over every ball (each Gaussian at its peak ``G_3(0) / s_i^3``); a ``()`` tensor."""
        w = self.weights.detach()
        if _tracing():
            return _G3_PEAK * (w[1:].abs() @ self.rbf.inv_var.to(w.dtype) ** 1.5)
        return cached(
            self,
            "third_sup",
            (w, self.rbf.inv_var),
            lambda: _G3_PEAK * (w[1:].abs() @ self.rbf.inv_var.to(w.dtype) ** 1.5),
        )

    def curvature_table(self) -> CurvatureTable:
        """Cell-wise upper bounds of ``||Hess V||_F`` (float64), built once per energy (on
        first use, some 10 ms; rebuilt when the weights, centres or widths change) and
        kept outside the module, so checkpoints are unchanged.

        The cells tile the centres' bounding box grown by five widths (about 4,096 of
        them); a cell's bound is ``2 |w_0| sqrt(n) + sum_i |w_i| F(rho_i) / s_i^2`` with the
        decreasing envelope :func:`frobenius_envelope` at the nearest distance
        ``rho_i = (|p - c_i| - r)_+ / s_i`` of the ball (centre ``p``, radius ``r`` a little
        over the half diagonal) that holds the cell; states beyond the box share one
        border bound (every centre at least five widths away).  :meth:`curvature_bound`
        looks it up.
        """
        w, rbf = self.weights, self.rbf
        return cached(
            self, "curvature", (w, rbf.centers, rbf.inv_var), lambda: _curvature_table(self)
        )

    def curvature_bound(self, z: torch.Tensor) -> torch.Tensor:
        """An upper bound of ``||Hess V(z)||_F`` (hence of the spectral norm) from
        :meth:`curvature_table`: one lookup per state, no pass over the centres.
        ``(..., n) -> (..., 1)``, in ``z``'s dtype (a NaN state gets the border bound)."""
        t = self.curvature_table()
        if t.bounds.dtype != z.dtype or t.bounds.device != z.device:
            t = cached(
                self,
                f"curvature:{z.dtype}:{z.device}",
                (t.bounds,),
                lambda: CurvatureTable(
                    t.offset.to(z), t.inv_h.to(z), t.limit, t.strides.to(z), _up(t.bounds, z)
                ),
            )
        cell = torch.addcmul(t.offset, z, t.inv_h).floor_().nan_to_num_(0.0).clamp_(0, t.limit)
        return t.bounds[(cell @ t.strides).long()].unsqueeze(-1)

    def bowl_radius(self) -> float:
        """A radius ``R`` beyond which the bowl dominates: ``x . grad V(x) > 0`` for ``|x| >= R``.

        ``x . grad V >= |x| (2 w_0 |x| - sum_i |w_i| H((|x| - |c_i|)_+ / s_i) / s_i)`` with
        ``|grad phi_i| <= H(|x - c_i| / s_i) / s_i`` and the decreasing envelope
        ``H(rho) = sup_{r >= rho} r exp(-r^2 / 2)``; the bracket grows with ``|x|``, so the
        smallest ``R`` where it is positive (found by bisection) bounds every critical point
        of ``V``: none lies outside the ball of radius ``R``.  ``inf`` when ``w_0 <= 0``.
        """
        w = self.weights.detach().double()
        w0, wi = float(w[0]), w[1:].abs()
        if w0 <= 0:
            return math.inf
        c = self.rbf.centers.detach().double().norm(dim=-1)
        s = self.rbf.widths.detach().double()

        def excess(R: float) -> float:
            rho = (R - c).clamp_min(0) / s
            return 2 * w0 * R - float((wi * _grad_envelope(rho) / s).sum())

        lo, hi = 0.0, float(c.max() + s.max())
        while excess(hi) <= 0:
            hi *= 2
        if excess(lo) > 0:
            return 0.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if excess(mid) > 0 else (mid, hi)
        return hi

    def lipschitz_grad(self) -> float:
        """An upper bound on the Lipschitz constant of ``grad V`` (on all of R^n).

        ``||Hess phi_i|| <= max(1, 2 e^{-3/2}) / s_i^2 = 1 / s_i^2`` for a Gaussian, so
        ``L <= 2 |w_0| + sum_i |w_i| / s_i^2``.
        """
        w = self.weights.detach()
        return float(2 * w[0].abs() + (w[1:].abs() * self.rbf.inv_var).sum())
