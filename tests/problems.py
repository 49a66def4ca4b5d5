"""Small problems with known answers."""

from __future__ import annotations

import torch

from lsdtorch.datasets import Demonstrations
from lsdtorch.models import Controller, Energy, StablePolicy
from lsdtorch.models.basis import GaussianRBF

F64 = torch.float64


def random_rbf(n: int = 2, k: int = 7, seed: int = 0) -> GaussianRBF:
    g = torch.Generator().manual_seed(seed)
    centers = torch.randn(k, n, generator=g, dtype=torch.float64)
    widths = 0.5 + torch.rand(k, generator=g, dtype=torch.float64)
    return GaussianRBF(centers, widths)


def linear_system_demos(n_demos: int = 3, n_steps: int = 200, dt: float = 0.02) -> Demonstrations:
    """Demonstrations of ``xdot = A x`` with ``A = [[-1, -2], [2, -1]]`` (a stable spiral).

    Its Lyapunov function ``V = ||x||^2`` is known: ``x^T (A + A^T) x = -2 ||x||^2 < 0``.
    """
    A = torch.tensor([[-1.0, -2.0], [2.0, -1.0]], dtype=torch.float64)
    starts = torch.tensor(
        [[3.0, 0.5], [-2.0, 2.5], [0.5, -3.0], [-3.0, -1.0]], dtype=torch.float64
    )[:n_demos]
    t = torch.arange(n_steps, dtype=torch.float64) * dt
    expA = torch.linalg.matrix_exp(A * t[:, None, None])  # (T, 2, 2)
    pos = [(expA @ s).to(torch.float64) for s in starts]
    pos = [p - p[-1] for p in pos]  # end exactly at the goal
    vel = [(A @ (p + 0).T).T for p in pos]
    return Demonstrations(pos, vel, dt=dt, goal=[0.0, 0.0])


def random_policy(
    n: int = 2, structure: str = "diagonal", seed: int = 0, gain: float = 3.0, **law
) -> StablePolicy:
    """A policy on random bases: a bowl with bumps (saddles and maxima), a controller that
    climbs it in places, so that every part of the law acts somewhere."""
    g = torch.Generator().manual_seed(seed)
    e_rbf = GaussianRBF(
        torch.rand(9, n, generator=g, dtype=F64) * 2 - 1,
        0.3 + 0.2 * torch.rand(9, generator=g, dtype=F64),
    )
    w = torch.cat([torch.tensor([1.0], dtype=F64), 0.6 * torch.randn(9, generator=g, dtype=F64)])
    energy = Energy(e_rbf, w)
    c_rbf = GaussianRBF(torch.rand(7, n, generator=g, dtype=F64) * 2 - 1, 0.4)
    ctrl = Controller(c_rbf, energy, structure)
    with torch.no_grad():
        ctrl.weights.copy_(gain * torch.randn(ctrl.n_vars, generator=g, dtype=F64))
        ctrl.weights[-1] = -0.5
    box = [[-1.5] * n, [1.5] * n]
    return StablePolicy(energy, ctrl, goal=[0.0] * n, workspace=box, **law)


#: Descent-law settings under which every part of the law acts somewhere on :func:`random_policy`.
LAWS = {
    "margin only": dict(sigma=0.2),
    "cap, floor and rate": dict(
        sigma=0.2, descent_cap=0.5, min_descent_speed=0.3, min_descent_radius=0.2, rate=0.8
    ),
    "speed bound": dict(sigma=0.2, max_speed=0.4, rate=2.0, rate_speed=0.3),
    "control period": dict(sigma=0.2, dt=0.05, max_speed=3.0, rate=0.5),
    "long control period": dict(sigma=0.2, dt=0.4, min_descent_speed=0.2, min_descent_radius=0.1),
    "escape everywhere": dict(sigma=0.2, stationary_tol=1e3, escape_speed=0.7),
    "unprojected": dict(sigma=0.2, project=False),
}
