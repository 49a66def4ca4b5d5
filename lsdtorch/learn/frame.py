"""The canonical frame of a fit, from the demonstrations (:class:`~lsdtorch.models.Frame`).

* origin ``x*``: the goal;
* length ``L``: the largest distance of a demonstration point from the goal;
* time ``T``: the median duration of the demonstrations;
* rotation ``R``: the principal axes of the demonstration points about the goal (the
  eigenvectors of their second moment, largest first), each signed so that the
  demonstrations' start points lie on its positive side -- or the data's own axes
  (``FitConfig(axes="data")``).

Every quantity is equivariant: translating, rotating or rescaling the data (in space or
time) moves the frame with it and leaves the canonical demonstrations unchanged, so the
fit -- done entirely in the canonical frame -- gives the same policy up to the transform.
"""

from __future__ import annotations

import torch

from ..datasets import Demonstrations
from ..models.frame import Frame
from ..obstacles import Obstacles

__all__ = ["candidate_frames", "canonical_demonstrations", "canonical_frame", "canonical_obstacles"]


def canonical_frame(demos: Demonstrations, axes: str = "principal") -> Frame:
    """The frame of the module docstring for ``demos``."""
    xi = torch.cat(demos.positions)  # goal-relative, (N, n)
    length = float(xi.norm(dim=-1).max())
    time = float(torch.tensor([float(t[-1]) for t in demos.times]).median())
    n = demos.n
    R = torch.eye(n, dtype=torch.float64)
    if axes == "principal" and n > 1:
        M = xi.T @ xi / len(xi)  # second moment about the goal
        _, vec = torch.linalg.eigh(M)
        R = vec.flip(-1)  # largest first
        starts = torch.stack([p[0] for p in demos.positions])  # (n_demos, n)
        side = (starts @ R).sum(0)  # (n,)
        big = R.gather(0, R.abs().argmax(0, keepdim=True))[0]  # the largest entry of each axis
        tie = side.abs() <= 1e-9 * length * len(starts)
        sign = torch.where(tie, big.sign(), side.sign())
        R = R * torch.where(sign == 0, torch.ones_like(sign), sign)
    return Frame(demos.goal, R, length=length, time=time)


def candidate_frames(demos: Demonstrations, axes: str = "principal") -> list[Frame]:
    """The frames a fit tries: the principal frame and the one turned by 45 degrees in the
    plane of the first two principal axes (``axes="principal"``), or the data's axes alone.

    Where the energy's grid of RBF centres sits relative to the demonstrations decides
    how hard its certificate is to meet; in rare orientations the cuts cascade.  Both
    candidates are defined by the data alone, so choosing between them (the fit keeps
    the one whose certified energy fits the demonstrations best) keeps the fit
    rotation-invariant.
    """
    first = canonical_frame(demos, axes)
    if axes != "principal" or demos.n < 2:
        return [first]
    c = 0.5**0.5
    turn = torch.eye(demos.n, dtype=torch.float64)
    turn[:2, :2] = torch.tensor([[c, -c], [c, c]], dtype=torch.float64)
    R = first.rotation @ turn
    return [first, Frame(demos.goal, R, length=float(first.length), time=float(first.time))]


def canonical_demonstrations(demos: Demonstrations, frame: Frame) -> Demonstrations:
    """``demos`` in ``frame``: goal at the origin, lengths over ``L``, times over ``T``, rotated by ``R^T``."""
    T = float(frame.time)
    return Demonstrations(
        [frame.offset_to_canonical(p) for p in demos.positions],
        [frame.velocity_to_canonical(v) for v in demos.velocities],
        times=[t / T for t in demos.times],
        goal=torch.zeros(demos.n, dtype=torch.float64),
        smooth=None,  # as given (smoothed on intake, if at all)
    )


def canonical_obstacles(obstacles: Obstacles, frame: Frame) -> Obstacles:
    """Polygons in data coordinates mapped into ``frame`` (a similarity: polygons stay polygons)."""
    polys = [frame.to_canonical(p.vertices.to(frame.origin)) for p in obstacles.polygons]
    return Obstacles(polys, units="canonical", description=obstacles.description)
