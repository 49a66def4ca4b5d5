"""Validated demonstrations ``xi^{t,n}`` with velocities ``xi_dot^{t,n}``."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import DataError, DataWarning, ShapeError

__all__ = [
    "END_TOLERANCE",
    "NOISE_RATIO",
    "Demonstrations",
    "gcv_window",
    "noise_variance",
    "roughness",
    "velocity_window",
]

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


#: Noise is detected in a demonstration whose rms second difference exceeds this fraction
#: of its rms first difference: white noise of standard deviation ``sigma`` on steps of
#: length ``s`` gives ``sqrt(6 sigma^2 / (s^2 + 2 sigma^2))`` (``0.5``: ``sigma = 0.21 s``;
#: ``1.73`` for noise alone); the 30 clean LASA motions give at most 0.04, with noise of
#: 0.5 or 2 mm at least 1.69 (measured over every demonstration).
NOISE_RATIO = 0.5

#: The Savitzky-Golay windows ``smooth="auto"`` chooses among (odd, samples; those a
#: demonstration is long enough for, :func:`velocity_window`).
AUTO_WINDOWS = tuple(range(5, 502, 2))


def roughness(p: torch.Tensor) -> float:
    """The rms second difference of a demonstration over its rms first difference
    (:data:`NOISE_RATIO`), ``(n_steps, n) -> float``."""
    d1 = p.diff(dim=0)
    d2 = d1.diff(dim=0)
    den = float(d1.pow(2).sum(-1).mean().sqrt())
    return float(d2.pow(2).sum(-1).mean().sqrt()) / den if den > 0 and len(d2) else 0.0


def _odd_extension(y: np.ndarray, half: int) -> np.ndarray:
    """``y`` (``(n_steps, n)``) extended by ``half`` samples at each end by point reflection
    through its end points (``2 y_0 - y_k`` before the start, ``2 y_N - y_{N-k}`` after the
    end; ``scipy.signal.filtfilt``'s default ``padtype="odd"``): a continuation with the
    ends' position and velocity, so a symmetric filter keeps the end points exactly."""
    head = 2 * y[0] - y[half:0:-1]
    tail = 2 * y[-1] - y[-2 : -half - 2 : -1]
    return np.concatenate([head, y, tail])


def _savgol_one(y: np.ndarray, window: int) -> np.ndarray:
    """Cubic Savitzky-Golay of ``y`` (``(n_steps, n)``, ``n_steps > window // 2 + 1``) over
    its odd extension (:func:`_odd_extension`): every sample, the ends included, from the
    same centred window, so the curve keeps its first and last points and has no step or
    kink where the ends' windows meet the inside's."""
    from scipy.signal import savgol_filter

    half = window // 2
    out = savgol_filter(_odd_extension(y, half), window, 3, axis=0, mode="interp")
    out = out[half : half + len(y)]
    out[0], out[-1] = y[0], y[-1]  # exact already, to rounding
    return out


def _savgol_trace(window: int, n_steps: int) -> float:
    """The trace of :func:`_savgol_one`'s smoother matrix on ``n_steps`` samples: the
    central weight ``c_0`` inside, ``c_0 - c_{2i}`` at ``i`` samples from an end (the
    reflected copy of sample ``i``), 1 at each end point (kept)."""
    from scipy.signal import savgol_coeffs

    c = savgol_coeffs(window, 3)
    half = window // 2
    diag = np.full(n_steps, c[half])
    i = np.arange(1, min(half // 2, (n_steps - 1) // 2) + 1)
    diag[i] -= c[half - 2 * i]
    diag[n_steps - 1 - i] -= c[half - 2 * i]
    diag[0] = diag[-1] = 1.0
    return float(diag.sum())


def gcv_window(p: torch.Tensor, windows: Sequence[int] = AUTO_WINDOWS) -> int:
    """The Savitzky-Golay window (cubic, end points kept: :func:`_savgol_one`) of least
    generalised cross-validation score ``(RSS / N) / (1 - tr(H) / N)^2`` for one
    demonstration ``(n_steps, n)`` (``H``: the smoother matrix, :func:`_savgol_trace`;
    ``tr(H) / N`` is about the filter's central weight ``c_0(w)``)."""
    y = p.numpy()

    def score(w: int) -> float:
        rss = float(((_savgol_one(y, w) - y) ** 2).sum(-1).mean())
        return rss / (1 - _savgol_trace(w, len(y)) / len(y)) ** 2

    return _least(score, windows, len(y))


#: :func:`_least`: windows scored per round (the first round spread geometrically).
SEARCH_POINTS = 12


def _least(score, windows: Sequence[int], n_steps: int) -> int:
    """The window of ``windows`` (increasing) of least ``score``, among those a
    demonstration of ``n_steps`` points takes (``3 < w <= n_steps - 2``).

    Coarse to fine: :data:`SEARCH_POINTS` windows spread geometrically, then evenly
    spaced ones between the best one's neighbours, until the bracket holds no more than
    that many, which are all scored (about 40 scores for LASA's 249 windows, each
    score a smoothing; the scores are smooth in the window, with one minimum on LASA at
    0.5 and 2 mm noise).  Ties go to the narrower window.
    """
    valid = []
    for w in windows:
        if w > n_steps - 2 or w <= 3:
            break
        valid.append(w)
    if not valid:
        raise DataError(
            f"smooth: expected demonstrations of at least {min(windows) + 2} points to choose a "
            f"window, got {n_steps}"
        )
    seen: dict[int, float] = {}

    def best_of(idx) -> int:
        for i in idx:
            if i not in seen:
                seen[i] = score(valid[i])
        return min(idx, key=lambda i: (seen[i], i))

    k = SEARCH_POINTS
    idx = sorted({int(round(i)) for i in np.geomspace(1, len(valid), k) - 1})
    while True:
        b = best_of(idx)
        lo, hi = idx[max(idx.index(b) - 1, 0)], idx[min(idx.index(b) + 1, len(idx) - 1)]
        if hi - lo + 1 <= k:
            return valid[best_of(list(range(lo, hi + 1)))]
        idx = sorted({int(round(i)) for i in np.linspace(lo, hi, k)})


def _savgol_entries(window: int, n_steps: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Entries ``H[i, j]`` of :func:`_savgol_one`'s smoother matrix on ``n_steps`` samples:
    the cubic weights ``c`` of the offset ``j - i``, less those of the reflected copies
    (``i + j`` before the start, ``2 (N - 1) - i - j`` after the end), plus twice the
    weights that fall past an end on that end point."""
    from scipy.signal import savgol_coeffs

    half, last = window // 2, n_steps - 1
    c = savgol_coeffs(window, 3)  # symmetric: c[half + o] is the weight of offset o
    tail = np.concatenate([np.cumsum(c[::-1])[::-1], [0.0]])  # tail[half + o]: sum of c(>= o)

    def cc(o):
        return np.where(np.abs(o) <= half, c[np.clip(half + o, 0, window - 1)], 0.0)

    def beyond(o):  # the weights of offsets >= o
        return np.where(o > half, 0.0, tail[np.clip(half + o, 0, window)])

    h = cc(j - i) - (j >= 1) * cc(i + j) - (j <= last - 1) * cc(2 * last - i - j)
    h = h + (j == 0) * 2 * beyond(i + 1) + (j == last) * 2 * beyond(last + 1 - i)
    keep = (i == 0) | (i == last)  # the end points are kept: rows e_0 and e_N
    return np.where(keep, (i == j).astype(float), h)


@functools.lru_cache(maxsize=4096)
def _velocity_variance(window: int, n_steps: int) -> float:
    """``|D H|_F^2``: the variance of the velocities ``D H y`` summed over the samples, per
    unit noise variance, ``H`` the smoother matrix (:func:`_savgol_entries`) and ``D`` the
    finite differences of :meth:`Demonstrations._finite_difference` in samples; rows away
    from the ends are the interior kernel's, the ends' rows exact."""
    from scipy.signal import savgol_coeffs

    half, last = window // 2, n_steps - 1
    kernel = np.convolve(savgol_coeffs(window, 3), [0.5, 0.0, -0.5])
    edge = half + 2  # rows 0..edge-1 and last-edge+1..last touch an end

    def h(a, b):
        return _savgol_entries(window, n_steps, a, b)

    if 2 * edge >= n_steps:  # short: the whole matrix
        i, j = np.meshgrid(np.arange(n_steps), np.arange(n_steps), indexing="ij")
        return float((_differences(h(i, j)) ** 2).sum())
    rows = np.arange(edge)
    cols = np.arange(min(n_steps, edge + half + 2))
    i, j = np.meshgrid(rows, cols, indexing="ij")
    inside = (h(i + 1, j) - h(np.maximum(i - 1, 0), j)) / 2
    inside[0] = h(i[0] * 0 + 1, j[0]) - h(i[0] * 0, j[0])  # forward at the start
    start = float((inside**2).sum())
    # the end: rows last-r, by the reflection symmetry of H the start's rows mirrored, but
    # D is not symmetric (central inside, zero at the last row): computed the same way
    ie, je = last - i, last - j
    outside = (h(np.minimum(ie + 1, last), je) - h(ie - 1, je)) / 2
    outside[0] = 0.0  # the last velocity is set to zero
    end = float((outside**2).sum())
    middle = max(0, n_steps - 2 * edge) * float((kernel**2).sum())
    return start + end + middle


def _differences(y: np.ndarray) -> np.ndarray:
    """:meth:`Demonstrations._finite_difference` in samples (unit time step)."""
    v = np.zeros_like(y)
    v[1:-1] = (y[2:] - y[:-2]) / 2
    v[0] = y[1] - y[0]
    return v


def noise_variance(p: torch.Tensor) -> float:
    """The noise variance per coordinate of a demonstration ``(n_steps, n)``, from its
    second differences: ``mean |y_{t+1} - 2 y_t + y_{t-1}|^2 / (6 n)`` (white noise of
    variance ``sigma^2`` gives ``6 sigma^2`` per coordinate; a curve sampled as densely as
    LASA adds about ``1e-4`` of that at 2 mm, :data:`NOISE_RATIO`)."""
    d2 = p.diff(dim=0).diff(dim=0)
    return float(d2.pow(2).mean()) / 6 if len(d2) else 0.0


def velocity_window(
    p: torch.Tensor, windows: Sequence[int] = AUTO_WINDOWS, pilot: int | None = None
) -> int:
    """The Savitzky-Golay window (cubic, end points kept: :func:`_savgol_one`) of least
    estimated error of the *velocities* the fit learns from -- the finite differences
    ``D q`` of the smoothed positions ``q = H_w y`` -- for one demonstration ``(n_steps, n)``.

    A plug-in rule: the error ``E |D (H_w y - x)|^2`` (``x`` the noise-free positions) is
    the squared bias ``|D (H_w - I) x|^2`` plus the variance ``n sigma^2 |D H_w|_F^2``
    (:func:`_velocity_variance`), with ``x`` estimated by a pilot smoothing (the window of
    least generalised cross-validation score of the positions, :func:`gcv_window`, unless
    ``pilot`` is given) and the noise variance ``sigma^2`` by the second differences
    (:func:`noise_variance`).  A velocity is a difference of positions, so its best window
    is wider than the positions' (LASA at 2 mm noise: 1.5 to 2 times).
    """
    y = p.numpy()
    var = noise_variance(p) * y.shape[1]
    x = _savgol_one(y, gcv_window(p, windows) if pilot is None else pilot)

    def score(w: int) -> float:
        bias = float((_differences(_savgol_one(x, w) - x) ** 2).sum())
        return bias + var * _velocity_variance(w, len(y))

    return _least(score, windows, len(y))


def _savgol(pos: list[torch.Tensor], window) -> list[torch.Tensor]:
    """Savitzky-Golay (cubic, ``window`` samples) along each demonstration, end points kept
    (:func:`_savgol_one`)."""
    if isinstance(window, bool) or not isinstance(window, int) or window < 5 or window % 2 == 0:
        raise DataError(f"smooth: expected an odd window length >= 5 (samples), got {window!r}")
    out = []
    for k, p in enumerate(pos):
        if p.ndim != 2 or p.shape[0] < window:
            raise DataError(
                f"smooth: expected demonstrations of at least {window} points, positions[{k}] has shape {tuple(p.shape)}"
            )
        out.append(torch.from_numpy(_savgol_one(p.numpy(), window)).to(p.dtype))
    return out


class Demonstrations:
    """Demonstrations of one motion, each ending at the goal -- a common one, or its own.

    Positions are stored relative to each demonstration's goal (the goal is the
    origin); the goals are kept in :attr:`goals` (data coordinates) and their mean in
    :attr:`goal`, the goal a fitted policy starts with.  A robot task whose target moves
    from episode to episode (a drawer, a cube) gives each demonstration's own goal
    (``goals=``) or the target it saw (``targets=``, the offset from target to end point
    then learned); the policy learns the motion goal-relative and is re-targeted per
    episode (``policy.goal = g`` or ``policy.target = t``).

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
        The common goal.  Default: the mean of the demonstrations' end points.
    goals : array, shape (n_demos, n), optional
        Each demonstration's own goal (data coordinates): demonstrations that end at
        different points (a target that moved between recordings).  Each is learned
        relative to its goal; :attr:`goal` is their mean.  Exclusive with ``goal`` and
        ``targets``.
    targets : array, shape (n_demos, n), optional
        The target each demonstration was recorded for (e.g. the object's position the
        robot saw), when the motion ends at a fixed offset from it rather than at it:
        each demonstration is learned relative to its own end point, and the offset
        from target to end point is learned as the mean of ``end_k - target_k``
        (:attr:`target_offset`, with the spread of the ends about it in
        :attr:`target_spread`); a fitted policy carries it, so ``policy.target = t``
        sets its goal to ``t + target_offset``.  Exclusive with ``goal`` and ``goals``.
        An offset longer than the data scale (targets in other units or another frame)
        raises :class:`DataError`.
    goal_tol : float, optional
        How far (data units) a demonstration may end from its goal and still be used.
        Default: ``END_TOLERANCE`` (10%) of the data scale, the largest distance of a
        demonstration point from its goal.  A demonstration that ends off its goal but
        within it is translated onto the goal (recorded data: sensor noise, a subsampling
        that drops the exact end), and a :class:`~lsdtorch.exceptions.DataWarning` says
        which and by how much; one that ends farther away raises :class:`DataError`.
        With ``targets``: the spread of the end points about ``target + target_offset``
        beyond it gives a :class:`~lsdtorch.exceptions.DataWarning` (a policy
        re-targeted from a target ends that far from where the demonstrations did).
    shift_to_goal : bool
        Translate every demonstration onto its goal, however far it ends (no warning).
    smooth : int, "auto" or None
        Savitzky-Golay smoothing of noisy recorded positions (cubic, this odd window
        length in samples, over the odd extension of each demonstration -- reflected
        through its first and last points, as ``scipy.signal.filtfilt`` pads -- so both
        are kept and the velocities have no step at the ends), for finite-difference
        velocities of noisy data (``benchmarks/generalisation.py`` measures it).
        ``"auto"`` (default): only the demonstrations where noise is detected (rms
        second difference above :data:`NOISE_RATIO` of the rms first difference; clean
        LASA is far below it), each with the window of least estimated error of its
        velocities (:func:`velocity_window`: a plug-in rule, noise variance from the
        second differences, a pilot curve from generalised cross-validation), said in a
        :class:`~lsdtorch.exceptions.DataWarning`; the windows are in
        :attr:`smoothing`.  ``None``: the positions as given.

    Examples
    --------
    >>> import torch
    >>> t = torch.linspace(0, 1, 50, dtype=torch.float64)
    >>> xi = torch.stack([1 - t, (1 - t) ** 2], -1)
    >>> demos = Demonstrations([xi], dt=t[1].item())
    >>> demos.n, demos.n_demos, demos.goal.tolist()
    (2, 1, [0.0, 0.0])

    Two recordings of one motion towards targets 1 m apart, each ending 5 cm past its target:

    >>> ends = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    >>> two = Demonstrations([xi + ends[0] + 0.05, xi + ends[1] + 0.05], dt=t[1].item(), targets=ends)
    >>> [round(v, 6) for v in two.target_offset.tolist()], two.goals.tolist()
    ([0.05, 0.05], [[0.05, 0.05], [1.05, 0.05]])
    """

    def __init__(
        self,
        positions,
        velocities=None,
        *,
        dt: float | Sequence[float] | None = None,
        times=None,
        goal=None,
        goals=None,
        targets=None,
        goal_tol: float | None = None,
        shift_to_goal: bool = False,
        smooth: int | str | None = "auto",
    ):
        pos = _as_list(positions, "positions")
        if smooth is not None and smooth != "auto":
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
        #: the Savitzky-Golay window applied to each demonstration (``None``: none)
        self.smoothing: list[int | None] = [smooth if isinstance(smooth, int) else None] * len(pos)
        if smooth == "auto":
            pos = self._auto_smooth(pos)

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
        given = [
            k for k, v in (("goal", goal), ("goals", goals), ("targets", targets)) if v is not None
        ]
        if len(given) > 1:
            raise DataError(
                f"{given[1]}: expected one of goal (a common goal), goals (one per demonstration) "
                f"and targets (one per demonstration, offset learned), got {' and '.join(given)}"
            )
        self.targets: torch.Tensor | None = None
        self.target_offset: torch.Tensor | None = None
        self.target_spread = 0.0
        if targets is not None:
            self.targets = self._per_demo(targets, "targets", len(pos))
            self.target_offset = (ends - self.targets).mean(0)
            goal_k = ends.clone()  # each demonstration relative to its own end point
        elif goals is not None:
            goal_k = self._per_demo(goals, "goals", len(pos))
        else:
            if goal is None:
                goal_t = ends.mean(0)
            else:
                goal_t = as_tensor(goal, "goal", dtype=torch.float64).reshape(-1)
                if goal_t.shape != (self.n,):
                    raise ShapeError(
                        f"goal: expected shape ({self.n},), got shape {tuple(goal_t.shape)}"
                    )
                check_finite(goal_t, "goal")
            goal_k = goal_t.expand(len(pos), -1)
        scale = max(float((p - g).norm(dim=-1).max()) for p, g in zip(pos, goal_k, strict=True))
        scale = scale or 1.0
        if goal_tol is None:
            goal_tol = END_TOLERANCE * scale
        check_positive(goal_tol, "goal_tol", allow_zero=True)
        if self.targets is not None:
            self._check_offset(ends, scale, goal_tol)
        miss = (ends - goal_k).norm(dim=-1)
        where = "its goal" if goals is not None else "the goal"
        if not shift_to_goal and (miss > goal_tol).any():
            k = int(miss.argmax())
            hint = (
                "pass shift_to_goal=True to translate each demonstration onto its goal, or a larger goal_tol"
                if goals is not None
                else "demonstrations that end at different points: pass goals= (each one's own goal) "
                "or targets= (the target each was recorded for; the offset is learned); "
                "shift_to_goal=True translates each demonstration onto the goal; or a larger goal_tol"
            )
            raise DataError(
                f"positions[{k}]: expected every demonstration to end at {where} "
                f"{[round(float(c), 6) for c in goal_k[k]]} "
                f"(within goal_tol={goal_tol:.3g}, {goal_tol / scale:.1%} of the data scale {scale:.4g}), "
                f"but it ends {float(miss[k]):.4g} away ({int((miss > goal_tol).sum())} of {len(pos)} miss); "
                f"{hint}"
            )
        off = miss > 1e-9 * scale
        if off.any() and not shift_to_goal:
            which = off.nonzero()[:, 0].tolist()
            warnings.warn(
                f"Demonstrations: {len(which)} of {len(pos)} demonstrations end off {where} "
                f"(by up to {float(miss.max()):.4g}, {float(miss.max()) / scale:.2%} of the data "
                f"scale; goal_tol={goal_tol:.3g}); translated onto it: demonstrations {which}",
                DataWarning,
                stacklevel=2,
            )
        if off.any():  # each onto its goal (translated by how far it ends off it)
            pos = [p - (p[-1] - g) for p, g in zip(pos, goal_k, strict=True)]
        self.positions = [p - g for p, g in zip(pos, goal_k, strict=True)]
        self.goals = goal_k.clone()
        self.goal = self.goals.mean(0) if given and given[0] != "goal" else goal_k[0].clone()
        self.velocities = vel
        self.times = times_l

    def _auto_smooth(self, pos: list[torch.Tensor]) -> list[torch.Tensor]:
        """``smooth="auto"``: each demonstration where noise is detected (:func:`roughness`
        above :data:`NOISE_RATIO`) smoothed with its :func:`velocity_window`, said in a
        :class:`DataWarning`; the others as they are."""
        noisy = [k for k, p in enumerate(pos) if len(p) >= 7 and roughness(p) > NOISE_RATIO]
        if not noisy:
            return pos
        out = list(pos)
        for k in noisy:
            w = velocity_window(pos[k])
            out[k] = _savgol([pos[k]], w)[0]
            self.smoothing[k] = w
        windows = [self.smoothing[k] for k in noisy]
        warnings.warn(
            f"Demonstrations: noise detected in {len(noisy)} of {len(pos)} demonstrations "
            f"(rms second difference above {NOISE_RATIO} of the first): smoothed with "
            f"Savitzky-Golay windows {windows} (cubic, each of least estimated velocity error; "
            "Demonstrations.smoothing); smooth=None keeps the positions as recorded",
            DataWarning,
            stacklevel=3,
        )
        return out

    def _per_demo(self, value, name: str, count: int) -> torch.Tensor:
        """``goals`` / ``targets``: one finite ``(n,)`` point per demonstration, ``(count, n)``."""
        if isinstance(value, Sequence) and not isinstance(value, str) and value:
            rows = [as_tensor(v, f"{name}[{k}]", dtype=torch.float64) for k, v in enumerate(value)]
            if any(r.shape != (self.n,) for r in rows):
                k = next(k for k, r in enumerate(rows) if r.shape != (self.n,))
                raise ShapeError(
                    f"{name}[{k}]: expected a point of shape ({self.n},), got shape {tuple(rows[k].shape)}"
                )
            t = torch.stack(rows)
        else:
            t = as_tensor(value, name, dtype=torch.float64)
        if t.shape != (count, self.n):
            raise ShapeError(
                f"{name}: expected one point per demonstration, shape ({count}, {self.n}), "
                f"got shape {tuple(t.shape)}"
            )
        check_finite(t, name)
        return t

    def _check_offset(self, ends: torch.Tensor, scale: float, goal_tol: float) -> None:
        """The learned target offset: no longer than the data scale; its spread reported."""
        assert self.targets is not None and self.target_offset is not None
        length = float(self.target_offset.norm())
        if length > scale:
            raise DataError(
                f"targets: the demonstrations end {length:.4g} from their targets on average "
                f"(offset {[round(float(c), 6) for c in self.target_offset]}), more than the data "
                f"scale {scale:.4g}; expected targets in the positions' coordinates and units"
            )
        spread = (ends - self.targets - self.target_offset).norm(dim=-1)
        self.target_spread = float(spread.max())
        if self.target_spread > goal_tol:
            k = int(spread.argmax())
            warnings.warn(
                f"Demonstrations: the end points scatter about target + offset by up to "
                f"{self.target_spread:.4g} (demonstration {k}; goal_tol={goal_tol:.3g}, "
                f"{self.target_spread / scale:.1%} of the data scale): a policy re-targeted from a "
                "target ends about that far from where a demonstration would",
                DataWarning,
                stacklevel=3,
            )

    def demonstration(self, k: int) -> torch.Tensor:
        """Demonstration ``k`` in data coordinates, ``(n_steps_k, n)``: its positions about its goal."""
        if isinstance(k, bool) or not isinstance(k, int) or not -self.n_demos <= k < self.n_demos:
            raise DataError(f"k: expected a demonstration index in [0, {self.n_demos}), got {k!r}")
        return self.positions[k] + self.goals[k]

    def subset(self, keep: Sequence[int]) -> Demonstrations:
        """The demonstrations ``keep`` (indices), each at its goal, as they are: positions and
        times, no smoothing again, velocities finite differences of the positions (the
        held-out folds of the refinement and of the benchmarks).

        >>> from lsdtorch.datasets import load_lasa
        >>> load_lasa("Angle").subset([0, 2]).n_demos
        2
        """
        keep = list(keep)
        for k in keep:
            self.demonstration(k)  # checks the index
        positions = [self.demonstration(k) for k in keep]
        times = [self.times[k] for k in keep]
        if self.shared_goal:
            return Demonstrations(positions, times=times, goal=self.goal, smooth=None)
        return Demonstrations(positions, times=times, goals=self.goals[keep], smooth=None)

    @property
    def shared_goal(self) -> bool:
        """Whether every demonstration has the same goal (:attr:`goal`)."""
        return bool((self.goals == self.goal).all())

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
        if isinstance(dt, str | bytes | bool) or not isinstance(
            dt, int | float | Sequence | np.ndarray | np.number | torch.Tensor
        ):
            raise DataError(
                f"dt: expected a positive number or one per demonstration, got {type(dt).__name__}"
            )
        arr = dt.detach().cpu().numpy() if isinstance(dt, torch.Tensor) else np.asarray(dt)
        if arr.dtype.kind not in "fiu":
            raise DataError(f"dt: expected a number or numbers, got {arr.dtype} values")
        if arr.ndim > 1:
            raise ShapeError(
                f"dt: expected a number or one per demonstration, shape ({len(pos)},), "
                f"got shape {arr.shape}"
            )
        dts = [float(arr)] * len(pos) if arr.ndim == 0 else [float(d) for d in arr]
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
        goal = f"goal={self.goal.tolist()}" if self.shared_goal else f"goals={self.goals.tolist()}"
        return f"Demonstrations(n_demos={self.n_demos}, n={self.n}, n_steps={steps}, {goal})"
