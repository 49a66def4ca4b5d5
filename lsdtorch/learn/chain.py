"""Fit a motion that leaves its goal before it reaches it as a chain of stable policies.

One policy's energy ``V`` falls towards the goal along every path the policy takes, so a
demonstration that first moves *away* from its goal (the drawer push: up over the
handle, back, down, then forward) cannot be its path.  :func:`fit_chain` splits each
demonstration where it has moved farthest back out (:func:`~lsdtorch.datasets.via_indices`), fits one policy
per leg with :func:`~lsdtorch.fit` (each leg ending at its own via point), fits where each
via point lies for a new episode (:func:`fit_via_points`) and returns a
:class:`~lsdtorch.models.chain.PolicyChain`.  A demonstration set that only approaches its
goal gives a chain of one policy: the plain fit.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import torch

from ..datasets import Demonstrations, split_legs, via_indices
from ..datasets._legs import RISE_FRACTION
from ..exceptions import ConfigError, DataError
from ..models.chain import PolicyChain
from .config import FitConfig
from .fit import FitResult, fit

#: A leg hands over within this fraction of its median length of its via point (LASA
#: Sshape, NShape, Leaf_1: SEA 179, 212, 121 mm^2 at 0.1; 164, 149, 77 at 0.02; the drawer's
#: path the same at both).
SWITCH_FRACTION = 0.02
#: A via point is kept when the held-out demonstrations' via points lie within this
#: fraction of its leg's median length of where its form predicts them (the drawer file:
#: 0.14-0.20 over its leave-one-out folds; LASA's split motions 0.03-0.08; GShape, whose
#: demonstrations turn back at different curls, 0.36).
VIA_AGREEMENT = 0.3


@dataclass(frozen=True)
class ViaFit:
    """Where one via point lies for a new episode: ``p = g + offset + gain (x0 - g)``.

    Attributes
    ----------
    kind : str
        The form chosen by leave-one-demonstration-out: ``"goal"`` (a fixed offset from
        the goal), ``"start"`` (a fixed offset from the start) or ``"linear"`` (ridge
        regression on the start relative to the goal).
    offset : torch.Tensor, shape (n,)
    gain : torch.Tensor, shape (n, n)
    held_out_error : dict
        Each form's mean leave-one-out distance from the demonstrations' via points
        (data units; ``nan`` with a single demonstration).
    """

    kind: str
    offset: torch.Tensor
    gain: torch.Tensor
    held_out_error: dict[str, float]


def _via_form(kind: str, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(offset, gain)`` of form ``kind`` fitted to starts ``x`` and via points ``y``
    (both ``(N, n)``, relative to the goals)."""
    n = x.shape[-1]
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    if kind == "goal":
        return y.mean(0), torch.zeros_like(eye)
    if kind == "start":
        return (y - x).mean(0), eye
    xc, yc = x - x.mean(0), y - y.mean(0)
    gram = xc.T @ xc
    ridge = 1e-2 * float(gram.trace()) / n + 1e-12 * float((x * x).sum() + 1.0)
    gain = torch.linalg.solve(gram + ridge * eye, xc.T @ yc).T
    return y.mean(0) - gain @ x.mean(0), gain


def fit_via_points(starts: torch.Tensor, goals: torch.Tensor, vias: torch.Tensor) -> ViaFit:
    """The via point of a new episode from its start and goal (all ``(N, n)``, data
    coordinates), the form chosen by leave-one-out (:class:`ViaFit`)."""
    x, y = starts - goals, vias - goals
    errors = {}
    for kind in ("goal", "start", "linear"):
        if x.shape[0] < 2:
            errors[kind] = float("nan")
            continue
        err = []
        for k in range(x.shape[0]):
            keep = torch.arange(x.shape[0]) != k
            b, a = _via_form(kind, x[keep], y[keep])
            err.append(float((b + a @ x[k] - y[k]).norm()))
        errors[kind] = sum(err) / len(err)
    finite = {k: v for k, v in errors.items() if v == v}
    kind = min(finite, key=finite.__getitem__) if finite else "goal"  # ties: the simplest
    b, a = _via_form(kind, x, y)
    return ViaFit(kind, b, a, errors)


@dataclass
class ChainResult:
    """What :func:`fit_chain` returns.

    Attributes
    ----------
    policy : PolicyChain
    legs : list of FitResult
        The fit of each leg (its own verification report, times and config).
    via : list of ViaFit
        Per via point, where it lies for a new episode.
    indices : list of list of int
        Per demonstration, the sample indices where its legs meet.
    notes : list of str
    """

    policy: PolicyChain
    legs: list[FitResult]
    via: list[ViaFit]
    indices: list[list[int]]
    notes: list[str] = field(default_factory=list)
    wall_seconds: float = 0.0

    @property
    def verified(self) -> bool:
        """Every leg verified: from any start each leg reaches its via point's switching
        ball (its energy's only minimum is the via point; its rollouts end within the
        verification's tolerance, which the radius is never below), so the chain ends at
        the goal."""
        return all(r.verified for r in self.legs)

    @property
    def seconds(self) -> float:
        """Learning: the legs' fits, without their verifications."""
        return sum(r.seconds for r in self.legs)

    @property
    def verify_seconds(self) -> float:
        """The legs' verifications."""
        return sum(r.verify_seconds for r in self.legs)

    @property
    def total_seconds(self) -> float:
        """Learning and verification of every leg."""
        return self.seconds + self.verify_seconds

    def summary(self) -> str:
        lines = [
            f"chain of {len(self.legs)} leg(s): "
            f"{'verified' if self.verified else 'NOT VERIFIED'}, learning {self.seconds:.2f} s "
            f"+ verification {self.verify_seconds:.2f} s"
        ]
        for j, r in enumerate(self.legs):
            lines.append(f"  leg {j}: {'verified' if r.verified else 'NOT VERIFIED'}")
        for j, v in enumerate(self.via):
            err = ", ".join(f"{k} {e:.3g}" for k, e in v.held_out_error.items())
            lines.append(f"  via point {j}: {v.kind} (held-out error: {err})")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def fit_chain(
    demos: Demonstrations,
    config: FitConfig | None = None,
    *,
    at: list[list[int]] | None = None,
    fraction: float = RISE_FRACTION,
    switch_fraction: float = SWITCH_FRACTION,
    **overrides,
) -> ChainResult:
    """Fit demonstrations that leave their goal before reaching it, one policy per leg.

    Parameters
    ----------
    demos : Demonstrations
        With a shared goal, goals of their own or targets (the last leg keeps them).
    config : FitConfig, optional
        Every leg's fit (keyword ``overrides`` as in :func:`~lsdtorch.fit`).
    at : list of list of int, optional
        Per demonstration, the sample indices of its via points (the same count for
        each, increasing, inside the demonstration); default :func:`~lsdtorch.datasets.via_indices`.
    fraction : float
        :func:`~lsdtorch.datasets.via_indices`' split threshold.
    switch_fraction : float
        A leg hands over within this fraction of its median length of its via point.

    Returns
    -------
    ChainResult
        ``result.policy`` is a :class:`~lsdtorch.models.chain.PolicyChain`; run an
        episode with ``policy.reset(x0)`` then ``policy(x)``, or ``policy.rollout``.

    Examples
    --------
    A motion that goes up and back before it comes down to its goal:

    >>> import torch, lsdtorch
    >>> s = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    >>> up = torch.cat([torch.zeros_like(s), 0.5 * s], 1)
    >>> over = torch.cat([1.0 * s, 0.5 * (1 - s)], 1)
    >>> demos = lsdtorch.Demonstrations([torch.cat([up, over[1:]]) + d for d in (0.0, 0.05)],
    ...                                 dt=0.02, goals=[[1.0, 0.0], [1.05, 0.05]])
    >>> result = lsdtorch.fit_chain(demos, verbose=False)   # doctest: +SKIP
    >>> result.policy.legs, result.verified                  # doctest: +SKIP
    (2, True)
    """
    t0 = time.perf_counter()
    if not isinstance(demos, Demonstrations):
        raise ConfigError(f"demos: expected Demonstrations, got {type(demos).__name__}")
    if not 0 < switch_fraction < 1:
        raise ConfigError(f"switch_fraction: expected a number in (0, 1), got {switch_fraction!r}")
    notes: list[str] = []
    if at is None:
        indices, notes = via_indices(demos, fraction)
    else:
        indices = _checked_indices(at, demos)
    starts = torch.stack([demos.demonstration(k)[0] for k in range(demos.n_demos)])
    legs, indices, vias, lengths = _agreed_legs(
        demos, starts, indices, notes, user_given=at is not None
    )
    verbose = bool(overrides.get("verbose", (config or FitConfig()).verbose))
    results = []
    for j, leg in enumerate(legs):
        if verbose and len(legs) > 1:  # which fit the progress bars below belong to
            print(f"lsdtorch.fit_chain: leg {j + 1} of {len(legs)}", file=sys.stderr, flush=True)
        results.append(fit(leg, config, **overrides))
    offsets = [v.offset for v in vias]
    gains = [v.gain for v in vias]
    radii = [switch_fraction * length for length in lengths]
    for j, r in enumerate(results[:-1]):
        # the leg's verified arrival: every region start ends within tol of its via point
        tol = float(r.verification.tol)
        if radii[j] < tol:
            notes.append(
                f"leg {j}: switching radius {radii[j]:.3g} below its verified arrival tolerance "
                f"{tol:.3g}; raised to it"
            )
            radii[j] = tol
    n = demos.n
    policy = PolicyChain(
        [r.policy for r in results],
        via_offset=torch.stack(offsets) if offsets else torch.zeros(0, n, dtype=torch.float64),
        via_gain=torch.stack(gains) if gains else torch.zeros(0, n, n, dtype=torch.float64),
        switch_radius=torch.tensor(radii, dtype=torch.float64),
    )
    return ChainResult(policy, results, vias, indices, notes, time.perf_counter() - t0)


def _agreed_legs(
    demos: Demonstrations,
    starts: torch.Tensor,
    indices: list[list[int]],
    notes: list[str],
    user_given: bool,
) -> tuple[list[Demonstrations], list[list[int]], list[ViaFit], list[float]]:
    """The legs, their via fits and median lengths, with via points the demonstrations
    agree on: a via point that no form predicts within :data:`VIA_AGREEMENT` of its leg's
    median length for the held-out demonstrations (the demonstrations turned back at
    different places, e.g. each at its own largest of several turns) is dropped, the two
    legs it joined merged (:func:`via_indices` only; indices the user gave are kept)."""
    while True:
        legs = split_legs(demos, indices)
        vias, lengths, worst = [], [], (0.0, -1)
        for j, leg in enumerate(legs[:-1]):
            v = fit_via_points(starts, demos.goals, leg.goals)
            run = torch.stack([leg.demonstration(k)[0] - leg.goals[k] for k in range(leg.n_demos)])
            length = float(run.norm(dim=-1).median())
            errors = [e for e in v.held_out_error.values() if e == e]
            ratio = min(errors) / length if errors and length > 0 else 0.0
            vias.append(v)
            lengths.append(length)
            worst = max(worst, (ratio, j))
        if user_given or worst[0] <= VIA_AGREEMENT:
            return legs, indices, vias, lengths
        j = worst[1]
        notes.append(
            f"via point {j}: the held-out demonstrations' via points lie {worst[0]:.2f} of the "
            f"leg's length from where any form predicts them (more than {VIA_AGREEMENT}): "
            "they turn back at different places; dropped, its two legs fitted as one"
        )
        indices = [row[:j] + row[j + 1 :] for row in indices]


def _checked_indices(at, demos: Demonstrations) -> list[list[int]]:
    if not isinstance(at, list | tuple) or len(at) != demos.n_demos:
        raise ConfigError(
            f"at: expected one list of via-point indices per demonstration ({demos.n_demos}), "
            f"got {at!r:.200}"
        )
    out = []
    for k, row in enumerate(at):
        steps = demos.positions[k].shape[0]
        row = list(row)
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in row):
            raise ConfigError(f"at[{k}]: expected integer sample indices, got {row!r}")
        if any(b <= a for a, b in zip([0, *row], [*row, steps - 1], strict=True)):
            raise DataError(
                f"at[{k}]: expected increasing indices strictly inside the demonstration's "
                f"{steps} samples (0 < i < {steps - 1}), got {row}"
            )
        out.append(row)
    if len({len(r) for r in out}) != 1:
        raise DataError(
            f"at: expected the same number of via points for every demonstration, got "
            f"{[len(r) for r in out]}"
        )
    return out
