"""``stabilize``: wrap any base policy with a learned energy, the drop-in stabilizer in one line.

The result is a :class:`~lsdtorch.models.policy.StablePolicy`; ``docs/stabilizer.md``
has the math.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .._validation import as_tensor, check_choice
from ..exceptions import ConfigError, ShapeError
from .controller import Controller
from .energy import Energy
from .policy import BASE_FRAMES, StablePolicy

__all__ = ["stabilize"]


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
    frame: str = "data",
    dtype: torch.dtype | None = None,
) -> StablePolicy:
    """Wrap any base policy with a learned energy: the drop-in stabilizer, in one line.

    The result is a :class:`StablePolicy` ``x -> xdot`` that runs ``base``, then
    projects its output so that ``grad V . xdot <= -sigma ||grad V||^2`` at every
    state where ``grad V != 0``, escapes stationary points of ``V`` (Lemma 3.2) and
    clips the speed to ``max_speed`` if given.  It is differentiable in the input and
    in ``base``'s parameters (train ``base`` end to end through it); the energy is
    fixed.  ``docs/stabilizer.md`` has the math.

    Parameters
    ----------
    base : nn.Module
        The base policy, ``(..., n) -> (..., n)`` (a behaviour-cloning MLP, an RL actor,
        a :class:`~lsdtorch.models.controller.Controller`, ...), pointwise in the states.
    energy : Energy or StablePolicy
        The energy ``V``; from a fitted policy (``lsdtorch.fit(...).policy``) its energy,
        goal, workspace, region, ``sigma`` (with its ``descent_cap``), ``escape_speed``, ``max_speed``, the descent
        floor, ``dt`` and the obstacle barrier are the defaults.  The energy is copied, so converting the result with
        ``.to()`` never touches the original.
    sigma : float, optional
        Descent rate; required with a bare :class:`Energy`.  Given with a policy, it
        replaces the policy's ``sigma`` and drops its ``descent_cap`` (plain
        ``sigma ||grad V||^2``).
    max_speed : float, optional
        Bound on ``||xdot||`` (direction kept, so descent is kept).
    goal : array-like, shape (n,), optional
        ``x*`` in data coordinates (default: the policy's, or the origin).
    workspace : array-like, shape (2, n), optional
        Box of the region of interest (default: the policy's, or the RBF centres'
        bounding box grown by three widths, around ``goal``).
    escape_speed : float, optional
        Speed at stationary points (default: the policy's, or 1).
    stationary_tol : float
        ``||grad V||`` under which a state away from the goal is stationary.
    min_descent_speed : float, "auto" or None
        Floor on the speed along ``-grad V / ||grad V||`` (see :class:`StablePolicy`);
        ``"auto"``: the policy's (and its ``min_descent_radius``), or for a bare energy
        :class:`StablePolicy`'s rule (off without obstacles).
    frame : {"data", "goal"}
        ``base`` sees data-coordinate states ``x`` (default) or goal-relative ``x - x*``
        (always "goal" for a Controller).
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
    >>> from lsdtorch.models.basis import GaussianRBF
    >>> from lsdtorch.models.energy import Energy
    >>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))  # ||x||^2
    >>> net = torch.nn.Linear(2, 2).double()            # any policy, here untrained
    >>> policy = stabilize(net, V, sigma=0.1, max_speed=2.0)
    >>> x = torch.randn(5, 2, dtype=torch.float64)
    >>> bool(((2 * x * policy(x)).sum(-1) <= -0.1 * (2 * x).pow(2).sum(-1) + 1e-12).all())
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
    if source is not None:
        cap = source.descent_cap if sigma is None else None
        sigma = source.sigma if sigma is None else sigma
        max_speed = source.max_speed if max_speed is None else max_speed
        escape_speed = source.escape_speed if escape_speed is None else escape_speed
        goal = source.goal if goal is None else goal
        region = source.region if workspace is None else None
        workspace = source.workspace if workspace is None else workspace
        dt, barrier = source.dt, copy.deepcopy(source.barrier)
        if isinstance(min_descent_speed, str) and min_descent_speed == "auto":
            min_descent_speed = source.min_descent_speed
        radius = source.min_descent_radius
    else:
        radius, cap = None, None
        if sigma is None:
            raise ConfigError(
                "sigma: required with a bare Energy (the descent rate, grad V . xdot <= -sigma |grad V|^2)"
            )
        goal = torch.zeros(n, dtype=energy.weights.dtype) if goal is None else goal
        region, dt, barrier = None, 0.01, None
        if workspace is None:
            c, s = energy.rbf.centers.detach(), energy.rbf.widths.detach()
            lo, hi = (c - 3 * s[:, None]).amin(0), (c + 3 * s[:, None]).amax(0)
            g = as_tensor(goal, "goal", dtype=c.dtype).reshape(-1)
            workspace = torch.stack([lo, hi]) + (g if g.shape == (n,) else 0)
    energy = copy.deepcopy(energy).to(dtype)
    policy = StablePolicy(
        energy,
        base,
        as_tensor(goal, "goal", dtype=dtype),
        as_tensor(workspace, "workspace", dtype=dtype),
        sigma=sigma,
        descent_cap=cap,
        escape_speed=1.0 if escape_speed is None else escape_speed,
        stationary_tol=stationary_tol,
        max_speed=max_speed,
        min_descent_speed=min_descent_speed,
        min_descent_radius=radius,
        dt=dt,
        region=None if region is None else as_tensor(region, "region", dtype=dtype),
        barrier=barrier,
        base_frame=frame,
    ).to(dtype)
    _probe(policy)
    return policy


def _probe(policy: StablePolicy) -> None:
    """Run the base once on a ``(2, n)`` batch: the shape checks happen here, at the boundary."""
    n = policy.n
    lo, hi = policy.workspace
    x = torch.stack([policy.goal, (lo + hi) / 2])  # (2, n)
    z = x - policy.goal
    inp = x if policy.base_frame == "data" else z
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
