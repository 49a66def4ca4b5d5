"""Unit quaternions, rotation vectors and the sphere ``S^m``: the maps an orientation policy needs.

Conventions (one set, used throughout lsdtorch)
-----------------------------------------------
- Quaternions are stored **w-first**, ``q = (w, x, y, z)``, unit length.  Functions that
  take user data (:func:`as_quaternions`) require the order to be named, ``order="wxyz"``
  or ``order="xyzw"`` (scipy's ``Rotation.as_quat`` is x-first); there is no default
  that silently reorders.  ``q`` and ``-q`` are one rotation.
- The product is Hamilton's, ``q1 ⊗ q2`` applies ``q2`` first, as for rotation
  matrices ``R(q1 ⊗ q2) = R(q1) R(q2)``.
- A rotation vector ``r = θ a`` (angle ``θ ∈ [0, π]`` about the unit axis ``a``) is the
  logarithm of a rotation: :func:`quaternion_log` returns it, :func:`quaternion_exp`
  inverts it (``exp(r) = (cos θ/2, sin θ/2 a)``).  On ``|r| < π`` the two are inverse
  diffeomorphisms; ``|r| = π`` (half-turns) is the *cut locus*, where the log jumps.
- The left Jacobian ``J_l(r)`` of ``SO(3)``'s exponential maps a rotation-vector rate
  to the world-frame angular velocity: ``d/dt Exp(r) = [J_l(r) ṙ]_× Exp(r)``
  (:func:`so3_left_jacobian`).
- On the sphere ``S^m ⊂ R^{m+1}`` the maps at a base point ``b``: ``log_b(p)`` is the
  tangent vector at ``b`` of length ``arccos(b·p)`` pointing at ``p``, ``exp_b(v) =
  cos|v| b + sin|v| v/|v|``; the antipode ``-b`` is the cut locus.  Coordinates in the
  tangent plane come from an orthonormal basis ``E`` (``(m+1, m)``, ``E^T b = 0``,
  :func:`tangent_basis`).

Every map takes ``(..., k)`` and keeps the leading dimensions; small angles use series,
so the maps are finite and smooth at the identity (``torch.where`` with safe operands:
autograd gives finite gradients there).
"""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_finite
from ..exceptions import ConfigError, DataError, ShapeError

__all__ = [
    "ORDERS",
    "UNIT_TOLERANCE",
    "as_quaternions",
    "check_sphere_points",
    "continuous_quaternions",
    "geodesic_distance",
    "matrix_to_quaternion",
    "quaternion_angle",
    "quaternion_conjugate",
    "quaternion_exp",
    "quaternion_log",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "rotvec_to_quaternion",
    "so3_left_jacobian",
    "so3_left_jacobian_inverse",
    "sphere_exp",
    "sphere_log",
    "sphere_velocity",
    "tangent_basis",
]

#: The quaternion orders :func:`as_quaternions` reads.
ORDERS = ("wxyz", "xyzw")

#: How far ``| |q| - 1 |`` may be for a quaternion (or ``|p| - 1`` for a sphere point) to
#: be accepted (then renormalised); farther raises :class:`~lsdtorch.exceptions.DataError`.
UNIT_TOLERANCE = 1e-3

#: Below this angle (radians) the maps use their Taylor series (float64 and float32 safe).
_SMALL = 1e-4


def _check_unit(t: torch.Tensor, name: str, tol: float) -> torch.Tensor:
    norm = t.norm(dim=-1)
    off = (norm - 1).abs()
    if (off > tol).any():
        idx = tuple(int(i) for i in (off > tol).nonzero()[0].tolist())
        raise DataError(
            f"{name}: expected unit vectors (| |q| - 1 | <= {tol:g}), got norm "
            f"{float(norm[idx]):.6g} at index {idx} ({int((off > tol).sum())} of {norm.numel()} "
            "off); normalise them if that is what you meant"
        )
    return t / norm.unsqueeze(-1)


def as_quaternions(
    q, name: str = "q", *, order: str, tol: float = UNIT_TOLERANCE, dtype=torch.float64
) -> torch.Tensor:
    """Validated unit quaternions, w-first: ``(..., 4) -> (..., 4)``.

    Parameters
    ----------
    q : array-like, shape (..., 4)
    name : str
        The argument's name in error messages.
    order : {"wxyz", "xyzw"}
        The order of ``q``'s components (required: scipy's ``as_quat`` is ``"xyzw"``,
        pytorch3d and MuJoCo ``"wxyz"``).
    tol : float
        Accepted ``| |q| - 1 |``; accepted quaternions are renormalised.

    Raises
    ------
    ConfigError
        An unknown ``order``.
    ShapeError
        A last dimension other than 4.
    DataError
        NaN/inf entries; a norm farther than ``tol`` from 1.
    """
    if order not in ORDERS:
        raise ConfigError(f"order: expected one of {list(ORDERS)}, got {order!r}")
    t = as_tensor(q, name, dtype=dtype)
    if t.ndim < 1 or t.shape[-1] != 4:
        raise ShapeError(
            f"{name}: expected quaternions of shape (..., 4) ({order}), got shape {tuple(t.shape)}"
        )
    check_finite(t, name)
    if order == "xyzw":
        t = t[..., [3, 0, 1, 2]]
    return _check_unit(t, name, tol)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` (w-first), ``(..., 4), (..., 4) -> (..., 4)`` (broadcast)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quaternion_conjugate(q: torch.Tensor) -> torch.Tensor:
    """``q* = (w, -x, -y, -z)``: the inverse of a unit quaternion, ``(..., 4) -> (..., 4)``."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quaternion_log(q: torch.Tensor) -> torch.Tensor:
    """The rotation vector ``r = θ a`` of unit quaternions, ``(..., 4) -> (..., 3)``, ``|r| = θ ∈ [0, π]``.

    ``q`` and ``-q`` give the same ``r`` (the hemisphere ``w >= 0`` is taken); at ``w = 0``
    (a half-turn, the cut locus, where ``±π a`` are one rotation) the representative whose
    first non-zero vector entry is positive, so ``q`` and ``-q`` agree there too.
    """
    w, v = q[..., :1], q[..., 1:]
    # w = 0 (a half-turn): the representative whose first non-zero vector entry is positive
    lead = torch.where(
        v[..., :1] != 0, v[..., :1], torch.where(v[..., 1:2] != 0, v[..., 1:2], v[..., 2:])
    )
    sign = torch.where((w < 0) | ((w == 0) & (lead < 0)), -1.0, 1.0).to(q.dtype)
    w, v = w * sign, v * sign  # w >= 0
    s = v.norm(dim=-1, keepdim=True)
    small = s < _SMALL
    s_safe = torch.where(small, torch.ones_like(s), s)
    w_safe = torch.where(small, w, torch.ones_like(w))
    # 2 atan2(s, w) / s, and its series 2 / w (1 - s^2 / (3 w^2)) for w ~ 1
    factor = torch.where(
        small, 2.0 / w_safe * (1 - s * s / (3 * w_safe * w_safe)), 2 * torch.atan2(s, w) / s_safe
    )
    return factor * v


def quaternion_exp(r: torch.Tensor) -> torch.Tensor:
    """The unit quaternion (w-first, ``w >= 0``) of rotation vectors, ``(..., 3) -> (..., 4)``.

    ``exp(r) = (cos θ/2, sin(θ/2) r/θ)`` with ``θ = |r|``; inverse of :func:`quaternion_log`
    on ``|r| < π`` (any ``r`` is accepted: ``|r| > π`` gives ``w < 0``, the same rotation
    as ``r - 2π r/|r|``).
    """
    th = r.norm(dim=-1, keepdim=True)
    small = th < _SMALL
    th_safe = torch.where(small, torch.ones_like(th), th)
    half_sinc = torch.where(small, 0.5 - th * th / 48, torch.sin(0.5 * th_safe) / th_safe)
    return torch.cat([torch.cos(0.5 * th), half_sinc * r], -1)


rotvec_to_quaternion = quaternion_exp


def quaternion_angle(q: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
    """The rotation angle ``θ ∈ [0, π]`` of ``q`` (or of ``q ⊗ goal*``, the angle between
    the two), ``(..., 4) -> (...)``; ``2 atan2(|v|, |w|)``, accurate at small angles."""
    if goal is not None:
        q = quaternion_multiply(q, quaternion_conjugate(goal))
    return 2 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of unit quaternions (w-first), ``(..., 4) -> (..., 3, 3)``."""
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(R, name: str = "R", *, tol: float = UNIT_TOLERANCE) -> torch.Tensor:
    """Unit quaternions (w-first, ``w >= 0``) of rotation matrices, ``(..., 3, 3) -> (..., 4)``.

    Each matrix must be a rotation: ``|R^T R - I|_max <= tol`` and ``det R > 0`` (else
    :class:`~lsdtorch.exceptions.DataError`).  Of the four textbook formulas the one with
    the largest denominator is taken per matrix (Shepperd's method), so half-turns are exact.
    """
    R = as_tensor(R, name, dtype=torch.float64 if not torch.is_tensor(R) else None)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ShapeError(
            f"{name}: expected rotation matrices of shape (..., 3, 3), got shape {tuple(R.shape)}"
        )
    check_finite(R, name)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2))
    det = torch.linalg.det(R)
    bad = (err > tol) | (det <= 0)
    if bad.any():
        idx = tuple(int(i) for i in bad.nonzero()[0].tolist())
        raise DataError(
            f"{name}: expected rotation matrices (|R^T R - I| <= {tol:g}, det R = 1), got "
            f"|R^T R - I| = {float(err[idx]):.3g}, det {float(det[idx]):.6g} at index {idx}"
        )
    m = R
    t = torch.stack(
        [
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        -1,
    )  # (..., 4): 4 w^2, 4 x^2, 4 y^2, 4 z^2
    k = t.argmax(-1, keepdim=True)
    s = 2 * t.gather(-1, k).clamp_min(1e-300).sqrt()  # (..., 1): 4 |q_k|
    a01, a10 = m[..., 0, 1], m[..., 1, 0]
    a02, a20 = m[..., 0, 2], m[..., 2, 0]
    a12, a21 = m[..., 1, 2], m[..., 2, 1]
    cands = torch.stack(
        [
            torch.stack([t[..., 0], a21 - a12, a02 - a20, a10 - a01], -1),
            torch.stack([a21 - a12, t[..., 1], a01 + a10, a02 + a20], -1),
            torch.stack([a02 - a20, a01 + a10, t[..., 2], a12 + a21], -1),
            torch.stack([a10 - a01, a02 + a20, a12 + a21, t[..., 3]], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    q = cands.gather(-2, k.unsqueeze(-1).expand(*k.shape[:-1], 1, 4)).squeeze(-2) / s
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def continuous_quaternions(q: torch.Tensor) -> torch.Tensor:
    """Sign flips along a recording repaired: ``(..., n_steps, 4) -> (..., n_steps, 4)``.

    Each quaternion is replaced by ``±q``, whichever is nearer its predecessor
    (``q_t · q_{t-1} >= 0``), starting from the first as given; the rotations are
    unchanged (``q`` and ``-q`` are one).
    """
    if q.ndim < 2 or q.shape[-1] != 4:
        raise ShapeError(
            f"q: expected a recording of shape (..., n_steps, 4), got shape {tuple(q.shape)}"
        )
    dots = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)  # (..., n_steps - 1)
    flips = torch.cat([torch.zeros_like(dots[..., :1]), (dots < 0).to(q.dtype)], -1)
    sign = 1 - 2 * (flips.cumsum(-1) % 2)
    return q * sign.unsqueeze(-1)


def _hat(r: torch.Tensor) -> torch.Tensor:
    """``[r]_×``: ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = r.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*r.shape[:-1], 3, 3)


def so3_left_jacobian(r: torch.Tensor) -> torch.Tensor:
    """``J_l(r) = I + (1 - cos θ)/θ² [r]_× + (θ - sin θ)/θ³ [r]_×²``, ``(..., 3) -> (..., 3, 3)``.

    ``ω = J_l(r) ṙ`` is the world-frame angular velocity of ``R(t) = Exp(r(t))``.
    """
    th = r.norm(dim=-1)[..., None, None]
    small = th < _SMALL
    ts = torch.where(small, torch.ones_like(th), th)
    a = torch.where(small, 0.5 - th * th / 24, (1 - torch.cos(ts)) / (ts * ts))
    b = torch.where(small, 1.0 / 6 - th * th / 120, (ts - torch.sin(ts)) / (ts**3))
    K = _hat(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + a * K + b * (K @ K)


def so3_left_jacobian_inverse(r: torch.Tensor) -> torch.Tensor:
    """``J_l(r)^{-1} = I - [r]_×/2 + (1/θ² - (1 + cos θ)/(2 θ sin θ)) [r]_×²`` (``θ < π``),
    ``(..., 3) -> (..., 3, 3)``: ``ṙ = J_l^{-1}(r) ω``."""
    th = r.norm(dim=-1)[..., None, None]
    small = th < _SMALL
    ts = torch.where(small, torch.ones_like(th), th)
    c = torch.where(
        small,
        1.0 / 12 + th * th / 720,
        1 / (ts * ts) - (1 + torch.cos(ts)) / (2 * ts * torch.sin(ts)),
    )
    K = _hat(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye - 0.5 * K + c * (K @ K)


# -- the sphere S^m ---------------------------------------------------------------------------
def tangent_basis(base: torch.Tensor) -> torch.Tensor:
    """An orthonormal basis of the tangent space of ``S^m`` at ``base``: ``(m+1,) -> (m+1, m)``.

    From the Householder reflection ``H`` that maps ``e_k`` to ``base`` (``k`` the axis of
    ``base``'s largest entry, for conditioning): the columns of ``H`` other than the ``k``-th.
    At the north pole ``e_{m+1}`` of ``S^2`` it is ``(e_1, e_2)``.
    """
    if base.ndim != 1 or base.shape[0] < 2:
        raise ShapeError(
            f"base: expected one point of shape (m + 1,), m >= 1, got shape {tuple(base.shape)}"
        )
    k = int(base.abs().argmax())
    e = torch.zeros_like(base)
    e[k] = 1.0
    u = e - base
    if float(u.norm()) < 1e-12:
        H = torch.eye(base.shape[0], dtype=base.dtype, device=base.device)
    else:
        u = u / u.norm()
        H = torch.eye(base.shape[0], dtype=base.dtype, device=base.device) - 2 * torch.outer(u, u)
    cols = [j for j in range(base.shape[0]) if j != k]
    return H[:, cols]


def sphere_log(base: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``log_b(p)``: the tangent vector at ``base`` ``(m+1,)`` towards ``p`` ``(..., m+1)``,
    of length the geodesic distance ``arccos(b·p) ∈ [0, π]``; ``(..., m+1)`` (ambient).
    At the antipode ``-b`` (the cut locus) it returns 0 (no direction is preferred)."""
    c = (p * base).sum(-1, keepdim=True)
    w = p - c * base
    s = w.norm(dim=-1, keepdim=True)
    th = torch.atan2(s, c)
    small = s < _SMALL
    s_safe = torch.where(small, torch.ones_like(s), s)
    # th / s, and its series (1 - s^2 / (3 c^2)) / c for c ~ 1; 0 at the antipode
    c_safe = torch.where(small & (c > 0), c, torch.ones_like(c))
    factor = torch.where(
        small,
        torch.where(c > 0, (1 - s * s / (3 * c_safe * c_safe)) / c_safe, torch.zeros_like(c)),
        th / s_safe,
    )
    return factor * w


def sphere_exp(base: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``exp_b(v) = cos|v| b + sin|v| v/|v|`` for tangent vectors ``v`` ``(..., m+1)`` at ``base``."""
    th = v.norm(dim=-1, keepdim=True)
    small = th < _SMALL
    ts = torch.where(small, torch.ones_like(th), th)
    sinc = torch.where(small, 1 - th * th / 6, torch.sin(ts) / ts)
    return torch.cos(th) * base + sinc * v


def sphere_velocity(base: torch.Tensor, v: torch.Tensor, vdot: torch.Tensor) -> torch.Tensor:
    """The differential of ``exp_b`` at ``v`` applied to ``vdot`` (tangent vectors at ``base``,
    ambient ``(..., m+1)``): the velocity ``d/dt exp_b(v(t))`` on the sphere.

    With ``θ = |v|``, ``a = v/θ``: ``-sin θ (a·v̇) b + cos θ (a·v̇) a + (sin θ / θ)(v̇ - (a·v̇) a)``.
    """
    th = v.norm(dim=-1, keepdim=True)
    small = th < _SMALL
    ts = torch.where(small, torch.ones_like(th), th)
    sinc = torch.where(small, 1 - th * th / 6, torch.sin(ts) / ts)
    # for small θ: a·v̇ a terms combine as (cos θ - sinc θ)(v·v̇)/θ² v -> -(1/3)(v·v̇) v
    dot = (v * vdot).sum(-1, keepdim=True)  # θ (a·v̇)
    coeff = torch.where(small, -1.0 / 3 + th * th / 30, (torch.cos(ts) - sinc) / (ts * ts))
    return -sinc * dot * base + sinc * vdot + coeff * dot * v


def geodesic_distance(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The angle between points of ``S^m``, ``(..., m+1), (..., m+1) -> (...)``, accurate at 0."""
    return 2 * torch.atan2((p - q).norm(dim=-1), (p + q).norm(dim=-1))


def check_sphere_points(
    p, name: str, dim: int | None = None, *, tol: float = UNIT_TOLERANCE
) -> torch.Tensor:
    """Validated points of ``S^m`` (renormalised), ``(..., m+1)``; ``dim = m + 1`` if given."""
    t = as_tensor(p, name, dtype=torch.float64 if not torch.is_tensor(p) else None)
    if t.ndim < 1 or t.shape[-1] < 2 or (dim is not None and t.shape[-1] != dim):
        want = "(..., m + 1), m >= 1" if dim is None else f"(..., {dim})"
        raise ShapeError(
            f"{name}: expected points of the sphere of shape {want}, got shape {tuple(t.shape)}"
        )
    check_finite(t, name)
    return _check_unit(t, name, tol)
