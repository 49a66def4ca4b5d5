"""Synthetic demonstrations in any dimension: smooth curves into the goal, and a helix.

Reproducible (seeded) test and benchmark data for ``n >= 3`` where no recorded data
set is at hand: :func:`synthetic_demos` bends each demonstration off the straight line
to the goal by a smooth detour, :func:`helix_demos` winds demonstrations round an axis
into the goal.
"""

from __future__ import annotations

import math

import torch

from .._validation import check_positive
from ..exceptions import ConfigError
from ._demonstrations import Demonstrations

__all__ = ["helix_demos", "synthetic_demos"]


def _check_counts(n: int, n_demos: int, n_steps: int) -> None:
    check_positive(n, "n", integer=True)
    check_positive(n_demos, "n_demos", integer=True)
    check_positive(n_steps, "n_steps", integer=True)
    if n_steps < 10:
        raise ConfigError(f"n_steps: expected at least 10 samples per demonstration, got {n_steps}")


def synthetic_demos(
    n: int = 3, n_demos: int = 3, n_steps: int = 200, *, seed: int = 0, duration: float = 4.0
) -> Demonstrations:
    """``n_demos`` smooth ``n``-D demonstrations of ``n_steps`` samples that end at rest at the origin.

    Demonstration ``k`` starts at ``a_k`` (random, norm 1 plus up to 20%, spread over
    the half-space ``a . e_0 > 0``) and follows
    ``x(s) = (1 - s)^2 (1 + 2 s) a_k + 0.6 sin(pi s) (1 - s) b_k`` for the time-warped
    ``s = (1 - cos(pi t / T)) / 2`` (at rest at both ends), with ``b_k`` a random unit
    detour; lengths in metres-like units of about 1.

    Returns
    -------
    Demonstrations
        ``n_demos`` arrays ``(n_steps, n)``, time step ``duration / (n_steps - 1)``.
    """
    _check_counts(n, n_demos, n_steps)
    check_positive(duration, "duration")
    gen = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    s = 0.5 * (1 - torch.cos(math.pi * t))[:, None]
    out = []
    for _ in range(n_demos):
        a = torch.randn(n, generator=gen, dtype=torch.float64)
        a[0] = a[0].abs() + 0.5
        a = a / a.norm() * (1 + 0.2 * float(torch.rand(1, generator=gen, dtype=torch.float64)))
        b = torch.randn(n, generator=gen, dtype=torch.float64)
        b = b - (b @ a) / (a @ a) * a
        b = b / b.norm().clamp_min(1e-12)
        x = (1 - s) ** 2 * (1 + 2 * s) * a + 0.6 * torch.sin(math.pi * s) * (1 - s) * b
        out.append(x)
    return Demonstrations(out, dt=duration / (n_steps - 1), goal=[0.0] * n)


def helix_demos(
    n_demos: int = 5, n_steps: int = 300, *, turns: float = 1.5, duration: float = 6.0
) -> Demonstrations:
    """``n_demos`` 3-D demonstrations that wind ``turns`` times round the ``z`` axis into the origin.

    Demonstration ``k`` starts at angle ``2 pi k / n_demos``, radius 0.5 and height 1;
    radius and height shrink to 0 as ``(1 - s)`` with ``s`` time-warped to start and end
    at rest.

    Returns
    -------
    Demonstrations
        ``n_demos`` arrays ``(n_steps, 3)``.
    """
    _check_counts(3, n_demos, n_steps)
    check_positive(turns, "turns")
    check_positive(duration, "duration")
    t = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    s = 0.5 * (1 - torch.cos(math.pi * t))
    out = []
    for k in range(n_demos):
        phi = 2 * math.pi * k / n_demos + 2 * math.pi * turns * s
        r = 0.5 * (1 - s)
        out.append(torch.stack([r * torch.cos(phi), r * torch.sin(phi), 1.0 - s], -1))
    return Demonstrations(out, dt=duration / (n_steps - 1), goal=[0.0, 0.0, 0.0])
