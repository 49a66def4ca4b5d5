"""The energy ``V(x) = w_0 ||x||^2 + sum_i w_i phi_i(x)`` (paper eq. 10).

``V`` is linear in its weights ``theta = (w_0, w_1, ..., w_K)``.  The fit
(:func:`lsdtorch.fit_energy`) chooses them so that ``V(0) = 0``, ``grad V(0) = 0``,
``w_0 > 0`` and the goal is the only minimum (eqs. 2-4); saddles and maxima stay
allowed.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import check_last_dim
from ..exceptions import ShapeError
from .basis import GaussianRBF, quadratic_bowl

__all__ = ["Energy"]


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
        check_last_dim(x, "x", self.n)
        w0, w = self._w(x)
        return 2.0 * w0 * x + self.rbf.weighted_grad(x, w)

    def hessian(self, x: torch.Tensor) -> torch.Tensor:
        """``Hess V(x)``, analytic: ``(..., n) -> (..., n, n)``."""
        check_last_dim(x, "x", self.n)
        w0, w = self._w(x)
        return w0 * quadratic_bowl(x)[2] + self.rbf.weighted_hessian(x, w)

    # -- features: V, grad V and Hess V are linear in theta ------------------------------
    def value_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d V / d theta``: ``(..., n) -> (..., K + 1)``."""
        return torch.cat([quadratic_bowl(x)[0].unsqueeze(-1), self.rbf.values(x)], dim=-1)

    def grad_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d grad V / d theta``: ``(..., n) -> (..., n, K + 1)``."""
        g = torch.cat([quadratic_bowl(x)[1].unsqueeze(-2), self.rbf.gradients(x)], dim=-2)
        return g.transpose(-1, -2)

    def hessian_features(self, x: torch.Tensor) -> torch.Tensor:
        """``d Hess V / d theta``: ``(..., n) -> (..., K + 1, n, n)``."""
        return torch.cat([quadratic_bowl(x)[2].unsqueeze(-3), self.rbf.hessians(x)], dim=-3)

    def lipschitz_grad(self) -> float:
        """An upper bound on the Lipschitz constant of ``grad V`` (on all of R^n).

        ``||Hess phi_i|| <= max(1, 2 e^{-3/2}) / s_i^2 = 1 / s_i^2`` for a Gaussian, so
        ``L <= 2 |w_0| + sum_i |w_i| / s_i^2``.
        """
        w = self.weights.detach()
        return float(2 * w[0].abs() + (w[1:].abs() * self.rbf.inv_var).sum())
