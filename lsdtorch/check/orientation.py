"""The certificate of a policy on ``SO(3)`` or ``S^m``: the angle within which every start reaches the goal.

A manifold policy (:class:`~lsdtorch.models.orientation.OrientationPolicy`,
:class:`~lsdtorch.models.orientation.SpherePolicy`) runs a tangent :class:`StablePolicy`
``u̇ = f(u)`` at the goal.  :func:`~lsdtorch.verify_policy` certifies that flow on all of
``R^n``; on the manifold it is the motion only while ``|u| < π`` (beyond, the log map of
the state is another tangent point: the cut locus ``|u| = π`` is where it jumps).  No
continuous field on a compact manifold attracts every state to one goal, so what is
certified is a ball of angles:

:func:`certify_angle` bounds ``c = min_{|u| = π} V`` from below and ``V`` on balls
``|u| <= θ`` from above, on a grid of cells over ``[-π, π]^n`` (each cell's value and
gradient at its centre and a bound of ``|Hess V|`` over it,
:meth:`~lsdtorch.models.Energy.hessian_bound`: ``V(c) ± |grad V(c)| d + |Hess V| d² / 2``
with ``d`` the half diagonal), and returns the largest ``θ_c`` whose open ball lies in
``{V < c}``.  That ball is connected and holds the goal, so it lies in the sublevel set's
component round the goal, which excludes the sphere ``|u| = π``; ``V`` decreases along
the flow, so no trajectory from it reaches the cut locus, and every one converges (the
tangent certificate).  Every orientation within ``θ_c`` of the goal reaches the goal.

:func:`verify_orientation` adds independent rollouts *on the manifold*: random starts
uniform on ``SO(3)`` (unit quaternions) or ``S^m`` within the stated angle, integrated
from the policy's output alone (``q̇ = ½ (0, ω) ⊗ q`` for the angular velocity ``ω``, or
``ṗ``; error-controlled Dormand-Prince steps in the ambient space, as
:func:`~lsdtorch.verify_policy`'s rollouts), arrival within ``tol`` (default 1°).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field

import torch
from torch import nn

from .._validation import check_choice, check_positive
from ..exceptions import ConfigError
from ..models import fast
from ..models.orientation import OrientationPolicy, SpherePolicy
from ..models.policy import fit_record
from ..models.rotations import quaternion_multiply
from .rollout import converge
from .verify import VerificationReport, verify_policy

__all__ = [
    "CutCertificate",
    "OrientationReport",
    "certify_angle",
    "random_starts",
    "sphere_converge",
    "verify_orientation",
]

#: Cells per axis of :func:`certify_angle`'s grid over ``[-π, π]^n`` (by dimension).
CELLS_PER_AXIS = {1: 4096, 2: 512, 3: 96}

#: The default arrival tolerance of :func:`verify_orientation`: one degree.
ONE_DEGREE = math.pi / 180

#: :func:`verify_orientation`'s rollouts run this many times the longest demonstration
#: (as :func:`~lsdtorch.verify_policy`'s); arrivals within :data:`BUDGET` times it are
#: counted apart (the benchmark's target).
MAX_TIME_FACTOR = 20
BUDGET = 3


@dataclass
class CutCertificate:
    """What :func:`certify_angle` proved.

    Attributes
    ----------
    angle : float
        ``θ_c`` (radians): every state within this angle of the goal lies in the sublevel
        set ``{V < level}``, which excludes the cut locus; 0 when nothing is certified.
    level : float
        A lower bound of ``min V`` over the cut locus ``|u| = π``.
    cells : int
        Cells evaluated.
    seconds : float
    """

    angle: float
    level: float
    cells: int
    seconds: float

    @property
    def degrees(self) -> float:
        return math.degrees(self.angle)


def _tangent(policy):
    if isinstance(policy, OrientationPolicy | SpherePolicy):
        return policy.tangent
    raise ConfigError(
        f"policy: expected an OrientationPolicy or SpherePolicy, got {type(policy).__name__}"
    )


@torch.no_grad()
def certify_angle(policy, cells_per_axis: int | None = None, chunk: int = 8192) -> CutCertificate:
    """The certified angle ``θ_c`` of a manifold policy (module docstring).

    The cells are refined where they decide something: a first grid of ``cells_per_axis /
    2^k`` cells per axis (``k`` up to :data:`REFINEMENTS`), halved ``k`` times, only where
    a bound is in doubt -- on the cut locus the cells whose lower bound is below the least
    value of ``V`` found on it, inside the cells whose upper bound reaches the level.  The
    result is at least as strong as the uniform grid of ``cells_per_axis`` per axis (the
    same finest cells wherever the uniform grid's bounds would be read; elsewhere coarser
    cells already prove more), for a fraction of the cells.

    Parameters
    ----------
    policy : OrientationPolicy or SpherePolicy
    cells_per_axis : int, optional
        The finest cells per axis; default :data:`CELLS_PER_AXIS` for the tangent
        dimension (finer: a tighter bound).
    chunk : int
        States per energy evaluation.
    """
    tangent = _tangent(policy)
    m = cells_per_axis or CELLS_PER_AXIS.get(tangent.n, 32)
    check_positive(m, "cells_per_axis", integer=True)
    levels = 0
    while levels < REFINEMENTS and m % 2 ** (levels + 1) == 0 and m >> (levels + 1) >= 4:
        levels += 1
    return _certify(policy, m, levels, chunk)


#: The most halvings of :func:`certify_angle`'s first cells.
REFINEMENTS = 5


def _certify(policy, m: int, levels: int, chunk: int) -> CutCertificate:
    """:func:`certify_angle` on cells of ``2π / m`` radians, from a first grid ``2^levels``
    times coarser (``levels = 0``: the uniform grid)."""
    t0 = time.perf_counter()
    tangent = _tangent(policy)
    n, frame, energy = tangent.n, tangent.frame, tangent.energy_model
    dtype, L = torch.float64, float(frame.length)
    evaluated = 0

    def bounds(c: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper bounds of ``V`` over the cells of centres ``c`` and side ``h``:
        value, gradient and a bound of ``|Hess V|`` over the cell's ball."""
        nonlocal evaluated
        evaluated += len(c)
        d = 0.5 * h * math.sqrt(n)  # half diagonal, radians
        lows, highs = [], []
        for part in c.split(chunk):
            z = frame.to_canonical(part.to(frame.origin))
            value, grad, _ = energy.derivatives(z)
            H = energy.hessian_bound(z.to(dtype), d / L)  # over the cell's ball, canonical
            spread = grad.to(dtype).norm(dim=-1) / L * d + 0.5 * H / L**2 * d * d
            lows.append(value.to(dtype) - spread)
            highs.append(value.to(dtype) + spread)
        return torch.cat(lows), torch.cat(highs)

    def halves(c: torch.Tensor, h: float) -> torch.Tensor:
        """The ``2^n`` cells of side ``h / 2`` of each cell."""
        signs = torch.cartesian_prod(*([torch.tensor([-1.0, 1.0], dtype=dtype)] * n))
        return (c[:, None, :] + 0.25 * h * signs.reshape(-1, n)[None]).reshape(-1, n)

    h0 = 2 * math.pi / (m >> levels)
    axis = -math.pi + h0 * (torch.arange(m >> levels, dtype=dtype) + 0.5)
    first = torch.cartesian_prod(*([axis] * n)).reshape(-1, n)

    def on_shell(c: torch.Tensor, h: float) -> torch.Tensor:
        return c[(c.norm(dim=-1) - math.pi).abs() <= 0.5 * h * math.sqrt(n)]

    # the level: a lower bound of V over the cut locus |u| = π, by cells meeting it
    cells, h = on_shell(first, h0), h0
    shell_points = cells / cells.norm(dim=-1, keepdim=True) * math.pi
    least = float(energy(frame.to_canonical(shell_points.to(frame.origin))).min())
    cover = []
    for k in range(levels + 1):
        low, _ = bounds(cells, h)
        doubt = low < least if k < levels else torch.ones_like(low, dtype=torch.bool)
        cover.append(low[~doubt] if k < levels else low)
        if k < levels:
            cells, h = on_shell(halves(cells[doubt], h), h / 2), h / 2
    level = float(torch.cat(cover).min())
    # the angle: the nearest radius of a cell where V may reach the level
    cells, h = first[first.norm(dim=-1) - 0.5 * h0 * math.sqrt(n) < math.pi], h0
    angle = math.pi
    for k in range(levels + 1):
        _, high = bounds(cells, h)
        bad = cells[high >= level]
        inner = (bad.norm(dim=-1) - 0.5 * h * math.sqrt(n)).clamp_min(0)
        if k == levels:
            angle = min(float(inner.min()), math.pi) if len(bad) else math.pi
        else:
            cells, h = halves(bad[inner < math.pi], h), h / 2
            cells = cells[cells.norm(dim=-1) - 0.5 * h * math.sqrt(n) < math.pi]
    return CutCertificate(angle, level, evaluated, time.perf_counter() - t0)


def random_starts(policy, count: int, max_angle: float, seed: int = 0) -> torch.Tensor:
    """``count`` states uniform on ``SO(3)`` (unit quaternions, w-first) or ``S^m``, within
    ``max_angle`` (radians) of the policy's goal (rejection sampling): ``(count, dim)``."""
    _tangent(policy)
    check_positive(count, "count", integer=True)
    if not 0 < max_angle <= math.pi:
        raise ConfigError(f"max_angle: expected an angle in (0, π], got {max_angle!r}")
    gen = torch.Generator().manual_seed(seed)
    dim = policy.dim
    out, have = [], 0
    while have < count:
        x = torch.randn(4 * count + 64, dim, generator=gen, dtype=torch.float64)
        x = x / x.norm(dim=-1, keepdim=True)
        if isinstance(policy, OrientationPolicy):  # uniform unit quaternions: uniform on SO(3)
            x = quaternion_multiply(x, policy.goal.to(x))
        keep = x[policy.angle(x) <= max_angle]
        out.append(keep)
        have += len(keep)
    return torch.cat(out)[:count].to(policy.goal)


def _ambient_velocity(policy, x: torch.Tensor) -> torch.Tensor:
    """``ṗ``, or ``q̇ = ½ (0, ω) ⊗ q / |q|`` (``ω`` world frame): a function of the
    direction of ``x`` alone, tangent to the sphere through ``x``."""
    v = policy(x)
    if isinstance(policy, OrientationPolicy):
        unit = x / x.norm(dim=-1, keepdim=True)
        return 0.5 * quaternion_multiply(torch.cat([torch.zeros_like(v[..., :1]), v], -1), unit)
    return v


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


class _Ambient(nn.Module):
    """A manifold policy's velocity in the ambient space (:func:`_ambient_velocity`), its
    tangent policy's batches through the compiled map where that is compiled
    (:func:`~lsdtorch.models.fast.rollout_map`: the same velocities to rounding)."""

    def __init__(self, policy):
        super().__init__()
        self.sphere = policy if isinstance(policy, SpherePolicy) else None
        tangent_map = fast.rollout_map(policy.tangent)
        self.compiled = tangent_map is not None
        if tangent_map is not None:  # a shallow copy reading the same buffers
            policy = copy.copy(policy)
            policy._modules = {**policy._modules, "tangent": tangent_map}
        self.policy = policy

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _ambient_velocity(self.policy, x)

    def dopri5(self, x, goal, *, project=None, **steps):
        """A sphere policy's rollouts row by row in the compiled kernel
        (:func:`lsdtorch.models.fast.dopri5`, renormalised after every step as ``project``
        asks); ``None`` (the batched loop runs) for quaternions or without the kernel."""
        if self.sphere is None or not self.compiled or project is not _unit:
            return None
        return fast.dopri5(self.sphere.tangent, x, goal, basis=self.sphere.basis, **steps)


#: :func:`sphere_converge`'s integrators.
SPHERE_METHODS = ("dopri5", "rk4")


@torch.no_grad()
def sphere_converge(
    policy,
    x0: torch.Tensor,
    *,
    dt: float,
    max_time: float,
    tol: float = ONE_DEGREE,
    method: str = "dopri5",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rollouts on the manifold from the policy's output alone, until within ``tol``.

    Integrated in the ambient space (quaternions: ``q̇ = ½ (0, ω) ⊗ q``, which keeps
    ``|q|``, as ``ṗ`` tangent to the sphere keeps ``|p|``), each state stopped on arrival:

    - ``"dopri5"`` (default): :func:`~lsdtorch.check.converge`'s error-controlled
      Dormand-Prince steps (from ``dt``, between ``dt / 64`` and ``16 dt``), arrival when
      the chord to the goal is below the chord of ``tol`` (``|q - q*| = 2 sin(θ / 4)`` for
      a rotation by ``θ``, starts taken in the goal's hemisphere; ``|p - p*| = 2 sin(θ /
      2)`` on ``S^m``), placed inside the arriving step; renormalised after every step;
    - ``"rk4"``: RK4 at the fixed step ``dt``, renormalised after every step, checked
      every step.

    Returns
    -------
    final_angle : torch.Tensor, shape (B,)
        Angle to the goal at arrival or at ``max_time`` (radians; NaN where the rollout
        stopped being finite).
    arrival : torch.Tensor, shape (B,)
        Arrival time (``inf``: never).
    """
    check_choice(method, "method", SPHERE_METHODS)
    _tangent(policy)
    x = x0 / x0.norm(dim=-1, keepdim=True)
    if method == "dopri5":
        quaternions = isinstance(policy, OrientationPolicy)
        goal = policy.goal.to(x)
        if quaternions:  # q and -q are one rotation: the copy on the goal's side
            x = torch.where((x @ goal)[:, None] < 0, -x, x)
        chord = 2 * math.sin(tol / 4 if quaternions else tol / 2)
        final, arrival, finite = converge(
            _Ambient(policy),
            x,
            goal,
            dt=dt,
            max_time=max_time,
            tol=chord,
            method="dopri5",
            project=_unit,  # renormalised after every step
        )
        angle = policy.angle(final)
        return torch.where(finite, angle, torch.full_like(angle, math.nan)), arrival
    final = policy.angle(x).clone()
    arrival = torch.full((x.shape[0],), math.inf, dtype=torch.float64)
    arrival[final < tol] = 0.0
    active = torch.nonzero(final >= tol)[:, 0]
    xa = x[active]
    steps = int(math.ceil(max_time / dt))
    for k in range(1, steps + 1):
        if len(active) == 0:
            break
        k1 = _ambient_velocity(policy, xa)
        k2 = _ambient_velocity(policy, xa + 0.5 * dt * k1)
        k3 = _ambient_velocity(policy, xa + 0.5 * dt * k2)
        k4 = _ambient_velocity(policy, xa + dt * k3)
        xa = xa + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xa = xa / xa.norm(dim=-1, keepdim=True)
        ang = policy.angle(xa)
        final[active] = ang.to(final)
        done = (ang < tol) | ~torch.isfinite(ang)
        arrival[active[done & (ang < tol)]] = k * dt
        active, xa = active[~done], xa[~done]
    return final, arrival


@dataclass
class OrientationReport:
    """What :func:`verify_orientation` found.

    Attributes
    ----------
    certificate : CutCertificate
        The certified angle ``θ_c``.
    max_angle : float
        The stated angle (radians) of the claim "every start within it reaches the goal".
    tangent : VerificationReport or None
        The tangent policy's verification (``None`` when not run here).
    starts, converged : int
        Random starts on the manifold within ``max_angle`` and how many came within ``tol``.
    tol : float
        Arrival angle (radians).
    worst_arrival, median_arrival : float
        Over the converged starts (data time).
    within_budget : int
        Starts that arrived within :data:`BUDGET` times ``horizon`` (all converged ones
        without a horizon).
    horizon : float
        The duration the arrival is measured in (the longest demonstration), or 0.
    worst_final_angle : float
        Largest angle to the goal at the end (radians).
    seconds : float
    """

    certificate: CutCertificate
    max_angle: float
    tangent: VerificationReport | None
    starts: int
    converged: int
    tol: float
    worst_arrival: float
    median_arrival: float
    horizon: float
    worst_final_angle: float
    within_budget: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def verified(self) -> bool:
        """The stated angle is certified, the tangent policy verified (when checked here),
        and every random start arrived."""
        return (
            self.certificate.angle >= self.max_angle
            and (self.tangent is None or self.tangent.verified)
            and self.converged == self.starts
        )

    def summary(self) -> str:
        lines = []
        if self.tangent is not None:
            lines.append(self.tangent.summary())
        lines.append(
            f"cut locus: V >= {self.certificate.level:.4g} on |u| = π; certified angle "
            f"{self.certificate.degrees:.2f}° ({self.certificate.cells} cells, "
            f"{self.certificate.seconds:.2f} s); stated {math.degrees(self.max_angle):.2f}°"
        )
        ratio = (
            f" = {self.worst_arrival / self.horizon:.2f}× the longest demonstration"
            if self.horizon
            else ""
        )
        lines.append(
            f"manifold rollouts: {self.converged}/{self.starts} within {math.degrees(self.tol):.2f}° "
            f"(uniform starts within {math.degrees(self.max_angle):.2f}°); arrival median "
            f"{self.median_arrival:.3g}, worst {self.worst_arrival:.3g}{ratio}"
            + (f"; {self.within_budget} within {BUDGET}× it" if self.horizon else "")
            + f"; worst final angle {math.degrees(self.worst_final_angle):.3g}°"
        )
        lines.extend(self.notes)
        return "\n".join(lines)


def verify_orientation(
    policy,
    *,
    max_angle: float | None = None,
    n_starts: int = 2000,
    seed: int = 0,
    tol: float = ONE_DEGREE,
    horizon: float | None = None,
    max_time: float | None = None,
    dt: float | None = None,
    tangent: bool | VerificationReport = True,
    cells_per_axis: int | None = None,
    certificate: CutCertificate | None = None,
    **verify_kwargs,
) -> OrientationReport:
    """The certificate of a manifold policy, with independent rollouts on the manifold.

    Parameters
    ----------
    policy : OrientationPolicy or SpherePolicy
    max_angle : float, optional
        The stated angle (radians, ``<= π``).  Default: the certified angle.
    n_starts : int
        Random starts, uniform on the manifold within ``max_angle``.
    tol : float
        Arrival angle, radians (default 1°).
    horizon : float, optional
        The longest demonstration's duration; rollouts run ``max_time`` (default
        :data:`MAX_TIME_FACTOR` ``* horizon``; give one of the two).
    dt : float, optional
        The rollouts' first step (:func:`sphere_converge`); default a two-hundredth of
        ``horizon`` (as :func:`~lsdtorch.verify_policy`'s rollouts), else the policy's
        ``dt``.
    tangent : bool or VerificationReport
        Run :func:`~lsdtorch.verify_policy` on the tangent policy (``True``, its
        ``verify_kwargs`` passed on), skip it (``False``), or a report already made (e.g.
        the fit's).
    certificate : CutCertificate, optional
        The certified angle already proved for this policy (the fit's,
        ``result.certificate``: the same cells, so the same bound); default: proved here
        (:func:`certify_angle` with ``cells_per_axis``).
    """
    t0 = time.perf_counter()
    tp = _tangent(policy)
    if certificate is not None and not isinstance(certificate, CutCertificate):
        raise ConfigError(
            f"certificate: expected a CutCertificate (e.g. the fit's result.certificate), "
            f"got {type(certificate).__name__}"
        )
    cert = certificate or certify_angle(policy, cells_per_axis)
    stated = cert.angle if max_angle is None else float(max_angle)
    if not 0 < stated <= math.pi:
        raise ConfigError(
            f"max_angle: expected an angle in (0, π] (the certified angle is {cert.angle:.4g}), got {stated!r}"
        )
    if max_time is None:
        if horizon is None:
            raise ConfigError(
                "max_time: expected max_time or horizon (the longest demonstration), got neither"
            )
        max_time = MAX_TIME_FACTOR * float(horizon)
    step = dt or (float(horizon) / 200 if horizon else tp.dt)
    if step is None:
        raise ConfigError(
            "dt: expected dt or horizon (the policy states no control period), got neither"
        )
    if isinstance(tangent, VerificationReport):
        tangent_report = tangent
    elif tangent:
        record = fit_record(tp)
        eps = record.grid_eps if record else float((tp.workspace[1] - tp.workspace[0]).max()) / 30
        verify_kwargs.setdefault("search", record.search if record else "auto")
        if horizon is not None:
            verify_kwargs.setdefault("horizon", float(horizon))
        tangent_report = verify_policy(tp, eps=eps, seed=seed, **verify_kwargs)
    else:
        tangent_report = None
    x0 = random_starts(policy, n_starts, stated, seed)
    final, arrival = sphere_converge(policy, x0, dt=step, max_time=max_time, tol=tol)
    ok = torch.isfinite(arrival)
    notes = []
    if cert.angle < stated:
        notes.append(
            f"the stated angle {math.degrees(stated):.2f}° exceeds the certified "
            f"{cert.degrees:.2f}°: starts beyond it are not covered by the certificate"
        )
    return OrientationReport(
        certificate=cert,
        max_angle=stated,
        tangent=tangent_report,
        starts=n_starts,
        converged=int(ok.sum()),
        tol=tol,
        worst_arrival=float(arrival[ok].max()) if ok.any() else math.inf,
        median_arrival=float(arrival[ok].median()) if ok.any() else math.inf,
        horizon=float(horizon or 0.0),
        worst_final_angle=float(final.max()),
        within_budget=int((arrival <= BUDGET * horizon).sum()) if horizon else int(ok.sum()),
        seconds=time.perf_counter() - t0,
        notes=notes,
    )
