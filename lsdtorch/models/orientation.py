"""Stable policies on the rotation group and on spheres: a tangent-space policy at the goal.

The energy ``V`` and the controller ``f`` of a :class:`StablePolicy` live in the tangent
space at the goal, reached by the logarithmic map; the motion is executed on the manifold
by the exponential map.

- :class:`OrientationPolicy` -- unit quaternions ``q`` (w-first) / ``SO(3)``.  The tangent
  coordinate is the world-frame rotation vector of the rotation from the goal,
  ``r = log(q ⊗ q*^{-1})`` (``R = Exp(r) R*``, ``|r| ∈ [0, π]``), the flow is ``ṙ = f(r)``
  and the output is the **world-frame angular velocity** ``ω = J_l(r) ṙ``, exactly
  (:func:`~lsdtorch.models.rotations.so3_left_jacobian`): ``Ṙ = [ω]_× R``.  ``q`` and
  ``-q`` give the same ``r`` and the same ``ω``.
- :class:`SpherePolicy` -- points ``p`` of ``S^m ⊂ R^{m+1}`` (``S^2`` for LASA lifted):
  ``u = E^T log_{p*}(p)`` in an orthonormal basis ``E`` of the tangent plane at the goal,
  ``u̇ = f(u)``, and the output is the velocity ``ṗ`` on the sphere (the differential of
  ``exp_{p*}``, :func:`~lsdtorch.models.rotations.sphere_velocity`).
- :class:`PosePolicy` -- position and orientation, ``R^3 × S^3``: a position
  :class:`StablePolicy` and an :class:`OrientationPolicy` side by side (product form);
  ``x = (p, q)`` ``(..., 7)`` -> ``(v, ω)`` ``(..., 6)``, the orientation's velocity
  scaled by a positive constant (``orientation_scale``) so that both arrive together.

What is certified
-----------------
No continuous velocity field on ``SO(3)`` (or on a sphere) brings *every* state to one
goal: the domain of attraction of a point of a compact manifold is homeomorphic to
``R^n``, never the whole manifold.  The certificate is therefore local, and stated
exactly: the tangent policy is verified on all of ``R^n`` (:func:`~lsdtorch.verify_policy`:
``V``'s only minimum is the goal, ``V`` decreases along every trajectory); and
:func:`~lsdtorch.check.orientation.certify_angle` proves that the ball ``|r| <= θ_c`` of
orientations within the angle ``θ_c`` of the goal lies inside the connected sublevel set
``{V < min_{|r| = π} V}`` -- forward invariant, so no trajectory from it reaches the cut
locus ``|r| = π`` (where the log map jumps), and on it the motion on the manifold is the
tangent flow mapped by ``exp``.  So every orientation within ``θ_c`` of the goal reaches the
goal; ``certified_angle`` holds ``θ_c`` once certified (``None`` before).

Integration (:meth:`step`, :meth:`rollout`): one step integrates the tangent flow from the
current tangent coordinate (Euler or RK4) and maps the result back by ``exp`` (unit by
construction, renormalised): the manifold is never left, and the step is the one the
discrete-time guarantee of the tangent policy (``policy.dt``) is about.
"""

from __future__ import annotations

import torch
from torch import nn

from .. import _steps
from .._validation import as_tensor, check_choice, check_positive, check_state
from ..exceptions import ConfigError, DataError, ShapeError
from .policy import StablePolicy
from .rotations import (
    check_sphere_points,
    geodesic_distance,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_exp,
    quaternion_log,
    quaternion_multiply,
    quaternion_to_matrix,
    so3_left_jacobian,
    sphere_exp,
    sphere_log,
    sphere_velocity,
    tangent_basis,
)

__all__ = ["OrientationPolicy", "PosePolicy", "SpherePolicy"]


def _check_tangent(tangent, n: int, name: str = "tangent") -> None:
    if not isinstance(tangent, StablePolicy):
        raise ConfigError(f"{name}: expected a StablePolicy, got {type(tangent).__name__}")
    if tangent.n != n:
        raise ShapeError(f"{name}: expected a policy of dimension {n}, got n={tangent.n}")
    if float(tangent.goal.abs().max()) != 0.0:
        raise ConfigError(
            f"{name}: expected the tangent policy's goal at the origin of the tangent space, "
            f"got {tangent.goal.tolist()}"
        )


class _TangentPolicy(nn.Module):
    """What the manifold policies share: a tangent :class:`StablePolicy`, log, exp, steps."""

    tangent: StablePolicy
    certified_angle: float | None
    horizon: float | None
    dim: int  # the ambient dimension of a state

    def tangent_state(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def from_tangent(self, u: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def angle(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def dt(self) -> float | None:
        """The control period of the tangent policy's discrete-time guarantee (or ``None``)."""
        return self.tangent.dt

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``V`` at the states' tangent coordinates, ``(..., dim) -> (...)``, 0 at the goal."""
        return self.tangent.energy(self.tangent_state(x))

    def step(self, x: torch.Tensor, dt: float, method: str = "rk4") -> torch.Tensor:
        """One step of length ``dt`` on the manifold, ``(..., dim) -> (..., dim)``: the
        tangent flow integrated from the state's tangent coordinate, mapped by ``exp``."""
        check_choice(method, "method", _steps.METHODS)
        check_positive(float(dt), "dt")
        u = _steps.step(self.tangent, self.tangent_state(x), dt, method)
        return self.from_tangent(u)

    @torch.no_grad()
    def rollout(
        self, x0: torch.Tensor, dt: float, n_steps: int, method: str = "rk4"
    ) -> torch.Tensor:
        """``n_steps`` steps of :meth:`step` from ``x0`` ``(..., dim)``: ``(..., n_steps + 1, dim)``."""
        check_positive(n_steps, "n_steps", integer=True)
        x = self._states(x0, "x0")
        out = [x]
        for _ in range(n_steps):
            x = self.step(x, dt, method)
            out.append(x)
        return torch.stack(out, dim=-2)

    def _states(self, x, name: str) -> torch.Tensor:
        check_state(x, name, self.dim)
        return x / x.norm(dim=-1, keepdim=True)


class OrientationPolicy(_TangentPolicy):
    """``q -> ω``: a stable orientation policy on unit quaternions (``SO(3)``).

    Parameters
    ----------
    tangent : StablePolicy
        A 3-D policy on rotation vectors ``r = log(q ⊗ goal^{-1})`` (radians), goal at the
        origin, e.g. fitted by :func:`~lsdtorch.learn.orientation.fit_orientation`.
    goal : array-like, shape (4,)
        The goal orientation, unit quaternion, order ``order``.
    order : {"wxyz", "xyzw"}
        The order of ``goal``'s components (required).  States are always w-first.
    certified_angle : float, optional
        ``θ_c``: the angle (radians) within which every orientation is certified to reach
        the goal (module docstring; :func:`~lsdtorch.check.orientation.certify_angle`).

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models import Energy, GaussianRBF, StablePolicy
    >>> V = Energy(GaussianRBF(torch.zeros(1, 3, dtype=torch.float64), 1.0))
    >>> class Decay(torch.nn.Module):
    ...     def forward(self, r):
    ...         return -r
    >>> box = [[-4.0] * 3, [4.0] * 3]
    >>> tangent = StablePolicy(V, Decay(), goal=[0.0] * 3, workspace=box, sigma=0.1)
    >>> policy = OrientationPolicy(tangent, goal=[1.0, 0.0, 0.0, 0.0], order="wxyz")
    >>> q = torch.tensor([[0.5**0.5, 0.5**0.5, 0.0, 0.0]], dtype=torch.float64)  # 90° about x
    >>> [round(v, 6) for v in policy(q)[0].tolist()], torch.equal(policy(q), policy(-q))
    ([-1.570796, 0.0, 0.0], True)
    """

    dim = 4
    _goal: torch.Tensor

    def __init__(
        self, tangent: StablePolicy, goal, *, order: str, certified_angle: float | None = None
    ):
        super().__init__()
        from .rotations import as_quaternions

        _check_tangent(tangent, 3)
        g = as_quaternions(goal, "goal", order=order, dtype=tangent.goal.dtype).reshape(-1)
        if g.shape != (4,):
            raise ShapeError(
                f"goal: expected one quaternion of shape (4,), got shape {tuple(g.shape)}"
            )
        self.tangent = tangent
        self.register_buffer("_goal", g.clone())
        self.certified_angle = None if certified_angle is None else float(certified_angle)
        self.horizon = None  # the longest demonstration's duration (set by the fit)

    @property
    def goal(self) -> torch.Tensor:
        """The goal quaternion ``(4,)``, w-first.  Assign (w-first, unit) to move it: the
        motion's world-frame rotation vectors relative to the goal are kept."""
        return self._goal

    @goal.setter
    def goal(self, value) -> None:
        from .rotations import as_quaternions

        g = as_quaternions(value, "goal", order="wxyz", dtype=self._goal.dtype).reshape(-1)
        if g.shape != (4,):
            raise ShapeError(
                f"goal: expected one quaternion of shape (4,), got shape {tuple(g.shape)}"
            )
        self._goal.copy_(g.to(self._goal.device))

    def tangent_state(self, q: torch.Tensor) -> torch.Tensor:
        """``r = log(q ⊗ goal^{-1})``: ``(..., 4) -> (..., 3)``, ``|r| ∈ [0, π]`` (radians)."""
        return quaternion_log(quaternion_multiply(q, quaternion_conjugate(self._goal.to(q))))

    def from_tangent(self, r: torch.Tensor) -> torch.Tensor:
        """``q = exp(r) ⊗ goal``: ``(..., 3) -> (..., 4)``, unit, w-first."""
        q = quaternion_multiply(quaternion_exp(r), self._goal.to(r))
        return q / q.norm(dim=-1, keepdim=True)

    def angle(self, q: torch.Tensor) -> torch.Tensor:
        """The angle (radians) between ``q`` and the goal, ``(..., 4) -> (...)``."""
        return quaternion_angle(q, self._goal.to(q))

    def tangent_velocity(self, q: torch.Tensor) -> torch.Tensor:
        """``ṙ = f(r)``, the rotation-vector rate: ``(..., 4) -> (..., 3)``."""
        return self.tangent(self.tangent_state(self._states(q, "q")))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """World-frame angular velocity ``ω = J_l(r) f(r)``: ``(..., 4)`` (w-first) ``-> (..., 3)``.

        ``q`` is renormalised; ``q`` and ``-q`` give the same ``ω``.  Radians per data
        time unit.
        """
        q = self._states(q, "q")
        r = self.tangent_state(q)
        rdot = self.tangent(r)
        return (so3_left_jacobian(r) @ rdot.unsqueeze(-1)).squeeze(-1)

    def body_velocity(self, q: torch.Tensor) -> torch.Tensor:
        """Body-frame angular velocity ``R(q)^T ω``: ``(..., 4) -> (..., 3)``."""
        q = self._states(q, "q")
        w = self.forward(q)
        return (quaternion_to_matrix(q).transpose(-1, -2) @ w.unsqueeze(-1)).squeeze(-1)

    def extra_repr(self) -> str:
        return f"goal(wxyz)={[round(v, 6) for v in self._goal.tolist()]}, certified_angle={self.certified_angle}"


class SpherePolicy(_TangentPolicy):
    """``p -> ṗ``: a stable policy on the sphere ``S^m ⊂ R^{m+1}``.

    Parameters
    ----------
    tangent : StablePolicy
        An ``m``-D policy on tangent coordinates ``u = E^T log_{p*}(p)`` (radians), goal
        at the origin.
    goal : array-like, shape (m + 1,)
        The goal point ``p*`` (unit).
    basis : array-like, shape (m + 1, m), optional
        ``E``, an orthonormal basis of the tangent plane at the goal; default
        :func:`~lsdtorch.models.rotations.tangent_basis` (``(e_1, e_2)`` at the north pole
        of ``S^2``).
    certified_angle : float, optional
        ``θ_c`` (module docstring).

    Notes
    -----
    The goal is fixed (moving it would need a transport of ``E`` with it).

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models import Energy, GaussianRBF, StablePolicy
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))
    >>> class Decay(torch.nn.Module):
    ...     def forward(self, u):
    ...         return -u
    >>> tangent = StablePolicy(V, Decay(), goal=[0.0, 0.0], workspace=[[-4.0, -4.0], [4.0, 4.0]], sigma=0.1)
    >>> policy = SpherePolicy(tangent, goal=[0.0, 0.0, 1.0])
    >>> p = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    >>> [round(v, 6) for v in policy(p)[0].tolist()]   # towards the north pole, π/2 from it
    [-0.0, 0.0, 1.570796]
    """

    _goal: torch.Tensor
    _basis: torch.Tensor

    def __init__(
        self, tangent: StablePolicy, goal, basis=None, *, certified_angle: float | None = None
    ):
        super().__init__()
        _check_tangent(tangent, tangent.n)
        m = tangent.n
        g = check_sphere_points(
            as_tensor(goal, "goal", dtype=tangent.goal.dtype), "goal", m + 1
        ).reshape(-1)
        if g.shape != (m + 1,):
            raise ShapeError(
                f"goal: expected one point of shape ({m + 1},), got shape {tuple(g.shape)}"
            )
        E = tangent_basis(g) if basis is None else as_tensor(basis, "basis", dtype=g.dtype)
        if E.shape != (m + 1, m):
            raise ShapeError(f"basis: expected shape ({m + 1}, {m}), got shape {tuple(E.shape)}")
        err = float((E.T @ E - torch.eye(m, dtype=g.dtype)).abs().max()) + float(
            (E.T @ g).abs().max()
        )
        if err > 1e-9:
            raise DataError(
                f"basis: expected an orthonormal basis of the tangent plane at the goal "
                f"(E^T E = I, E^T goal = 0), off by {err:.3g}"
            )
        self.tangent = tangent
        self.register_buffer("_goal", g.clone())
        self.register_buffer("_basis", E.clone())
        self.certified_angle = None if certified_angle is None else float(certified_angle)
        self.horizon = None  # the longest demonstration's duration (set by the fit)

    @property
    def dim(self) -> int:  # type: ignore[override]
        """The ambient dimension ``m + 1``."""
        return self._goal.shape[0]

    @property
    def goal(self) -> torch.Tensor:
        """The goal point ``(m + 1,)`` (read-only)."""
        return self._goal

    @property
    def basis(self) -> torch.Tensor:
        """``E``, ``(m + 1, m)``."""
        return self._basis

    def tangent_state(self, p: torch.Tensor) -> torch.Tensor:
        """``u = E^T log_{p*}(p)``: ``(..., m + 1) -> (..., m)`` (radians)."""
        g, E = self._goal.to(p), self._basis.to(p)
        return sphere_log(g, p) @ E

    def from_tangent(self, u: torch.Tensor) -> torch.Tensor:
        """``p = exp_{p*}(E u)``: ``(..., m) -> (..., m + 1)``, unit."""
        g, E = self._goal.to(u), self._basis.to(u)
        p = sphere_exp(g, u @ E.T)
        return p / p.norm(dim=-1, keepdim=True)

    def angle(self, p: torch.Tensor) -> torch.Tensor:
        """The geodesic distance (radians) from ``p`` to the goal, ``(..., m + 1) -> (...)``."""
        return geodesic_distance(p, self._goal.to(p))

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """``ṗ``: ``(..., m + 1)`` points -> ``(..., m + 1)`` velocities tangent to the sphere
        (``p`` renormalised): ``d exp_{p*}`` at ``E u`` applied to ``E f(u)``."""
        p = self._states(p, "p")
        g, E = self._goal.to(p), self._basis.to(p)
        u = sphere_log(g, p) @ E
        udot = self.tangent(u)
        return sphere_velocity(g, u @ E.T, udot @ E.T)

    def extra_repr(self) -> str:
        return f"goal={[round(v, 6) for v in self._goal.tolist()]}, certified_angle={self.certified_angle}"


class PosePolicy(nn.Module):
    """``(p, q) -> (v, ω)``: position and orientation (``R^3 × S^3``), product form.

    ``v = position(p)``; ``ω = orientation_scale · orientation(q)`` (world frame).  A
    positive constant scaling of a field changes its speed, not its paths: the
    orientation's certificate is kept and its arrival time divided by the scale
    (:func:`~lsdtorch.learn.orientation.fit_pose` sets it so that the two arrive
    together on the demonstrations).  ``energy`` is ``V_p + V_o``, which decreases along
    the product flow.

    Parameters
    ----------
    position : StablePolicy
        3-D, data units.
    orientation : OrientationPolicy
    orientation_scale : float
        Positive.
    """

    _scale: torch.Tensor

    def __init__(
        self, position: StablePolicy, orientation: OrientationPolicy, orientation_scale: float = 1.0
    ):
        super().__init__()
        if not isinstance(position, StablePolicy) or position.n != 3:
            raise ConfigError(
                f"position: expected a 3-D StablePolicy, got {type(position).__name__}"
                + (f" of dimension {position.n}" if isinstance(position, StablePolicy) else "")
            )
        if not isinstance(orientation, OrientationPolicy):
            raise ConfigError(
                f"orientation: expected an OrientationPolicy, got {type(orientation).__name__}"
            )
        check_positive(orientation_scale, "orientation_scale")
        self.position = position
        self.orientation = orientation
        self.register_buffer(
            "_scale", torch.tensor(float(orientation_scale), dtype=position.goal.dtype)
        )

    @property
    def orientation_scale(self) -> float:
        """The positive time scaling of the orientation's field."""
        return float(self._scale)

    @orientation_scale.setter
    def orientation_scale(self, value) -> None:
        check_positive(value, "orientation_scale")
        self._scale.fill_(float(value))

    @property
    def goal(self) -> torch.Tensor:
        """``(7,)``: the position goal and the goal quaternion (w-first)."""
        return torch.cat([self.position.goal, self.orientation.goal.to(self.position.goal)])

    @property
    def dt(self) -> float | None:
        """The position policy's control period."""
        return self.position.dt

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """``V_p(p) + V_o(q)``: ``(..., 7) -> (...)``."""
        check_state(x, "x", 7)
        return self.position.energy(x[..., :3]) + self.orientation.energy(x[..., 3:])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(v, ω)``: ``(..., 7)`` states ``(p, q)`` -> ``(..., 6)`` (linear first, world frame)."""
        check_state(x, "x", 7)
        v = self.position(x[..., :3])
        w = self.orientation(x[..., 3:])
        return torch.cat([v, self._scale.to(w) * w], -1)

    def step(self, x: torch.Tensor, dt: float, method: str = "rk4") -> torch.Tensor:
        """One step of both (:meth:`OrientationPolicy.step` with ``orientation_scale * dt``)."""
        check_state(x, "x", 7)
        check_choice(method, "method", _steps.METHODS)
        p = _steps.step(self.position, x[..., :3], dt, method)
        q = self.orientation.step(x[..., 3:], float(self._scale) * dt, method)
        return torch.cat([p, q], -1)

    @torch.no_grad()
    def rollout(
        self, x0: torch.Tensor, dt: float, n_steps: int, method: str = "rk4"
    ) -> torch.Tensor:
        """``(..., 7) -> (..., n_steps + 1, 7)``."""
        check_positive(n_steps, "n_steps", integer=True)
        check_state(x0, "x0", 7)
        x = x0
        out = [x]
        for _ in range(n_steps):
            x = self.step(x, dt, method)
            out.append(x)
        return torch.stack(out, dim=-2)
