"""Skills in sequence: one stable policy per leg of a motion that leaves its goal first.

A demonstration that moves *away* from its goal before it comes back (over a drawer's
handle, down, then push) is not the flow of one policy whose energy only falls towards the
goal.  :class:`PolicyChain` runs such a motion as legs: policy ``j`` drives the state to
via point ``j`` until it is within ``switch_radius[j]`` of it, then policy ``j + 1``
takes over; the last drives it to the goal.  Each leg keeps its policy's certificate
(``V_j``'s only minimum is its via point and the flow descends ``V_j`` everywhere), so
every start reaches each via point's switching ball in turn and ends at the goal.

The via points of an episode follow from its start ``x0`` and goal ``g``,
``p_j = g + b_j + A_j (x0 - g)`` (fitted by :func:`lsdtorch.fit_chain` from the
demonstrations, the form chosen by leave-one-out); :meth:`PolicyChain.reset` fixes them
and the leg of each row at the start of an episode.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .._validation import as_tensor, check_finite
from ..exceptions import ConfigError, ShapeError

#: A leg also hands over once the state moves away from its via point after coming within
#: this many switching radii of it.
PASSING = 3.0


class PolicyChain(nn.Module):
    """Stable policies run one after another through via points.

    Parameters
    ----------
    policies : sequence of nn.Module
        ``K >= 1`` policies on the same ``n``-dimensional state, each with a settable
        ``goal`` (e.g. :class:`~lsdtorch.models.StablePolicy`); the last one's goal is the
        chain's :attr:`goal`.  Each intermediate policy is evaluated translated so that its
        goal sits at the episode's via point (a policy's field moves with its goal).
    via_offset : torch.Tensor, shape (K - 1, n)
        ``b_j``: the via points' offsets from the goal (data units).
    via_gain : torch.Tensor, shape (K - 1, n, n)
        ``A_j``: how each via point moves with the start relative to the goal.
    switch_radius : torch.Tensor, shape (K - 1,)
        Leg ``j`` hands over once the state is this close to via point ``j`` (data units),
        or once it moves away from it after coming within :data:`PASSING` times that.
        Either way the next leg converges from wherever it takes over (its certificate
        holds on all of ``R^n``); the radius decides only how close to the via point.

    Examples
    --------
    >>> import torch
    >>> class Toward(torch.nn.Module):   # stands in for fitted policies
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.register_buffer("goal", torch.zeros(2, dtype=torch.float64))
    ...     def forward(self, x):
    ...         return self.goal - x
    >>> chain = PolicyChain([Toward(), Toward()], via_offset=torch.tensor([[0.0, 1.0]]),
    ...                     via_gain=torch.zeros(1, 2, 2), switch_radius=torch.tensor([0.05]))
    >>> path = chain.rollout(torch.tensor([1.0, 0.0]), dt=0.1, n_steps=200)
    >>> path.shape, round(float(path[0, :, 1].max()), 2), path[0, -1].abs().max().item() < 1e-6
    (torch.Size([1, 201, 2]), 0.96, True)
    """

    #: this episode's via points ``(B, K - 1, n)`` and each row's leg ``(B,)`` (not saved:
    #: a loaded chain starts with no episode)
    _via: torch.Tensor | None = None
    _leg: torch.Tensor | None = None
    _closest: torch.Tensor | None = None  # (B,) each row's closest approach to its via point
    via_offset: torch.Tensor
    via_gain: torch.Tensor
    switch_radius: torch.Tensor

    def __init__(self, policies, via_offset, via_gain, switch_radius):
        super().__init__()
        policies = list(policies)
        if not policies or not all(isinstance(p, nn.Module) for p in policies):
            raise ConfigError(
                f"policies: expected one or more nn.Module policies, got {policies!r:.200}"
            )
        self.count = len(policies)
        for j, p in enumerate(policies):  # children leg0, leg1, ...: no torch.nn container,
            self.add_module(f"leg{j}", p)  # so that plain torch.load (weights_only) reads it
        goal = self._goal_of(policies[-1], len(policies) - 1)
        n, legs = goal.shape[0], len(policies) - 1
        for j, p in enumerate(policies[:-1]):
            g = self._goal_of(p, j)
            if g.shape != (n,):
                raise ShapeError(f"policies[{j}].goal: expected shape ({n},), got {tuple(g.shape)}")
        kw = dict(dtype=goal.dtype, device=goal.device)
        b = as_tensor(via_offset, "via_offset", **kw)
        a = as_tensor(via_gain, "via_gain", **kw)
        r = as_tensor(switch_radius, "switch_radius", **kw)
        for name, t, shape in (
            ("via_offset", b, (legs, n)),
            ("via_gain", a, (legs, n, n)),
            ("switch_radius", r, (legs,)),
        ):
            if tuple(t.shape) != shape:
                raise ShapeError(
                    f"{name}: expected shape {shape} for {len(policies)} policies on "
                    f"{n}-D states, got {tuple(t.shape)}"
                )
            check_finite(t, name)
        if (r <= 0).any():
            raise ConfigError(f"switch_radius: expected positive radii, got {r.tolist()}")
        self.register_buffer("via_offset", b.clone())
        self.register_buffer("via_gain", a.clone())
        self.register_buffer("switch_radius", r.clone())
        self.n = n

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())
        for episode in ("_via", "_leg", "_closest"):
            state.pop(episode, None)
        return state

    @staticmethod
    def _goal_of(policy: nn.Module, j: int) -> torch.Tensor:
        goal = getattr(policy, "goal", None)
        if not isinstance(goal, torch.Tensor):
            raise ConfigError(
                f"policies[{j}]: expected a policy with a goal tensor, got "
                f"{type(policy).__name__} without one"
            )
        return goal

    @property
    def policies(self) -> list[nn.Module]:
        """The ``K`` policies, in order."""
        return [getattr(self, f"leg{j}") for j in range(self.count)]

    @property
    def legs(self) -> int:
        """Number of policies ``K``."""
        return self.count

    @property
    def goal(self) -> torch.Tensor:
        """``(n,)``: where the chain ends (the last policy's goal).  Assign to move it;
        the via points of the next :meth:`reset` follow."""
        return self._goal_of(self.policies[-1], self.count - 1)

    @goal.setter
    def goal(self, value) -> None:
        self.policies[-1].goal = value

    @property
    def target_offset(self) -> torch.Tensor:
        """``(n,)``: where the chain ends relative to a task's target (the last policy's)."""
        return getattr(self.policies[-1], "target_offset", torch.zeros_like(self.goal))

    @property
    def target(self) -> torch.Tensor:
        """``(n,)``: the task target, ``goal - target_offset``; assign to re-target (the
        goal moves to ``target + target_offset``)."""
        return self.goal - self.target_offset

    @target.setter
    def target(self, value) -> None:
        self.goal = (
            as_tensor(value, "target", dtype=self.goal.dtype, device=self.goal.device).reshape(-1)
            + self.target_offset
        )

    @property
    def dt(self) -> float:
        """The control period at which every leg's guarantees hold (the smallest)."""
        return min(float(getattr(p, "dt", float("inf"))) for p in self.policies)

    @property
    def leg(self) -> torch.Tensor:
        """``(B,)``: the leg each row of the current episode is on (``K - 1``: the last)."""
        if self._leg is None:
            raise ConfigError("leg: expected an episode; call reset(x0) first")
        return self._leg

    def via_points(self, x0) -> torch.Tensor:
        """``(B, K - 1, n)``: the via points of episodes starting at ``x0`` ``(B, n)``."""
        x0 = self._states(x0, "x0")
        g = self.goal.to(x0)
        return (
            g + self.via_offset.to(x0) + torch.einsum("jab,Bb->Bja", self.via_gain.to(x0), x0 - g)
        )

    def reset(self, x0) -> torch.Tensor:
        """Start episodes at ``x0`` ``(B, n)`` or ``(n,)``: fixes their via points (for the
        current :attr:`goal`) and puts every row on the first leg.  Returns the via points."""
        x0 = self._states(x0, "x0")
        self._via = self.via_points(x0)
        self._leg = torch.zeros(x0.shape[0], dtype=torch.long, device=x0.device)
        self._closest = torch.full((x0.shape[0],), math.inf, dtype=x0.dtype, device=x0.device)
        self._advance(x0)
        return self._via

    def _states(self, x, name: str) -> torch.Tensor:
        x = as_tensor(x, name, dtype=self.goal.dtype, device=self.goal.device)
        x = x.unsqueeze(0) if x.ndim == 1 else x
        if x.ndim != 2 or x.shape[-1] != self.n:
            raise ShapeError(
                f"{name}: expected shape (B, {self.n}) or ({self.n},), got {tuple(x.shape)}"
            )
        return x

    def _advance(self, x: torch.Tensor) -> None:
        """Rows within their via point's switching radius, or moving away from it after
        coming within :data:`PASSING` radii (a plant that lags its commands circles the
        via point rather than settling), go on to the next leg."""
        assert self._via is not None and self._leg is not None and self._closest is not None
        last = self.legs - 1
        for _ in range(last):
            on = self._leg < last
            if not bool(on.any()):
                return
            j = self._leg.clamp(max=last - 1)
            via = self._via.gather(1, j[:, None, None].expand(-1, 1, self.n))[:, 0]
            d = (x - via).norm(dim=-1)
            r = self.switch_radius.to(x)[j]
            passed = (self._closest < PASSING * r) & (d > self._closest)
            step = on & ((d < r) | passed)
            self._closest = torch.where(step, math.inf, torch.minimum(self._closest, d))
            if not bool(step.any()):
                return
            self._leg = self._leg + step.long()

    def along(self, path) -> torch.Tensor:
        """``(T, n)`` states visited in this order in one episode -> ``(T, n)`` velocities:
        what the chain commands along a recorded path (e.g. a demonstration), each state
        on the leg the chain is on when it gets there (a new episode from ``path[0]``)."""
        path = self._states(path, "path")
        self.reset(path[:1])
        assert self._leg is not None and self._via is not None
        legs = torch.empty(path.shape[0], dtype=torch.long, device=path.device)
        for t in range(path.shape[0]):
            self._advance(path[t : t + 1])
            legs[t] = self._leg[0]
        return self._velocities(path, legs, self._via[0].expand(path.shape[0], -1, -1))

    def _velocities(self, x: torch.Tensor, legs: torch.Tensor, via: torch.Tensor) -> torch.Tensor:
        """Each row's velocity on leg ``legs`` ``(B,)`` with via points ``via`` ``(B, K - 1, n)``."""
        v = torch.empty_like(x)
        last = self.legs - 1
        for j, p in enumerate(self.policies):
            rows = (legs == j).nonzero().flatten()
            if rows.numel() == 0:
                continue
            xj = x[rows]
            if j < last:  # the policy's field, moved from its goal to each row's via point
                xj = xj - via[rows, j] + self._goal_of(p, j).to(xj)
            v[rows] = p(xj)
        return v

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` states -> ``(B, n)`` velocities of each row's current leg.

        Rows within their via point's switching radius move on to the next leg first
        (the chain remembers each row's leg; :meth:`reset` starts an episode).
        """
        if self._leg is None or self._via is None or x.shape[0] != self._leg.shape[0]:
            got = "none" if self._leg is None else f"{self._leg.shape[0]} rows"
            raise ConfigError(
                f"x: expected the rows of the current episode; call reset(x0) with the "
                f"{x.shape[0]} start states first (episode: {got})"
            )
        self._advance(x)
        return self._velocities(x, self.leg, self._via)

    @torch.no_grad()
    def rollout(self, x0, dt, n_steps: int | None = None) -> torch.Tensor:
        """Euler rollouts of whole episodes from ``x0`` ``(B, n)`` or ``(n,)``: ``(B,
        n_steps + 1, n)`` (a new episode: :meth:`reset` is called).

        ``dt``: a constant step (with ``n_steps``) or one step per integration step,
        shape ``(n_steps,)`` (e.g. a demonstration's own)."""
        x = self._states(x0, "x0").clone()
        steps = torch.as_tensor(dt, dtype=x.dtype).reshape(-1)
        if n_steps is not None:
            steps = steps.expand(int(n_steps)) if steps.numel() == 1 else steps
            if steps.numel() != int(n_steps):
                raise ShapeError(f"dt: expected one step or {n_steps}, got {steps.numel()}")
        elif steps.numel() == 1 and not isinstance(dt, torch.Tensor):
            raise ConfigError("n_steps: expected a step count with a constant dt, got none")
        if not bool((steps > 0).all()) or not bool(torch.isfinite(steps).all()):
            raise ConfigError(f"dt: expected positive finite steps, got {steps.tolist()[:5]}")
        self.reset(x)
        out = [x]
        for h in steps.tolist():
            x = x + h * self(x)
            out.append(x)
        return torch.stack(out, dim=1)

    def extra_repr(self) -> str:
        return f"legs={self.legs}, n={self.n}"
