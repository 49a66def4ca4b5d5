"""Small problems with known answers."""

from __future__ import annotations

import torch

from lsdtorch.datasets import Demonstrations
from lsdtorch.models.basis import GaussianRBF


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
