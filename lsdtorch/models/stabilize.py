"""``stabilize``: wrap any base policy with a learned energy, the drop-in stabilizer in one line.

The result is a :class:`~lsdtorch.models.policy.StablePolicy`; ``docs/stabilizer.md``
has the math.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from .._validation import as_tensor, check_choice
from ..exceptions import ConfigError, ShapeError
from .controller import Controller
from .energy import Energy
from .policy import BASE_FRAMES, StablePolicy, _positive

__all__ = ["STABILIZE_RATE", "stabilize"]

#: The rate ``gamma`` (per canonical time unit, the demonstrations' median duration) that
#: :func:`stabilize` asks of a base wrapped round a fitted policy, at least: ``V`` falls by
#: ``exp(-gamma)`` per duration, so from anywhere in the training box a trajectory comes
#: within a thousandth of the data scale of the goal in about three durations.
STABILIZE_RATE = 4.0


def stabilize(
    base: nn.Module,
    energy: Energy | StablePolicy,
    *,
    sigma: float | None = None,
    max_speed: float | None = None,
    goal=None,
    workspace=None,
    escape_speed: float | None = None,
    stationary_tol: float = 1e-9,
    min_descent_speed: float | str | None = "auto",
    rate: float | None = None,
    dt: float | None = None,
    frame: str = "data",
    dtype: torch.dtype | None = None,
) -> StablePolicy:
    """Wrap any base policy with a learned energy: the drop-in stabilizer, in one line.

    The result is a :class:`StablePolicy` ``x -> xdot`` that runs ``base``, then applies
    the :class:`~lsdtorch.models.descent.DescentLaw`: ``grad V . xdot < 0`` at every state
    where ``grad V != 0`` (with the margin, rate and floor below), the Lemma 3.2 escape at
    stationary points of ``V``, the speed bound and, at the control period ``dt``,
    descent in discrete time.  It is differentiable in the input and in ``base``'s
    parameters (train ``base`` end to end through it); the energy is fixed.
    ``docs/stabilizer.md`` has the math.

    Parameters
    ----------
    base : nn.Module
        The base policy, ``(..., n) -> (..., n)`` (a behaviour-cloning MLP, an RL actor,
        a :class:`~lsdtorch.models.controller.Controller`, ...), pointwise in the states,
        data units in and out.
    energy : Energy or StablePolicy
        The energy ``V``.  From a fitted policy (``lsdtorch.fit(...).policy``) its frame
        (units, axes), goal, target offset (``policy.target = t``), boxes, descent law
        (margin, cap, floor, **rate**, speed bound, ``dt``) and obstacle barrier are the defaults: any base wrapped
        round a fitted policy inherits its arrival rate.  The energy is copied, so
        converting the result with ``.to()`` never touches the original.
    sigma : float, optional
        Descent rate (in the policy's canonical frame); required with a bare
        :class:`Energy`.  Given with a policy, it replaces the policy's ``sigma`` and drops
        its ``descent_cap`` (plain ``sigma ||grad V||^2``).
    max_speed : float, optional
        Bound on ``||xdot||`` (data units), keeping the descent.
    goal : array-like, shape (n,), optional
        ``x*`` in data coordinates (default: the policy's, or the origin).
    workspace : array-like, shape (2, n), optional
        Box of the region of interest, data coordinates (default: the policy's, or the RBF
        centres' bounding box grown by three widths, around ``goal``).
    escape_speed : float, optional
        Speed at stationary points (default: the policy's, or 1; canonical units).
    stationary_tol : float
        ``||grad V||`` under which a state away from the goal is stationary.
    min_descent_speed : float, "auto" or None
        Floor on the speed along ``-grad V / ||grad V||`` (see :class:`StablePolicy`);
        ``"auto"``: the policy's (and its ``min_descent_radius``), or for a bare energy
        :class:`StablePolicy`'s rule (off without obstacles).
    rate : float, optional
        ``gamma`` of ``dV/dt <= -gamma V`` (1 / data time units); default: the policy's,
        but round a fitted policy (one with a control period ``dt``) at least
        :data:`STABILIZE_RATE` per median demonstration duration, so that a foreign base
        arrives in about the demonstrations' time; off for a bare energy.
    dt : float, optional
        Control period (data time units) of the discrete-time descent; default: the
        policy's, or none for a bare energy.  With a bare energy it needs ``max_speed``
        for the local step bound (else the global Hessian bound is used).
    frame : {"data", "goal"}
        ``base`` sees data-coordinate states ``x`` (default) or goal-relative ``x - x*``
        (a Controller always sees the canonical states).
    dtype : torch.dtype, optional
        The dtype of the result (default: that of ``base``'s floating parameters, else
        the energy's).

    Returns
    -------
    StablePolicy
        ``(..., n) -> (..., n)``, data coordinates in and out.

    Raises
    ------
    ShapeError
        If ``base`` does not map a ``(2, n)`` probe batch to ``(2, n)`` (wrong output
        shape, or an energy of another dimension than the base).
    ConfigError
        If ``base`` is not a module, ``sigma`` is missing for a bare energy, or an
        option is out of range.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.models import Energy, GaussianRBF
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))  # ||x||^2
    >>> net = torch.nn.Linear(2, 2).double()            # any policy, here untrained
    >>> policy = stabilize(net, V, sigma=0.1, max_speed=2.0)
    >>> x = torch.randn(5, 2, dtype=torch.float64)
    >>> bool(((2 * x * policy(x)).sum(-1) <= 0).all())
    True
    """
    if not isinstance(base, nn.Module):
        raise ConfigError(
            f"base: expected an nn.Module mapping (..., n) -> (..., n), got {type(base).__name__}"
        )
    check_choice(frame, "frame", BASE_FRAMES)
    source = energy if isinstance(energy, StablePolicy) else None
    if source is not None:
        energy = source.energy_model
    if not isinstance(energy, Energy):
        raise ConfigError(
            f"energy: expected an Energy or a StablePolicy, got {type(energy).__name__}"
        )
    n = energy.n
    if isinstance(base, Controller):
        frame = "goal"
        if base.n != n:
            raise ShapeError(
                f"energy: expected dimension n={base.n} like the base Controller, got n={n}"
            )
    if dtype is None:
        floats = [
            t.dtype for t in list(base.parameters()) + list(base.buffers()) if t.is_floating_point()
        ]
        dtype = floats[0] if floats else energy.weights.dtype
    energy = copy.deepcopy(energy)
    if source is not None:
        policy = _around_policy(
            source, base, energy, sigma, max_speed, goal, workspace, escape_speed,
            min_descent_speed, rate, dt, frame,
        )  # fmt: skip
    else:
        if sigma is None:
            raise ConfigError(
                "sigma: required with a bare Energy (the descent rate, grad V . xdot <= -sigma |grad V|^2)"
            )
        goal = torch.zeros(n, dtype=energy.weights.dtype) if goal is None else goal
        if workspace is None:
            c, s = energy.rbf.centers.detach(), energy.rbf.widths.detach()
            lo, hi = (c - 3 * s[:, None]).amin(0), (c + 3 * s[:, None]).amax(0)
            g = as_tensor(goal, "goal", dtype=c.dtype).reshape(-1)
            workspace = torch.stack([lo, hi]) + (g if g.shape == (n,) else 0)
        policy = StablePolicy(
            energy,
            base,
            as_tensor(goal, "goal", dtype=energy.weights.dtype),
            as_tensor(workspace, "workspace", dtype=energy.weights.dtype),
            sigma=sigma,
            escape_speed=1.0 if escape_speed is None else escape_speed,
            stationary_tol=stationary_tol,
            max_speed=max_speed,
            min_descent_speed=min_descent_speed,
            rate=0.0 if rate is None else rate,
            dt=dt,
            base_frame=frame,
        )
    policy = policy.to(dtype)
    _probe(policy)
    return policy


def _around_policy(
    source: StablePolicy, base, energy, sigma, max_speed, goal, workspace, escape_speed,
    min_descent_speed, rate, dt, frame,
) -> StablePolicy:  # fmt: skip
    """A :class:`StablePolicy` round ``base`` with the frame, boxes, law and barrier of ``source``."""
    fr = copy.deepcopy(source.frame)
    if goal is not None:
        g = as_tensor(goal, "goal", dtype=fr.origin.dtype).reshape(-1)
        if g.shape != (source.n,):
            raise ShapeError(f"goal: expected shape ({source.n},), got {tuple(g.shape)}")
        fr.origin.copy_(g)
    box, region = source._box, source._region
    if workspace is not None:
        ws = as_tensor(workspace, "workspace", dtype=fr.origin.dtype)
        if ws.shape != (2, source.n):
            raise ShapeError(f"workspace: expected shape (2, {source.n}), got {tuple(ws.shape)}")
        box = region = fr.box_to_canonical(ws)
    law = source.law
    T, L = float(fr.time), float(fr.length)
    period = source.dt if dt is None else dt  # data time, as given
    params = law.hyperparameters().replace(  # the source's law, with what the caller changes
        sigma=float(law.sigma) if sigma is None else sigma,
        descent_cap=source.descent_cap if sigma is None else None,
        escape_speed=float(law.escape_speed) if escape_speed is None else escape_speed,
        max_speed=_canonical_speed(law, max_speed, T / L),
        min_descent_speed=source.min_descent_speed
        if isinstance(min_descent_speed, str) and min_descent_speed == "auto"
        else min_descent_speed,
        rate=_default_rate(source) if rate is None else float(rate) * T,
        dt=None if period is None else _positive(period, "dt") / T,
        goal_radius=1e-6 * float((box[1] - box[0]).max()),  # StablePolicy's rule, this box
    )
    policy = StablePolicy(
        energy,
        base,
        workspace=box,
        region=region,
        frame=fr,
        law=params,
        barrier=copy.deepcopy(source.barrier),
        base_frame=frame,
    )
    policy.target_offset = source.target_offset  # ``policy.target = t`` re-targets it alike
    return policy


def _default_rate(source: StablePolicy) -> float:
    """The source's rate, but at least :data:`STABILIZE_RATE` round a fitted policy (one that
    states its control period, so its canonical time unit is the demonstrations' duration)."""
    rate = float(source.law.rate)
    return max(rate, STABILIZE_RATE) if source.dt is not None else rate


def _canonical_speed(law, max_speed: float | None, factor: float) -> float | None:
    """``max_speed`` (data units) in the canonical frame, or the law's own bound."""
    if max_speed is not None:
        return float(max_speed) * factor
    s = float(law.max_speed)
    return None if math.isinf(s) else s


def _probe(policy: StablePolicy) -> None:
    """Run the base once on a ``(2, n)`` batch: the shape checks happen here, at the boundary."""
    n = policy.n
    lo, hi = policy.workspace
    x = torch.stack([policy.goal, (lo + hi) / 2])  # (2, n)
    z = policy.frame.to_canonical(x)
    inp = x if policy.base_frame == "data" else x - policy.goal
    try:
        with torch.no_grad():
            u = (
                policy.base(z, energy_grad=policy.energy_model.grad(z))
                if isinstance(policy.base, Controller)
                else policy.base(inp)
            )
    except (RuntimeError, ValueError, IndexError) as e:
        raise ShapeError(
            f"base: failed on a probe batch of shape (2, {n}) (the energy's dimension is n={n}; "
            f"does the base take {n}-D states?): {e}"
        ) from e
    if not isinstance(u, torch.Tensor) or u.shape != (2, n):
        got = tuple(u.shape) if isinstance(u, torch.Tensor) else type(u).__name__
        raise ShapeError(
            f"base: expected an output of shape (2, {n}) for an input of shape (2, {n}), got {got}"
        )
