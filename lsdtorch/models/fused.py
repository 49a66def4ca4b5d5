"""Compiled rollouts of a stable policy: the refinement's and the verification's inner loops in numba.

The refinement (:mod:`lsdtorch.learn.refine`) rolls the stabilised policy out thousands of
times per motion -- every line-search batch, every full-resolution score -- on a few dozen
states at a time.  In eager PyTorch each velocity evaluation is some 375 tensor operations
on tensors of 35 rows: overhead-bound, about 0.85 ms.  This module runs the same map
(:func:`lsdtorch.learn.refine.velocity`: the energy's value, gradient and Hessian, the
controller, the :class:`~lsdtorch.models.DescentLaw` -- projection, descent floor and rate,
speed bound, the discrete-time step bound with its local third-derivative bound, the
Lemma 3.2 escape) as loops compiled by numba, state by state:

* :func:`rollout`: every step of every candidate, no graph (LASA Angle, five candidates
  of the line search: 17 ms against 111 ms; a full-resolution score 29 ms against 770 ms);
* :func:`_converge_rows`: :func:`lsdtorch.check.converge`'s Dormand-Prince rollouts, each
  row to its end, for the verification (through :func:`lsdtorch.models.fast.rollout_map`);
* :func:`adjoint`: the adjoint recursion of those steps, back from the last state, for
  :meth:`Rollouts.gradient <lsdtorch.learn.refine.Rollouts.gradient>` (the Jacobians it
  reads are the modules' own, by autograd: no derivative is written here).

The law's formulas are not written here: :func:`compiled` compiles the functions of
:mod:`lsdtorch.models.law_terms` that :class:`~lsdtorch.models.DescentLaw` itself runs,
their array namespace bound to numba's scalar operations, and the hyperparameters arrive
by name (:class:`~lsdtorch.models.law_terms.LawValues`); :func:`_law_at` is the vector
skeleton around them (:data:`FORMULAS_DIGEST` keeps numba's disk cache honest about
them).  The energy's and the controller's sums are written here for numba: the Gaussians
as products of per-axis factors (:func:`_basis`), exact for any centres and a tenth of
the exponentials on a grid.  The same numbers as the modules up to rounding: the tests
hold the map and the steps to ``1e-10`` against them, law branch by law branch.
:func:`supported` says when it applies: a :class:`~lsdtorch.models.Controller` base, no
obstacle barrier, float64, and numba importable (a core dependency); otherwise the
refinement takes the modules' own path.  The first use on a machine compiles (about 25 s
on a 2-core machine; numba caches the result on disk).
"""

from __future__ import annotations

import hashlib
import math
import types
import warnings
import weakref
from typing import Any, cast

import numpy as np
import torch

from . import law_terms
from .basis import GaussianRBF
from .controller import Controller
from .energy import _G3_KNEE, _G3_PEAK, Energy
from .policy import StablePolicy
from .rotations import _SMALL as _SPHERE_SMALL

numba: Any
try:  # a core dependency; the refinement falls back to the modules without it
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

__all__ = [
    "adjoint",
    "rollout",
    "supported",
    "warm_up",
    "velocity_ready",
    "warm_up_velocity",
]

_TINY = float(np.finfo(np.float64).tiny) ** 0.5
_TINY_NORMAL = float(np.finfo(np.float64).tiny)

_HUGE = float(np.finfo(np.float64).max) ** 0.25


def supported(policy: StablePolicy, dtype: torch.dtype = torch.float64) -> bool:
    """Whether :func:`rollout` runs ``policy``'s map: numba present,
    float64 states, and the parts the kernels were written from
    (:func:`lsdtorch.models.fast.kernel_structure`: no subclass, a known law, no barrier)."""
    from .fast import kernel_structure

    return numba is not None and dtype == torch.float64 and kernel_structure(policy)


def rollout(
    policy: StablePolicy,
    start: torch.Tensor,
    dt: torch.Tensor,
    theta: torch.Tensor,
    weights: torch.Tensor,
    heun: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll ``policy`` out from ``start`` for every candidate, in its canonical frame, no graph.

    Parameters
    ----------
    policy : StablePolicy
        :func:`supported`.
    start : torch.Tensor, shape (D, n)
        The starts (one per demonstration).
    dt : torch.Tensor, shape (D, S)
        The time steps (0: the state stays put).
    theta : torch.Tensor, shape (C, n_vars)
        Controller weights, one per candidate.
    weights : torch.Tensor, shape (C, K + 1)
        Energy weights, one per candidate (the law's third-derivative bounds and the
        escape's Hessian read the module's own, as :func:`~lsdtorch.learn.refine.velocity`).
    heun : bool
        Heun steps ``z + h/2 (v(z) + v(z + h v(z)))``, else Euler ``z + h v(z)``.

    Returns
    -------
    trajectory : torch.Tensor, shape (C, D, S + 1, n)
    states : torch.Tensor, shape (C, S, stages, D, n)
        Where the velocity was evaluated (Heun: ``z`` and ``z + h v(z)``; Euler: ``z``).
    """
    traj, states = _run(_np(start), _np(dt), _np(theta), _np(weights), _model(policy), bool(heun))
    return torch.from_numpy(traj), torch.from_numpy(states)


def adjoint(J: np.ndarray, r: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """The adjoint of Heun (two stages) or Euler (one) steps, back from the last state: the
    weight of the velocity at every evaluated state in the loss's gradient,
    ``(S, stages, D, n)`` (:class:`~lsdtorch.learn.refine.Rollouts` gives the recursion).

    ``J`` ``(S, stages, D, n, n)``: ``dv_i / dz_j`` at ``[..., i, j]``; ``r`` ``(D, S + 1, n)``:
    the loss's own derivative in every state; ``dt`` ``(D, S)``.  Compiled with numba when
    present, plain loops otherwise."""
    return _adjoint(np.ascontiguousarray(J), np.ascontiguousarray(r), np.ascontiguousarray(dt))


def warm_up_velocity() -> None:
    """Compile (or load) the kernels of :mod:`lsdtorch.models.fast`: :func:`_velocities`
    and the rollouts' :func:`_converge_rows`."""
    if numba is None:
        return
    args = _warm_up_arguments()
    _velocities(*args)
    # any tableau of these shapes compiles the same code (the rollouts pass their own)
    stages, error, control = np.zeros((7, 7)), np.zeros(7), np.array([1e-2, 1e-4, 1 / 64, 16.0])
    x, goal = args[0].copy(), np.zeros(2)
    _converge_rows(
        *converge_arguments(args[:10], x, goal, 0.1, 0.2, 1e-3, stages, error, control, 64)
    )


def velocity_ready() -> bool:
    """Whether :func:`_velocities` runs without compiling: compiled or loaded in this
    process, or found in numba's on-disk cache (then loaded now, a few hundredths of a
    second).  ``False`` without numba; never compiles."""
    if numba is not None and _velocities.signatures:
        return True  # loaded in this process (building the probe's arguments costs ~2 ms)
    args = _warm_up_arguments()
    hit = cached(_velocities, args)
    if hit and not _velocities.signatures:
        _velocities(*args)  # loads what the probe found (no compile)
    return hit


def cached(kernel, args: tuple) -> bool:
    """Whether ``kernel(*args)`` runs without compiling: compiled for these argument types
    in this process, or found for them in numba's on-disk cache (a later call loads it).
    ``False`` without numba; never compiles."""
    if numba is None:
        return False
    try:
        signature = tuple(numba.typeof(a) for a in args)
        if signature in kernel.signatures:
            return True
        # numba's own first step of a compile: the on-disk cache (NullCache: never a hit)
        return kernel._cache.load_overload(signature, kernel.targetctx) is not None
    except Exception:  # a numba without this internal API: treat as not compiled
        return False


def converge_arguments(
    velocity_args: tuple,
    x: np.ndarray,
    goal: np.ndarray,
    dt: float,
    max_time: float,
    tol: float,
    stages: np.ndarray,
    error: np.ndarray,
    control: np.ndarray,
    points: int,
    basis: np.ndarray | None = None,
) -> tuple:
    """:func:`_converge_rows`' arguments: ``velocity_args`` (:func:`_velocities`' first ten:
    states, frame, weights, model, scratch, a velocity row), the rows ``x`` ``(B, n)``
    (overwritten with the final states), the goal, the steps' tableau and control
    (:func:`_converge_rows`), the tangent basis ``(n, n - 1)`` of a sphere policy (else
    ``None``), and the outputs."""
    B, n = x.shape
    _, origin, rotation, length, speed, theta, w, model, W, v = velocity_args[:10]
    m = origin.shape[0]
    sphere = basis is not None
    E = np.zeros((1, 1)) if basis is None else basis
    work = (np.empty(m), v, np.empty(n), np.empty(m), np.empty(m), np.empty(n), np.empty(n))
    return (
        x, goal, sphere, E, (origin, rotation, length, speed), theta, w, model, W, work,
        float(dt), float(max_time), float(tol), stages, error, control, int(points),
        np.empty(B), np.empty(B, dtype=np.bool_),
    )  # fmt: skip


def _warm_up_arguments() -> tuple:
    """:func:`_velocities`' arguments for a small policy of the usual structure."""
    z = np.array([[0.3, 0.2]])
    energy = Energy(GaussianRBF(torch.tensor([[0.5, 0.0]], dtype=torch.float64), 1.0))
    policy = StablePolicy(
        energy,
        Controller(energy.rbf, energy),
        goal=[0.0, 0.0],
        workspace=[[-1.0, -1.0], [1.0, 1.0]],
        sigma=0.1,
        dt=0.01,
    )
    model = _model(policy)
    theta = _np(cast(Controller, policy.base).weights)
    return (
        z, np.zeros(2), np.eye(2), 1.0, 1.0, theta, model[0], model,
        scratch(2, model), np.empty(2), np.empty_like(z),
    )  # fmt: skip


def warm_up() -> None:
    """Compile the kernels now (or load them from numba's on-disk cache: a fraction of a
    second), so that no later timing sees it: the first use on a machine compiles for about
    10 s.  A no-op without numba."""
    if numba is None:
        return
    rbf = GaussianRBF(torch.tensor([[0.5, 0.0]], dtype=torch.float64), 1.0)
    energy = Energy(rbf)
    policy = StablePolicy(
        energy,
        Controller(rbf, energy),
        goal=[0.0, 0.0],
        workspace=[[-1.0, -1.0], [1.0, 1.0]],
        sigma=0.1,
        dt=0.01,
    )
    z = torch.tensor([[0.3, 0.2]], dtype=torch.float64)
    theta, w = cast(Controller, policy.base).weights.detach(), energy.weights.detach()
    for heun in (True, False):
        rollout(policy, z, torch.full((1, 2), 0.1, dtype=torch.float64), theta[None], w[None], heun)
    warm_up_velocity()
    for stages in (1, 2):  # Euler and Heun steps
        adjoint(np.zeros((1, stages, 1, 2, 2)), np.zeros((1, 2, 2)), np.full((1, 1), 0.1))


def _model(policy: StablePolicy) -> tuple:
    """What the compiled map reads: the module's energy weights, both bases
    (:func:`_basis`), the controller's structure, the law's parameters, whether it projects,
    and the third-derivative bound's constants (:meth:`Energy.third_derivative_sup` and,
    per RBF, ``s_i`` and ``|w_i| / s_i^3``, of the module's weights)."""
    energy = policy.energy_model
    ctrl = cast(Controller, policy.base)
    wm = _np(energy.weights)
    widths = _np(energy.rbf.widths)
    bound = (widths, np.abs(wm[1:]) / widths**3)
    sup = float(energy.third_derivative_sup())
    return (
        wm,
        _basis(energy.rbf),
        _basis(ctrl.rbf),
        ctrl.structure == "full",
        _law_params(policy),
        bool(policy.project),
        sup,
        bound,
    )


#: :func:`_basis` of each basis module, with the versions of the buffers it was read from.
_BASES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _basis(rbf) -> tuple:
    """:func:`_read_basis`, kept per module while its buffers are unchanged (the refinement
    runs the same bases a few hundred times)."""
    key = (
        rbf.centers._version,
        rbf.inv_var._version,
        rbf.centers.data_ptr(),
        rbf.inv_var.data_ptr(),
    )
    hit = _BASES.get(rbf)
    if hit is None or hit[0] != key:
        hit = (key, _read_basis(rbf))
        _BASES[rbf] = hit
    return hit[1]


def _read_basis(rbf) -> tuple:
    """A basis as the compiled map reads it: centres ``(K, n)``, ``1 / s^2`` ``(K,)``, and its
    Gaussians as products over the coordinates, ``phi_i = prod_j E[j, idx[i, j]]`` with
    ``E[j, a] = exp(-(z_j - values[j, a])^2 / 2 * scales[j, a])`` over the distinct pairs
    (coordinate, ``1 / s^2``) of each axis (``counts[j]`` of them): 12 + 12 exponentials
    instead of 144 for a 12 x 12 grid of one width, and exact for any centres.  The
    indices ``idx`` and a copy of the centres ``cT`` come transposed, ``(n, K)``: the
    kernels' loops over the centres read them contiguously."""
    c, iv = _np(rbf.centers), _np(rbf.inv_var)
    K, n = c.shape
    idx = np.empty((K, n), dtype=np.int64)
    axes = []
    for j in range(n):
        pairs, inverse = np.unique(np.stack([c[:, j], iv], 1), axis=0, return_inverse=True)
        idx[:, j] = inverse.reshape(-1)
        axes.append(pairs)
    A = max(len(a) for a in axes)
    values, scales = np.zeros((n, A)), np.zeros((n, A))
    for j, pairs in enumerate(axes):
        values[j, : len(pairs)], scales[j, : len(pairs)] = pairs[:, 0], pairs[:, 1]
    counts = np.array([len(a) for a in axes], dtype=np.int64)
    return c, iv, values, scales, counts, np.ascontiguousarray(idx.T), np.ascontiguousarray(c.T)


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float64).numpy())


def _law_params(policy: StablePolicy) -> law_terms.LawValues:
    """The law's hyperparameters as plain numbers, by name (the kernels read ``p.sigma``,
    ...)."""
    return law_terms.LawValues(**policy.law.values())


#: The floating-point liberties of the kernels' sums over the centres (:func:`_jit` with
#: ``sums=True``): reassociation (so that they run on vector registers) and fused
#: multiply-adds, no others (NaN and infinity keep their meaning); the sums move by
#: rounding only (``tests/test_fused.py`` holds them to ``1e-12`` of the modules).
SUM_LIBERTIES = frozenset({"reassoc", "contract", "nsz"})


def _jit(fn=None, *, sums: bool = False, inline: bool = False):
    """``numba.njit`` with the on-disk cache; the plain function without numba (never called:
    :func:`supported` is then false).  ``sums``: compiled with :data:`SUM_LIBERTIES`.

    Where numba finds no writable cache directory (a read-only install, no
    ``NUMBA_CACHE_DIR``) the kernels are compiled in memory, once per process, with a
    warning, rather than failing.  ``inline``: numba inlines the function where it is
    called (the descent law: its sixteen arguments, tuples of arrays among them, cost a
    fifth of a velocity when passed; inlining the smaller functions too gains little and
    costs minutes of compilation)."""
    if fn is None:
        return lambda f: _jit(f, sums=sums, inline=inline)
    if numba is None:
        return fn
    flags = {
        "nogil": True,
        "error_model": "numpy",
        "fastmath": set(SUM_LIBERTIES) if sums else False,
        "inline": "always" if inline else "never",
    }
    if not _FORMULAS_CACHED:
        return numba.njit(cache=False, **flags)(fn)
    try:
        return numba.njit(cache=True, **flags)(fn)
    except RuntimeError as e:  # numba: "cannot cache function ...: no locator available"
        _warn_no_cache(e)
        return numba.njit(cache=False, **flags)(fn)


#: The SHA-256 (first 16 hex digits) of ``law_terms.py`` and ``_scalar_ops.py``, whose
#: compiled code the kernels here embed.  numba's on-disk cache watches only the file a
#: kernel is defined in, so a change there would leave this module's cached kernels stale:
#: where the digest no longer matches (a formula edited without this constant), the kernels
#: are compiled in memory, with a warning, instead of loaded.  ``tests/test_fused.py``
#: holds it to the files.
FORMULAS_DIGEST = "2b0face5b6cea230"


def formulas_digest() -> str | None:
    """The digest of the formulas' sources as installed (``None`` without the sources)."""
    from pathlib import Path

    here = Path(__file__).parent
    try:
        data = b"".join((here / name).read_bytes() for name in ("law_terms.py", "_scalar_ops.py"))
    except OSError:
        return None
    return hashlib.sha256(data.replace(b"\r\n", b"\n")).hexdigest()[:16]


def _formulas_cached() -> bool:
    found = formulas_digest()
    if found is None or found == FORMULAS_DIGEST:
        return True
    warnings.warn(
        f"lsdtorch.models.fused: law_terms.py / _scalar_ops.py changed (digest {found}, "
        f"expected {FORMULAS_DIGEST}); the kernels are compiled in memory rather than loaded "
        "from numba's cache, which would hold the old formulas. Set "
        "lsdtorch.models.fused.FORMULAS_DIGEST to the new digest.",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


_FORMULAS_CACHED = numba is not None and _formulas_cached()


_warned_no_cache = False


def _warn_no_cache(error: Exception) -> None:
    global _warned_no_cache
    if not _warned_no_cache:
        _warned_no_cache = True
        warnings.warn(
            f"lsdtorch.models.fused: numba cannot cache the refinement's kernels here ({error}); "
            "they are compiled in memory in each process (about 25 s at the first refined "
            "fit). Set NUMBA_CACHE_DIR to a writable directory to keep them.",
            RuntimeWarning,
            stacklevel=3,
        )


@_jit(sums=True)
def _gaussians(z, basis, E, phi):
    """``phi_i(z)`` of ``basis`` (:func:`_basis`) into ``phi``: products of per-axis factors
    (``E`` ``(n, A)`` scratch)."""
    values, scales, counts, idx = basis[2], basis[3], basis[4], basis[5]
    n, K = idx.shape
    for j in range(n):
        for a in range(counts[j]):
            d = z[j] - values[j, a]
            E[j, a] = math.exp(-0.5 * scales[j, a] * d * d)
    row, e = idx[0], E[0]
    for i in range(K):
        phi[i] = e[row[i]]
    for j in range(1, n):
        row, e = idx[j], E[j]
        for i in range(K):
            phi[i] *= e[row[i]]


@_jit(sums=True)
def _energy_at(z, w, eb, E, phi, A, D, g, H, hessian):
    """``V`` (returned), ``grad V`` into ``g`` and (``hessian``) ``Hess V`` into ``H``, for the
    weights ``w``; ``phi`` gets the Gaussians (``A`` ``(K,)``, ``D`` ``(n, K)``: scratch,
    ``D[j, i] = c_ij - z_j``)."""
    iv, cT = eb[1], eb[6]
    n, K = cT.shape
    _gaussians(z, eb, E, phi)
    zz = 0.0
    for j in range(n):
        zz += z[j] * z[j]
    value = w[0] * zz
    sa = 0.0
    for i in range(K):
        value += w[i + 1] * phi[i]
        a = phi[i] * iv[i] * w[i + 1]
        A[i] = a
        sa += a
    for j in range(n):  # g_j = 2 w_0 z_j + sum_i a_i (c_ij - z_j)
        c, d, zj = cT[j], D[j], z[j]
        s = 0.0
        for i in range(K):
            d[i] = c[i] - zj
            s += A[i] * d[i]
        g[j] = 2.0 * w[0] * zj + s
    if hessian:  # H = sum_i a_i / s_i^2 d_i d_i^T + (2 w_0 - sum_i a_i) I
        for i in range(K):
            A[i] *= iv[i]
        for j in range(n):
            dj = D[j]
            for k in range(j, n):
                dk = D[k]
                s = 0.0
                for i in range(K):
                    s += A[i] * dj[i] * dk[i]
                H[j, k] = s
                H[k, j] = s
        for j in range(n):
            H[j, j] += 2.0 * w[0] - sa
    return value


@_jit(sums=True)
def _controller_at(z, theta, g, cb, E, a, full, u):
    """``u = f(z) = sum_i W_i grad phi_i + w_v g``; ``a`` gets ``phi_i / s_i^2`` (``grad phi_i =
    a_i (c_i - z)``)."""
    iv, cT = cb[1], cb[6]
    n, K = cT.shape
    _gaussians(z, cb, E, a)
    wv = theta[theta.shape[0] - 1]
    for i in range(K):
        a[i] *= iv[i]
    for j in range(n):
        s = 0.0
        if full:
            for k in range(n):
                c, zk, at = cT[k], z[k], j * n + k
                for i in range(K):
                    s += a[i] * theta[i * n * n + at] * (c[i] - zk)
        else:
            c, zj = cT[j], z[j]
            for i in range(K):
                s += a[i] * theta[i * n + j] * (c[i] - zj)
        u[j] = wv * g[j] + s


@_jit
def _third_bound(z, reach, eb, bound):
    """:meth:`Energy.third_derivative_bound` over the ball ``|y - z| <= reach`` (``bound``: the
    widths and ``|w_i| / s_i^3`` of the module's weights)."""
    c = eb[0]
    s, coef = bound
    n, K = z.shape[0], c.shape[0]
    total = 0.0
    for i in range(K):
        d2 = 0.0
        for j in range(n):
            d = z[j] - c[i, j]
            d2 += d * d
        rho = math.sqrt(d2) - reach
        rho = (rho if rho > 0.0 else 0.0) / s[i]
        if rho <= _G3_KNEE:
            G = _G3_PEAK
        else:
            G = (rho**3 + 3.0 * rho) * math.exp(-0.5 * rho * rho)
        total += G * coef[i]
    return total


def compiled(formula):
    """A :mod:`~lsdtorch.models.law_terms` function compiled for the kernels: the same code
    object, its ``xp`` bound to :mod:`lsdtorch.models._scalar_ops` (numba's scalar
    operations) instead of :class:`~lsdtorch.models.law_terms.TorchOps`."""
    if numba is None:
        return formula
    from . import _scalar_ops

    scope = {**formula.__globals__, "xp": _scalar_ops}
    copy = types.FunctionType(formula.__code__, scope, formula.__name__, formula.__defaults__)
    copy.__qualname__ = formula.__qualname__
    return _jit(copy)


_speed_asked = compiled(law_terms.speed_asked)
_step_scale = compiled(law_terms.step_scale)
_curvature = compiled(law_terms.curvature)
_step_speed = compiled(law_terms.step_speed)
_settled = compiled(law_terms.settled)
_speed_bounds = compiled(law_terms.speed_bounds)


@_jit(inline=True)
def _law_at(z, u, value, g, H, model, W, v):
    """:class:`DescentLaw` at one state into ``v`` (steps 1-4 and the escape; ``model``:
    :func:`_model`; ``W``: :func:`_scratch`): the vector steps around the law's formulas,
    which are :mod:`~lsdtorch.models.law_terms`' own, compiled (:func:`compiled`).  The
    projection is written ``u - max(0, g . u + |g| rho) / |g|^2 g`` (the module's
    ``g / |g|`` form, equal to rounding; the rounding the refinement was measured with)."""
    n = z.shape[0]
    wm, eb, p, M3sup, bound = model[0], model[1], model[4], model[6], model[7]
    finite = True
    for j in range(n):
        if not math.isfinite(u[j]):
            finite = False
    g2 = 0.0
    zz = 0.0
    gu = 0.0
    for j in range(n):
        if not finite:
            u[j] = 0.0
        g2 += g[j] * g[j]
        zz += z[j] * z[j]
        gu += g[j] * u[j]
    gn = math.sqrt(g2)
    zn = math.sqrt(zz)
    rho = _speed_asked(p, zn, gn, value)
    # 1. projection, g . v <= -|g| rho: v = u - max(0, g . u + |g| rho) / |g|^2 g
    ex = gu + gn * rho
    c = (ex if ex > 0.0 else 0.0) / max(g2, _TINY)
    for j in range(n):
        v[j] = u[j] - c * g[j]
    # 3.-4. speed and step bounds (DescentLaw._bounded): v -> w (across g) and a (along -g)
    inv = 1.0 / max(gn, _TINY)
    a = 0.0
    for j in range(n):
        a -= g[j] * inv * v[j]
    wn2 = 0.0
    for j in range(n):
        v[j] = v[j] + a * g[j] * inv  # v holds the part across g from here
        wn2 += v[j] * v[j]
    wn = math.sqrt(wn2)
    S = min(p.max_speed, _HUGE)
    if p.dt > 0.0:  # DescentLaw._step_speed
        reach = p.dt * min(math.hypot(a, wn), S)
        scale = _step_scale(gn, p.dt)
        Hn = 0.0
        for j in range(n):
            for k in range(n):
                Hn += H[j, k] * H[j, k]
        Hn = math.sqrt(Hn)
        q = _step_speed(scale, _curvature(Hn, M3sup, reach))
        if not _settled(q, a, wn, S):  # the local third-derivative bound decides
            q = _step_speed(scale, _curvature(Hn, _third_bound(z, reach, eb, bound), reach))
    else:
        q = _HUGE
    a_new, shrink = _speed_bounds(a, wn, q, S)
    for j in range(n):
        v[j] = v[j] * shrink - a_new * g[j] * inv
    # 2. escape at a stationary point away from the goal (module Hessian, as the law)
    if gn < p.stationary_tol and zn > p.goal_radius:
        E, phi, Hm, A, D = W[0], W[1], W[6], W[7], W[8]
        _energy_at(z, wm, eb, E, phi, A, D, u, Hm, True)
        _, vec = np.linalg.eigh(Hm)
        dzv = 0.0
        for j in range(n):
            dzv += vec[j, 0] * z[j]
        sign = -1.0 if dzv > 0.0 else 1.0
        for j in range(n):
            v[j] = p.escape_speed * sign * vec[j, 0]


@_jit
def _scratch(n, model):
    """The per-state work arrays: ``E`` and the energy's and controller's Gaussians, ``g``,
    ``u``, ``H``, the escape's Hessian, and :func:`_energy_at`'s ``A`` ``(K,)`` and ``D``
    ``(n, K)``."""
    eb, cb = model[1], model[2]
    A = max(eb[2].shape[1], cb[2].shape[1])
    K = eb[0].shape[0]
    return (
        np.empty((n, A)), np.empty(K), np.empty(cb[0].shape[0]),
        np.empty(n), np.empty(n), np.empty((n, n)), np.empty((n, n)),
        np.empty(K), np.empty((n, K)),
    )  # fmt: skip


def scratch(n: int, model: tuple) -> tuple:
    """:func:`_scratch` run by Python (numpy allocations: nothing to compile), for callers
    outside the kernels."""
    return cast(Any, getattr(_scratch, "py_func", _scratch))(n, model)


@_jit
def _velocity_at(z, theta, w, model, W, v):
    """The policy's canonical velocity at ``z`` into ``v`` (:func:`~lsdtorch.learn.refine.velocity`)."""
    eb, cb, full, p, project = model[1], model[2], model[3], model[4], model[5]
    E, phi, a, g, u, H, _, A, D = W
    value = _energy_at(z, w, eb, E, phi, A, D, g, H, project and p.dt > 0.0)
    _controller_at(z, theta, g, cb, E, a, full, u)
    if project:
        _law_at(z, u, value, g, H, model, W, v)
    else:
        v[:] = u


@_jit(inline=True)
def _data_velocity(x, origin, rotation, length, speed, theta, w, model, W, z, v, out):
    """The policy's data-coordinate velocity at the state ``x`` into ``out`` (both ``(n,)``;
    ``z``, ``v``: scratch): ``z = R^T (x - x*) / L``, :func:`_velocity_at`, ``R v L / T``."""
    n = x.shape[0]
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += (x[i] - origin[i]) * rotation[i, j]
        z[j] = acc / length
    _velocity_at(z, theta, w, model, W, v)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += rotation[i, j] * v[j]
        out[i] = acc * speed


@_jit
def _velocities(x, origin, rotation, length, speed, theta, w, model, W, v, out):
    """The policy's data-coordinate velocities at the rows of ``x`` into ``out`` (both
    ``(B, n)``, :func:`_data_velocity`)."""
    z = np.empty(x.shape[1])
    for b in range(x.shape[0]):
        _data_velocity(x[b], origin, rotation, length, speed, theta, w, model, W, z, v, out[b])


@_jit(inline=True)
def _field(x, sphere, basis, goal, frame, theta, w, model, W, work, out):
    """The rollouts' velocity at ``x`` into ``out``: the policy's (:func:`_data_velocity`;
    ``frame``: origin, rotation, length, speed), or with ``sphere`` a
    :class:`~lsdtorch.models.SpherePolicy`'s ``ṗ`` round it (``basis`` ``E`` ``(m + 1, m)``
    at ``goal``): ``u = E^T log_{p*}(x / |x|)``, the policy's ``f(u)``, and ``d exp_{p*}`` at
    ``E u`` applied to ``E f(u)`` (:func:`~lsdtorch.models.rotations.sphere_log`,
    :func:`~lsdtorch.models.rotations.sphere_velocity`, the same formulas and branches).
    ``work``: scratch (:func:`converge_arguments`)."""
    origin, rotation, length, speed = frame
    z, v, p, u, ud, tv, tvd = work
    if not sphere:
        _data_velocity(x, origin, rotation, length, speed, theta, w, model, W, z, v, out)
        return
    n, m = basis.shape
    norm = 0.0
    for i in range(n):
        norm += x[i] * x[i]
    norm = math.sqrt(norm)
    c = 0.0
    for i in range(n):
        p[i] = x[i] / norm
        c += p[i] * goal[i]
    s2 = 0.0
    for i in range(n):
        p[i] = p[i] - c * goal[i]  # w, the part of p across the goal
        s2 += p[i] * p[i]
    sw = math.sqrt(s2)
    if sw < _SPHERE_SMALL:
        factor = (1 - sw * sw / (3 * c * c)) / c if c > 0 else 0.0
    else:
        factor = math.atan2(sw, c) / sw
    for k in range(m):
        acc = 0.0
        for i in range(n):
            acc += factor * p[i] * basis[i, k]
        u[k] = acc
    _data_velocity(u, origin, rotation, length, speed, theta, w, model, W, z, v, ud)
    th2, dot = 0.0, 0.0
    for i in range(n):
        a1 = 0.0
        a2 = 0.0
        for k in range(m):
            a1 += u[k] * basis[i, k]
            a2 += ud[k] * basis[i, k]
        tv[i], tvd[i] = a1, a2
        th2 += a1 * a1
        dot += a1 * a2
    th = math.sqrt(th2)
    if th < _SPHERE_SMALL:
        sinc, coeff = 1 - th * th / 6, -1.0 / 3 + th * th / 30
    else:
        sinc = math.sin(th) / th
        coeff = (math.cos(th) - sinc) / (th * th)
    for i in range(n):
        out[i] = -sinc * dot * goal[i] + sinc * tvd[i] + coeff * dot * tv[i]


@_jit
def _converge_rows(
    x, goal, sphere, basis, frame, theta, w, model, W, work,
    dt, max_time, tol, A, E, control, points, arrival, finite,
):  # fmt: skip
    """:func:`lsdtorch.check.rollout.converge`'s Dormand-Prince loop (``shrink``) for each
    row of ``x`` ``(B, n)`` in turn, in place: the final states into ``x``, arrival times
    into ``arrival`` and finiteness into ``finite`` (both ``(B,)``).  The velocity is
    :func:`_field`'s (with ``sphere``, each step renormalised onto the sphere, as
    :func:`~lsdtorch.check.orientation.sphere_converge` asks).  ``A`` ``(7, 7)`` and ``E``
    ``(7,)``: the tableau's stage and error weights (the last row of ``A`` the fifth-order
    solution); ``control``: the absolute and relative error fractions and the least and
    largest step as multiples of ``dt``; ``points``: the arrival's interpolation points per
    step.  Operation for operation the batched loop's arithmetic, row by row."""
    B, n = x.shape
    S = A.shape[0]
    atol, rtol, h_min, h_max = control[0], control[1], dt * control[2], dt * control[3]
    least = h_min * (1 + 1e-12)
    k = np.empty((S, n))
    xa, xs = np.empty(n), np.empty(n)
    for b in range(B):
        for j in range(n):
            xa[j] = x[b, j]
        _field(xa, sphere, basis, goal, frame, theta, w, model, W, work, k[0])
        t, h = 0.0, dt
        arrival[b], finite[b] = math.inf, True
        while True:
            hc = min(h, max_time - t)
            for stage in range(1, S):
                for j in range(n):
                    acc = 0.0
                    for q in range(stage):
                        if A[stage, q] != 0.0:
                            acc += A[stage, q] * k[q, j]
                    xs[j] = xa[j] + hc * acc
                _field(xs, sphere, basis, goal, frame, theta, w, model, W, work, k[stage])
            if sphere:  # the step's end renormalised (its slope k[S - 1] is read before)
                norm = 0.0
                for j in range(n):
                    norm += xs[j] * xs[j]
                norm = math.sqrt(norm)
                for j in range(n):
                    xs[j] = xs[j] / norm
            dist = 0.0
            for j in range(n):
                dist += (xa[j] - goal[j]) ** 2
            scale = atol * tol + rtol * math.sqrt(dist)
            ok, ratio = True, 0.0
            for j in range(n):
                acc = 0.0
                for q in range(S):
                    if E[q] != 0.0:
                        acc += E[q] * k[q, j]
                r = abs(hc * acc / scale)
                if not (math.isfinite(xs[j]) and math.isfinite(r)):
                    ok = False
                elif r > ratio:
                    ratio = r
            accept = (ratio <= 1.0 or hc <= least) and ok
            blown = not ok and hc <= least
            factor = min(max(0.9 * max(ratio, 1e-10) ** -0.2, 0.2), 5.0) if ok else 0.2
            h = min(max(hc * factor, h_min), h_max)
            if accept:
                t += hc
            inside = False
            if accept:
                d1 = 0.0
                for j in range(n):
                    d1 += (xs[j] - goal[j]) ** 2
                inside = math.sqrt(d1) < tol
            if inside:
                arrival[b] = t - hc + _first_entry(xa, k[0], xs, k[S - 1], hc, goal, tol, points)
            if accept:
                for j in range(n):
                    xa[j] = xs[j]
                    k[0, j] = k[S - 1, j]
            if blown:
                finite[b] = False
                for j in range(n):
                    xa[j] = math.nan
            if blown or inside or t >= max_time * (1 - 1e-12):
                break
        for j in range(n):
            x[b, j] = xa[j]


@_jit
def _first_entry(x0, k0, x1, k1, h, goal, tol, points):
    """When, after the step's start, the step ``x0 -> x1`` (slopes ``k0``, ``k1``, length
    ``h``) first comes within ``tol`` of ``goal``: the cubic Hermite interpolant at
    ``points + 1`` points, linear between the last outside and the first inside
    (``lsdtorch.check.rollout._first_entry`` for one row)."""
    n = x0.shape[0]
    before = 0.0
    for p in range(points + 1):
        s = p / points
        h00, h10 = (1 + 2 * s) * (1 - s) ** 2, s * (1 - s) ** 2
        h01, h11 = s * s * (3 - 2 * s), s * s * (s - 1)
        d2 = 0.0
        for j in range(n):
            c = (
                h00 * (x0[j] - goal[j]) + h10 * (h * k0[j])
                + h01 * (x1[j] - goal[j]) + h11 * (h * k1[j])
            )  # fmt: skip
            d2 += c * c
        dist = math.sqrt(d2)
        if dist < tol or p == points:
            if p == 0:
                return 0.0
            gap = max(before - dist, _TINY_NORMAL)
            part = min(max((before - tol) / gap, 0.0), 1.0)
            return h * ((p - 1) / points + part / points)
        before = dist
    return h


@_jit
def _adjoint(J, r, dt):
    """:func:`adjoint`."""
    S, per, D, n = J.shape[0], J.shape[1], J.shape[2], J.shape[3]
    weights = np.empty((S, per, D, n))
    mu = r[:, S].copy()  # (D, n)
    t, Jmu = np.empty(n), np.empty(n)
    for s in range(S - 1, -1, -1):
        for d in range(D):
            h = dt[d, s]
            last = per - 1  # the last stage's J^T mu (Heun: at zh; Euler: at z)
            for j in range(n):
                acc = 0.0
                for i in range(n):
                    acc += J[s, last, d, i, j] * mu[d, i]
                Jmu[j] = acc
            if per == 1:
                for j in range(n):
                    weights[s, 0, d, j] = h * mu[d, j]
                for j in range(n):
                    mu[d, j] = r[d, s, j] + mu[d, j] + h * Jmu[j]
                continue
            for j in range(n):
                t[j] = mu[d, j] + h * Jmu[j]
                weights[s, 0, d, j] = 0.5 * h * t[j]
                weights[s, 1, d, j] = 0.5 * h * mu[d, j]
            for j in range(n):
                acc = 0.0
                for i in range(n):
                    acc += J[s, 0, d, i, j] * t[i]
                mu[d, j] = r[d, s, j] + mu[d, j] + 0.5 * h * (Jmu[j] + acc)
    return weights


@_jit
def _run(z0, dts, thetas, ws, model, heun):
    """Every candidate's steps from every start (:func:`rollout`)."""
    C, (D, n), S = thetas.shape[0], z0.shape, dts.shape[1]
    per = 2 if heun else 1
    traj = np.empty((C, D, S + 1, n))
    states = np.empty((C, S, per, D, n))
    W = _scratch(n, model)
    va, vb, zh = np.empty(n), np.empty(n), np.empty(n)
    for c in range(C):
        theta, w = thetas[c], ws[c]
        for d in range(D):
            z = z0[d].copy()
            traj[c, d, 0] = z
            for s in range(S):
                h = dts[d, s]
                states[c, s, 0, d] = z
                _velocity_at(z, theta, w, model, W, va)
                if heun:
                    for j in range(n):
                        zh[j] = z[j] + h * va[j]
                    states[c, s, 1, d] = zh
                    _velocity_at(zh, theta, w, model, W, vb)
                    for j in range(n):
                        z[j] = z[j] + 0.5 * h * (va[j] + vb[j])
                else:
                    for j in range(n):
                        z[j] = z[j] + h * va[j]
                traj[c, d, s + 1] = z
    return traj, states
