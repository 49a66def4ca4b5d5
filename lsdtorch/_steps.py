"""One explicit step of ``xdot = f(x)``: the fixed-step schemes every rollout shares."""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["METHODS", "step"]

#: The fixed-step schemes: explicit Euler and classic fourth-order Runge-Kutta.
METHODS = ("euler", "rk4")


def step(
    f: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, dt, method: str
) -> torch.Tensor:
    """``x`` after one step of length ``dt`` (a number or a broadcastable tensor) of ``f``
    by ``method`` (one of :data:`METHODS`, already checked)."""
    if method == "euler":
        return x + dt * f(x)
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
