"""Validated demonstrations ``xi^{t,n}`` with velocities ``xi_dot^{t,n}``."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import cast

import torch

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import DataError, DataWarning, ShapeError

__all__ = ["END_TOLERANCE", "Demonstrations"]

#: How far a demonstration may end from the goal, as a fraction of the data scale (the
#: largest distance of a point from the goal), and still be translated onto it.
END_TOLERANCE = 0.1


def _as_list(value, name: str) -> list[torch.Tensor]:
    if value is None:
        return []
    if isinstance(value, torch.Tensor) or hasattr(value, "__array__"):
        t = as_tensor(value, name, dtype=torch.float64)
        if t.ndim == 2:
            raise ShapeError(
                f"{name}: expected (n_demos, n_steps, n) or a list of (n_steps, n) arrays, got one 2-D array "
                f"of shape {tuple(t.shape)} (wrap a single demonstration in a list)"
            )
        if t.ndim != 3:
            raise ShapeError(
                f"{name}: expected shape (n_demos, n_steps, n), got shape {tuple(t.shape)}"
            )
        return list(t.unbind(0))
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [as_tensor(v, f"{name}[{k}]", dtype=torch.float64) for k, v in enumerate(value)]
    raise DataError(
        f"{name}: expected a tensor/array or a list of them, got {type(value).__name__}"
    )


def _savgol(pos: list[torch.Tensor], window) -> list[torch.Tensor]:
    """Savitzky-Golay (cubic, ``window`` samples) along each demonstration, end points kept."""
    if isinstance(window, bool) or not isinstance(window, int) or window < 5 or window % 2 == 0:
        raise DataError(f"smooth: expected an odd window length >= 5 (samples), got {window!r}")
    from scipy.signal import savgol_filter

    out = []
    for k, p in enumerate(pos):
        if p.ndim != 2 or p.shape[0] < window:
            raise DataError(
                f"smooth: expected demonstrations of at least {window} points, positions[{k}] has shape {tuple(p.shape)}"
            )
        q = torch.from_numpy(savgol_filter(p.numpy(), window, 3, axis=0, mode="interp"))
        q[0], q[-1] = p[0], p[-1]
        out.append(q.to(p.dtype))
    return out


class Demonstrations:
    """Demonstrations of one motion that ends at a common goal.

    Positions are stored relative to the goal (the goal is the origin); the goal
    itself is kept in :attr:`goal` (data coordinates).

    Parameters
    ----------
    positions : list of array, each shape (n_steps_k, n), or array (n_demos, n_steps, n)
        Positions in data coordinates.
    velocities : same layout as ``positions``, optional
        Velocities.  If absent, they are computed from ``times`` or ``dt`` by finite
        differences (central inside, one-sided at the ends, zero at the last point).
    dt : float or sequence of float, optional
        Constant time step, one for all or one per demonstration.
    times : list of array, each shape (n_steps_k,), optional
        Time stamps, strictly increasing.  One of ``times`` and ``dt`` is required.
    goal : array, shape (n,), optional
        The goal.  Default: the mean of the demonstrations' end points.
    goal_tol : float, optional
        How far (data units) a demonstration may end from the goal and still be used.
        Default: ``END_TOLERANCE`` (10%) of the data scale, the largest distance of a
        demonstration point from the goal.  A demonstration that ends off the goal but
        within it is translated onto the goal (recorded data: sensor noise, a subsampling
        that drops the exact end), and a :class:`~lsdtorch.exceptions.DataWarning` says
        which and by how much; one that ends farther away raises :class:`DataError`.
    shift_to_goal : bool
        Translate every demonstration onto the goal, however far it ends (no warning).
    smooth : int, optional
        Savitzky-Golay smoothing of noisy recorded positions before anything else
        (``scipy.signal.savgol_filter``, cubic, this odd window length in samples; each
        demonstration's first and last points are kept): for finite-difference
        velocities of noisy data (``benchmarks/generalisation.py`` measures it).
        Default: none.

    Examples
    --------
    >>> import torch
    >>> t = torch.linspace(0, 1, 50, dtype=torch.float64)
    >>> xi = torch.stack([1 - t, (1 - t) ** 2], -1)
    >>> demos = Demonstrations([xi], dt=t[1].item())
    >>> demos.n, demos.n_demos, demos.goal.tolist()
    (2, 1, [0.0, 0.0])
    """

    def __init__(
        self,
        positions,
        velocities=None,
        *,
        dt: float | Sequence[float] | None = None,
        times=None,
        goal=None,
        goal_tol: float | None = None,
        shift_to_goal: bool = False,
        smooth: int | None = None,
    ):
        pos = _as_list(positions, "positions")
        if smooth is not None:
            pos = _savgol(pos, smooth)
        if not pos:
            raise DataError("positions: expected at least one demonstration, got none")
        n = pos[0].shape[-1] if pos[0].ndim == 2 else None
        for k, p in enumerate(pos):
            if p.ndim != 2 or n is None or p.shape[-1] != n or n < 1:
                raise ShapeError(
                    f"positions[{k}]: expected shape (n_steps, {'n' if n is None else n}), got shape {tuple(p.shape)}"
                )
            if p.shape[0] < 2:
                raise DataError(f"positions[{k}]: expected at least 2 points, got {p.shape[0]}")
            check_finite(p, f"positions[{k}]")
            if float((p - p[0]).abs().max()) == 0.0:
                raise DataError(
                    f"positions[{k}]: expected a demonstration that moves, got {p.shape[0]} identical points"
                )
        self.n = int(cast(int, n))  # checked above: every demonstration has n columns

        times_l = self._times(pos, dt, times)
        vel = _as_list(velocities, "velocities")
        if vel:
            if len(vel) != len(pos):
                raise ShapeError(
                    f"velocities: expected {len(pos)} demonstrations like positions, got {len(vel)}"
                )
            for k, (p, v) in enumerate(zip(pos, vel, strict=True)):
                if v.shape != p.shape:
                    raise ShapeError(
                        f"velocities[{k}]: expected shape {tuple(p.shape)} like positions[{k}], got {tuple(v.shape)}"
                    )
                check_finite(v, f"velocities[{k}]")
        else:
            vel = [self._finite_difference(p, t) for p, t in zip(pos, times_l, strict=True)]

        ends = torch.stack([p[-1] for p in pos])
        if goal is None:
            goal_t = ends.mean(0)
        else:
            goal_t = as_tensor(goal, "goal", dtype=torch.float64).reshape(-1)
            if goal_t.shape != (self.n,):
                raise ShapeError(
                    f"goal: expected shape ({self.n},), got shape {tuple(goal_t.shape)}"
                )
            check_finite(goal_t, "goal")
        scale = float((torch.cat(pos) - goal_t).norm(dim=-1).max()) or 1.0
        if goal_tol is None:
            goal_tol = END_TOLERANCE * scale
        check_positive(goal_tol, "goal_tol", allow_zero=True)
        miss = (ends - goal_t).norm(dim=-1)
        if not shift_to_goal and (miss > goal_tol).any():
            k = int(miss.argmax())
            raise DataError(
                f"positions[{k}]: expected every demonstration to end at the goal {goal_t.tolist()} "
                f"(within goal_tol={goal_tol:.3g}, {goal_tol / scale:.1%} of the data scale {scale:.4g}), "
                f"but it ends {float(miss[k]):.4g} away ({int((miss > goal_tol).sum())} of {len(pos)} miss); "
                f"pass shift_to_goal=True to translate each demonstration onto the goal, or a larger goal_tol"
            )
        off = miss > 1e-9 * scale
        if off.any():
            if not shift_to_goal:
                which = off.nonzero()[:, 0].tolist()
                warnings.warn(
                    f"Demonstrations: {len(which)} of {len(pos)} demonstrations end off the goal "
                    f"{[round(float(c), 6) for c in goal_t]} (by up to {float(miss.max()):.4g}, "
                    f"{float(miss.max()) / scale:.2%} of the data scale; goal_tol={goal_tol:.3g}); "
                    f"translated onto it: demonstrations {which}",
                    DataWarning,
                    stacklevel=2,
                )
            pos = [p - (p[-1] - goal_t) for p in pos]
        self.goal = goal_t
        self.positions = [p - goal_t for p in pos]
        self.velocities = vel
        self.times = times_l

    @staticmethod
    def _times(pos: list[torch.Tensor], dt, times) -> list[torch.Tensor]:
        if times is not None and dt is not None:
            raise DataError("dt: expected either dt or times, got both")
        if times is not None:
            tl = (
                _as_list(times, "times")
                if not isinstance(times, torch.Tensor) or times.ndim != 2
                else list(times.to(torch.float64).unbind(0))
            )
            if len(tl) != len(pos):
                raise ShapeError(f"times: expected {len(pos)} arrays like positions, got {len(tl)}")
            out = []
            for k, (t, p) in enumerate(zip(tl, pos, strict=True)):
                t = t.reshape(-1)
                if t.shape[0] != p.shape[0]:
                    raise ShapeError(
                        f"times[{k}]: expected {p.shape[0]} stamps like positions[{k}], got {t.shape[0]}"
                    )
                check_finite(t, f"times[{k}]")
                steps = t.diff()
                if (steps <= 0).any():
                    i = int((steps <= 0).nonzero()[0])
                    raise DataError(
                        f"times[{k}]: expected strictly increasing stamps, got step {float(steps[i]):.4g} at index {i}"
                    )
                out.append(t - t[0])
            return out
        if dt is None:
            raise DataError("dt: expected a time step (or times=...), got neither")
        dts = (
            list(dt)
            if isinstance(dt, Sequence | torch.Tensor) and not isinstance(dt, str)
            else [dt] * len(pos)
        )
        if len(dts) != len(pos):
            raise ShapeError(
                f"dt: expected one step or {len(pos)} (one per demonstration), got {len(dts)}"
            )
        out = []
        for k, (d, p) in enumerate(zip(dts, pos, strict=True)):
            d = float(d)
            check_positive(d, f"dt[{k}]" if len(dts) > 1 else "dt")
            out.append(torch.arange(p.shape[0], dtype=torch.float64) * d)
        return out

    @staticmethod
    def _finite_difference(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        v = torch.empty_like(p)
        v[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2]).unsqueeze(-1)
        v[0] = (p[1] - p[0]) / (t[1] - t[0])
        v[-1] = 0.0
        return v

    @property
    def n_demos(self) -> int:
        """Number of demonstrations."""
        return len(self.positions)

    def stacked(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All points and velocities, goal-relative: two ``(sum n_steps, n)`` tensors."""
        return torch.cat(self.positions), torch.cat(self.velocities)

    def dts(self) -> list[torch.Tensor]:
        """Per demonstration, the ``(n_steps - 1,)`` time steps."""
        return [t.diff() for t in self.times]

    def __len__(self) -> int:
        return self.n_demos

    def __repr__(self) -> str:
        steps = sorted({p.shape[0] for p in self.positions})
        return f"Demonstrations(n_demos={self.n_demos}, n={self.n}, n_steps={steps}, goal={self.goal.tolist()})"
