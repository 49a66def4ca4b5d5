"""Demonstrations from ``.npz`` files (the ``lsdtorch train <file.npz>`` format).

Format (NumPy ``.npz``, all arrays float unless noted):

* ``positions``: ``(n_demos, n_steps, n)`` when all demonstrations have the same
  length, **or** ``positions_0``, ``positions_1``, ... each ``(n_steps_k, n)``;
* one of ``velocities`` (same layout as positions, or ``velocities_<k>``),
  ``times`` (``(n_demos, n_steps)`` or ``times_<k>``), ``dt`` (scalar or ``(n_demos,)``);
* optionally ``goal`` ``(n,)`` (default: the common end point).

Other keys are ignored (they may carry extra data such as dependent dimensions).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import DataError
from ._demonstrations import Demonstrations

__all__ = ["load_npz", "save_npz"]


def _collect(data, key: str):
    if key in data:
        return data[key]
    parts = sorted(
        (k for k in data.files if k.startswith(key + "_") and k[len(key) + 1 :].isdigit()),
        key=lambda k: int(k[len(key) + 1 :]),
    )
    return [data[k] for k in parts] if parts else None


def load_npz(path: str | Path, **kwargs) -> Demonstrations:
    """Read demonstrations from ``path`` (see the module docstring for the keys).

    ``kwargs`` go to :class:`Demonstrations` (e.g. ``shift_to_goal=True``).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"path: expected an existing .npz file, got {str(path)!r}")
    with np.load(path, allow_pickle=False) as data:
        positions = _collect(data, "positions")
        if positions is None:
            raise DataError(
                f"{path}: expected key 'positions' or 'positions_0', 'positions_1', ...; found {sorted(data.files)}"
            )
        velocities = _collect(data, "velocities")
        times = _collect(data, "times")
        dt = data["dt"] if "dt" in data else None
        if dt is not None:
            dt = float(dt) if np.ndim(dt) == 0 else [float(v) for v in dt]
        goal = data["goal"] if "goal" in data else kwargs.pop("goal", None)
    if velocities is None and times is None and dt is None:
        raise DataError(
            f"{path}: expected one of 'velocities', 'times' or 'dt' besides the positions"
        )
    return Demonstrations(
        positions, velocities, dt=dt if times is None else None, times=times, goal=goal, **kwargs
    )


def save_npz(path: str | Path, demos: Demonstrations) -> None:
    """Write ``demos`` in the format :func:`load_npz` reads (data coordinates, ``times``)."""
    arrays: dict[str, Any] = {"goal": demos.goal.numpy()}
    for k, (p, v, t) in enumerate(zip(demos.positions, demos.velocities, demos.times, strict=True)):
        arrays[f"positions_{k}"] = (p + demos.goal).numpy()
        arrays[f"velocities_{k}"] = v.numpy()
        arrays[f"times_{k}"] = t.numpy()
    np.savez(path, **arrays)
