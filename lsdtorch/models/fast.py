"""One state and small batches through the compiled map: a control loop's fast path.

A :class:`~lsdtorch.models.StablePolicy` call on a few states is almost all Python and
dispatch overhead in eager torch (some 300 tensor operations of a few microseconds each,
about 0.8 ms per call whatever the batch).  After :meth:`StablePolicy.realtime()
<lsdtorch.models.StablePolicy.realtime>` a policy runs batches of at most
:data:`FAST_STATES` states through its map compiled (:mod:`lsdtorch.models.fused`,
numba: frame, energy, controller and every step of the descent law, state by state, the
same formula the trajectory refinement runs), some tens of microseconds per call.  The
velocities equal the modules' to rounding (``tests/test_inference.py`` holds them to
``1e-12`` relative).

It is opt-in because the kernels are compiled once per machine (some 15 to 30 s the
first time; numba keeps them on disk, and later processes load them in well under a
second): :meth:`~lsdtorch.models.StablePolicy.realtime` does that up front, so nothing
compiles inside a control loop, and no other call ever does.

It is taken only where nothing is lost: a float64 policy on the CPU made of exactly the
modules the kernel was written from (:func:`kernel_structure`: an
:class:`~lsdtorch.models.Energy` and a learned :class:`~lsdtorch.models.Controller` over
Gaussian bases, a :class:`~lsdtorch.models.DescentLaw` whose hyperparameters the kernel
knows; no subclass, no obstacle barrier), a float64 CPU tensor
as input that needs no autograd graph (no ``requires_grad`` input or weight while grad
mode is on), no ``torch.func`` transform, no tracing.  Everything else takes the
modules' path.  The policy's weights and buffers are read once and kept while none
changes (each tensor's identity and version are compared per call).
"""

from __future__ import annotations

import importlib.util
import threading
import weakref

import numpy as np
import torch
from torch import nn

from .basis import GaussianRBF
from .controller import Controller
from .descent import DescentLaw, _tracing
from .energy import Energy

__all__ = ["FAST_STATES", "ROLLOUT_STATES", "enable", "rollout_map", "usable", "velocity"]

#: The largest batch (number of states) that takes the compiled path (up to about this
#: many states it is faster than one pass of the modules on a CPU).
FAST_STATES = 32

#: The largest batch :func:`rollout_map` sends through the compiled map: some 2.5 to 3 us
#: a state there, against eager torch's 0.85 ms a call plus 1 to 15 us a state (how many
#: rows need the exact step bound; LASA, one thread), so the compiled map is the faster up
#: to some 500 to 2000 states; the verification's 384 default starts (256 in the region,
#: 64 padded, 64 far) fit in one batch.
ROLLOUT_STATES = 1024

#: Rows per call of the compiled rollouts (:meth:`_RolloutMap.dopri5`): a progress bar's
#: step.
CONVERGE_ROWS = 32

#: The policies whose small batches take the compiled path (:func:`enable`).
_ENABLED: weakref.WeakSet = weakref.WeakSet()


def enable(policy, on: bool = True) -> bool:
    """Route ``policy``'s small batches through the compiled map (``on``), compiling the
    kernels first if this process has not; ``False`` (and nothing changed) where numba is
    not installed.  ``on=False`` routes them back."""
    if not on:
        _ENABLED.discard(policy)
        return True
    if importlib.util.find_spec("numba") is None:
        return False
    from . import fused

    fused.warm_up_velocity()
    _ENABLED.add(policy)
    return True


def usable(policy, x: torch.Tensor) -> bool:
    """Whether ``policy(x)`` takes the compiled path (:func:`enable`, and the module
    docstring's conditions; ``x`` already validated and in the policy's dtype)."""
    if policy not in _ENABLED or x.numel() > FAST_STATES * x.shape[-1]:
        return False
    return _eligible(policy, x)


#: The law's hyperparameters the kernels were written for (``fused._law_at`` reads them
#: by name, :class:`~lsdtorch.models.law_terms.LawValues`): a :class:`DescentLaw` whose
#: :data:`~DescentLaw.PARAMETERS` differ -- a new feature the kernels would not apply --
#: is not run compiled.
KNOWN_LAW = (
    "sigma", "descent_cap", "min_descent_speed", "min_descent_radius", "rate", "rate_speed",
    "max_speed", "dt", "stationary_tol", "goal_radius", "escape_speed",
)  # fmt: skip


def kernel_structure(policy) -> bool:
    """Whether the compiled kernels compute ``policy``'s map: its parts are exactly the
    modules the kernels were written from -- an :class:`Energy` and a :class:`Controller`
    over :class:`GaussianRBF` bases, a :class:`DescentLaw` with :data:`KNOWN_LAW`'s
    hyperparameters, no obstacle barrier.  A subclass of any of them may change a formula
    the kernels cannot see, so it is refused (the modules run it)."""
    energy, base = policy.energy_model, policy.base
    return (
        policy.barrier is None
        and type(energy) is Energy
        and type(base) is Controller
        and type(energy.rbf) is GaussianRBF
        and type(base.rbf) is GaussianRBF
        and type(policy.law) is DescentLaw
        and DescentLaw.PARAMETERS == KNOWN_LAW
    )


def _eligible(policy, x: torch.Tensor) -> bool:
    """The module docstring's conditions on ``policy`` and ``x`` (any batch size)."""
    if _tracing() or x.dtype != torch.float64 or x.device.type != "cpu":
        return False  # no shape is read under tracing
    if not kernel_structure(policy):
        return False
    if torch._C._functorch.is_functorch_wrapped_tensor(x):
        return False
    return not (torch.is_grad_enabled() and (x.requires_grad or _wants_grad(policy)))


def _wants_grad(policy) -> bool:
    return policy.energy_model.weights.requires_grad or policy.base.weights.requires_grad


def velocity(policy, x: torch.Tensor) -> torch.Tensor:
    """``policy(x)`` through the compiled map (:func:`usable` holds): ``(..., n) -> (..., n)``."""
    snap = _snapshot(policy)
    flat = x.detach().reshape(-1, x.shape[-1]).contiguous().numpy()  # one array layout
    out = np.empty_like(flat)
    W, v = snap.scratch()
    snap.kernel(
        flat, snap.origin, snap.rotation, snap.length, snap.speed,
        snap.theta, snap.model[0], snap.model, W, v, out,
    )  # fmt: skip
    return torch.from_numpy(out).reshape(x.shape)


def rollout_map(policy) -> nn.Module | None:
    """``policy`` for many calls on changing batches (a verification's rollouts): a module
    whose batches of at most :data:`ROLLOUT_STATES` states run through the compiled map and
    the others through ``policy``, the same velocities to rounding, and whose
    ``dopri5`` runs :func:`~lsdtorch.check.converge`'s Dormand-Prince rollouts row by row
    inside the kernel (the batched loop's arithmetic without its per-step tensor work:
    the verification's rollouts 1.3 to 1.4 times faster); ``None`` where the
    compiled map cannot run *without compiling* (numba missing, the kernel neither
    compiled in this process nor in numba's on-disk cache, a policy of another structure
    than the compiled one) or does not apply (a float32 policy, an obstacle barrier, a
    network base).  Nothing is compiled here: :meth:`StablePolicy.realtime()
    <lsdtorch.models.StablePolicy.realtime>` or ``lsdtorch warm-up`` compile once per
    machine."""
    probe = torch.zeros(1, policy.n, dtype=policy.energy_model.weights.dtype)
    if policy.frame.origin.device.type != "cpu" or not _eligible(policy, probe):
        return None
    if importlib.util.find_spec("numba") is None:
        return None
    from . import fused

    if not fused.velocity_ready() or not _snapshot(policy).compiled():
        return None
    return _RolloutMap(policy)


class _RolloutMap(nn.Module):
    """:func:`rollout_map`'s module."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        small = x.ndim == 2 and len(x) <= ROLLOUT_STATES and _eligible(self.policy, x)
        return velocity(self.policy, x) if small else self.policy(x)

    def dopri5(
        self,
        x: torch.Tensor,
        goal: torch.Tensor,
        *,
        dt: float,
        max_time: float,
        tol: float,
        tableau: tuple[np.ndarray, np.ndarray],
        control: np.ndarray,
        points: int,
        done=None,
        project=None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """:func:`lsdtorch.check.rollout.converge`'s Dormand-Prince rollouts of the rows of
        ``x`` ``(B, n)`` in the compiled kernel, each row to its end in turn (the same
        arithmetic as the batched loop, without its per-step tensor work): ``(final,
        arrival, finite)``; ``None`` (nothing done) where that kernel is not compiled or a
        ``project`` is asked.  ``done``: called with a ``(B,)`` mask of the rows finished so
        far, after every :data:`CONVERGE_ROWS` rows."""
        if project is not None:
            return None
        return dopri5(self.policy, x, goal, dt, max_time, tol, tableau, control, points, done)


def dopri5(
    policy, x, goal, dt, max_time, tol, tableau, control, points, done=None, basis=None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """:meth:`_RolloutMap.dopri5` for ``policy`` (a :class:`StablePolicy`), or with ``basis``
    ``E`` ``(n, n - 1)`` for the :class:`~lsdtorch.models.SpherePolicy` round it as tangent
    policy (goal ``goal``, each step renormalised); ``None`` where the kernel does not run
    without compiling or does not apply."""
    from . import fused

    probe = torch.zeros(1, policy.n, dtype=x.dtype)
    if not (x.ndim == 2 and x.dtype == torch.float64 and _eligible(policy, probe)):
        return None
    snap = _snapshot(policy)
    W, v = snap.scratch()
    final = x.detach().contiguous().numpy().copy()
    velocity_args = (
        final, snap.origin, snap.rotation, snap.length, snap.speed,
        snap.theta, snap.model[0], snap.model, W, v,
    )  # fmt: skip
    g = goal.detach().to(x).contiguous().numpy()
    E = None if basis is None else basis.detach().to(x).contiguous().numpy()
    stages, error = tableau
    args = fused.converge_arguments(
        velocity_args, final, g, dt, max_time, tol, stages, error, control, points, E
    )
    if not fused.cached(fused._converge_rows, args):
        return None
    arrival, finite = args[-2], args[-1]
    finished = np.zeros(len(final), dtype=np.bool_)
    for start in range(0, len(final), CONVERGE_ROWS):
        rows = slice(start, start + CONVERGE_ROWS)
        fused._converge_rows(final[rows], *args[1:-2], arrival[rows], finite[rows])
        finished[rows] = True
        if done is not None:
            done(torch.from_numpy(finished))
    return torch.from_numpy(final), torch.from_numpy(arrival), torch.from_numpy(finite)


class _Snapshot:
    """What the kernel reads of one policy, as arrays, and the key they were read under."""

    def __init__(self, policy, key: tuple):
        from . import fused

        self.key = key
        self.model = fused._model(policy)
        self.theta = fused._np(policy.base.weights)
        self.n = policy.n
        self.local = threading.local()  # the kernel's work arrays, one set per thread
        frame = policy.frame
        self.origin = fused._np(frame.origin)
        self.rotation = fused._np(frame.rotation)
        self.length = float(frame.length)
        self.speed = float(frame.length) / float(frame.time)
        self.kernel = fused._velocities
        self.tensors: list = []
        self._compiled: bool | None = None

    def compiled(self) -> bool:
        """Whether the kernel is compiled for this policy's argument types (so a call
        compiles nothing); read once per snapshot."""
        if self._compiled is None:
            import numba

            W, v = self.scratch()
            x = np.zeros((1, self.n))
            args = (
                x, self.origin, self.rotation, self.length, self.speed, self.theta,
                self.model[0], self.model, W, v, x,
            )  # fmt: skip
            self._compiled = tuple(numba.typeof(a) for a in args) in self.kernel.signatures
        return self._compiled

    def scratch(self) -> tuple:
        """This thread's work arrays (the kernel runs without the GIL)."""
        local = self.local
        if not hasattr(local, "W"):
            from . import fused

            local.W, local.v = fused.scratch(self.n, self.model), np.empty(self.n)
        return local.W, local.v


def _tensors(policy) -> list[tuple[dict, str]]:
    """The parameter and buffer slots the kernel reads (energy, controller, law, frame; read
    per call by name, so a replaced tensor is seen as well as one changed in place)."""
    modules = (
        policy.energy_model,
        policy.energy_model.rbf,
        policy.base,
        policy.base.rbf,
        policy.law,
        policy.frame,
    )
    slots = []
    for module in modules:
        slots += [(module._parameters, k) for k in module._parameters]
        slots += [(module._buffers, k) for k in module._buffers]
    return slots


#: Per policy: the identities of its parts, its tensor slots and the last snapshot.
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _snapshot(policy) -> _Snapshot:
    parts = tuple(map(id, (policy.energy_model, policy.base, policy.law, policy.frame)))
    parts += (policy.project,)
    cache = _CACHE.get(policy)
    if cache is None or cache["parts"] != parts:
        cache = _CACHE[policy] = {"parts": parts, "slots": _tensors(policy), "snapshot": None}
    tensors = [d[k] for d, k in cache["slots"]]
    # the snapshot holds the tensors it was read from, so no other tensor can take an id
    key = tuple((id(t), t._version) for t in tensors if t is not None)
    snap = cache["snapshot"]
    if snap is None or snap.key != key:
        snap = cache["snapshot"] = _Snapshot(policy, key)
        snap.tensors = tensors
    return snap
