"""The controller ``f(x) = sum_i W_i grad phi_i(x) + w_v grad V(x)`` (paper eq. 15).

``W_i`` acts on the basis gradient either elementwise (``"diagonal"``, ``n`` weights per
basis: ``f_j = sum_i W_ij d phi_i / d x_j``, as in the paper) or as a full matrix
(``"full"``, ``n^2`` weights per basis, which can also express rotation about the
goal).  ``f`` is linear in ``theta = (vec W, w_v)``.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import check_choice, check_last_dim
from ..exceptions import ShapeError
from .basis import (
    GaussianRBF,
    _forget,
    cached,
    grid_contract,
    grid_factors,
    without_grad,
)
from .energy import Energy, grid_for

__all__ = ["Controller"]

STRUCTURES = ("diagonal", "full")


class Controller(nn.Module):
    """Learned velocity field ``f(x)``, relative to the goal.

    Parameters
    ----------
    rbf : GaussianRBF
        The bases ``phi^c_1..phi^c_K`` of the controller.
    energy : Energy
        The energy ``V`` whose gradient is the last basis.
    structure : {"diagonal", "full"}
        How ``W_i`` acts on ``grad phi_i`` (see the module docstring).
    weights : torch.Tensor, optional
        ``theta``: ``K n + 1`` (diagonal) or ``K n^2 + 1`` (full) entries, ``w_v`` last.
        Default: ``W = 0, w_v = -1``, i.e. ``f = -grad V``.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models.basis import GaussianRBF
    >>> rbf = GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0)
    >>> f = Controller(rbf, Energy(rbf))
    >>> f(torch.tensor([1.0, 0.0], dtype=torch.float64))
    tensor([-2., -0.], dtype=torch.float64)
    """

    def __init__(
        self,
        rbf: GaussianRBF,
        energy: Energy,
        structure: str = "diagonal",
        weights: torch.Tensor | None = None,
    ):
        super().__init__()
        check_choice(structure, "structure", STRUCTURES)
        if energy.n != rbf.n:
            raise ShapeError(
                f"energy: expected dimension n={rbf.n} like the controller bases, got n={energy.n}"
            )
        self.rbf = rbf
        self.energy = energy
        self.structure = structure
        nv = self.n_vars
        if weights is None:
            weights = torch.zeros(nv, dtype=rbf.centers.dtype)
            weights[-1] = -1.0
        weights = torch.as_tensor(weights, dtype=rbf.centers.dtype)
        if weights.shape != (nv,):
            raise ShapeError(
                f"weights: expected shape ({nv},) for a {structure} controller, got shape {tuple(weights.shape)}"
            )
        self.weights = nn.Parameter(weights.clone(), requires_grad=False)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.rbf.n

    @property
    def n_vars(self) -> int:
        """Number of weights (``W`` entries plus ``w_v``)."""
        per = self.n if self.structure == "diagonal" else self.n * self.n
        return len(self.rbf) * per + 1

    def _matrices(
        self, dtype: torch.dtype, weights: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``W`` ``(..., K, n)`` (diagonal) or ``(..., K, n, n)`` and ``w_v`` ``(...)``."""
        k, n = len(self.rbf), self.n
        w = (self.weights if weights is None else weights).to(dtype)
        per = (n,) if self.structure == "diagonal" else (n, n)
        return w[..., :-1].reshape(*w.shape[:-1], k, *per), w[..., -1]

    def forward(
        self,
        x: torch.Tensor,
        energy_grad: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``f(x)``: ``(..., n) -> (..., n)``; pass ``energy_grad = grad V(x)`` when known.

        ``weights`` ``(n_vars,)`` or ``(C, n_vars)`` replace the module's (``f`` is linear
        in them; differentiable); ``C`` of them need ``x`` of shape ``(C, ..., n)``.
        """
        check_last_dim(x, "x", self.n)
        if weights is None:
            fast = self._grid_forward(x, energy_grad)
            if fast is not None:
                return fast
        W, wv = self._matrices(x.dtype, weights)
        shape = x.shape
        if wv.ndim:  # C weight vectors: x as (C, P, n), one batch of states each
            x = x.reshape(wv.shape[0], -1, self.n)
            wv = wv[:, None, None]
            if energy_grad is not None:
                energy_grad = energy_grad.reshape(x.shape)
        c = self.rbf.centers.to(x.dtype)
        a = self.rbf.values(x) * self.rbf.inv_var.to(
            x.dtype
        )  # (..., K); grad phi_i = -a_i (x - c_i)
        if self.structure == "diagonal":
            # f_j = -sum_i a_i W_ij (x_j - c_ij)
            f = a @ (W * c) - (a @ W) * x
        else:
            # f = -sum_i a_i W_i (x - c_i)
            M = (a @ W.flatten(-2)).unflatten(-1, (self.n, self.n))  # (..., n, n)
            Wc = (W * c.unsqueeze(-2)).sum(-1)  # (..., K, n): W_i c_i
            f = a @ Wc - (M @ x.unsqueeze(-1)).squeeze(-1)
        if energy_grad is None:
            energy_grad = self.energy.grad(x)
        return (f + wv * energy_grad).reshape(shape)

    def _grid_forward(
        self, x: torch.Tensor, energy_grad: torch.Tensor | None
    ) -> torch.Tensor | None:
        """``f(x)`` from per-axis factors (:meth:`GaussianRBF.grid`, as
        :meth:`Energy._grid_derivatives`); ``None`` where that does not apply."""
        rbf = self.rbf
        grid = grid_for(rbf, self.weights, x)
        if grid is None:
            return None
        n, k = self.n, len(rbf)
        w = self.weights

        def make() -> tuple:
            W = w.detach()[:-1].reshape(k, n if self.structure == "diagonal" else n * n)
            return grid, rbf.grid_weights(grid, W), float(w[-1])

        held, Wt, wv = cached(self, "grid_weights", (w,), make)
        if held is not grid:  # the centres changed: a new grid
            _forget(self, "grid_weights")
            return self._grid_forward(x, energy_grad)
        flat = x.reshape(-1, n)
        M = n if self.structure == "diagonal" else n * n
        F = grid_factors(grid, flat)  # (2, B, n, m)
        if self.structure == "diagonal" and n == 2:  # only the two contractions f needs
            T = (F[:, :, 1] @ Wt.to(x.dtype)).view(2, -1, 2, grid.m)  # [E_1 | dE_1] contracted
            f = torch.stack(
                [(T[0, :, 0] * F[1, :, 0]).sum(-1), (T[1, :, 1] * F[0, :, 0]).sum(-1)], -1
            )
            if energy_grad is None:
                energy_grad = self.energy.grad(x)
            return f.reshape(x.shape) + wv * energy_grad
        out = grid_contract(grid, F, Wt.to(x.dtype), M)  # (B, M, n + 1)
        if self.structure == "diagonal":  # f_j = sum_i W_ij d phi_i / d x_j
            f = out[:, :, 1:].diagonal(dim1=1, dim2=2)
        else:  # f_j = sum_il W_ijl d phi_i / d x_l
            f = out[:, :, 1:].reshape(-1, n, n, n).diagonal(dim1=2, dim2=3).sum(-1)
        if energy_grad is None:
            energy_grad = self.energy.grad(x)
        return f.reshape(x.shape) + wv * energy_grad

    def features(self, x: torch.Tensor, energy_grad: torch.Tensor | None = None) -> torch.Tensor:
        """``d f / d theta``: ``(..., n) -> (..., n, n_vars)``.

        ``energy_grad`` (``grad V(x)``, shape ``(..., n)``) may be passed when known.
        """
        check_last_dim(x, "x", self.n)
        g = self.rbf.gradients(x)  # (..., K, n)
        n = self.n
        if self.structure == "diagonal":
            # variable (i, j) moves f_j by d phi_i / d x_j
            eye = torch.eye(n, dtype=x.dtype, device=x.device)
            F = g.unsqueeze(-3) * eye[:, None, :]  # (..., n, K, n): [j, i, l] = g_il delta_jl
        else:
            # variable (i, j, l) moves f_j by d phi_i / d x_l
            eye = torch.eye(n, dtype=x.dtype, device=x.device)
            F = eye[:, None, :, None] * g.unsqueeze(-3).unsqueeze(-2)  # (..., n, K, n, n)
        F = F.reshape(*x.shape[:-1], n, -1)
        if energy_grad is None:
            energy_grad = self.energy.grad(x)
        return torch.cat([F, energy_grad.unsqueeze(-1)], dim=-1)

    def features_along(
        self, x: torch.Tensor, d: torch.Tensor, energy_grad: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``d . f`` as a row in the weights (``d^T`` :meth:`features`) without
        ``(..., n, n_vars)`` temporaries: ``x, d (..., n) -> (..., n_vars)``."""
        check_last_dim(x, "x", self.n)
        in_place = without_grad(x, d)
        if in_place:  # grad phi_i = a_i (c_i - x) in one (..., K, n) buffer
            a = self.rbf.values(x).mul_(self.rbf.inv_var.to(x.dtype))
            g = (self.rbf.centers.to(x.dtype) - x.unsqueeze(-2)).mul_(a.unsqueeze(-1))
        else:
            g = self.rbf.gradients(x)  # (..., K, n)
        if self.structure == "diagonal":  # variable (i, j): d_j d phi_i / d x_j
            F = g.mul_(d.unsqueeze(-2)) if in_place else g * d.unsqueeze(-2)
        else:  # variable (i, j, l): d_j d phi_i / d x_l
            F = d.unsqueeze(-2).unsqueeze(-1) * g.unsqueeze(-2)
        if energy_grad is None:
            energy_grad = self.energy.grad(x)
        row = (d * energy_grad).sum(-1, keepdim=True)
        return torch.cat([F.reshape(*x.shape[:-1], -1), row], dim=-1)

    def extra_repr(self) -> str:
        return f"structure={self.structure!r}, n_vars={self.n_vars}"
