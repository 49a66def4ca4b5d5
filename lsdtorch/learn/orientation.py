"""Learning orientation (``SO(3)``), sphere (``S^m``) and pose (``R^3 × S^3``) policies.

The recordings are taken to the tangent space at the goal by the logarithmic map
(:mod:`lsdtorch.models.rotations`), where they are ordinary :class:`Demonstrations`
(radians, goal at the origin); :func:`~lsdtorch.fit` learns the tangent policy there with
its two stages, refinement and verification, unchanged; the result is wrapped in an
:class:`~lsdtorch.models.orientation.OrientationPolicy` / ``SpherePolicy`` and its
certified angle computed (:func:`~lsdtorch.check.orientation.certify_angle`).

Intake (:func:`orientation_demonstrations`): quaternions in a stated order (``"wxyz"``
or ``"xyzw"``), rotation matrices (``"matrix"``) or rotation vectors (``"rotvec"``);
sign flips along a quaternion recording are repaired (the tangent coordinates do not
depend on the sign, the goal's mean does); non-unit (beyond
:data:`~lsdtorch.models.rotations.UNIT_TOLERANCE`), NaN and wrongly shaped input raise
:class:`~lsdtorch.exceptions.DataError` / ``ShapeError`` naming the recording.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass

import torch

from .._validation import as_tensor, check_positive
from ..check.orientation import CutCertificate, certify_angle
from ..datasets import Demonstrations
from ..datasets._demonstrations import _as_list
from ..exceptions import ConfigError, DataError, ShapeError
from ..models.orientation import OrientationPolicy, PosePolicy, SpherePolicy
from ..models.rotations import (
    ORDERS,
    as_quaternions,
    check_sphere_points,
    continuous_quaternions,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_exp,
    quaternion_log,
    quaternion_multiply,
    sphere_log,
    tangent_basis,
)
from .config import FitConfig
from .fit import FitResult, fit

__all__ = [
    "CUT_MARGIN",
    "FORMS",
    "OrientationData",
    "OrientationFit",
    "PoseFit",
    "fit_orientation",
    "fit_pose",
    "fit_sphere",
    "orientation_demonstrations",
    "sphere_demonstrations",
]

#: The forms :func:`orientation_demonstrations` reads.
FORMS = (*ORDERS, "matrix", "rotvec")

#: Demonstrations must stay this far (radians) inside the cut locus ``|u| = π``, where
#: the tangent coordinates jump.
CUT_MARGIN = 1e-3


def _to_quaternions(value, name: str, form: str) -> torch.Tensor:
    if form in ORDERS:
        return as_quaternions(value, name, order=form)
    t = as_tensor(value, name, dtype=torch.float64)
    if form == "matrix":
        return matrix_to_quaternion(t, name)
    if t.ndim < 1 or t.shape[-1] != 3:
        raise ShapeError(
            f"{name}: expected rotation vectors of shape (..., 3), got shape {tuple(t.shape)}"
        )
    from .._validation import check_finite

    check_finite(t, name)
    return quaternion_exp(t)


@dataclass
class OrientationData:
    """Orientation recordings taken to the tangent space at the goal.

    Attributes
    ----------
    demos : Demonstrations
        Tangent coordinates (radians; rotation vectors ``r = log(q ⊗ goal^{-1})`` for
        ``SO(3)``, ``u = E^T log_{p*}(p)`` for a sphere), goal at the origin.
    goal : torch.Tensor
        The goal: a quaternion ``(4,)`` (w-first) or a sphere point ``(m + 1,)``.
    states : list of torch.Tensor
        The recordings on the manifold, ``(n_steps, 4)`` quaternions with sign flips
        repaired, or ``(n_steps, m + 1)`` points.
    flips : int
        Sign flips repaired (quaternions).
    max_angle : float
        The largest angle of a recorded state from the goal (radians).
    basis : torch.Tensor or None
        ``E`` of a sphere.
    """

    demos: Demonstrations
    goal: torch.Tensor
    states: list[torch.Tensor]
    flips: int
    max_angle: float
    basis: torch.Tensor | None = None

    @property
    def horizon(self) -> float:
        """The longest demonstration's duration."""
        return float(max(float(t[-1]) for t in self.demos.times))


def _check_cut(angles: list[torch.Tensor], what: str) -> float:
    worst = max(float(a.max()) for a in angles)
    if worst > math.pi - CUT_MARGIN:
        k = max(range(len(angles)), key=lambda i: float(angles[i].max()))
        raise DataError(
            f"{what}[{k}]: expected every recorded state within π - {CUT_MARGIN:g} rad of the goal "
            f"(the tangent coordinates at the goal jump at π, the cut locus), got "
            f"{math.degrees(worst):.3f}°"
        )
    return worst


def orientation_demonstrations(
    orientations, *, form: str, dt=None, times=None, goal=None, **demo_kwargs
) -> OrientationData:
    """Orientation recordings as tangent-space :class:`Demonstrations` at the goal.

    Parameters
    ----------
    orientations : list of array, or array (n_demos, n_steps, ...)
        Per recording ``(n_steps, 4)`` quaternions, ``(n_steps, 3, 3)`` rotation matrices
        or ``(n_steps, 3)`` rotation vectors, as ``form`` says.
    form : {"wxyz", "xyzw", "matrix", "rotvec"}
        Required: quaternion order (w-first or x-first), or another form.
    dt, times
        As for :class:`Demonstrations`.
    goal : array-like, optional
        The goal orientation in the same ``form``.  Default: the normalised mean of the
        recordings' end quaternions (signs aligned to the first).
    **demo_kwargs
        Passed to :class:`Demonstrations` (``goal_tol``, ``shift_to_goal``, ``smooth``).
    """
    if form not in FORMS:
        raise ConfigError(f"form: expected one of {list(FORMS)}, got {form!r}")
    if isinstance(orientations, torch.Tensor) or hasattr(orientations, "__array__"):
        arr = as_tensor(orientations, "orientations", dtype=torch.float64)
        rank = 4 if form == "matrix" else 3
        if arr.ndim != rank:
            raise ShapeError(
                f"orientations: expected shape (n_demos, n_steps, {'3, 3' if form == 'matrix' else 4 if form in ORDERS else 3}) "
                f"or a list of recordings, got shape {tuple(arr.shape)}"
            )
        recs = list(arr.unbind(0))
    elif isinstance(orientations, list | tuple) and orientations:
        recs = list(orientations)
    else:
        raise DataError(
            f"orientations: expected a list of recordings or an array, got {type(orientations).__name__}"
        )
    quats, flips = [], 0
    for k, rec in enumerate(recs):
        q = _to_quaternions(rec, f"orientations[{k}]", form)
        if q.ndim != 2:
            raise ShapeError(
                f"orientations[{k}]: expected one recording (n_steps, ...) per entry, got quaternions of shape {tuple(q.shape)}"
            )
        flips += int(((q[1:] * q[:-1]).sum(-1) < 0).sum())
        quats.append(continuous_quaternions(q))
    if goal is None:
        ends = torch.stack([q[-1] for q in quats])
        ends = torch.where((ends @ ends[0] < 0)[:, None], -ends, ends)
        g = ends.mean(0)
        g = g / g.norm()
    else:
        g = _to_quaternions(goal, "goal", form).reshape(-1)
        if g.shape != (4,):
            raise ShapeError(f"goal: expected one orientation, got {tuple(g.shape)} values")
    g = torch.where(g[0] < 0, -g, g)
    angles = [quaternion_angle(q, g) for q in quats]
    worst = _check_cut(angles, "orientations")
    tangent = [quaternion_log(quaternion_multiply(q, quaternion_conjugate(g))) for q in quats]
    demos = Demonstrations(
        tangent, dt=dt, times=times, goal=torch.zeros(3, dtype=torch.float64), **demo_kwargs
    )
    return OrientationData(demos, g, quats, flips, worst)


def sphere_demonstrations(
    points, *, dt=None, times=None, goal=None, basis=None, **demo_kwargs
) -> OrientationData:
    """Recordings on ``S^m`` (``(n_steps, m + 1)`` unit vectors each) as tangent-space
    :class:`Demonstrations` at the goal (default: the normalised mean of the end points)
    in the basis ``E`` (default :func:`~lsdtorch.models.rotations.tangent_basis`)."""
    pts = _as_list(points, "points")
    if not pts:
        raise DataError("points: expected at least one recording, got none")
    dim = pts[0].shape[-1] if pts[0].ndim == 2 else None
    recs = []
    for k, p in enumerate(pts):
        if p.ndim != 2:
            raise ShapeError(
                f"points[{k}]: expected shape (n_steps, m + 1), got shape {tuple(p.shape)}"
            )
        recs.append(check_sphere_points(p, f"points[{k}]", dim))
    if goal is None:
        g = torch.stack([p[-1] for p in recs]).mean(0)
        g = g / g.norm()
    else:
        g = check_sphere_points(as_tensor(goal, "goal", dtype=torch.float64), "goal", dim).reshape(
            -1
        )
    E = tangent_basis(g) if basis is None else as_tensor(basis, "basis", dtype=torch.float64)
    angles = [torch.arccos((p @ g).clamp(-1, 1)) for p in recs]
    worst = _check_cut(angles, "points")
    tangent = [sphere_log(g, p) @ E for p in recs]
    m = g.shape[0] - 1
    demos = Demonstrations(
        tangent, dt=dt, times=times, goal=torch.zeros(m, dtype=torch.float64), **demo_kwargs
    )
    return OrientationData(demos, g, recs, 0, worst, E)


@dataclass
class OrientationFit:
    """What :func:`fit_orientation` / :func:`fit_sphere` return.

    Attributes
    ----------
    policy : OrientationPolicy or SpherePolicy
        ``policy.certified_angle`` set to ``certificate.angle``.
    fit : FitResult
        The tangent fit (its ``verification`` certifies the tangent flow on ``R^n``).
    certificate : CutCertificate
    data : OrientationData
    seconds : float
        Learning (the tangent fit's learning and the certified angle), without the
        tangent verification (``fit.verify_seconds``).
    """

    policy: OrientationPolicy | SpherePolicy
    fit: FitResult
    certificate: CutCertificate
    data: OrientationData
    seconds: float

    @property
    def verified(self) -> bool:
        """The tangent fit is verified and some angle round the goal is certified."""
        return self.fit.verified and self.certificate.angle > 0

    def summary(self) -> str:
        return (
            f"{self.fit.summary()}\ncertified angle: {self.certificate.degrees:.2f}° (demonstrations "
            f"reach {math.degrees(self.data.max_angle):.2f}°; {self.data.flips} sign flips repaired)"
        )


def _fit_tangent(data: OrientationData, config, overrides) -> tuple[FitResult, float]:
    t0 = time.perf_counter()
    result = fit(data.demos, config, **overrides)
    return result, time.perf_counter() - t0 - result.verify_seconds


def fit_orientation(
    orientations,
    *,
    form: str,
    dt=None,
    times=None,
    goal=None,
    config: FitConfig | None = None,
    **overrides,
) -> OrientationFit:
    """Learn a stable orientation policy (``SO(3)``) from recordings.

    ``orientations``, ``form``, ``dt``, ``times`` and ``goal`` as for
    :func:`orientation_demonstrations` (or pass its :class:`OrientationData` as
    ``orientations``; ``form`` is then unused); ``config`` and keyword
    ``overrides`` as for :func:`~lsdtorch.fit`.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models.rotations import quaternion_exp
    >>> t = torch.linspace(0, 1, 200, dtype=torch.float64)[:, None]
    >>> r = (1 - t) ** 2 * torch.tensor([1.0, -0.5, 0.3], dtype=torch.float64)
    >>> result = fit_orientation([quaternion_exp(r)], form="wxyz", dt=float(t[1]), verbose=False)  # doctest: +SKIP
    >>> result.certificate.degrees > 60  # doctest: +SKIP
    True
    """
    t0 = time.perf_counter()
    if isinstance(orientations, OrientationData):
        data = orientations
    else:
        data = orientation_demonstrations(orientations, form=form, dt=dt, times=times, goal=goal)
    result, _ = _fit_tangent(data, config, overrides)
    policy = OrientationPolicy(result.policy, data.goal, order="wxyz")
    cert = certify_angle(policy)
    policy.certified_angle = cert.angle
    policy.horizon = data.horizon
    seconds = time.perf_counter() - t0 - result.verify_seconds
    return OrientationFit(policy, result, cert, data, seconds)


def fit_sphere(
    points,
    *,
    dt=None,
    times=None,
    goal=None,
    basis=None,
    config: FitConfig | None = None,
    **overrides,
) -> OrientationFit:
    """Learn a stable policy on ``S^m`` from recordings (``(n_steps, m + 1)`` unit vectors,
    or an :class:`OrientationData` from :func:`sphere_demonstrations`); see :func:`fit_orientation`."""
    t0 = time.perf_counter()
    if isinstance(points, OrientationData):
        data = points
    else:
        data = sphere_demonstrations(points, dt=dt, times=times, goal=goal, basis=basis)
    result, _ = _fit_tangent(data, config, overrides)
    policy = SpherePolicy(result.policy, data.goal, data.basis)
    cert = certify_angle(policy)
    policy.certified_angle = cert.angle
    policy.horizon = data.horizon
    seconds = time.perf_counter() - t0 - result.verify_seconds
    return OrientationFit(policy, result, cert, data, seconds)


@dataclass
class PoseFit:
    """What :func:`fit_pose` returns.

    Attributes
    ----------
    policy : PosePolicy
    position : FitResult
    orientation : OrientationFit
    arrival_position, arrival_orientation : list of float
        Per demonstration, the arrival time of the fitted position policy (within
        ``position_tol``) and of the orientation policy (within ``orientation_tol``),
        from the demonstration's start, before the time scaling.
    orientation_scale : float
        ``median(arrival_orientation / arrival_position)``, clipped to [1/4, 4]; the
        orientation field is multiplied by it, so the arrival-time difference becomes
        ``arrival_orientation / scale - arrival_position``.
    seconds : float
        Learning of both and the scaling (without the verifications).
    """

    policy: PosePolicy
    position: FitResult
    orientation: OrientationFit
    arrival_position: list[float]
    arrival_orientation: list[float]
    orientation_scale: float
    seconds: float

    def lag(self, scaled: bool = True) -> list[float]:
        """Per demonstration, orientation arrival minus position arrival (data time)."""
        s = self.orientation_scale if scaled else 1.0
        return [
            to / s - tp
            for tp, to in zip(self.arrival_position, self.arrival_orientation, strict=True)
        ]

    @property
    def verified(self) -> bool:
        return self.position.verified and self.orientation.verified


@torch.no_grad()
def _arrival(step, x0: torch.Tensor, dist, tol: float, dt: float, max_steps: int) -> float:
    x = x0[None]
    for k in range(1, max_steps + 1):
        x = step(x, dt)
        if float(dist(x)[0]) < tol:
            return k * dt
    return math.inf


def fit_pose(
    positions,
    orientations,
    *,
    form: str,
    dt=None,
    times=None,
    position_tol: float | None = None,
    orientation_tol: float = math.pi / 180,
    config: FitConfig | None = None,
    orientation_config: FitConfig | None = None,
    **overrides,
) -> PoseFit:
    """Learn position and orientation (``R^3 × S^3``) from the same recordings, product form.

    ``positions``: ``(n_steps, 3)`` per recording (data units); ``orientations`` as for
    :func:`orientation_demonstrations`, sample by sample with ``positions``.  The two
    policies are fitted apart (``config`` for the position, ``orientation_config`` for
    the orientation, default ``config``); the orientation's time scaling is then set from
    the arrival times (within ``position_tol``, default 1% of the data scale, and within
    ``orientation_tol``, default 1°) from every demonstration's start (:class:`PoseFit`).
    """
    t0 = time.perf_counter()
    check_positive(orientation_tol, "orientation_tol")
    demos = Demonstrations(positions, dt=dt, times=times)
    if demos.n != 3:
        raise ShapeError(f"positions: expected 3-D positions (n_steps, 3), got n={demos.n}")
    pos = fit(demos, config, **overrides)
    ori = fit_orientation(
        orientations,
        form=form,
        dt=dt,
        times=times,
        config=orientation_config or config,
        **overrides,
    )
    if ori.data.demos.n_demos != demos.n_demos:
        raise ShapeError(
            f"orientations: expected {demos.n_demos} recordings like positions, got {ori.data.demos.n_demos}"
        )
    scale_len = max(float(p.norm(dim=-1).max()) for p in demos.positions)
    ptol = 0.01 * scale_len if position_tol is None else float(position_tol)
    check_positive(ptol, "position_tol")
    step = float(torch.cat(demos.dts()).median())
    horizon = float(max(float(t[-1]) for t in demos.times))
    max_steps = int(math.ceil(5 * horizon / step))
    pp, op = pos.policy, ori.policy
    assert isinstance(op, OrientationPolicy)  # fit_orientation's
    tp, to = [], []
    for k in range(demos.n_demos):
        p0 = demos.demonstration(k)[0]
        tp.append(
            _arrival(
                lambda x, h: x + h / 6 * _rk4(pp, x, h),
                p0,
                lambda x: (x - pp.goal).norm(dim=-1),
                ptol,
                step,
                max_steps,
            )
        )
        q0 = ori.data.states[k][0]
        to.append(_arrival(op.step, q0, op.angle, orientation_tol, step, max_steps))
    ratios = [
        b / a
        for a, b in zip(tp, to, strict=True)
        if math.isfinite(a) and math.isfinite(b) and a > 0
    ]
    scale = min(4.0, max(0.25, statistics.median(ratios))) if ratios else 1.0
    policy = PosePolicy(pp, op, orientation_scale=scale)
    seconds = time.perf_counter() - t0 - pos.verify_seconds - ori.fit.verify_seconds
    return PoseFit(policy, pos, ori, tp, to, scale, seconds)


def _rk4(policy, x, h):
    k1 = policy(x)
    k2 = policy(x + 0.5 * h * k1)
    k3 = policy(x + 0.5 * h * k2)
    k4 = policy(x + h * k3)
    return k1 + 2 * k2 + 2 * k3 + k4
