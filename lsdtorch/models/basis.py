"""Basis functions phi: a quadratic bowl and Gaussian radial basis functions.

Each basis maps states ``x`` of shape ``(..., n)`` (relative to the goal) to

* values     ``(..., K)``,
* gradients  ``(..., K, n)``,
* Hessians   ``(..., K, n, n)``,

with ``K`` the number of basis functions.  These full feature tensors build the QPs
(paper eqs. 10 and 15 are linear in the weights).  The hot path of a trained policy
never materialises ``(..., K, n)``: :meth:`GaussianRBF.weighted` (value, gradient and
Hessian from one pass) contracts the weights first and only keeps
``(..., K)`` temporaries.  All formulas are analytic; the tests check them against
autograd.
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim
from ..exceptions import ConfigError, ShapeError

__all__ = ["GaussianRBF", "grid_centers", "quadratic_bowl"]

#: The per-axis factorisation (:meth:`GaussianRBF.grid`) is used up to this dimension,
#: and from this many states on (below, the ``(B, K)`` formulas take fewer operations: at
#: one state a call is all per-operation overhead).
GRID_MAX_DIM = 3
GRID_MIN_STATES = 128


class Grid(NamedTuple):
    """A basis whose centres are a full Cartesian grid with one width (:meth:`GaussianRBF.grid`).

    ``phi_i(x) = prod_j exp(-(x_j - a_{j, i_j})^2 / (2 s^2))``: ``n m`` exponentials per
    state instead of ``K``.  ``knots (n m,)``: the axes' values, axis by axis (an axis with
    fewer than ``m`` knots is padded by repeating its last, weighted 0); ``spread (n, n m)``:
    ``x @ spread`` repeats each coordinate ``m`` times; ``flat_index (K,)``: each centre's flat
    position in the padded ``m^n`` grid (``ij`` order); ``iv``: ``1 / s^2``.
    """

    knots: torch.Tensor
    spread: torch.Tensor
    flat_index: torch.Tensor
    m: int
    iv: float


#: Derived data of a module, rebuilt when the tensors it came from change (compared by
#: value, so that an in-place change through ``.data`` is seen too): module -> {name: (sources, value)}.
_DERIVED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cached(module: nn.Module, name: str, sources: tuple[torch.Tensor, ...], make):
    """``make()``, kept for ``module`` until one of ``sources`` changes (by value, dtype or device).

    Nothing is stored on the module (checkpoints and ``state_dict`` are unchanged); a
    copy of the module (``deepcopy``, ``.to()``) builds its own.  Not under
    ``torch.compile`` / ``torch.export`` tracing (callers take their plain path there).
    """
    slot = _DERIVED.setdefault(module, {})
    hit = slot.get(name)
    if hit is not None:
        old, value = hit
        if all(
            a.dtype == b.dtype and a.device == b.device and a.shape == b.shape and torch.equal(a, b)
            for a, b in zip(old, sources, strict=True)
        ):
            return value
    value = make()
    slot[name] = (tuple(t.detach().clone() for t in sources), value)
    return value


def _forget(module: nn.Module, name: str) -> None:
    """Drop one :func:`cached` entry of ``module``."""
    _DERIVED.get(module, {}).pop(name, None)


def _grid_of(centers: torch.Tensor, inv_var: torch.Tensor) -> Grid | None:
    """The :class:`Grid` of these centres and widths, or ``None`` when they are not one."""
    K, n = centers.shape
    if n > GRID_MAX_DIM or K < 2 or not bool((inv_var == inv_var[0]).all()):
        return None
    axes = [torch.unique(centers[:, j]) for j in range(n)]
    sizes = [len(a) for a in axes]
    m = max(sizes)
    if m**n > 4 * K or int(torch.tensor(sizes).prod()) != K:
        return None
    pos = [torch.searchsorted(a, centers[:, j].contiguous()) for j, a in enumerate(axes)]
    index = pos[0]
    for p in pos[1:]:
        index = index * m + p
    if torch.unique(index).numel() != K:
        return None
    knots = torch.cat([torch.cat([a, a[-1:].expand(m - len(a))]) for a in axes])  # (n m,)
    spread = torch.zeros(n, n * m, dtype=centers.dtype, device=centers.device)
    for j in range(n):
        spread[j, j * m : (j + 1) * m] = 1.0
    return Grid(knots, spread, index, m, float(inv_var[0]))


def grid_factors(grid: Grid, x: torch.Tensor) -> torch.Tensor:
    """``(2, B, n, m)``: the per-axis factors ``E_j = exp(-d_j^2 s^-2 / 2)`` (``[0]``) and their
    derivatives ``-d_j E_j / s^2`` (``[1]``), ``d_j = x_j - a_j``, at ``x (B, n)``.

    Far states are exact: ``d_j^2`` overflowing to ``inf`` gives ``E_j = 0`` and a zero
    derivative (not ``inf * 0``), so ``x`` may be any finite state.
    """
    B, n = x.shape
    iv = grid.iv
    # d = x_j - a_j as one (B, n m) product (a broadcast subtraction is several times slower)
    d = torch.addmm(grid.knots.to(x.dtype), x, grid.spread.to(x.dtype), alpha=1, beta=-1)
    if without_grad(x):  # in place, into one buffer
        F = torch.empty((2, B, n * grid.m), dtype=x.dtype, device=x.device)
        E = torch.mul(d, d, out=F[0]).mul_(-0.5 * iv).exp_()
        torch.mul(E, d, out=F[1]).mul_(-iv)  # E * d first: 0 * (finite d), never 0 * inf
    else:
        E = torch.exp(d * d * (-0.5 * iv))
        F = torch.stack([E, E * d * (-iv)])
    return F.view(2, B, n, grid.m)


def grid_contract(grid: Grid, F: torch.Tensor, Wt: torch.Tensor, M: int) -> torch.Tensor:
    """``sum_i W_{i r} D phi_i`` for ``M`` weight columns ``r``: ``(B, M, n + 1)``, entry
    ``[:, r, 0]`` the weighted value and ``[:, r, 1 + l]`` its derivative along ``x_l``.

    ``F``: :func:`grid_factors`; ``Wt (m, M m^(n-1))``: the weights on the padded grid,
    laid out by :meth:`GaussianRBF.grid_weights`.
    """
    n, m, B = F.shape[2], grid.m, F.shape[1]
    T = F[:, :, n - 1] @ Wt  # (2, B, M m^(n-1)): the last axis contracted, [1] differentiated
    # partial contractions: (tensor (B, M m^j), differentiated axis or -1)
    parts = [(T[0], -1), (T[1], n - 1)]
    for j in range(n - 2, -1, -1):
        E, dE = F[0, :, j].unsqueeze(1), F[1, :, j].unsqueeze(1)  # (B, 1, m)
        new = []
        for t, ax in parts:
            t = t.reshape(B, -1, m)
            new.append(((t * E).sum(-1), ax))
            if ax < 0:
                new.append(((t * dE).sum(-1), j))
        parts = new
    out: list[torch.Tensor | None] = [None] * (n + 1)
    for t, ax in parts:
        out[ax + 1] = t.reshape(B, M)
    return torch.stack(out, -1)  # type: ignore[arg-type]


def without_grad(*tensors: torch.Tensor) -> bool:
    """No gradient can flow from these tensors: a result may then be computed in place."""
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def quadratic_bowl(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The bowl ``phi_0(x) = ||x||^2`` with its gradient and Hessian.

    Parameters
    ----------
    x : torch.Tensor, shape (..., n)
        States relative to the goal.

    Returns
    -------
    value : torch.Tensor, shape (...)
    grad : torch.Tensor, shape (..., n)
    hessian : torch.Tensor, shape (..., n, n)
    """
    n = x.shape[-1]
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    return (x * x).sum(-1), 2.0 * x, (2.0 * eye).expand(*x.shape[:-1], n, n)


def grid_centers(lower: torch.Tensor, upper: torch.Tensor, per_dim: int) -> torch.Tensor:
    """Centres on a regular ``per_dim ** n`` grid spanning the box ``[lower, upper]``.

    Parameters
    ----------
    lower, upper : torch.Tensor, shape (n,)
        Box corners.
    per_dim : int
        Centres along each axis (``>= 1``; one centre sits in the middle).

    Returns
    -------
    torch.Tensor, shape (per_dim ** n, n)
    """
    if isinstance(per_dim, bool) or not isinstance(per_dim, int) or per_dim < 1:
        raise ConfigError(f"per_dim: expected a positive integer, got {per_dim!r}")
    if per_dim == 1:
        axes = [((lo + hi) / 2).reshape(1) for lo, hi in zip(lower, upper, strict=True)]
    else:
        axes = [
            torch.linspace(float(lo), float(hi), per_dim, dtype=lower.dtype)
            for lo, hi in zip(lower, upper, strict=True)
        ]
    mesh = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([m.reshape(-1) for m in mesh], dim=-1)


class GaussianRBF(nn.Module):
    """Gaussian radial basis functions ``phi_i(x) = exp(-||x - c_i||^2 / (2 s_i^2))``.

    Parameters
    ----------
    centers : torch.Tensor, shape (K, n)
        Centres ``c_i``, relative to the goal.
    widths : float or torch.Tensor, shape () or (K,)
        Standard deviations ``s_i > 0``.

    Examples
    --------
    >>> import torch
    >>> rbf = GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0)
    >>> rbf.values(torch.zeros(3, 2, dtype=torch.float64)).shape
    torch.Size([3, 1])
    """

    centers: torch.Tensor
    inv_var: torch.Tensor

    def __init__(self, centers: torch.Tensor, widths: float | torch.Tensor):
        super().__init__()
        centers = as_tensor(centers, "centers")
        if centers.ndim != 2 or centers.shape[0] < 1:
            raise ShapeError(
                f"centers: expected shape (K, n) with K >= 1, got shape {tuple(centers.shape)}"
            )
        check_finite(centers, "centers")
        widths_t = torch.as_tensor(widths, dtype=centers.dtype)
        if widths_t.ndim == 0:
            widths_t = widths_t.expand(centers.shape[0]).clone()
        if widths_t.shape != (centers.shape[0],):
            raise ShapeError(
                f"widths: expected a scalar or shape ({centers.shape[0]},), got shape {tuple(widths_t.shape)}"
            )
        if not torch.isfinite(widths_t).all() or (widths_t <= 0).any():
            raise ConfigError(
                f"widths: expected positive finite widths, got min {float(widths_t.min())!r}"
            )
        self.register_buffer("centers", centers.clone())
        self.register_buffer("inv_var", 1.0 / widths_t**2)
        # the exponent's right factor (see values); it follows .to() like the others
        self.register_buffer("exponent_factor", self._exponent_factor(), persistent=False)

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self.exponent_factor = self._exponent_factor()  # derived from the loaded centres

    def _exponent_factor(self) -> torch.Tensor:
        """``(n + 2, K)``: columns ``[c_i / s_i^2, -1 / (2 s_i^2), -|c_i|^2 / (2 s_i^2)]``."""
        c, iv = self.centers, self.inv_var
        rows = [c * iv[:, None], (-0.5 * iv)[:, None], (-0.5 * iv * (c * c).sum(-1))[:, None]]
        return torch.cat(rows, -1).T.contiguous()

    @property
    def n(self) -> int:
        """State dimension."""
        return self.centers.shape[1]

    def __len__(self) -> int:
        return self.centers.shape[0]

    @property
    def widths(self) -> torch.Tensor:
        """Standard deviations ``s_i``, shape ``(K,)``."""
        return self.inv_var.rsqrt()

    def grid(self) -> Grid | None:
        """The per-axis factorisation (:class:`Grid`) when the centres are a full Cartesian
        grid with one width (as :func:`grid_centers` makes them) in at most
        :data:`GRID_MAX_DIM` dimensions, else ``None``.  Derived from the centres and
        widths, rebuilt when they change."""
        return cached(
            self, "grid", (self.centers, self.inv_var), lambda: _grid_of(self.centers, self.inv_var)
        )

    def grid_weights(self, grid: Grid, w: torch.Tensor) -> torch.Tensor:
        """Weights ``(K, M)`` (``M`` columns) on the padded grid, as :func:`grid_contract`
        reads them: ``(m, M m^(n-1))``."""
        K, M = w.shape
        n, m = self.n, grid.m
        pad = w.new_zeros(m**n, M).index_copy(0, grid.flat_index.to(w.device), w)  # (m^n, M)
        return pad.reshape(m ** (n - 1), m, M).permute(1, 2, 0).reshape(m, M * m ** (n - 1))

    def _check(self, x: torch.Tensor) -> None:
        check_last_dim(x, "x", self.n)

    def values(self, x: torch.Tensor) -> torch.Tensor:
        """``phi_i(x)``: ``(..., n) -> (..., K)``.

        The exponent ``-|x - c_i|^2 / (2 s_i^2)`` is one matrix product of the augmented
        ``[x, |x|^2, 1]`` with the ``(n + 2, K)`` factor built once from the centres and
        widths (one pass over the ``(..., K)`` result instead of four), clamped at 0
        against rounding.
        """
        self._check(x)
        factor = self._buffers.get("exponent_factor")
        if factor is None:  # a basis pickled before the factor was kept
            factor = self._exponent_factor()
        xa = torch.cat([x, (x * x).sum(-1, keepdim=True), torch.ones_like(x[..., :1])], -1)
        e = xa @ factor.to(x.dtype)  # (..., K)
        if without_grad(x, factor):  # in place: no second and third (..., K) buffer
            return e.clamp_max_(0.0).exp_()
        return torch.exp(e.clamp_max(0.0))

    def gradients(self, x: torch.Tensor) -> torch.Tensor:
        """``grad phi_i(x) = -(x - c_i) phi_i / s_i^2``: ``(..., n) -> (..., K, n)``."""
        phi = self.values(x) * self.inv_var.to(x.dtype)  # (..., K)
        d = x.unsqueeze(-2) - self.centers.to(x.dtype)  # (..., K, n)
        return -d * phi.unsqueeze(-1)

    def hessians(self, x: torch.Tensor) -> torch.Tensor:
        """``(d d^T / s^4 - I / s^2) phi_i``: ``(..., n) -> (..., K, n, n)``."""
        iv = self.inv_var.to(x.dtype)
        phi = self.values(x)  # (..., K)
        d = (x.unsqueeze(-2) - self.centers.to(x.dtype)) * iv.unsqueeze(-1)  # (..., K, n)
        eye = torch.eye(self.n, dtype=x.dtype, device=x.device)
        outer = d.unsqueeze(-1) * d.unsqueeze(-2) - iv[:, None, None] * eye  # (..., K, n, n)
        return outer * phi[..., None, None]

    def weighted(
        self, x: torch.Tensor, w: torch.Tensor, hessian: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``sum_i w_i phi_i``, its gradient and (optionally) its Hessian, from one pass over the RBFs.

        Only ``(..., K)`` temporaries: with ``a_i = w_i phi_i / s_i^2``, ``b_i = a_i / s_i^2``
        and ``d_i = x - c_i``, the gradient is ``-sum_i a_i d_i = A c - (sum a) x`` and the
        Hessian ``sum_i b_i d_i d_i^T - (sum a) I`` with
        ``sum_i b_i d_i d_i^T = (sum b) x x^T - x m^T - m x^T + sum_i b_i c_i c_i^T``,
        ``m = sum_i b_i c_i``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
        w : torch.Tensor, shape (K,) or (C, K)
            Weights; ``C`` weight vectors need ``x`` of shape ``(C, ..., n)`` (each batch
            ``x[c]`` with its own ``w[c]``).
        hessian : bool
            Also return the Hessian (else ``None``).

        Returns
        -------
        value (...), grad (..., n), hessian (..., n, n) or None
        """
        n = x.shape[-1]
        c = self.centers.to(x.dtype)
        iv = self.inv_var.to(x.dtype)
        if w.ndim > 1:  # (C, K) against x (C, ..., n): broadcast over the middle axes
            w = w.reshape(w.shape[0], *([1] * (x.ndim - 2)), w.shape[-1])
        phi = self.values(x)  # (..., K)
        value = (phi * w).sum(-1) if w.ndim > 1 else phi @ w
        a = phi * (iv * w)  # (..., K)
        sa = a.sum(-1, keepdim=True)  # (..., 1)
        grad = a @ c - sa * x
        if not hessian:
            return value, grad, None
        b = a * iv
        m = (b @ c).unsqueeze(-1)  # (..., n, 1)
        cc = (c.unsqueeze(-1) * c.unsqueeze(-2)).reshape(-1, n * n)  # (K, n*n)
        xo = x.unsqueeze(-1)  # (..., n, 1)
        sb = b.sum(-1)[..., None, None]
        # x x^T overflows at far states, where every b_i is 0: 0 there, not inf * 0
        far = torch.where(sb != 0, sb * (xo * xo.transpose(-1, -2)), 0.0)
        H = (b @ cc).reshape(*x.shape[:-1], n, n) + far
        H = H - xo * m.transpose(-1, -2) - m * xo.transpose(-1, -2)
        eye = torch.eye(n, dtype=x.dtype, device=x.device)
        return value, grad, H - sa.unsqueeze(-1) * eye

    def weighted_value(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``sum_i w_i phi_i(x)``: ``(..., n) -> (...)``."""
        return self.values(x) @ w

    def weighted_grad(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``sum_i w_i grad phi_i(x)`` without ``(..., K, n)`` temporaries: ``(..., n) -> (..., n)``
        (:meth:`weighted`)."""
        return self.weighted(x, w)[1]

    def weighted_hessian(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``sum_i w_i Hess phi_i(x)`` without ``(..., K, n, n)`` temporaries: ``(..., n) -> (..., n, n)``
        (:meth:`weighted`)."""
        H = self.weighted(x, w, hessian=True)[2]
        assert H is not None
        return H

    def extra_repr(self) -> str:
        return f"K={len(self)}, n={self.n}"
