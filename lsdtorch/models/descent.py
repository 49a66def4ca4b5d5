"""The runtime descent law: a base velocity made to descend the energy, at every state.

Given a goal-relative (canonical) state ``z``, a base velocity ``u`` and the energy's value
``V = V(z)`` and gradient ``g = grad V(z)``, :class:`DescentLaw` returns the velocity

1. **projection** onto the half-space ``g . v <= -m(z)`` (closed form, the identity where
   ``u`` already descends fast enough): ``v = u - max(0, g . u + m) / |g|^2 g``, with the
   margin ``m = |g| rho(z)`` and the speed ``rho`` asked along ``-g / |g|``

   .. math::

       \\rho = \\max\\big(\\sigma \\min(|g|, c),\\; s_0 \\min(1, |z| / r_0),\\;
                     \\min(\\gamma V / |g|,\\; s_\\gamma)\\big) :

   the fit's margin (``sigma``, ``descent_cap`` ``c``), a descent floor (``min_descent_speed``
   ``s_0``, ramping to 0 within ``min_descent_radius`` ``r_0`` of the goal) and a **rate**
   ``gamma`` (``dV/dt <= -gamma V`` wherever the speed it needs stays below ``s_gamma``:
   exponential arrival, with a bounded speed where ``|g|`` is small near saddles);
2. **escape** (paper Lemma 3.2): at a stationary point of ``V`` away from the goal
   (``|g| < stationary_tol``), ``escape_speed`` along the Hessian eigenvector of the
   smallest eigenvalue;
3. **speed bound** ``|v| <= max_speed`` that keeps the descent: the part of ``v`` across
   ``g`` is shortened first, the part along ``-g`` only down to ``max_speed``;
4. **discrete-time descent** at the control period ``dt``: Taylor's theorem with a bound
   ``M_3`` on the third derivative over the ball the step can reach gives
   ``V(z + h) <= V(z) + g . h + K |h|^2 / 2`` with ``K = ||Hess V(z)||_F + M_3 |h|_max / 3``
   (:meth:`~lsdtorch.models.Energy.hessian` at ``z``,
   :meth:`~lsdtorch.models.Energy.third_derivative_bound` over the ball of radius
   ``|h|_max = dt min(|v|, max_speed)``), so ``V(z + dt v) < V(z)`` whenever
   ``K dt |v|^2 / 2 < (1 - delta) |g . v|``; the part across ``g`` is shortened to make it
   so, then the part along ``-g`` (where even a pure descent step would overshoot).  The
   bound is local (the curvature at ``z``, not over a region), so it slows the flow only
   where a step of ``dt`` really could climb.  In eager mode the Hessian is not formed
   per call: a cell-wise bound of ``||Hess V||_F`` (:meth:`~lsdtorch.models.Energy.curvature_bound`,
   a table built once per energy) and the global third-derivative bound give a smaller
   speed limit first; only the rows where that limit could change the velocity (about 1%
   of workspace states) get the exact Hessian and the local bound, so the velocity is the
   local bound's everywhere (:meth:`_step_speed`).

Every piece is closed form and branch-free but the escape (a ``torch.cond`` under
``torch.compile`` / ``torch.export``); the result is differentiable in ``z`` and ``u``.
Every hyperparameter is a buffer, so ``state_dict()`` holds them (``inf``/``0`` mean "off").
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from .._validation import check_positive
from ..exceptions import ConfigError
from . import law_terms as terms
from .energy import Energy, _compiling, _tracing
from .law_terms import LawValues

__all__ = ["DescentLaw", "LawParameters"]


def _keep(z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor) -> torch.Tensor:
    return v.clone()


def _norm(x: torch.Tensor) -> torch.Tensor:
    """``|x|`` over the last axis, keepdim; in eager mode without overflow where ``x * x``
    would (far states): there the largest entry is factored out first."""
    r = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    if _tracing() or math.isfinite(r.sum().item()):  # (two operations; isfinite is four)
        return r
    m = x.abs().amax(-1, keepdim=True)
    scaled = m * torch.linalg.vector_norm(x / torch.where(m > 0, m, 1.0), dim=-1, keepdim=True)
    return torch.where(torch.isinf(r) & torch.isfinite(m), scaled, r)


def _off(value: float | None, off: float) -> float:
    return off if value is None else float(value)


#: The buffers' values that mean "off" (``None`` in :class:`LawParameters`).
_OFF = {
    "descent_cap": math.inf,
    "min_descent_speed": 0.0,
    "rate_speed": math.inf,
    "max_speed": math.inf,
    "dt": 0.0,
}


@dataclass(frozen=True)
class LawParameters:
    """The descent law's hyperparameters, in the policy's canonical frame: what
    :class:`DescentLaw` is built from, what :class:`~lsdtorch.StablePolicy` takes as
    ``law=`` and what :func:`~lsdtorch.stabilize` hands on from a fitted policy
    (``policy.law.hyperparameters()``).  ``None`` turns a bound off.  The fields are those of
    :class:`DescentLaw`'s docstring; every value is checked here.

    >>> p = LawParameters(sigma=0.1, min_descent_radius=0.1, max_speed=2.0)
    >>> DescentLaw(p).hyperparameters() == p
    True
    """

    sigma: float
    min_descent_radius: float
    goal_radius: float = 0.0
    descent_cap: float | None = None
    min_descent_speed: float | None = None
    rate: float = 0.0
    rate_speed: float | None = None
    max_speed: float | None = None
    dt: float | None = None
    escape_speed: float = 1.0
    stationary_tol: float = 1e-9

    def __post_init__(self) -> None:
        check_positive(self.sigma, "sigma")
        for name in ("descent_cap", "min_descent_speed", "rate_speed", "max_speed", "dt"):
            if getattr(self, name) is not None:
                check_positive(getattr(self, name), name)
        check_positive(self.min_descent_radius, "min_descent_radius")
        check_positive(self.rate, "rate", allow_zero=True)
        check_positive(self.escape_speed, "escape_speed")
        check_positive(self.stationary_tol, "stationary_tol")
        check_positive(self.goal_radius, "goal_radius", allow_zero=True)

    def replace(self, **changes) -> LawParameters:
        """A copy with ``changes`` (checked again)."""
        return dataclasses.replace(self, **changes)


class DescentLaw(nn.Module):
    """The velocity law of a stable policy, in the policy's canonical coordinates.

    Built from one :class:`LawParameters` (``DescentLaw(params)``) or from its fields as
    keywords (``DescentLaw(sigma=0.1, ...)``, the same); each is a float64 buffer of the
    same name, ``0`` or ``inf`` where a bound is off.

    Attributes
    ----------
    sigma : float
        Descent rate of the fit's margin, ``g . v <= -sigma |g| min(|g|, descent_cap)``.
    descent_cap : float, optional
        ``c``; default: no cap.
    min_descent_speed : float, optional
        ``s_0`` of the descent floor; default: off.
    min_descent_radius : float
        ``r_0`` (positive).
    rate : float
        ``gamma >= 0`` of ``dV/dt <= -gamma V``; 0: off.
    rate_speed : float, optional
        ``s_gamma``: the most speed along ``-g / |g|`` the rate may ask; default
        ``max_speed`` (no limit when that is unset too).
    max_speed : float, optional
        Bound on ``|v|``; default: none.
    dt : float, optional
        The control period for the discrete-time descent; default: none (continuous time only).
    escape_speed : float
        Speed of the Lemma 3.2 escape.
    stationary_tol : float
        ``|g|`` below which a state away from the goal counts as stationary.
    goal_radius : float
        States closer to the goal than this are never "stationary".

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models import Energy, GaussianRBF
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))  # ||z||^2
    >>> law = DescentLaw(sigma=0.1, min_descent_radius=0.1, goal_radius=1e-9)
    >>> z = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    >>> v = law(V, z, torch.tensor([[3.0, 1.0]], dtype=torch.float64))  # climbs V: corrected
    >>> bool((V.grad(z) * v).sum() <= -0.1 * 4.0 + 1e-12)
    True
    """

    sigma: torch.Tensor
    descent_cap: torch.Tensor
    min_descent_speed: torch.Tensor
    min_descent_radius: torch.Tensor
    rate: torch.Tensor
    rate_speed: torch.Tensor
    max_speed: torch.Tensor
    dt: torch.Tensor
    escape_speed: torch.Tensor
    stationary_tol: torch.Tensor
    goal_radius: torch.Tensor

    def __init__(self, parameters: LawParameters | None = None, /, **fields):
        super().__init__()
        if parameters is None:
            parameters = LawParameters(**fields)
        elif fields or not isinstance(parameters, LawParameters):
            raise ConfigError(
                "parameters: expected a LawParameters or the fields as keywords, got "
                f"{type(parameters).__name__}" + (" and keywords" if fields else "")
            )
        for name in self.PARAMETERS:  # a bound that is off: its _OFF value
            value = getattr(parameters, name)
            value = _off(value, _OFF[name]) if name in _OFF else float(value)
            self.register_buffer(name, torch.tensor(value, dtype=torch.float64))

    def hyperparameters(self) -> LawParameters:
        """The law's :class:`LawParameters`, read from its buffers (a bound that is off:
        ``None``); ``DescentLaw(law.hyperparameters())`` is the same law."""
        q: dict[str, float | None] = {k: float(getattr(self, k)) for k in self.PARAMETERS}
        for name, off in _OFF.items():
            if q[name] == off:
                q[name] = None
        return LawParameters(**q)  # type: ignore[arg-type]

    def extra_repr(self) -> str:
        parts = [f"sigma={float(self.sigma):.3g}"]
        for name in ("descent_cap", "min_descent_speed", "rate", "max_speed", "dt"):
            v = float(getattr(self, name))
            if v not in (0.0, math.inf):
                parts.append(f"{name}={v:.3g}")
        return ", ".join(parts)

    def step_curvature(self, energy: Energy, z: torch.Tensor, reach: torch.Tensor) -> torch.Tensor:
        """``K`` of the step bound at ``z``: ``V(z + h) <= V(z) + g . h + K |h|^2 / 2`` for ``|h| <= reach``.

        ``K = ||Hess V(z)||_F + M_3 reach / 3``, ``M_3`` bounding the third derivative over
        the ball of radius ``reach`` around ``z`` (Taylor's theorem with the Lagrange
        remainder).  ``z (..., n)``, ``reach (..., 1)`` -> ``(..., 1)``.
        """
        n = z.shape[-1]
        H = energy.hessian(z)
        curvature = torch.linalg.matrix_norm(H).unsqueeze(-1)  # Frobenius >= spectral
        flat = reach.detach().reshape(-1)
        M3 = energy.third_derivative_bound(z.detach().reshape(-1, n), flat)
        return terms.curvature(curvature, M3.reshape(reach.shape), reach.detach())

    # -- the law --------------------------------------------------------------------------
    #: The hyperparameters the law reads, in :class:`~lsdtorch.models.law_terms.LawValues`'
    #: order (:meth:`values`).
    PARAMETERS = LawValues._fields

    def values(self) -> dict[str, float]:
        """The hyperparameters (:data:`PARAMETERS`) as plain numbers, ``rate_speed``
        defaulting to ``max_speed`` (what the law reads; ``inf`` / ``0``: off)."""
        # one stack and one transfer rather than a float() per buffer (a call's overhead)
        q = dict(
            zip(
                self.PARAMETERS,
                torch.stack([getattr(self, k) for k in self.PARAMETERS]).tolist(),
                strict=True,
            )
        )
        if not math.isfinite(q["rate_speed"]):
            q["rate_speed"] = q["max_speed"]
        return q

    def _params(self, dtype: torch.dtype) -> LawValues:
        """The hyperparameters for one call: plain floats in eager mode (no tensor op per
        use, :meth:`values`), the buffers themselves under ``torch.compile`` /
        ``torch.export`` (so the traced graph keeps reading them)."""
        if _tracing():
            t = {k: getattr(self, k).to(dtype) for k in self.PARAMETERS}
            rs = t["rate_speed"]
            t["rate_speed"] = torch.where(torch.isfinite(rs), rs, t["max_speed"])
            return LawValues(**t)
        return LawValues(**self.values())

    @property
    def needs_hessian(self) -> bool:
        """Whether the law reads ``Hess V(z)`` at every state (the discrete-time bound, step 4)."""
        return _tracing() or float(self.dt) > 0

    def _rho(
        self,
        zn: torch.Tensor,
        gn: torch.Tensor,
        value: torch.Tensor | None,
        p: LawValues,
    ) -> torch.Tensor:
        """``rho`` from ``|z|``, ``|g|`` and ``V`` (same shapes; module docstring):
        :func:`~lsdtorch.models.law_terms.speed_asked` (``V`` clamped to the largest float:
        finite where ``V`` itself overflows, ``|z| ~ 1e154``; no ``V``: no rate term)."""
        if value is None:
            value, p = gn, p._replace(rate=0.0)
        return terms.speed_asked(p, zn, gn, value)

    def speed_along(
        self, z: torch.Tensor, gn: torch.Tensor, value: torch.Tensor | None
    ) -> torch.Tensor:
        """``rho``: the speed asked along ``-g / |g|`` (module docstring): ``(..., n), (...) -> (...)``."""
        zn = torch.linalg.vector_norm(z, dim=-1)
        return self._rho(zn, gn, value, self._params(z.dtype))

    def descent_margin(
        self, z: torch.Tensor, g: torch.Tensor, value: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``m = |g| rho``, the law guarantees ``g . v <= -m`` (before the bounds of steps 3-4)."""
        gn = torch.linalg.vector_norm(g, dim=-1)
        return gn * self.speed_along(z, gn, value)

    def forward(
        self,
        energy: Energy,
        z: torch.Tensor,
        u: torch.Tensor,
        value: torch.Tensor | None = None,
        g: torch.Tensor | None = None,
        hessian: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Apply the law (module docstring): ``z, u (..., n)`` -> ``v (..., n)``.

        ``value`` (``V(z)``) and ``g`` (``grad V(z)``) may be passed when known (both or
        neither), and ``hessian`` (``Hess V(z)``, ``(..., n, n)``) with them
        (:meth:`Energy.derivatives` gives all three from one pass; read only where
        :attr:`needs_hessian`).  A row of ``u`` with a NaN or inf entry is replaced by 0
        first (so ``v`` is pure descent there).
        """
        if value is None or g is None:
            value, g, hessian = energy.derivatives(z, hessian=_tracing())
        p = self._params(z.dtype)
        if _tracing() or not math.isfinite(u.sum().item()):
            u = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, 0.0)
        tiny = torch.finfo(z.dtype).tiny ** 0.5
        gn = _norm(g)  # (..., 1), no overflow at far states
        ghat = g / gn.clamp_min(tiny)
        zn = _norm(z)
        rho = self._rho(zn, gn, value.unsqueeze(-1), p)
        # 1. projection, g . v <= -|g| rho, written with g / |g| (no |g|^2 to overflow)
        v = u - torch.relu((ghat * u).sum(-1, keepdim=True) + rho) * ghat
        v = self._bounded(energy, z, v, g, gn, hessian, p, ghat)  # 3.-4.
        stationary = gn < p.stationary_tol
        if not _tracing() and not bool(stationary.any()):
            return v
        stationary = stationary & (zn > p.goal_radius)
        return self._escape(energy, z, v, stationary)  # 2. (exactly at stationary points)

    def _bounded(
        self,
        energy: Energy,
        z: torch.Tensor,
        v: torch.Tensor,
        g: torch.Tensor,
        gn: torch.Tensor,
        hessian: torch.Tensor | None,
        p: LawValues,
        ghat: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Steps 3-4: ``|v| <= max_speed`` and ``V(z + dt v) < V(z)``, keeping the descent
        (``p``: :meth:`_params`; ``ghat = g / |g|`` when known).

        "No bound" is a huge finite speed rather than ``inf``, so that no ``inf * 0`` turns
        a gradient into NaN.
        """
        tiny = torch.finfo(z.dtype).tiny ** 0.5
        huge = torch.finfo(z.dtype).max ** 0.25
        if ghat is None:
            ghat = g / gn.clamp_min(tiny)
        a = -(ghat * v).sum(-1, keepdim=True)  # speed along -g (>= rho >= 0)
        w = v + a * ghat  # the part across g
        wn = _norm(w)
        S = p.max_speed
        S = S.clamp_max(huge) if isinstance(S, torch.Tensor) else min(S, huge)
        # q: the largest speed along -g at which a step of dt still descends ("huge" without dt)
        if _tracing():
            assert isinstance(p.dt, torch.Tensor)
            q = self._step_speed(energy, z, a, wn, gn, S, hessian, p)
            q = torch.where(p.dt > 0, q, torch.full_like(gn, huge))
        elif p.dt > 0:
            q = self._step_speed(energy, z, a, wn, gn, S, hessian, p)
        else:
            q = torch.full_like(gn, huge)
        a_new, shrink = terms.speed_bounds(a, wn, q, S)
        return w * shrink - a_new * ghat

    def _step_speed(
        self,
        energy: Energy,
        z: torch.Tensor,
        a: torch.Tensor,
        wn: torch.Tensor,
        gn: torch.Tensor,
        S: float | torch.Tensor,
        hessian: torch.Tensor | None,
        p: LawValues,
    ) -> torch.Tensor:
        """``q = 2 (1 - delta) |g| / (K dt)``: the most speed along ``-g`` for which a step of
        ``dt`` still descends, with ``K`` of :meth:`step_curvature` (all ``(..., 1)``).

        ``q`` enters the law only through ``min(a, S, q)`` and ``a' (q - a')`` (``a' =
        min(a, S)``) against ``|w|^2`` (:meth:`_bounded`), so where a lower bound ``q_lo``
        already gives ``q_lo >= a'`` and ``a' (q_lo - a') >= |w|^2``, every ``q >= q_lo``
        gives the same velocity.  ``q_lo`` comes from the global third-derivative bound
        (:meth:`~lsdtorch.models.Energy.third_derivative_sup`, no pass over the centres) and,
        when ``hessian`` is not given, the cell-wise bound of ``||Hess V||_F``
        (:meth:`~lsdtorch.models.Energy.curvature_bound`: no Hessian); only the other rows
        pay for the exact Hessian and the local bound over their ball.  Same result, value
        and gradient, as the local bound everywhere (which ``torch.compile`` /
        ``torch.export`` take, branch-free).  ``hessian``: ``Hess V(z)`` when known (then
        read at every row, as the refinement passes it); ``p``: :meth:`_params`.
        """
        step = p.dt
        speed = a.hypot(wn)
        reach = step * (
            torch.minimum(speed, S) if isinstance(S, torch.Tensor) else speed.clamp_max(S)
        )
        scale = terms.step_scale(gn, step)
        if _tracing():
            return terms.step_speed(scale, self.step_curvature(energy, z, reach))
        n = z.shape[-1]
        M3 = self._third_sup(energy, z.dtype)
        if hessian is None:
            # the cell-wise bound of ||Hess V||_F (no Hessian); the exact one on the other rows
            Hn = energy.curvature_bound(z)
        else:
            Hn = torch.linalg.matrix_norm(hessian).unsqueeze(-1)  # Frobenius >= spectral
        q = terms.step_speed(scale, terms.curvature(Hn, M3, reach.detach()))
        rows = ~terms.settled(q, a, wn, S).reshape(-1)
        if bool(rows.any()):  # the local bound where the global one may change the velocity
            flat_z, flat_r = z.reshape(-1, n)[rows], reach.reshape(-1)[rows].detach()
            if hessian is None:
                Hn_rows = torch.linalg.matrix_norm(energy.hessian(flat_z))
            else:
                Hn_rows = Hn.reshape(-1)[rows]
            M3_local = energy.third_derivative_bound(flat_z.detach(), flat_r)
            K_local = terms.curvature(Hn_rows, M3_local, flat_r)
            q_local = terms.step_speed(scale.reshape(-1)[rows], K_local)
            q = q.reshape(-1).index_put((rows.nonzero().squeeze(-1),), q_local).reshape(q.shape)
        return q

    @staticmethod
    def _third_sup(energy: Energy, dtype: torch.dtype) -> float:
        """:meth:`Energy.third_derivative_sup` as a plain number."""
        return float(energy.third_derivative_sup())

    def _escape(
        self, energy: Energy, z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor
    ) -> torch.Tensor:
        """Lemma 3.2 at the ``stationary`` rows ``(..., 1)``; the Hessian only where needed."""

        def dense(z: torch.Tensor, v: torch.Tensor, stationary: torch.Tensor) -> torch.Tensor:
            return torch.where(stationary, self._escape_direction(z, energy.hessian(z)), v)

        if _compiling():
            return torch.cond(stationary.any(), dense, _keep, (z, v, stationary))
        if _tracing():  # torch.func, meta: every row; elsewhere a Hessian of distinct eigenvalues
            H = energy.hessian(z)
            calm = torch.diag(torch.arange(1, z.shape[-1] + 1, dtype=z.dtype, device=z.device))
            H = torch.where(stationary[..., None], H, calm)  # no 0 / 0 in eigh's derivative
            return torch.where(stationary, self._escape_direction(z, H), v)
        if not bool(stationary.any()):
            return v
        mask = stationary.squeeze(-1)
        v = v.clone()
        v[mask] = self._escape_direction(z[mask], energy.hessian(z[mask]))
        return v

    def _escape_direction(self, z: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
        """``escape_speed`` times the eigenvector of the smallest eigenvalue, sign with ``d . z <= 0``."""
        _, vec = torch.linalg.eigh(H)
        d = vec[..., 0]
        d = torch.where((d * z).sum(-1, keepdim=True) > 0, -d, d)
        return self.escape_speed.to(z.dtype) * d
