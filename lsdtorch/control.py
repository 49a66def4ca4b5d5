"""From the policy's velocity to an environment's action, and a runner for Gymnasium-style environments.

A fitted policy maps a state ``x`` (data coordinates) to a velocity ``f(x)`` (data units
per data time unit).  Environments take other things: a velocity, the position change
over one control step (often in their own units: "1 unit = 1 cm"), or the next target
position.  :class:`ActionMap` states the control period and the scale once and converts
both ways; :class:`PolicyRunner` closes the loop on any environment with the Gymnasium
API (``reset(seed=...) -> (obs, info)``, ``step(action) -> (obs, reward, terminated,
truncated, info)``): observation to state, state to velocity, velocity to action, with
other action dimensions (a gripper) passed through.  Gymnasium itself is not imported.

Examples
--------
>>> import torch
>>> amap = ActionMap("delta", dt=0.0125, scale=0.01)   # actions in cm per control step
>>> v = torch.tensor([0.8, 0.0], dtype=torch.float64)   # m/s
>>> amap.to_action(torch.zeros(2, dtype=torch.float64), v).tolist()
[1.0, 0.0]
>>> amap.to_velocity(torch.zeros(2, dtype=torch.float64), torch.tensor([1.0, 0.0])).tolist()
[0.8, 0.0]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from ._validation import check_choice, check_positive
from .exceptions import ConfigError, ShapeError

__all__ = ["ACTIONS", "ActionMap", "Episode", "PolicyRunner"]

#: What an action can be: the velocity itself, the position change over one control
#: period, or the position to be at after it.
ACTIONS = ("velocity", "delta", "target")


@dataclass(frozen=True)
class ActionMap:
    """How a velocity becomes an action, and back.

    Parameters
    ----------
    kind : {"velocity", "delta", "target"}
        ``"velocity"``: ``a = v / scale``; ``"delta"``: the position change over one
        control period, ``a = dt v / scale``; ``"target"``: the position after it,
        ``a = (x + dt v) / scale``.
    dt : float, optional
        The environment's control period, in the data's time units (``policy.dt``, the
        period the policy's discrete-time guarantee holds at, when it runs at the
        demonstrations' rate).  Required for ``"delta"`` and ``"target"``.
    scale : float
        Data units per action unit (``0.01``: actions in cm for data in metres).
    """

    kind: str = "delta"
    dt: float | None = None
    scale: float = 1.0

    def __post_init__(self) -> None:
        check_choice(self.kind, "kind", ACTIONS)
        check_positive(self.scale, "scale")
        if self.dt is not None:
            check_positive(self.dt, "dt")
        elif self.kind != "velocity":
            raise ConfigError(
                f"dt: expected the control period for kind={self.kind!r} actions, got None"
            )

    @classmethod
    def for_policy(cls, policy: nn.Module, kind: str = "delta", scale: float = 1.0) -> ActionMap:
        """The map at the policy's own control period (``policy.dt``, the demonstrations' step)."""
        dt = getattr(policy, "dt", None)
        if dt is None and kind != "velocity":
            raise ConfigError(
                f"policy: expected a policy with a control period (policy.dt) for {kind!r} "
                f"actions, got {type(policy).__name__} without one; pass ActionMap(kind, dt=...)"
            )
        return cls(kind, dt, scale)

    def to_action(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The action for velocity ``v`` at state ``x``: ``(..., n), (..., n) -> (..., n)``."""
        if x.shape != v.shape:
            raise ShapeError(f"v: expected the shape of x {tuple(x.shape)}, got {tuple(v.shape)}")
        if self.kind == "velocity":
            return v / self.scale
        assert self.dt is not None  # checked at construction
        step = v * self.dt
        return (step if self.kind == "delta" else x + step) / self.scale

    def to_velocity(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The velocity an action stands for (the inverse of :meth:`to_action`)."""
        a = action.to(x) * self.scale
        if a.shape != x.shape:
            raise ShapeError(
                f"action: expected the shape of x {tuple(x.shape)}, got {tuple(action.shape)}"
            )
        if self.kind == "velocity":
            return a
        assert self.dt is not None  # checked at construction
        return (a if self.kind == "delta" else a - x) / self.dt


@dataclass
class Episode:
    """One episode of :meth:`PolicyRunner.run`.

    Attributes
    ----------
    states : np.ndarray, shape (steps + 1, n)
        The states read from the observations (data coordinates).
    actions : np.ndarray, shape (steps, action dim)
    reward : float
        The sum of the rewards.
    steps : int
    terminated, truncated : bool
        As the environment said at the last step (``truncated`` also when ``max_steps``
        ended the episode).
    success : bool
        ``info["is_success"]`` (or ``info["success"]``) at the last step, else ``terminated``.
    infos : list of dict
    last_obs : object
        The last observation, to go on from (``PolicyRunner.run(env, obs=episode.last_obs)``).
    """

    states: np.ndarray
    actions: np.ndarray
    reward: float = 0.0
    steps: int = 0
    terminated: bool = False
    truncated: bool = False
    success: bool = False
    infos: list[dict] = field(default_factory=list, repr=False)
    last_obs: Any = field(default=None, repr=False)


class PolicyRunner:
    """Drive a Gymnasium-style environment with a policy.

    Parameters
    ----------
    policy : nn.Module
        State (data coordinates) to velocity, e.g. a fitted
        :class:`~lsdtorch.models.StablePolicy`.
    actions : ActionMap
        How its velocity becomes the motion part of the action.
    state : callable or sequence of int
        Observation to state: a function ``obs -> (n,)`` array, or the indices of the
        state in a flat observation vector.
    passthrough : callable, optional
        ``(obs, step) -> array``: the other action dimensions (a gripper command, ...),
        placed at ``passthrough_at``.
    passthrough_at : sequence of int, optional
        Where the passthrough values go in the action; default: after the motion part.
    clip : bool
        Clip each action to the environment's ``action_space`` bounds (when it has
        them); the runner counts the steps where that changed the action
        (:attr:`clipped`: the policy asked for more than the environment allows).

    Examples
    --------
    >>> import torch
    >>> class Toward(torch.nn.Module):   # stands in for a fitted policy
    ...     dt = 0.1
    ...     def forward(self, x):
    ...         return -x
    >>> runner = PolicyRunner(Toward(), ActionMap.for_policy(Toward()), state=[0, 1])
    >>> runner.act(np.array([1.0, -2.0])).tolist()
    [-0.1, 0.2]
    """

    def __init__(
        self,
        policy: nn.Module,
        actions: ActionMap,
        state: Callable | Sequence[int],
        passthrough: Callable | None = None,
        passthrough_at: Sequence[int] | None = None,
        clip: bool = True,
    ):
        if not isinstance(policy, nn.Module):
            raise ConfigError(f"policy: expected a torch.nn.Module, got {type(policy).__name__}")
        if not isinstance(actions, ActionMap):
            raise ConfigError(f"actions: expected an ActionMap, got {type(actions).__name__}")
        if not callable(state):
            idx = list(state)
            if not idx or not all(isinstance(i, int | np.integer) for i in idx):
                raise ConfigError(
                    f"state: expected a function obs -> state or state indices into the "
                    f"observation, got {state!r}"
                )
        if passthrough_at is not None and passthrough is None:
            raise ConfigError("passthrough_at: expected passthrough values to place, got none")
        self.policy, self.actions, self.state = policy, actions, state
        self.passthrough, self.passthrough_at, self.clip = passthrough, passthrough_at, clip
        dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), None)
        self.dtype = dtype or next(
            (p.dtype for p in policy.parameters() if p.is_floating_point()), torch.float64
        )
        self.clipped = 0

    def read_state(self, obs) -> np.ndarray:
        """The state in an observation, ``(n,)`` float64."""
        if callable(self.state):
            x = np.asarray(self.state(obs), dtype=np.float64)
        else:
            x = np.asarray(obs, dtype=np.float64).reshape(-1)[list(self.state)]
        if x.ndim != 1 or not np.isfinite(x).all():
            raise ShapeError(f"state: expected a finite (n,) state from the observation, got {x!r}")
        return x

    def act(self, obs, step: int = 0, action_space=None) -> np.ndarray:
        """The action for an observation (float64 NumPy)."""
        x_np = self.read_state(obs)
        x = torch.as_tensor(x_np, dtype=self.dtype)
        with torch.no_grad():
            v = self.policy(x[None])[0]
        motion = self.actions.to_action(x, v).to(torch.float64).numpy()
        if self.passthrough is None:
            action = motion
        else:
            extra = np.atleast_1d(np.asarray(self.passthrough(obs, step), dtype=np.float64))
            if self.passthrough_at is None:
                action = np.concatenate([motion, extra])
            else:
                at = list(self.passthrough_at)
                if len(at) != len(extra):
                    raise ShapeError(
                        f"passthrough: expected {len(at)} values for passthrough_at={at}, got {len(extra)}"
                    )
                action = np.empty(len(motion) + len(extra))
                mask = np.ones(len(action), dtype=bool)
                mask[at] = False
                action[at], action[mask] = extra, motion
        low, high = getattr(action_space, "low", None), getattr(action_space, "high", None)
        if self.clip and low is not None and high is not None:
            if np.shape(low) != action.shape:
                raise ShapeError(
                    f"action_space: expected actions of shape {action.shape}, the environment's "
                    f"are {np.shape(low)}"
                )
            clipped = np.clip(action, low, high)
            self.clipped += int(not np.array_equal(clipped, action))
            action = clipped
        return action

    def run(
        self,
        env,
        *,
        seed: int | None = None,
        max_steps: int = 1000,
        options: dict | None = None,
        obs=None,
    ) -> Episode:
        """One episode from ``env.reset(seed=seed, options=options)`` until the environment
        terminates or truncates it, or ``max_steps`` steps.

        ``obs``: go on from this observation instead of resetting (the next skill of a
        sequence on the same simulation: the last episode's :attr:`Episode.last_obs`);
        ``seed`` and ``options`` must then be left out.  A policy with a ``reset(x0)``
        method (:class:`~lsdtorch.models.PolicyChain`) is reset at the first state of a
        new episode (not when going on from ``obs``).  Steps
        in the Gymnasium API (``obs, reward, terminated, truncated, info``) and in the
        older Gym one (``obs, reward, done, info``, as robosuite's) are both read; with
        the latter ``done`` counts as terminated unless ``info["TimeLimit.truncated"]``.
        """
        check_positive(max_steps, "max_steps", integer=True)
        fresh = obs is None
        if obs is None:
            obs, info = env.reset(seed=seed, options=options)
        elif seed is not None or options is not None:
            raise ConfigError(
                "obs: going on from an observation resets nothing; expected no seed or "
                f"options with it, got seed={seed!r}, options={options!r}"
            )
        else:
            info = {}
        space = getattr(env, "action_space", None)
        states, actions, infos = [self.read_state(obs)], [], [info]
        reset = getattr(self.policy, "reset", None)
        if fresh and callable(reset):  # an episodic policy (a PolicyChain): via points from here
            reset(torch.as_tensor(states[0], dtype=self.dtype))
        reward, terminated, truncated = 0.0, False, False
        for k in range(max_steps):
            action = self.act(obs, k, space)
            dtype = getattr(space, "dtype", None)
            out = env.step(action.astype(dtype) if dtype is not None else action)
            if len(out) == 5:
                obs, r, terminated, truncated, info = out
            elif len(out) == 4:  # the older Gym API: done, and a time limit in info
                obs, r, done, info = out
                truncated = bool(info.get("TimeLimit.truncated", False))
                terminated = bool(done) and not truncated
            else:
                raise ShapeError(
                    f"env.step: expected (obs, reward, terminated, truncated, info) or (obs, "
                    f"reward, done, info), got a {type(out).__name__} of {len(out)} items"
                )
            reward += float(r)
            actions.append(action)
            states.append(self.read_state(obs))
            infos.append(info)
            if terminated or truncated:
                break
        else:
            truncated = True
        last = infos[-1] if infos else {}
        success = last.get("is_success", last.get("success", terminated))
        return Episode(
            np.stack(states),
            np.stack(actions) if actions else np.zeros((0, 0)),
            reward,
            len(actions),
            bool(terminated),
            bool(truncated),
            bool(success),
            infos,
            obs,
        )
