"""Gaussian mixtures shared by the baselines: EM on joint data and Gaussian mixture regression.

- :func:`_check_demos` turns demonstrations (a list of ``(n_steps, n)`` arrays or one
  ``(n_demos, n_steps, n)`` array) into stacked float64 tensors, with the library's errors.
- :func:`_em` fits a full-covariance mixture by EM (k-means++ seeding), batched over
  points and components.
- :class:`GMR` / :func:`fit_gmr`: the conditional mean of a joint mixture over
  ``(x, y)``,

  .. math::

      \\hat y(x) = \\sum_k h_k(x) \\big(\\mu^y_k + \\Sigma^{yx}_k (\\Sigma^{xx}_k)^{-1}
      (x - \\mu^x_k)\\big), \\qquad
      h_k(x) = \\frac{\\pi_k \\mathcal N(x; \\mu^x_k, \\Sigma^{xx}_k)}
      {\\sum_j \\pi_j \\mathcal N(x; \\mu^x_j, \\Sigma^{xx}_j)}.

SEDS (:mod:`._seds`) uses the EM and the input handling (its field is a constrained GMR
with its own parameterization); CLF-DM (:mod:`._clfdm`) uses :class:`GMR` as its nominal
velocity field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import ConfigError, DataError, ShapeError

__all__ = ["GMR", "fit_gmr"]

_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------
# Input handling
# ---------------------------------------------------------------------------------------


def _as_demo_list(value, name: str) -> list[torch.Tensor]:
    """Turn ``(n_demos, n_steps, n)`` arrays or a list of ``(n_steps, n)`` into float64 tensors."""
    if isinstance(value, torch.Tensor | np.ndarray):
        t = as_tensor(value, name, dtype=torch.float64, device="cpu")
        if t.ndim != 3:
            raise ShapeError(
                f"{name}: expected a 3-D array of shape (n_demos, n_steps, n) or a list of "
                f"(n_steps, n) arrays, got shape {tuple(t.shape)}"
            )
        demos = list(t.unbind(0))
    elif isinstance(value, Sequence) and not isinstance(value, str):
        demos = []
        for i, d in enumerate(value):
            t = as_tensor(d, f"{name}[{i}]", dtype=torch.float64, device="cpu")
            if t.ndim != 2:
                raise ShapeError(
                    f"{name}[{i}]: expected a 2-D array of shape (n_steps, n), "
                    f"got shape {tuple(t.shape)}"
                )
            demos.append(t)
    else:
        raise DataError(
            f"{name}: expected a list of (n_steps, n) arrays or an (n_demos, n_steps, n) "
            f"array, got {type(value).__name__}"
        )
    if not demos:
        raise DataError(f"{name}: expected at least one demonstration, got none")
    return demos


def _check_demo_lists(positions, velocities) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Validated per-demonstration float64 tensors, each ``(n_steps, n)``."""
    pos = _as_demo_list(positions, "positions")
    vel = _as_demo_list(velocities, "velocities")
    if len(pos) != len(vel):
        raise ShapeError(
            f"velocities: expected {len(pos)} demonstrations (as many as positions), got {len(vel)}"
        )
    n = pos[0].shape[1]
    if n < 1:
        raise ShapeError(
            f"positions[0]: expected shape (n_steps, n) with n >= 1, got {tuple(pos[0].shape)}"
        )
    for i, (p, v) in enumerate(zip(pos, vel, strict=True)):
        if p.shape[1] != n:
            raise ShapeError(f"positions[{i}]: expected shape (n_steps, {n}), got {tuple(p.shape)}")
        if p.shape[0] < 1:
            raise ShapeError(
                f"positions[{i}]: expected at least one step, got shape {tuple(p.shape)}"
            )
        if v.shape != p.shape:
            raise ShapeError(
                f"velocities[{i}]: expected shape {tuple(p.shape)} (as positions[{i}]), "
                f"got {tuple(v.shape)}"
            )
        check_finite(p, f"positions[{i}]")
        check_finite(v, f"velocities[{i}]")
    return pos, vel


def _check_demos(positions, velocities) -> tuple[torch.Tensor, torch.Tensor]:
    """Validated demonstrations stacked into ``(N, n)`` positions and velocities."""
    pos, vel = _check_demo_lists(positions, velocities)
    return torch.cat(pos, 0), torch.cat(vel, 0)


def _check_seed(seed) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"seed: expected an integer, got {seed!r}")


# ---------------------------------------------------------------------------------------
# EM on joint data
# ---------------------------------------------------------------------------------------


def _kmeans_pp(data: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding followed by a few Lloyd steps; ``(N, d) -> (k, d)`` centers."""
    n_pts = data.shape[0]
    idx = int(torch.randint(n_pts, (1,), generator=gen))
    centers = [data[idx]]
    d2 = ((data - centers[0]) ** 2).sum(-1)  # (N,)
    for _ in range(1, k):
        total = d2.sum()
        probs = d2 / total if total > 0 else torch.full_like(d2, 1.0 / n_pts)
        idx = int(torch.multinomial(probs, 1, generator=gen))
        centers.append(data[idx])
        d2 = torch.minimum(d2, ((data - data[idx]) ** 2).sum(-1))
    c = torch.stack(centers)  # (k, d)
    for _ in range(10):
        labels = torch.cdist(data, c).argmin(1)  # (N,)
        one_hot = torch.nn.functional.one_hot(labels, k).to(data.dtype)  # (N, k)
        counts = one_hot.sum(0)  # (k,)
        new = (one_hot.T @ data) / counts.clamp_min(1.0)[:, None]  # (k, d)
        c = torch.where(counts[:, None] > 0, new, c)
    return c


def _em(
    data: torch.Tensor, k: int, gen: torch.Generator, max_iter: int, reg: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Full-covariance GMM by EM, batched over points and components.

    Returns weights ``(k,)``, means ``(k, d)``, covariances ``(k, d, d)`` and iterations.
    """
    n_pts, d = data.shape
    eye = torch.eye(d, dtype=data.dtype)
    mu = _kmeans_pp(data, k, gen)  # (k, d)
    resp = torch.nn.functional.one_hot(torch.cdist(data, mu).argmin(1), k).to(data.dtype)  # (N, k)
    prev = -math.inf
    n_iter = 0
    while n_iter < max_iter:
        n_iter += 1
        # M step
        nk = resp.sum(0).clamp_min(1e-10)  # (k,)
        w = nk / n_pts  # (k,)
        mu = (resp.T @ data) / nk[:, None]  # (k, d)
        diff = data[None] - mu[:, None]  # (k, N, d)
        cov = torch.einsum("nk,kni,knj->kij", resp, diff, diff) / nk[:, None, None] + reg * eye
        # E step
        chol = torch.linalg.cholesky(cov)  # (k, d, d)
        white = torch.linalg.solve_triangular(chol, diff.mT, upper=False)  # (k, d, N)
        log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (k,)
        log_p = -0.5 * ((white**2).sum(1) + log_det[:, None] + d * _LOG_2PI)  # (k, N)
        log_p = log_p.T + torch.log(w.clamp_min(1e-300))  # (N, k)
        ll = torch.logsumexp(log_p, dim=1)  # (N,)
        resp = torch.exp(log_p - ll[:, None])  # (N, k)
        mean_ll = float(ll.mean())
        if abs(mean_ll - prev) < 1e-7 * max(1.0, abs(mean_ll)):
            break
        prev = mean_ll
    nk = resp.sum(0).clamp_min(1e-10)
    w = nk / n_pts
    mu = (resp.T @ data) / nk[:, None]
    diff = data[None] - mu[:, None]
    cov = torch.einsum("nk,kni,knj->kij", resp, diff, diff) / nk[:, None, None] + reg * eye
    return w, mu, cov, n_iter


# ---------------------------------------------------------------------------------------
# Gaussian mixture regression
# ---------------------------------------------------------------------------------------


class GMR(nn.Module):
    """Gaussian mixture regression ``ŷ(x) = Σ_k h_k(x) (μ^y_k + G_k (x - μ^x_k))``.

    ``G_k = Σ^{yx}_k (Σ^{xx}_k)⁻¹`` is the regression gain of component ``k`` and ``h_k`` the
    posterior of component ``k`` under the input marginal (module docstring of
    :mod:`lsdtorch.baselines._gmm`). Everything is stored as buffers in the data's units;
    build one with :func:`fit_gmr` (the constructor gives ``K`` identical components with
    ``ŷ = 0``).

    Parameters
    ----------
    n_in : int
        Input dimension ``n``.
    n_out : int
        Output dimension ``m``.
    n_components : int, optional
        Number of Gaussians ``K``.
    dtype : torch.dtype, optional

    Attributes
    ----------
    log_priors : torch.Tensor, shape (K,)
        ``log π_k``.
    means_in : torch.Tensor, shape (K, n)
        ``μ^x_k``.
    chol_in : torch.Tensor, shape (K, n, n)
        Lower Cholesky factors of ``Σ^{xx}_k``.
    means_out : torch.Tensor, shape (K, m)
        ``μ^y_k``.
    gains : torch.Tensor, shape (K, m, n)
        ``G_k``.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import fit_gmr
    >>> x = torch.linspace(-1, 1, 200, dtype=torch.float64)[:, None]
    >>> gmr = fit_gmr(x, 3 * x - 1, n_components=2, seed=0)
    >>> gmr(torch.tensor([[0.5]], dtype=torch.float64)).round(decimals=4)
    tensor([[0.5000]], dtype=torch.float64)
    """

    log_priors: torch.Tensor
    means_in: torch.Tensor
    chol_in: torch.Tensor
    means_out: torch.Tensor
    gains: torch.Tensor
    em_iterations: int  # set by fit_gmr

    def __init__(
        self, n_in: int, n_out: int, n_components: int = 6, *, dtype: torch.dtype = torch.float64
    ):
        super().__init__()
        check_positive(n_in, "n_in", integer=True)
        check_positive(n_out, "n_out", integer=True)
        check_positive(n_components, "n_components", integer=True)
        self.n_in, self.n_out, self.n_components = n_in, n_out, n_components
        k = n_components
        self.register_buffer("log_priors", torch.full((k,), -math.log(k), dtype=dtype))
        self.register_buffer("means_in", torch.zeros(k, n_in, dtype=dtype))
        self.register_buffer("chol_in", torch.eye(n_in, dtype=dtype).repeat(k, 1, 1))
        self.register_buffer("means_out", torch.zeros(k, n_out, dtype=dtype))
        self.register_buffer("gains", torch.zeros(k, n_out, n_in, dtype=dtype))

    def _check_inputs(self, x) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            kind = f"tensor of {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise DataError(f"x: expected a floating-point torch.Tensor, got {kind}")
        if x.ndim < 1 or x.shape[-1] != self.n_in:
            raise ShapeError(f"x: expected shape (..., {self.n_in}), got shape {tuple(x.shape)}")
        return x

    def responsibilities(self, x: torch.Tensor) -> torch.Tensor:
        """The weights ``h_k(x)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)

        Returns
        -------
        torch.Tensor, shape (..., K)
            Non-negative, summing to one over the last axis.
        """
        x = self._check_inputs(x)
        flat = x.reshape(-1, self.n_in)  # (B, n)
        return _gmr_weights(flat, self._buffers_like(flat)).reshape(*x.shape[:-1], -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The regression ``ŷ(x)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            Inputs; the computation runs in ``x``'s dtype and on its device.

        Returns
        -------
        torch.Tensor, shape (..., m)
        """
        x = self._check_inputs(x)
        flat = x.reshape(-1, self.n_in)  # (B, n)
        b = self._buffers_like(flat)
        h = _gmr_weights(flat, b)  # (B, K)
        diff = flat[:, None, :] - b["means_in"]  # (B, K, n)
        local = b["means_out"] + torch.einsum("kmn,bkn->bkm", b["gains"], diff)  # (B, K, m)
        return torch.einsum("bk,bkm->bm", h, local).reshape(*x.shape[:-1], self.n_out)

    def _buffers_like(self, ref: torch.Tensor) -> dict[str, torch.Tensor]:
        names = ("log_priors", "means_in", "chol_in", "means_out", "gains")
        return {name: getattr(self, name).to(ref) for name in names}

    def extra_repr(self) -> str:
        return f"n_in={self.n_in}, n_out={self.n_out}, n_components={self.n_components}"


def _gmr_weights(x: torch.Tensor, b: dict[str, torch.Tensor]) -> torch.Tensor:
    """``h_k(x)``, ``(B, n) -> (B, K)``."""
    diff = x[:, None, :] - b["means_in"]  # (B, K, n)
    chol = b["chol_in"]  # (K, n, n)
    eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
    white = torch.einsum(
        "kij,bkj->bki", torch.linalg.solve_triangular(chol, eye, upper=False), diff
    )
    log_det_half = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (K,)
    log_pdf = -0.5 * (white**2).sum(-1) - log_det_half  # (B, K); the 2π term cancels
    return torch.softmax(b["log_priors"] + log_pdf, dim=-1)


def fit_gmr(
    inputs,
    outputs,
    *,
    n_components: int = 6,
    seed: int = 0,
    em_max_iter: int = 200,
    reg: float = 1e-6,
) -> GMR:
    """Fit a joint mixture on ``(x, y)`` by EM and return its regression of ``y`` on ``x``.

    Both blocks are normalized by their RMS before EM (so ``reg`` is scale-free) and the
    result is mapped back to the data's units.

    Parameters
    ----------
    inputs : array-like, shape (N, n)
        Inputs ``x``.
    outputs : array-like, shape (N, m)
        Targets ``y``, one row per input row.
    n_components : int, optional
        Number of Gaussians ``K`` (at most ``N``).
    seed : int, optional
        Seed of the k-means++ initialization; equal seeds give identical models.
    em_max_iter : int, optional
        Cap on EM iterations.
    reg : float, optional
        Ridge added to every covariance (normalized units).

    Returns
    -------
    GMR
        Float64 on the CPU, with ``em_iterations`` attached.

    Raises
    ------
    ShapeError, DataError, ConfigError
        Malformed shapes, non-finite data, out-of-range options.

    Examples
    --------
    >>> import torch
    >>> x = torch.randn(300, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    >>> gmr = fit_gmr(x, -x, n_components=3)
    >>> float((gmr(x) + x).abs().max()) < 1e-4
    True
    """
    check_positive(n_components, "n_components", integer=True)
    _check_seed(seed)
    check_positive(em_max_iter, "em_max_iter", integer=True)
    check_positive(reg, "reg")
    x = as_tensor(inputs, "inputs", dtype=torch.float64, device="cpu")
    y = as_tensor(outputs, "outputs", dtype=torch.float64, device="cpu")
    if x.ndim != 2:
        raise ShapeError(f"inputs: expected shape (N, n), got shape {tuple(x.shape)}")
    if y.ndim != 2 or y.shape[0] != x.shape[0]:
        raise ShapeError(
            f"outputs: expected shape ({x.shape[0]}, m) (one row per input), got shape {tuple(y.shape)}"
        )
    check_finite(x, "inputs")
    check_finite(y, "outputs")
    n_pts, n = x.shape
    m = y.shape[1]
    if n_components > n_pts:
        raise ConfigError(
            f"n_components: expected at most the number of points ({n_pts}), got {n_components}"
        )
    s_x = float(x.pow(2).mean().sqrt()) or 1.0
    s_y = float(y.pow(2).mean().sqrt()) or 1.0
    gen = torch.Generator().manual_seed(seed)
    w, mu, cov, iters = _em(torch.cat([x / s_x, y / s_y], 1), n_components, gen, em_max_iter, reg)
    cov_xx = cov[:, :n, :n] * s_x**2  # (K, n, n)
    cov_yx = cov[:, n:, :n] * (s_x * s_y)  # (K, m, n)
    chol = torch.linalg.cholesky(cov_xx)  # (K, n, n)
    gains = torch.cholesky_solve(cov_yx.mT, chol).mT  # (K, m, n) = Σ_yx Σ_xx⁻¹
    model = GMR(n, m, n_components, dtype=torch.float64)
    with torch.no_grad():
        model.log_priors.copy_(torch.log(w.clamp_min(1e-300)))
        model.means_in.copy_(mu[:, :n] * s_x)
        model.chol_in.copy_(chol)
        model.means_out.copy_(mu[:, n:] * s_y)
        model.gains.copy_(gains)
    model.em_iterations = iters
    return model
