"""CLF-DM: control Lyapunov function-based dynamic movements (Khansari-Zadeh & Billard, 2014).

"Learning control Lyapunov function to ensure stability of dynamical system-based robot
reaching motions", Robotics and Autonomous Systems 62(6), 2014 — the paper's other measured
comparison. Three parts, with the goal ``x*`` at the origin of ``e = x - x*``:

1. **Energy** — a weighted sum of asymmetric quadratic functions (WSAQF) of the normalized
   state ``z = e / s`` (``s`` the RMS of the training positions),

   .. math::

       V(z) = z^T P_0 z + \\sum_{l=1}^{L} \\beta_l(z)\\, s_l(z)^2, \\qquad
       s_l(z) = z^T P_l (z - \\mu_l), \\qquad \\beta_l = [s_l(z) \\ge 0],

   with symmetric ``P_l ≻ 0``. It is ``C¹``, ``V(z) ≥ λ_min(P_0)|z|²``, and
   ``zᵀ∇V = 2zᵀP_0 z + 2Σ_l β_l s_l (s_l + zᵀP_l z) > 0`` for ``z ≠ 0``: positive definite,
   radially unbounded, and its only stationary point (so its only minimum) is the goal.
   The parameters solve the paper's program: minimize, over the demonstration points,

   .. math::

       J = \\frac1N \\sum_i \\Big(\\frac{1 + \\bar w}{2}\\,\\mathrm{sign}(\\psi_i)\\,\\psi_i^2
           + \\frac{1 - \\bar w}{2}\\,\\psi_i^2\\Big), \\qquad
       \\psi_i = \\frac{\\nabla V(z_i)^T \\dot\\xi_i}{|\\nabla V(z_i)|\\,|\\dot\\xi_i|},

   i.e. ``ψ²`` where V increases along a demonstrated velocity and ``-w̄ψ²`` where it
   decreases (V should decrease along the demonstrations as much as possible), subject to
   ``P_l ≻ 0``. ``J`` is invariant to the scale of ``V``, and on LASA it lets the asymmetric
   matrices grow into steep, narrow valleys of ``V`` (eigenvalues ~10³ next to ~10⁻¹)
   that a discrete-time rollout crosses in a zig-zag, far from the goal; a small penalty
   ``γ Σ_l (tr P_l / tr P_0)²`` (``γ = 10⁻³``; 0 gives the paper's program) keeps their
   size relative to ``P_0`` bounded, and ``(tr P_0 - 1)²`` fixes the scale (so the floor
   ``δ`` bounds every condition number). The constraint is built into the parameterization ``P_l = F_l F_lᵀ + δI``, so
   the objective is minimized without constraints by L-BFGS (SciPy) on exact gradients
   (analytic, vectorised over points and terms), from a few seeded starts.
2. **Nominal field** — Gaussian mixture regression ``r(e)`` of the velocities on the
   positions (:class:`~lsdtorch.baselines.GMR`), with its value at the goal faded out,
   ``f̂(e) = r(e) - r(0) exp(-|e|/ℓ)`` (``ℓ`` as in the correction below), so that
   ``f̂(0) = 0``: a regression leaves ``r(0) ≠ 0`` (several mm/s on LASA), which the
   correction would not remove (only the uphill part of ``f̂`` is), and the velocity would
   not vanish at the goal. It carries no stability guarantee.
3. **Runtime correction** — with ``ρ(e) = |∇V(e)| ν(e)``, ``ν(e) = ν_max (1 - exp(-|e|/ℓ))``,

   .. math::

       \\dot x = \\hat f(e) + u(e), \\qquad
       u = \\begin{cases}
       -\\frac{\\nabla V^T \\hat f + \\rho}{|\\nabla V|^2}\\,\\nabla V
           & \\nabla V^T \\hat f > -\\rho,\\\\
       0 & \\text{otherwise,} \\end{cases}

   and ``ẋ = 0`` at the goal, so ``V̇ = ∇Vᵀẋ ≤ -ρ(e) < 0`` for every ``e ≠ 0``: globally
   asymptotically stable at ``x*``. In words, the corrected velocity moves down the energy
   at a speed of at least ``ν(e)``, and ``|u| ≤ |f̂| + ν``. The paper uses
   ``ρ = ρ₀(1 - e^{-κ₀|e|})``, a function of ``|e|`` alone; on a learned quartic energy
   whose gradient varies over orders of magnitude across the workspace, a fixed ``V̇`` floor
   asks for huge speeds where ``V`` is flat (measured: 100× the demonstrated speeds on
   LASA ``Leaf_1``), so the floor here is a speed. It is still continuous and positive
   definite, vanishes like ``|e|²`` at the goal (``|u| = O(|e|)``, no chatter in an
   explicit-Euler rollout) and gives an exponential rate near it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .._validation import check_positive
from ..exceptions import ConfigError, DataError, ShapeError
from ._gmm import GMR, _check_demo_lists, _check_seed, _kmeans_pp, fit_gmr

__all__ = ["CLFDM", "CLFDMFitInfo", "WSAQF", "fit_clfdm", "fit_wsaqf"]


def _check_states(x, n: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        kind = f"tensor of {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise DataError(f"x: expected a floating-point torch.Tensor, got {kind}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ShapeError(f"x: expected shape (..., {n}), got shape {tuple(x.shape)}")
    return x


# ---------------------------------------------------------------------------------------
# The WSAQF energy
# ---------------------------------------------------------------------------------------


def _wsaqf(z: torch.Tensor, mats: torch.Tensor, centers: torch.Tensor):
    """``V(z)`` and ``∇_z V(z)`` of the WSAQF, ``(B, n) -> (B,), (B, n)``.

    ``mats`` is ``(L + 1, n, n)`` symmetric (``P_0`` first), ``centers`` ``(L, n)``.
    """
    p0, pl = mats[0], mats[1:]  # (n, n), (L, n, n)
    p0z = z @ p0  # (B, n)
    value = (p0z * z).sum(-1)  # (B,)
    grad = 2.0 * p0z  # (B, n)
    if pl.shape[0]:
        plz = torch.einsum("lij,bj->bli", pl, z)  # (B, L, n)
        plmu = torch.einsum("lij,lj->li", pl, centers)  # P_l μ_l, (L, n)
        pd = plz - plmu  # P_l (z - μ_l), (B, L, n)
        s = (pd * z[:, None, :]).sum(-1)  # s_l = zᵀP_l(z - μ_l), (B, L)
        act = s.clamp_min(0.0)  # β_l s_l
        value = value + (act**2).sum(-1)
        grad = grad + 2.0 * torch.einsum("bl,bli->bi", act, pd + plz)
    return value, grad


class WSAQF(nn.Module):
    """A weighted sum of asymmetric quadratic functions, ``V(e)`` of goal-relative states.

    ``V(e) = zᵀP_0z + Σ_l [s_l ≥ 0] s_l²``, ``s_l = zᵀP_l(z - μ_l)``, ``z = e / s``
    (module docstring of :mod:`lsdtorch.baselines._clfdm`). Positive definite with its only
    stationary point at ``e = 0`` whenever every ``P_l ≻ 0`` (:meth:`min_eigenvalue` > 0).
    Build one with :func:`fit_wsaqf` (or :func:`fit_clfdm`); the constructor gives
    ``P_0 = I`` and ``P_l = 10⁻³ I``, ``μ_l = 0``.

    Parameters
    ----------
    n : int
        State dimension.
    n_asymmetric : int, optional
        Number ``L`` of asymmetric terms (0 gives a quadratic).
    dtype : torch.dtype, optional

    Attributes
    ----------
    matrices : torch.Tensor, shape (L + 1, n, n)
        Symmetric ``P_0, ..., P_L`` (normalized coordinates).
    centers : torch.Tensor, shape (L, n)
        ``μ_1, ..., μ_L`` (normalized coordinates).
    pos_scale : torch.Tensor, shape ()
        ``s``.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import WSAQF
    >>> v = WSAQF(2, n_asymmetric=0)  # a quadratic: V = |e|²
    >>> e = torch.tensor([[3.0, 4.0], [0.0, 0.0]], dtype=torch.float64)
    >>> v(e)
    tensor([25.,  0.], dtype=torch.float64)
    >>> v.gradient(e)
    tensor([[6., 8.],
            [0., 0.]], dtype=torch.float64)
    """

    matrices: torch.Tensor
    centers: torch.Tensor
    pos_scale: torch.Tensor

    def __init__(self, n: int, n_asymmetric: int = 3, *, dtype: torch.dtype = torch.float64):
        super().__init__()
        check_positive(n, "n", integer=True)
        check_positive(n_asymmetric, "n_asymmetric", integer=True, allow_zero=True)
        self.n, self.n_asymmetric = n, n_asymmetric
        mats = torch.eye(n, dtype=dtype).repeat(n_asymmetric + 1, 1, 1)
        mats[1:] *= 1e-3
        centers = torch.zeros(n_asymmetric, n, dtype=dtype)
        self.register_buffer("matrices", mats)
        self.register_buffer("centers", centers)
        self.register_buffer("pos_scale", torch.tensor(1.0, dtype=dtype))

    def value_and_gradient(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``V(e)`` and ``∇_e V(e)``, analytically.

        Parameters
        ----------
        e : torch.Tensor, shape (..., n)
            Goal-relative states (data units); computed in ``e``'s dtype.

        Returns
        -------
        value : torch.Tensor, shape (...)
        gradient : torch.Tensor, shape (..., n)
        """
        e = _check_states(e, self.n)
        scale = self.pos_scale.to(e)
        flat = e.reshape(-1, self.n) / scale
        value, grad = _wsaqf(flat, self.matrices.to(e), self.centers.to(e))
        return value.reshape(e.shape[:-1]), (grad / scale).reshape(e.shape)

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """``V(e)``, shape ``(..., n) -> (...)``; 0 only at ``e = 0``."""
        return self.value_and_gradient(e)[0]

    def gradient(self, e: torch.Tensor) -> torch.Tensor:
        """``∇_e V(e)``, shape ``(..., n) -> (..., n)``; 0 only at ``e = 0``."""
        return self.value_and_gradient(e)[1]

    def min_eigenvalue(self) -> float:
        """Smallest eigenvalue over all ``P_l`` (normalized units); positive means the
        certificate holds (V positive definite, ``eᵀ∇V(e) > 0`` for ``e ≠ 0``)."""
        return float(torch.linalg.eigvalsh(self.matrices).min())

    def extra_repr(self) -> str:
        return f"n={self.n}, n_asymmetric={self.n_asymmetric}"


def _unpack(theta: torch.Tensor, n: int, n_asym: int, margin: float):
    """Parameter vector -> ``(L + 1, n, n)`` matrices ``F Fᵀ + δI`` and ``(L, n)`` centers."""
    k = (n_asym + 1) * n * n
    f = theta[:k].reshape(n_asym + 1, n, n)
    mats = f @ f.mT + margin * torch.eye(n, dtype=theta.dtype)
    return mats, theta[k:].reshape(n_asym, n)


def _wsaqf_objective(
    theta, z, d, n_asym: int, margin: float, w_bar: float, penalty: float = 0.0
) -> torch.Tensor:
    """The CLF-DM objective ``J`` (module docstring) at parameter vector ``theta``."""
    mats, centers = _unpack(theta, z.shape[1], n_asym, margin)
    _, grad = _wsaqf(z, mats, centers)  # (N, n)
    psi = (grad * d).sum(-1) / (grad.pow(2).sum(-1) + 1e-300).sqrt()  # (N,)
    tr = torch.diagonal(mats, dim1=-2, dim2=-1).sum(-1)  # (L + 1,)
    reg = penalty * ((tr[1:] / tr[0]) ** 2).sum() + (tr[0] - 1.0) ** 2
    return torch.where(psi > 0, psi**2, -w_bar * psi**2).mean() + reg


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Inner product over the (short) last axis: a loop over it beats ``sum(-1)`` in NumPy."""
    out = x[..., 0] * y[..., 0]
    for k in range(1, x.shape[-1]):
        out = out + x[..., k] * y[..., k]
    return out


def _sum_terms(x: np.ndarray) -> np.ndarray:
    """Sum over the (short) middle axis, ``(N, L, n) -> (N, n)``."""
    out = x[:, 0]
    for k in range(1, x.shape[1]):
        out = out + x[:, k]
    return out


def _objective_and_gradient(
    theta, z, d, n_asym: int, margin: float, w_bar: float, penalty: float = 0.0
):
    """``J`` and its exact gradient ``∂J/∂θ``, written out (no autograd) in NumPy, vectorised
    over the ``N`` points and ``L`` terms (arrays laid out ``(L, N, n)``).

    With ``g = 2P_0z + 2Σ_l a_l P_l w_l`` (``a_l = max(s_l, 0)``, ``w_l = 2z - μ_l``) and
    ``c = ∂J/∂g = φ'(ψ)/N · (d - ψ ĝ)/|g|`` (``ĝ = g/|g|``):
    ``∂J/∂P_0 = Σ 2czᵀ``, ``∂J/∂P_l = Σ 2a_l c w_lᵀ + b_l [s_l>0] z(z - μ_l)ᵀ`` with
    ``b_l = 2cᵀP_l w_l``, ``∂J/∂μ_l = -Σ 2a_l P_l c + b_l [s_l>0] P_l z``, and
    ``∂J/∂F = (G + Gᵀ)F`` for ``P = FFᵀ + δI``.

    Parameters
    ----------
    theta : np.ndarray, shape ((L + 1) n² + L n,)
    z, d : np.ndarray, shape (N, n)
        Normalized positions and unit velocity directions.

    Returns
    -------
    float, np.ndarray of theta's shape
    """
    n_pts, n = z.shape
    k = (n_asym + 1) * n * n
    f = theta[:k].reshape(n_asym + 1, n, n)
    mats = f @ f.transpose(0, 2, 1) + margin * np.eye(n)
    mu = theta[k:].reshape(n_asym, n)
    p0, pl = mats[0], mats[1:]
    # z @ P_l for every l as one GEMM: (N, n) @ (n, L n) -> (N, L, n) (P_l symmetric).
    pl_wide = pl.transpose(1, 0, 2).reshape(n, n_asym * n)
    grad = 2.0 * z @ p0  # (N, n)
    if n_asym:
        zmu = z[:, None, :] - mu  # (N, L, n)
        plz = (z @ pl_wide).reshape(n_pts, n_asym, n)  # P_l z
        plzmu = plz - np.einsum("lij,lj->li", pl, mu)  # P_l (z - μ_l)
        s = _dot(plzmu, z[:, None, :])  # (N, L)
        on = s > 0
        a = np.where(on, s, 0.0)
        plw = plz + plzmu  # P_l w_l
        grad = grad + 2.0 * _sum_terms(a[..., None] * plw)
    norm = np.sqrt(np.maximum(_dot(grad, grad), 1e-300))  # (N,)
    ghat = grad / norm[:, None]
    psi = _dot(ghat, d)
    pos = psi > 0
    loss = float(np.where(pos, psi * psi, -w_bar * psi * psi).mean())
    dphi = np.where(pos, 2.0 * psi, -2.0 * w_bar * psi) / n_pts  # (N,)
    c = (dphi / norm)[:, None] * (d - psi[:, None] * ghat)  # (N, n)
    g_mats = np.empty_like(mats)
    g_mats[0] = 2.0 * c.T @ z
    parts = []
    if n_asym:
        b = np.where(on, 2.0 * _dot(c[:, None, :], plw), 0.0)  # (N, L)
        w = zmu + z[:, None, :]  # 2z - μ_l
        # Σ_N outer products as one GEMM each, (L n, N) @ (N, L n), keeping the diagonal
        # blocks: ∂J/∂P_l = Σ 2 a_l c w_lᵀ + b_l z (z - μ_l)ᵀ.
        ac = (a[..., None] * c[:, None, :]).reshape(n_pts, -1)  # (N, L n)
        bz = (b[..., None] * z[:, None, :]).reshape(n_pts, -1)
        full = 2.0 * ac.T @ w.reshape(n_pts, -1) + bz.T @ zmu.reshape(n_pts, -1)
        idx = np.arange(n_asym)
        g_mats[1:] = full.reshape(n_asym, n, n_asym, n)[idx, :, idx, :]
        pc = (c @ pl_wide).reshape(n_pts, n_asym, n)  # P_l c
        g_mu = -(np.einsum("bl,bli->li", 2.0 * a, pc) + np.einsum("bl,bli->li", b, plz))  # (L, n)
        parts.append(g_mu.reshape(-1))
    # (tr P_0 - 1)² fixes the scale J is blind to (so the floor δ on the eigenvalues means
    # the same at every iterate): ∂/∂P_0 = 2(tr P_0 - 1) I.
    tr = np.trace(mats, axis1=1, axis2=2)  # (L + 1,)
    loss += float((tr[0] - 1.0) ** 2)
    g_mats[0] += 2.0 * (tr[0] - 1.0) * np.eye(n)
    if n_asym and penalty > 0:
        # γ Σ_l (tr P_l / tr P_0)²: ∂/∂P_l = 2γ tr P_l / tr P_0² I, ∂/∂P_0 = -2γ Σ tr P_l² / tr P_0³ I
        ratio = tr[1:] / tr[0]
        loss += float(penalty * (ratio**2).sum())
        eye = np.eye(n)
        g_mats[1:] += (2.0 * penalty * ratio / tr[0])[:, None, None] * eye
        g_mats[0] += -2.0 * penalty * float((ratio**2).sum()) / tr[0] * eye
    g_f = (g_mats + g_mats.transpose(0, 2, 1)) @ f
    return loss, np.concatenate([g_f.reshape(-1), *parts])


def _minimize_wsaqf(theta0, z, d, n_asym, margin, w_bar, penalty, max_iter):
    from scipy.optimize import minimize

    def fun(vec: np.ndarray):
        return _objective_and_gradient(vec, z_np, d_np, n_asym, margin, w_bar, penalty)

    z_np, d_np = z.numpy(), d.numpy()

    res = minimize(
        fun,
        theta0.numpy(),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": max_iter, "maxcor": 30, "ftol": 1e-12, "gtol": 1e-9},
    )
    return torch.from_numpy(res.x), float(res.fun), int(res.nit)


def _directions(x: torch.Tensor, xd: torch.Tensor, s: float):
    """Training points for the energy: normalized positions and unit velocity directions of
    the points that are neither at the goal nor at rest."""
    speed = xd.norm(dim=-1)
    dist = x.norm(dim=-1)
    keep = (speed > 1e-9 * float(speed.max().clamp_min(1e-300))) & (dist > 1e-9 * s)
    if not bool(keep.any()):
        raise DataError("velocities: every demonstration point is at rest or at the goal")
    return x[keep] / s, xd[keep] / speed[keep, None]


def _fit_wsaqf_points(x, xd, n_asym, seed, max_iter, restarts, w_bar, penalty, margin):
    """The energy fit on stacked ``(N, n)`` goal-relative points; returns the model and
    ``(loss_init, loss_final, iterations)``."""
    n = x.shape[1]
    s = float(x.pow(2).sum(-1).mean().sqrt()) or 1.0
    z, d = _directions(x, xd, s)
    gen = torch.Generator().manual_seed(seed)
    eye = torch.eye(n, dtype=torch.float64)
    best = None
    total_iter = 0
    loss_init = math.inf
    for r in range(restarts):
        if n_asym:
            # Centers from k-means++ on the positions (a fresh draw per start), factors near
            # the identity: every asymmetric term starts active on part of the data.
            mu = _kmeans_pp(z, n_asym, gen)
            f = eye.repeat(n_asym, 1, 1) + (0.3 if r else 0.0) * torch.randn(
                n_asym, n, n, generator=gen, dtype=torch.float64
            )
            f_l = f.reshape(-1)
        else:
            mu, f_l = torch.zeros(0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64)
        theta0 = torch.cat([eye.reshape(-1) / math.sqrt(n), f_l, mu.reshape(-1)])
        with torch.no_grad():
            j0 = _wsaqf_objective(theta0, z, d, n_asym, margin, w_bar, penalty)
            loss_init = min(loss_init, float(j0))
        theta, loss, nit = _minimize_wsaqf(theta0, z, d, n_asym, margin, w_bar, penalty, max_iter)
        total_iter += nit
        if math.isfinite(loss) and (best is None or loss < best[1]):
            best = (theta, loss)
    if best is None:
        raise DataError("positions/velocities: the WSAQF fit diverged (non-finite objective)")
    mats, centers = _unpack(best[0], n, n_asym, margin)
    model = WSAQF(n, n_asym, dtype=torch.float64)
    with torch.no_grad():
        # Scale-free objective: normalize so that P_0 has unit trace (V's scale is arbitrary;
        # a common factor c maps the WSAQF with (P_0, P_l) to (c P_0, sqrt(c) P_l)).
        c = float(torch.diagonal(mats[0]).sum())
        mats = torch.cat([mats[:1] / c, mats[1:] / math.sqrt(c)])
        model.matrices.copy_(0.5 * (mats + mats.mT))
        model.centers.copy_(centers)
        model.pos_scale.fill_(s)
    return model, (loss_init, best[1], total_iter)


def _check_energy_options(n_asymmetric, seed, max_iter, restarts, w_bar, penalty, margin):
    check_positive(n_asymmetric, "n_asymmetric", integer=True, allow_zero=True)
    _check_seed(seed)
    check_positive(max_iter, "max_iter", integer=True, allow_zero=True)
    check_positive(restarts, "restarts", integer=True)
    check_positive(w_bar, "w_bar")
    check_positive(penalty, "penalty", allow_zero=True)
    check_positive(margin, "margin")


def fit_wsaqf(
    positions,
    velocities,
    *,
    n_asymmetric: int = 3,
    seed: int = 0,
    max_iter: int = 300,
    restarts: int = 3,
    w_bar: float = 1e-4,
    penalty: float = 1e-3,
    margin: float = 0.05,
) -> WSAQF:
    """Fit the CLF-DM energy to demonstrations (the paper's program, module docstring).

    Parameters
    ----------
    positions : list of array-like, shape (n_steps, n), or array-like, shape (n_demos, n_steps, n)
        Goal-relative positions (the goal is the origin).
    velocities : same shapes as ``positions``
        Velocities at those positions; only their directions enter the objective.
    n_asymmetric : int, optional
        Number ``L`` of asymmetric terms.
    seed : int, optional
        Seeds the starts; equal seeds give identical energies.
    max_iter : int, optional
        L-BFGS iterations per start (0 keeps the start).
    restarts : int, optional
        Starts (the first at identity factors, the others perturbed); the best is kept.
    w_bar : float, optional
        ``w̄``, the reward weight of a decrease along the demonstrations.
    penalty : float, optional
        ``γ`` of the term ``γ Σ_l (tr P_l / tr P_0)²`` added to ``J`` (module docstring);
        0 gives the paper's objective.
    margin : float, optional
        ``δ`` in ``P_l = F_lF_lᵀ + δI``: the floor on every eigenvalue during the fit (with
        ``tr P_0`` held near 1, so it bounds the condition numbers and keeps ``V`` from
        being flat in any direction).

    Returns
    -------
    WSAQF
        Float64 on the CPU, with ``fit_loss`` ``(initial, final)`` and ``fit_iterations``
        attached.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import fit_wsaqf
    >>> t = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    >>> x = torch.cat([torch.cos(3 * t), torch.sin(3 * t)], 1) * (1 - t)
    >>> v = torch.gradient(x, spacing=(t[:, 0],), dim=0)[0]
    >>> energy = fit_wsaqf([x], [v], n_asymmetric=1, restarts=1, max_iter=50)
    >>> energy.min_eigenvalue() > 0
    True
    """
    _check_energy_options(n_asymmetric, seed, max_iter, restarts, w_bar, penalty, margin)
    pos, vel = _check_demo_lists(positions, velocities)
    model, (l0, l1, nit) = _fit_wsaqf_points(
        torch.cat(pos),
        torch.cat(vel),
        n_asymmetric,
        seed,
        max_iter,
        restarts,
        w_bar,
        penalty,
        margin,
    )
    model.fit_loss = (l0, l1)
    model.fit_iterations = nit
    return model


# ---------------------------------------------------------------------------------------
# The corrected policy
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CLFDMFitInfo:
    """What :func:`fit_clfdm` did.

    Attributes
    ----------
    energy_loss_init, energy_loss_final : float
        The CLF-DM objective ``J`` at the best start's initial point and at the result.
    energy_iterations : int
        L-BFGS iterations, all starts together.
    descent_fraction : float
        Fraction of the training points (neither at rest nor at the goal) where ``V``
        decreases along the demonstrated velocity, ``∇V·ξ̇ < 0``.
    em_iterations : int
        EM iterations of the regression's mixture.
    energy_seconds, regression_seconds, train_seconds : float
        Wall-clock times of the energy fit, the GMR fit and the whole call.
    """

    energy_loss_init: float
    energy_loss_final: float
    energy_iterations: int
    descent_fraction: float
    em_iterations: int
    energy_seconds: float
    regression_seconds: float
    train_seconds: float


class CLFDM(nn.Module):
    """The CLF-DM policy: a GMR velocity field corrected at runtime to descend a WSAQF.

    ``policy(x) = f̂(e) + u(e)``, ``e = x - x*`` (module docstring of
    :mod:`lsdtorch.baselines._clfdm`), so ``∇V(e)·policy(x) ≤ -ρ(e) < 0`` away from the goal.
    It follows the saved-policy contract (``policy(x)``, ``policy.energy``, ``policy.goal``,
    ``policy.workspace``, ``policy.dt``); every number that decides the output is a buffer.
    Build one with :func:`fit_clfdm`.

    Parameters
    ----------
    energy : WSAQF
        ``V`` of goal-relative states.
    regressor : GMR
        ``f̂`` of goal-relative states, ``n -> n``.
    speed_min : float
        ``ν_max`` (data units per time unit) of the downhill speed floor
        ``ν(e) = ν_max(1 - exp(-|e|/ℓ))``; ``ρ(e) = |∇V(e)| ν(e)``.
    speed_length : float
        ``ℓ`` (data units).

    Attributes
    ----------
    goal : torch.Tensor, shape (n,)
        ``x*`` (zeros unless changed); settable.
    workspace : torch.Tensor, shape (2, n)
        Lower and upper corners of the training positions (with the goal), data coordinates.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import fit_clfdm
    >>> t = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    >>> x = torch.cat([torch.cos(3 * t), torch.sin(3 * t)], 1) * (1 - t)
    >>> v = torch.gradient(x, spacing=(t[:, 0],), dim=0)[0]
    >>> policy = fit_clfdm([x], [v], n_components=2, n_asymmetric=1, restarts=1)
    >>> xs = torch.randn(100, 2, dtype=torch.float64)
    >>> policy(xs).shape
    torch.Size([100, 2])
    >>> bool(((policy.energy_gradient(xs) * policy(xs)).sum(-1) < 0).all())
    True
    """

    goal: torch.Tensor
    workspace: torch.Tensor
    speed_min: torch.Tensor
    speed_length: torch.Tensor
    goal_velocity: torch.Tensor
    fit_info: CLFDMFitInfo  # set by fit_clfdm

    def __init__(self, energy: WSAQF, regressor: GMR, speed_min: float, speed_length: float):
        super().__init__()
        if not isinstance(energy, WSAQF):
            raise ConfigError(f"energy: expected a WSAQF, got {type(energy).__name__}")
        if not isinstance(regressor, GMR):
            raise ConfigError(f"regressor: expected a GMR, got {type(regressor).__name__}")
        n = energy.n
        if regressor.n_in != n or regressor.n_out != n:
            raise ShapeError(
                f"regressor: expected a GMR from {n} to {n} dimensions (as the energy), "
                f"got {regressor.n_in} -> {regressor.n_out}"
            )
        check_positive(speed_min, "speed_min")
        check_positive(speed_length, "speed_length")
        self.n = n
        self.lyapunov = energy
        self.regressor = regressor
        dtype = energy.matrices.dtype
        self.register_buffer("goal", torch.zeros(n, dtype=dtype))
        self.register_buffer("workspace", torch.stack([-torch.ones(n), torch.ones(n)]).to(dtype))
        self.register_buffer("speed_min", torch.tensor(float(speed_min), dtype=dtype))
        self.register_buffer("speed_length", torch.tensor(float(speed_length), dtype=dtype))
        with torch.no_grad():
            goal_velocity = regressor(torch.zeros(1, n, dtype=dtype))[0]
        self.register_buffer("goal_velocity", goal_velocity)  # r(0), faded out by nominal

    @property
    def dt(self) -> None:
        """``None``: the guarantee is in continuous time (no control period)."""
        return None

    def _relative(self, x) -> torch.Tensor:
        x = _check_states(x, self.n)
        return x - self.goal.to(x)

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x - x*)``, shape ``(..., n) -> (...)``; 0 only at the goal."""
        return self.lyapunov(self._relative(x))

    def energy_gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``∇V(x - x*)``, shape ``(..., n) -> (..., n)``; 0 only at the goal."""
        return self.lyapunov.gradient(self._relative(x))

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """The uncorrected field ``f̂(e) = r(e) - r(0) exp(-|e|/ℓ)``, ``(..., n) -> (..., n)``."""
        return self._nominal(self._relative(x))

    def _nominal(self, e: torch.Tensor) -> torch.Tensor:
        fade = torch.exp(-e.norm(dim=-1, keepdim=True) / self.speed_length.to(e))
        return self.regressor(e) - fade * self.goal_velocity.to(e)

    def rho(self, x: torch.Tensor) -> torch.Tensor:
        """The required decrease ``ρ(e) = |∇V(e)| ν_max(1 - exp(-|e|/ℓ))``, ``(..., n) -> (...)``;
        positive away from the goal, ``O(|e|²)`` at it."""
        e = self._relative(x)
        return self.lyapunov.gradient(e).norm(dim=-1) * self._speed(e)

    def _speed(self, e: torch.Tensor) -> torch.Tensor:
        r = e.norm(dim=-1) / self.speed_length.to(e)
        return self.speed_min.to(e) * -torch.expm1(-r)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The corrected velocity ``f̂(e) + u(e)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States in data coordinates; computed in ``x``'s dtype and on its device.

        Returns
        -------
        torch.Tensor, shape (..., n)
            Velocities in data units; exactly 0 at the goal.
        """
        e = self._relative(x)
        f = self._nominal(e)
        _, g = self.lyapunov.value_and_gradient(e)
        g2 = g.pow(2).sum(-1, keepdim=True)  # (..., 1)
        rho = g2.sqrt() * self._speed(e)[..., None]  # (..., 1)
        excess = (g * f).sum(-1, keepdim=True) + rho  # ∇V·f̂ + ρ
        active = (excess > 0) & (g2 > 0)
        u = torch.where(active, -excess / torch.where(g2 > 0, g2, 1.0), 0.0) * g
        return torch.where(g2 > 0, f + u, torch.zeros_like(f))

    def correction_active(self, x: torch.Tensor) -> torch.Tensor:
        """Where the correction changes the nominal field (``∇V·f̂ > -ρ``), ``(..., n) -> (...)``
        booleans."""
        e = self._relative(x)
        f = self._nominal(e)
        g = self.lyapunov.gradient(e)
        return (g * f).sum(-1) + g.norm(dim=-1) * self._speed(e) > 0

    def extra_repr(self) -> str:
        return f"n={self.n}"


def fit_clfdm(
    positions,
    velocities,
    *,
    n_components: int = 6,
    n_asymmetric: int = 3,
    seed: int = 0,
    max_iter: int = 300,
    restarts: int = 3,
    w_bar: float = 1e-4,
    penalty: float = 1e-3,
    margin: float = 0.05,
    speed: float = 0.1,
    speed_width: float = 0.1,
    em_max_iter: int = 200,
    energy_subsample: int = 1,
    verbose: bool = False,
) -> CLFDM:
    """Fit CLF-DM to demonstrations: the WSAQF energy, the GMR field, and the correction.

    Parameters
    ----------
    positions : list of array-like, shape (n_steps, n), or array-like, shape (n_demos, n_steps, n)
        Goal-relative positions (the goal is the origin; set ``policy.goal`` afterwards for
        another one).
    velocities : same shapes as ``positions``
        Velocities at those positions (data units per time unit).
    n_components : int, optional
        Gaussians ``K`` of the GMR (at most the number of points).
    n_asymmetric, seed, max_iter, restarts, w_bar, penalty, margin
        The energy fit (see :func:`fit_wsaqf`); ``seed`` also seeds the GMR's k-means++.
    speed : float, optional
        ``ν_max``, the floor on the downhill speed far from the goal, as a fraction of the
        median demonstrated speed.
    speed_width : float, optional
        ``ℓ``, where the floor fades towards the goal, as a fraction of the RMS distance of
        the training positions to the goal.
    em_max_iter : int, optional
        Cap on the GMR's EM iterations.
    energy_subsample : int, optional
        Fit the energy on every ``energy_subsample``-th point of each demonstration.
    verbose : bool, optional
        Print a summary.

    Returns
    -------
    CLFDM
        Float64 on the CPU, with ``fit_info`` (:class:`CLFDMFitInfo`) attached.

    Raises
    ------
    ShapeError, DataError, ConfigError
        Malformed shapes, non-finite data, out-of-range options.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.baselines import fit_clfdm
    >>> t = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    >>> x = torch.cat([torch.cos(3 * t), torch.sin(3 * t)], 1) * (1 - t)
    >>> v = torch.gradient(x, spacing=(t[:, 0],), dim=0)[0]
    >>> policy = fit_clfdm([x], [v], n_components=2, n_asymmetric=1, restarts=1)
    >>> policy.fit_info.descent_fraction > 0.9
    True
    """
    t0 = time.perf_counter()
    check_positive(n_components, "n_components", integer=True)
    _check_energy_options(n_asymmetric, seed, max_iter, restarts, w_bar, penalty, margin)
    check_positive(speed, "speed")
    check_positive(speed_width, "speed_width")
    check_positive(em_max_iter, "em_max_iter", integer=True)
    check_positive(energy_subsample, "energy_subsample", integer=True)
    if not isinstance(verbose, bool):
        raise ConfigError(f"verbose: expected a bool, got {verbose!r}")
    pos, vel = _check_demo_lists(positions, velocities)
    x, xd = torch.cat(pos), torch.cat(vel)  # (N, n)
    n_pts, n = x.shape
    if n_components > n_pts:
        raise ConfigError(
            f"n_components: expected at most the number of points ({n_pts}), got {n_components}"
        )
    xe = torch.cat([p[::energy_subsample] for p in pos])
    xde = torch.cat([v[::energy_subsample] for v in vel])
    energy, (l0, l1, nit) = _fit_wsaqf_points(
        xe, xde, n_asymmetric, seed, max_iter, restarts, w_bar, penalty, margin
    )
    t1 = time.perf_counter()
    gmr = fit_gmr(x, xd, n_components=n_components, seed=seed, em_max_iter=em_max_iter)
    t2 = time.perf_counter()
    with torch.no_grad():
        _, g = energy.value_and_gradient(x)
        moving = (xd.norm(dim=-1) > 0) & (x.norm(dim=-1) > 0)
        descent = float(((g * xd).sum(-1)[moving] < 0).double().mean()) if moving.any() else 1.0
        typical = float(xd.norm(dim=-1)[moving].median()) if moving.any() else 0.0
    if not typical > 0:
        raise DataError("velocities: expected moving demonstrations, every velocity is 0")
    s = float(energy.pos_scale)
    policy = CLFDM(energy, gmr, speed_min=speed * typical, speed_length=speed_width * s)
    with torch.no_grad():
        lo = torch.minimum(x.amin(0), torch.zeros(n, dtype=x.dtype))
        hi = torch.maximum(x.amax(0), torch.zeros(n, dtype=x.dtype))
        policy.workspace.copy_(torch.stack([lo, hi]))
    policy.fit_info = CLFDMFitInfo(
        energy_loss_init=l0,
        energy_loss_final=l1,
        energy_iterations=nit,
        descent_fraction=descent,
        em_iterations=gmr.em_iterations,
        energy_seconds=t1 - t0,
        regression_seconds=t2 - t1,
        train_seconds=time.perf_counter() - t0,
    )
    if verbose:
        info = policy.fit_info
        print(
            f"CLF-DM: n={n} L={n_asymmetric} K={n_components} points={n_pts} "
            f"J {info.energy_loss_init:.4g} -> {info.energy_loss_final:.4g} "
            f"({info.energy_iterations} L-BFGS it.), V decreases along {100 * descent:.1f}% of "
            f"the demonstrated velocities, time {info.train_seconds:.2f}s "
            f"(energy {info.energy_seconds:.2f}s, GMR {info.regression_seconds:.2f}s)"
        )
    return policy
