"""SEDS: Stable Estimator of Dynamical Systems (Khansari-Zadeh & Billard, 2011).

The baseline of the paper's Table I. A Gaussian mixture over ``(x, ẋ)`` is turned into a
velocity field by Gaussian mixture regression (GMR),

.. math::

    f(x) = \\sum_k h_k(x) A_k x, \\qquad
    h_k(x) = \\frac{\\pi_k \\mathcal N(x; \\mu_k, \\Sigma_k)}{\\sum_j \\pi_j \\mathcal N(x; \\mu_j, \\Sigma_j)},

with the offsets ``b_k = 0`` because the goal is the origin. With the quadratic energy
``V(x) = xᵀx``, ``V̇ = Σ_k h_k xᵀ(A_k + A_kᵀ)x / 2 · 2 < 0`` whenever every ``A_k + A_kᵀ ≺ 0``
(SEDS, Theorem 1). SEDS solves a constrained non-linear program for this; here the
constraint is built into the parameterization,

.. math::

    A_k = -(L_k L_kᵀ + δ I) + (S_k - S_kᵀ),

so ``A_k + A_kᵀ = -2(L_k L_kᵀ + δ I) ≼ -2δ I`` at *every* parameter value, and the
objective (SEDS-MSE, mean ``||f(ξ) - ξ̇||²``) is minimized without constraints by L-BFGS.
Priors are a softmax, position covariances a Cholesky factor with a log-diagonal.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from torch import nn

from .._validation import check_positive
from ..exceptions import ConfigError, DataError, ShapeError
from ._gmm import _check_demos, _em

__all__ = ["SEDS", "SEDSFitInfo", "fit_seds"]


@dataclass(frozen=True)
class SEDSFitInfo:
    """What :func:`fit_seds` did.

    Attributes
    ----------
    em_iterations : int
        EM iterations of the initial mixture.
    lbfgs_iterations : int
        L-BFGS iterations of the MSE refinement.
    loss_init : float
        SEDS-MSE objective (normalized units) after initialization, before L-BFGS.
    loss_final : float
        SEDS-MSE objective (normalized units) at the returned parameters.
    vrmse : float
        Root mean squared velocity error ``sqrt(mean ||f(ξ) - ξ̇||²)`` on the training
        points, in the data's units.
    train_seconds : float
        Wall-clock time of the whole fit.
    """

    em_iterations: int
    lbfgs_iterations: int
    loss_init: float
    loss_final: float
    vrmse: float
    train_seconds: float


class SEDS(nn.Module):
    """A globally asymptotically stable GMR velocity field ``f(x) = Σ_k h_k(x) A_k (x - x*)``.

    Parameters live in normalized coordinates ``z = (x - x*) / pos_scale`` and
    ``ż = ẋ / vel_scale`` (two scalars, so the quadratic Lyapunov condition is unchanged);
    :meth:`forward` takes and returns the data's own coordinates. Build one with
    :func:`fit_seds`; the constructor gives an untrained model with ``A_k = -(1 + δ) I``.

    Parameters
    ----------
    n : int
        State dimension.
    n_components : int, optional
        Number of Gaussian components ``K``.
    margin : float, optional
        ``δ > 0`` in ``A_k = -(L_k L_kᵀ + δ I) + (S_k - S_kᵀ)`` (normalized units): a floor
        on the contraction rate, so the Lyapunov condition holds strictly.
    dtype : torch.dtype, optional
        Dtype of parameters and buffers.

    Attributes
    ----------
    goal : torch.Tensor, shape (n,)
        The target x* (zeros unless changed); settable.
    workspace : torch.Tensor, shape (2, n)
        Lower and upper corners of the training positions (with the goal) in data coordinates.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import fit_seds
    >>> t = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None]
    >>> x = torch.cat([torch.cos(3 * t), torch.sin(3 * t)], 1) * (1 - t)
    >>> v = torch.gradient(x, spacing=(t[:, 0],), dim=0)[0]
    >>> model = fit_seds([x], [v], n_components=2, seed=0, max_iter=50)
    >>> model(x).shape
    torch.Size([50, 2])
    >>> model.max_symmetric_eigenvalue() < 0
    True
    """

    goal: torch.Tensor
    workspace: torch.Tensor
    pos_scale: torch.Tensor
    vel_scale: torch.Tensor
    margin: torch.Tensor
    fit_info: SEDSFitInfo  # attached by fit_seds

    def __init__(
        self,
        n: int,
        n_components: int = 6,
        *,
        margin: float = 1e-3,
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        check_positive(n, "n", integer=True)
        check_positive(n_components, "n_components", integer=True)
        check_positive(margin, "margin")
        self.n = n
        self.n_components = n_components
        k = n_components
        self.prior_logits = nn.Parameter(torch.zeros(k, dtype=dtype))  # (K,)
        self.means = nn.Parameter(torch.zeros(k, n, dtype=dtype))  # (K, n)
        # Raw Cholesky factor: strict lower part as is, diagonal as log.
        self.cov_raw = nn.Parameter(torch.zeros(k, n, n, dtype=dtype))  # (K, n, n)
        self.sym_factor = nn.Parameter(torch.eye(n, dtype=dtype).repeat(k, 1, 1))  # (K, n, n)
        self.skew_factor = nn.Parameter(torch.zeros(k, n, n, dtype=dtype))  # (K, n, n)
        self.register_buffer("goal", torch.zeros(n, dtype=dtype))
        self.register_buffer("workspace", torch.stack([-torch.ones(n), torch.ones(n)]).to(dtype))
        self.register_buffer("pos_scale", torch.tensor(1.0, dtype=dtype))
        self.register_buffer("vel_scale", torch.tensor(1.0, dtype=dtype))
        self.register_buffer("margin", torch.tensor(float(margin), dtype=dtype))

    # -- parameterization -------------------------------------------------------------------

    def _tensors(self, ref: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Parameters and buffers, cast to ``ref``'s dtype and device when given (a no-op when
        they match, so gradients flow during training)."""
        names: tuple[str, ...] = (
            "prior_logits", "means", "cov_raw", "sym_factor", "skew_factor", "margin"
        )  # fmt: skip
        names += ("goal", "pos_scale", "vel_scale")
        out = {name: getattr(self, name) for name in names}
        if ref is not None:
            out = {name: t.to(ref) for name, t in out.items()}
        return out

    def system_matrices(self) -> torch.Tensor:
        """The local linear systems ``A_k`` in data coordinates.

        Returns
        -------
        torch.Tensor, shape (K, n, n)
            ``f(x) = Σ_k h_k(x) A_k (x - x*)``.
        """
        p = self._tensors()
        return _matrices(p) * (p["vel_scale"] / p["pos_scale"])

    def priors(self) -> torch.Tensor:
        """Mixture weights ``π_k``.

        Returns
        -------
        torch.Tensor, shape (K,)
        """
        return torch.softmax(self.prior_logits, dim=0)

    def max_symmetric_eigenvalue(self) -> float:
        """Largest eigenvalue of ``A_k + A_kᵀ`` over all ``k`` (data units, 1/time).

        Negative means ``V(x) = ||x - x*||²`` strictly decreases along ``f`` everywhere
        except at the goal. By construction it is at most ``-2 δ vel_scale / pos_scale``.

        Returns
        -------
        float
        """
        with torch.no_grad():
            a = self.system_matrices()
            return float(torch.linalg.eigvalsh(a + a.mT).max())

    # -- evaluation -------------------------------------------------------------------------

    def _check_states(self, x) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            kind = f"tensor of {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise DataError(f"x: expected a floating-point torch.Tensor, got {kind}")
        if x.ndim < 1 or x.shape[-1] != self.n:
            raise ShapeError(f"x: expected shape (..., {self.n}), got shape {tuple(x.shape)}")
        return x

    def responsibilities(self, x: torch.Tensor) -> torch.Tensor:
        """The GMR weights ``h_k(x)`` of the position marginals.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States in data coordinates.

        Returns
        -------
        torch.Tensor, shape (..., K)
            Non-negative, summing to one over the last axis.
        """
        x = self._check_states(x)
        p = self._tensors(x)
        z = ((x - p["goal"]) / p["pos_scale"]).reshape(-1, self.n)  # (B, n)
        return _responsibilities(z, p).reshape(*x.shape[:-1], self.n_components)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Velocity ``f(x) = Σ_k h_k(x) A_k (x - x*)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States in data coordinates; the computation runs in ``x``'s dtype and on its
            device.

        Returns
        -------
        torch.Tensor, shape (..., n)
            Velocities in data units.
        """
        x = self._check_states(x)
        p = self._tensors(x)
        z = ((x - p["goal"]) / p["pos_scale"]).reshape(-1, self.n)  # (B, n)
        return (p["vel_scale"] * _field(z, p)).reshape(x.shape)

    def lyapunov(self, x: torch.Tensor) -> torch.Tensor:
        """The quadratic Lyapunov function ``V(x) = (x - x*)ᵀ(x - x*)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States in data coordinates.

        Returns
        -------
        torch.Tensor, shape (...)
        """
        x = self._check_states(x)
        return ((x - self.goal.to(x)) ** 2).sum(-1)

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`lyapunov`, for the saved-policy contract (``policy.energy``).

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States in data coordinates.

        Returns
        -------
        torch.Tensor, shape (...)
        """
        return self.lyapunov(x)

    def extra_repr(self) -> str:
        return f"n={self.n}, n_components={self.n_components}"


# ---------------------------------------------------------------------------------------
# The field in normalized coordinates (pure functions of the parameter dict)
# ---------------------------------------------------------------------------------------


def _cholesky(cov_raw: torch.Tensor) -> torch.Tensor:
    """Cholesky factors from the raw parameter (log-diagonal), ``(K, n, n) -> (K, n, n)``."""
    diag = torch.diagonal(cov_raw, dim1=-2, dim2=-1)  # (K, n)
    return torch.tril(cov_raw, -1) + torch.diag_embed(diag.exp())


def _matrices(p: dict[str, torch.Tensor]) -> torch.Tensor:
    """``A_k = -(L_k L_kᵀ + δ I) + (S_k - S_kᵀ)`` in normalized coordinates, ``(K, n, n)``."""
    lf, sf = p["sym_factor"], p["skew_factor"]
    eye = torch.eye(lf.shape[-1], dtype=lf.dtype, device=lf.device)
    return -(lf @ lf.mT + p["margin"] * eye) + (sf - sf.mT)


def _responsibilities(z: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """``h_k(z)``, ``(B, n) -> (B, K)``."""
    chol = _cholesky(p["cov_raw"])  # (K, n, n)
    diff = z[:, None, :] - p["means"]  # (B, K, n)
    eye = torch.eye(z.shape[-1], dtype=z.dtype, device=z.device)
    chol_inv = torch.linalg.solve_triangular(chol, eye, upper=False)  # (K, n, n)
    white = torch.einsum("kij,bkj->bki", chol_inv, diff)  # (B, K, n)
    log_det_half = torch.diagonal(p["cov_raw"], dim1=-2, dim2=-1).sum(-1)  # (K,)
    log_pdf = -0.5 * (white**2).sum(-1) - log_det_half  # (B, K); the 2π term cancels
    return torch.softmax(torch.log_softmax(p["prior_logits"], 0) + log_pdf, dim=-1)  # (B, K)


def _field(z: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """``Σ_k h_k(z) A_k z``, ``(B, n) -> (B, n)``."""
    h = _responsibilities(z, p)  # (B, K)
    a_mix = torch.einsum("bk,kij->bij", h, _matrices(p))  # (B, n, n)
    return torch.einsum("bij,bj->bi", a_mix, z)  # (B, n)


# ---------------------------------------------------------------------------------------
# Fit
# ---------------------------------------------------------------------------------------


def _init_from_gmm(
    model: SEDS, z: torch.Tensor, zd: torch.Tensor, w, mu, cov, margin: float
) -> None:
    """Position marginals from the GMM; ``A_k`` by responsibility-weighted least squares with
    ``b_k = 0``, projected onto ``A_k + A_kᵀ ≼ -2(δ + floor) I``."""
    n = z.shape[1]
    eye = torch.eye(n, dtype=z.dtype)
    cov_x = cov[:, :n, :n]  # (K, n, n)
    chol = torch.linalg.cholesky(cov_x)  # (K, n, n)
    raw = torch.tril(chol, -1) + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))
    with torch.no_grad():
        model.prior_logits.copy_(torch.log(w))
        model.means.copy_(mu[:, :n])
        model.cov_raw.copy_(raw)
        h = _responsibilities(z, model._tensors())  # (N, K)
        zz = torch.einsum("nk,ni,nj->kij", h, z, z)  # (K, n, n)
        dz = torch.einsum("nk,ni,nj->kij", h, zd, z)  # (K, n, n)
        ridge = 1e-6 * torch.diagonal(zz, dim1=-2, dim2=-1).sum(-1).clamp_min(1e-12)  # (K,)
        a = torch.linalg.solve(zz + ridge[:, None, None] * eye, dz.mT).mT  # (K, n, n)
        sym = 0.5 * (a + a.mT)
        skew = 0.5 * (a - a.mT)
        evals, evecs = torch.linalg.eigh(-sym - margin * eye)  # (K, n), (K, n, n)
        # A floor keeps every column of L_k alive (a zero column has zero gradient).
        floor = 0.05 * evals.abs().amax(-1, keepdim=True).clamp_min(1e-3)  # (K, 1)
        evals = torch.maximum(evals, floor)
        model.sym_factor.copy_(evecs * evals.sqrt()[:, None, :])
        model.skew_factor.copy_(0.5 * skew)


def fit_seds(
    positions,
    velocities,
    *,
    n_components: int = 6,
    seed: int = 0,
    max_iter: int = 500,
    em_max_iter: int = 200,
    margin: float = 1e-3,
    verbose: bool = False,
) -> SEDS:
    """Fit SEDS (SEDS-MSE objective) to demonstrations.

    1. Normalize: ``z = x / s_x``, ``ż = ẋ / s_v`` with scalar RMS scales.
    2. EM for a ``K``-component full-covariance GMM on ``(z, ż)`` (k-means++ seeding from
       ``seed``).
    3. Initialize ``SEDS`` from the position marginals; each ``A_k`` by least squares
       weighted with ``h_k`` under ``b_k = 0``, projected onto the stable set.
    4. Minimize ``mean ||f(z) - ż||²`` over all parameters with L-BFGS (strong Wolfe line
       search) for at most ``max_iter`` iterations. The stability constraint holds at every
       iterate by construction.

    Parameters
    ----------
    positions : list of array-like, shape (n_steps, n), or array-like, shape (n_demos, n_steps, n)
        Goal-relative positions (the goal is the origin).
    velocities : list of array-like, shape (n_steps, n), or array-like, shape (n_demos, n_steps, n)
        Velocities at those positions, same shapes as ``positions``.
    n_components : int, optional
        Number of Gaussians ``K`` (at most the number of points).
    seed : int, optional
        Seed of the k-means++ initialization; equal seeds give identical models.
    max_iter : int, optional
        L-BFGS iterations (0 keeps the initialization).
    em_max_iter : int, optional
        Cap on EM iterations.
    margin : float, optional
        ``δ`` of the parameterization, in normalized units (see :class:`SEDS`).
    verbose : bool, optional
        Print a summary of each stage.

    Returns
    -------
    SEDS
        The fitted model (float64, CPU), with ``fit_info`` (:class:`SEDSFitInfo`) attached.

    Raises
    ------
    ShapeError
        Mismatched or malformed shapes.
    DataError
        Non-finite or non-numeric data.
    ConfigError
        Out-of-range options.
    """
    t0 = time.perf_counter()
    check_positive(n_components, "n_components", integer=True)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"seed: expected an integer, got {seed!r}")
    check_positive(max_iter, "max_iter", integer=True, allow_zero=True)
    check_positive(em_max_iter, "em_max_iter", integer=True)
    check_positive(margin, "margin")
    if not isinstance(verbose, bool):
        raise ConfigError(f"verbose: expected a bool, got {verbose!r}")
    x, xd = _check_demos(positions, velocities)  # (N, n), (N, n)
    n_pts, n = x.shape
    if n_components > n_pts:
        raise ConfigError(
            f"n_components: expected at most the number of points ({n_pts}), got {n_components}"
        )

    s_x = float(x.pow(2).mean().sqrt())
    s_v = float(xd.pow(2).mean().sqrt())
    s_x = s_x if s_x > 0 else 1.0
    s_v = s_v if s_v > 0 else 1.0
    z, zd = x / s_x, xd / s_v  # (N, n)

    gen = torch.Generator().manual_seed(seed)
    w, mu, cov, em_iters = _em(torch.cat([z, zd], 1), n_components, gen, em_max_iter, reg=1e-6)

    model = SEDS(n, n_components, margin=margin, dtype=torch.float64)
    with torch.no_grad():
        model.pos_scale.fill_(s_x)
        model.vel_scale.fill_(s_v)
        lo = torch.minimum(x.amin(0), torch.zeros(n, dtype=x.dtype))
        hi = torch.maximum(x.amax(0), torch.zeros(n, dtype=x.dtype))
        model.workspace.copy_(torch.stack([lo, hi]))
    _init_from_gmm(model, z, zd, w, mu, cov, margin)

    def objective() -> torch.Tensor:
        return ((_field(z, model._tensors()) - zd) ** 2).sum(-1).mean()

    with torch.no_grad():
        loss_init = float(objective())
    n_lbfgs = 0
    if max_iter > 0:
        opt = torch.optim.LBFGS(
            model.parameters(),
            lr=1.0,
            max_iter=max_iter,
            max_eval=int(max_iter * 1.5) + 10,
            tolerance_grad=1e-9,
            tolerance_change=1e-12,
            history_size=50,
            line_search_fn="strong_wolfe",
        )

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = objective()
            loss.backward()
            return loss

        opt.step(closure)
        n_lbfgs = int(opt.state[next(iter(model.parameters()))].get("n_iter", 0))
    for p in model.parameters():
        p.grad = None
    with torch.no_grad():
        loss_final = float(objective())
        vrmse = math.sqrt(loss_final) * s_v
    if not math.isfinite(loss_final):
        raise DataError("positions/velocities: the SEDS fit diverged (non-finite loss)")
    model.fit_info = SEDSFitInfo(
        em_iterations=em_iters,
        lbfgs_iterations=n_lbfgs,
        loss_init=loss_init,
        loss_final=loss_final,
        vrmse=vrmse,
        train_seconds=time.perf_counter() - t0,
    )
    if verbose:
        info = model.fit_info
        print(
            f"SEDS: n={n} K={n_components} points={n_pts} EM iterations={info.em_iterations} "
            f"L-BFGS iterations={info.lbfgs_iterations} loss {info.loss_init:.4g} -> "
            f"{info.loss_final:.4g} vRMSE={info.vrmse:.4g} time={info.train_seconds:.2f}s"
        )
    return model
