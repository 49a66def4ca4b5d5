"""The energy ``V(x) = w_0 ||x||^2 + sum_i w_i phi_i(x)`` (paper eq. 10).

``V`` is linear in its weights ``theta = (w_0, w_1, ..., w_K)``.  The fit
(:func:`lsdtorch.fit_energy`) chooses them so that ``V(0) = 0``, ``grad V(0) = 0``,
``w_0 > 0`` and the goal is the only minimum (eqs. 2-4); saddles and maxima stay
allowed.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import nn

from .._validation import check_last_dim
from ..exceptions import ShapeError
from .basis import GaussianRBF, quadratic_bowl, without_grad

__all__ = ["Energy", "hessian_envelope"]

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
    far = (rho * rho - 1) * near
    mid = torch.full_like(rho, _G_PEAK)
    return torch.where(rho <= _G_KNEE, near, torch.where(rho <= math.sqrt(3.0), mid, far))


_G3_KNEE = 3.0**0.25  # where (r^3 + 3 r) exp(-r^2 / 2) peaks


_G3_PEAK = (_G3_KNEE**3 + 3 * _G3_KNEE) * math.exp(-0.5 * _G3_KNEE**2)  # G_3(0)


def _third_envelope(rho: torch.Tensor) -> torch.Tensor:
    """``G_3(rho) = sup_{r >= rho} (r^3 + 3 r) exp(-r^2 / 2)``, elementwise."""
    far = (rho**3 + 3 * rho) * torch.exp(-0.5 * rho * rho)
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
        return _G3_PEAK * (w[1:].abs() @ self.rbf.inv_var.to(w.dtype) ** 1.5)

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
