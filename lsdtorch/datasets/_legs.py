"""Where demonstrations leave the path one stable flow could take: their legs.

A stable policy's energy falls towards its goal along every motion, so a demonstration
that first moves away from its goal is not its path.  :func:`via_indices` finds where each
demonstration turns back towards its goal after moving away; :func:`split_legs` cuts the
demonstrations there (:func:`lsdtorch.fit_chain` fits one policy per leg).
"""

from __future__ import annotations

from typing import Any

import torch

from ..exceptions import ConfigError
from ._demonstrations import Demonstrations

#: A demonstration is split where its distance to the leg's end has risen by more than
#: this fraction of the leg's largest distance above the lowest it had been before.
RISE_FRACTION = 0.2
#: Each leg holds at least this many samples (and 5% of the demonstration).
MIN_LEG_SAMPLES = 4


def _rise(x: torch.Tensor) -> tuple[int, float, float]:
    """Where ``x`` ``(T, n)`` has moved farthest away from its end after being closer:
    ``(index, rise, largest distance)``."""
    r = (x - x[-1]).norm(dim=-1)
    rise = r - torch.cummin(r, 0).values
    i = int(rise.argmax())
    return i, float(rise[i]), float(r.max())


def _splits(
    x: torch.Tensor, lo: int, hi: int, fraction: float, min_len: int
) -> list[tuple[int, float]]:
    """Split points ``(index, rise)`` of ``x[lo:hi + 1]``, recursively."""
    if hi - lo < 2 * min_len:
        return []
    i, rise, span = _rise(x[lo : hi + 1])
    if rise <= fraction * span or i < min_len or hi - lo - i < min_len:
        return []
    i += lo
    return _splits(x, lo, i, fraction, min_len) + [(i, rise)] + _splits(x, i, hi, fraction, min_len)


def via_indices(
    demos: Demonstrations, fraction: float = RISE_FRACTION
) -> tuple[list[list[int]], list[str]]:
    """Where each demonstration leaves the path a single stable flow could take.

    Each demonstration is split, recursively, at the sample where its distance to the
    end of the piece has risen most above the smallest it had been before, when that
    rise is more than ``fraction`` of the piece's largest distance.  Every
    demonstration must give the same number of legs: where some give more, each keeps
    its ``m`` largest rises (``m`` the fewest any gives) and a note says so.

    Returns
    -------
    indices : list of list of int
        Per demonstration, the ``K - 1`` sample indices of its via points, increasing.
    notes : list of str
    """
    if not 0 < fraction < 1:
        raise ConfigError(f"fraction: expected a number in (0, 1), got {fraction!r}")
    found = []
    for k in range(demos.n_demos):
        x = demos.demonstration(k)
        min_len = max(MIN_LEG_SAMPLES, x.shape[0] // 20)
        found.append(_splits(x, 0, x.shape[0] - 1, fraction, min_len))
    m = min(len(s) for s in found)
    notes = []
    if any(len(s) != m for s in found):
        notes.append(
            "via points: the demonstrations split into "
            f"{sorted({len(s) + 1 for s in found})} legs; kept the {m} largest turns of each "
            f"({m + 1} legs)"
        )
    keep = [sorted(i for i, _ in sorted(s, key=lambda p: -p[1])[:m]) for s in found]
    return keep, notes


def split_legs(demos: Demonstrations, indices: list[list[int]]) -> list[Demonstrations]:
    """The demonstrations of each leg, cut at ``indices`` (per demonstration, as from
    :func:`via_indices`): intermediate legs end at their own via points (``goals=``), the
    last keeps the demonstrations' goal, goals or targets.  Positions and velocities as
    they are (``smooth=None``; the velocity at a via point is the demonstration's, not
    zero); the cut samples belong to both legs they join.  No via point: ``[demos]``."""
    count = len(indices[0]) + 1
    if count == 1:
        return [demos]
    legs = []
    for j in range(count):
        pos, vel, times = [], [], []
        for k in range(demos.n_demos):
            cuts = [0, *indices[k], demos.positions[k].shape[0] - 1]
            part = slice(cuts[j], cuts[j + 1] + 1)
            pos.append(demos.demonstration(k)[part])
            vel.append(demos.velocities[k][part])
            times.append(demos.times[k][part])
        ends: dict[str, Any]  # the one of goal, goals and targets this leg ends at
        if j < count - 1:
            ends = {"goals": torch.stack([p[-1] for p in pos])}
        elif demos.targets is not None:
            ends = {"targets": demos.targets}
        elif demos.shared_goal:
            ends = {"goal": demos.goal}
        else:
            ends = {"goals": demos.goals}
        legs.append(Demonstrations(pos, vel, times=times, smooth=None, **ends))
    return legs
