"""Demonstrations from ``.npz`` files (the ``lsdtorch train <file.npz>`` format).

Format (NumPy ``.npz``, all arrays float unless noted):

* ``positions``: ``(n_demos, n_steps, n)`` when all demonstrations have the same
  length, **or** ``positions_0``, ``positions_1``, ... each ``(n_steps_k, n)``;
* at least one of ``velocities`` (same layout as positions, or ``velocities_<k>``),
  ``times`` (``(n_demos, n_steps)`` or ``times_<k>``), ``dt`` (scalar or ``(n_demos,)``);
  with velocities alone the time stamps are recovered from the path: a step takes its
  length over the mean of its two end speeds;
* optionally ``goal`` ``(n,)`` (default: the common end point), **or** ``goals``
  ``(n_demos, n)`` (or ``goals_<k>``, each ``(n,)``: each demonstration's own goal), **or**
  ``targets`` ``(n_demos, n)`` (or ``targets_<k>`` / ``target_<k>``: the target each
  demonstration was recorded for; the offset from target to end point is learned,
  :class:`Demonstrations`).

Other keys are ignored (they may carry extra data such as dependent dimensions).  A file
that is not a readable ``.npz`` (empty, truncated, corrupt, text, pickled or object
arrays) raises :class:`~lsdtorch.exceptions.DataError` naming the file.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import DataError, LSDError
from ._demonstrations import Demonstrations

__all__ = ["load_npz", "save_npz"]


def _collect(data: dict, key: str):
    if key in data:
        return data[key]
    parts = sorted(
        (k for k in data if k.startswith(key + "_") and k[len(key) + 1 :].isdigit()),
        key=lambda k: int(k[len(key) + 1 :]),
    )
    return [data[k] for k in parts] if parts else None


def _as_rows(value):
    """A ``(n_demos, n_steps)`` array of stamps -> a list of rows (lists pass through)."""
    if isinstance(value, np.ndarray) and value.ndim == 2:
        return list(value)
    return value


def _times_from_velocities(p: np.ndarray, v: np.ndarray, name: str) -> np.ndarray:
    """Stamps of a path ``p`` (T, n) sampled with velocities ``v`` (T, n)."""
    p, v = np.asarray(p, dtype=np.float64), np.asarray(v, dtype=np.float64)
    if p.ndim != 2 or v.shape != p.shape:
        raise DataError(
            f"{name}: expected velocities of shape {p.shape} like the positions, got {v.shape}"
        )
    step = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    speed = np.linalg.norm(v, axis=-1)
    mean = 0.5 * (speed[1:] + speed[:-1])
    moving = step > 0
    if (moving & ~(mean > 0)).any():
        i = int(np.nonzero(moving & ~(mean > 0))[0][0])
        raise DataError(
            f"{name}: the positions move at step {i} while both velocities are zero; "
            f"velocities alone cannot give its duration, add 'times' or 'dt' to the file"
        )
    dt = np.where(moving, step / np.where(mean > 0, mean, 1.0), 0.0)
    if not moving.any():
        raise DataError(f"{name}: expected a demonstration that moves")
    dt[~moving] = np.median(dt[moving])  # a pause: a typical step
    return np.concatenate([[0.0], np.cumsum(dt)])


def load_npz(path: str | Path, **kwargs) -> Demonstrations:
    """Read demonstrations from ``path`` (see the module docstring for the keys).

    ``kwargs`` go to :class:`Demonstrations` (e.g. ``shift_to_goal=True``).

    Raises
    ------
    DataError
        The file is missing or not a readable ``.npz`` of that layout.
    ShapeError
        Arrays of inconsistent shapes.

    Examples
    --------
    >>> import tempfile, numpy as np
    >>> t = np.linspace(0.0, 1.0, 50)
    >>> p = np.stack([1 - t, (1 - t) ** 2], -1)[None]  # (1 demo, 50 steps, n=2)
    >>> f = tempfile.mktemp(suffix=".npz"); np.savez(f, positions=p, dt=0.02)
    >>> load_npz(f).n
    2
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"path: expected an existing .npz file, got {str(path)!r}")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise DataError(
                f"{path}: expected a .npz archive of named arrays (numpy.savez), got a single "
                f"{type(data).__name__}"
            )
        with data:
            arrays = {k: data[k] for k in data.files}
    except LSDError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, TypeError) as e:
        raise DataError(
            f"{path}: expected a NumPy .npz file (numpy.savez), it cannot be read: "
            f"{type(e).__name__}: {e}"
        ) from e
    for k, a in arrays.items():
        if a.dtype.kind not in "fiu":
            raise DataError(f"{path}: key {k!r}: expected a numeric array, got dtype {a.dtype}")
    positions = _collect(arrays, "positions")
    if positions is None:
        raise DataError(
            f"{path}: expected key 'positions' or 'positions_0', 'positions_1', ...; found {sorted(arrays)}"
        )
    velocities = _collect(arrays, "velocities")
    times = _as_rows(_collect(arrays, "times"))
    dt_array = arrays.get("dt")
    dt: float | list[float] | None = None
    if dt_array is not None:
        dt = float(dt_array) if np.ndim(dt_array) == 0 else [float(v) for v in np.ravel(dt_array)]
    points = {
        "goal": arrays.get("goal"),
        "goals": _points(arrays, "goals"),
        "targets": _points(arrays, "targets", "target"),
    }
    for key, value in points.items():
        if value is not None and kwargs.get(key) is not None:
            raise DataError(
                f"{key}: given both in {path} (key {key!r}) and as an argument; expected one of them"
            )
        if value is None:
            points[key] = kwargs.pop(key, None)
        else:
            kwargs.pop(key, None)
    if velocities is None and times is None and dt is None:
        raise DataError(
            f"{path}: expected one of 'velocities', 'times' or 'dt' besides the positions"
        )
    if times is None and dt is None:  # velocities alone
        times = [
            _times_from_velocities(p, v, f"{path}: demonstration {k}")
            for k, (p, v) in enumerate(zip(positions, velocities, strict=False))
        ]
        if len(velocities) != len(positions):
            raise DataError(
                f"{path}: expected {len(positions)} velocity arrays like the positions, "
                f"got {len(velocities)}"
            )
    return Demonstrations(
        positions, velocities, dt=dt if times is None else None, times=times, **points, **kwargs
    )


def _points(arrays: dict, *keys: str):
    """One point per demonstration under ``key`` ``(n_demos, n)`` or ``key_<k>`` (the first
    of ``keys`` found), as an array or a list, or ``None``."""
    for key in keys:
        value = _collect(arrays, key)
        if value is not None:
            return value
    return None


def save_npz(path: str | Path, demos: Demonstrations) -> None:
    """Write ``demos`` in the format :func:`load_npz` reads (data coordinates, ``times``).

    Written atomically (a failed write keeps any previous file); ``.npz`` is appended to
    a path without it, as :func:`numpy.savez` does."""
    arrays: dict[str, Any] = (
        {"targets": demos.targets.numpy()}
        if demos.targets is not None
        else {"goal": demos.goal.numpy()}
        if demos.shared_goal
        else {"goals": demos.goals.numpy()}
    )
    for k, (v, t) in enumerate(zip(demos.velocities, demos.times, strict=True)):
        arrays[f"positions_{k}"] = demos.demonstration(k).numpy()
        arrays[f"velocities_{k}"] = v.numpy()
        arrays[f"times_{k}"] = t.numpy()
    from .._files import atomic_write

    path = Path(path)
    if path.suffix != ".npz":  # as numpy.savez names it
        path = path.with_name(path.name + ".npz")
    atomic_write(path, lambda tmp: np.savez(tmp, **arrays))
