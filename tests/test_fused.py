"""The compiled rollout (lsdtorch.models.fused) is the modules' map, branch by branch."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from problems import LAWS
from problems import random_policy as _policy

from lsdtorch.datasets import Demonstrations
from lsdtorch.learn.refine import TrajectoryLoss, velocity
from lsdtorch.models import StablePolicy, fused

F64 = torch.float64
pytestmark = pytest.mark.skipif(fused.numba is None, reason="numba is not installed")


def _loss(n: int = 2, scheme: str = "heun", seed: int = 1) -> TrajectoryLoss:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 61, dtype=F64)[:, None]
    curves = [(torch.rand(n, generator=g, dtype=F64) * 2 - 1) * (1 - t) ** 2 for _ in range(3)]
    demos = Demonstrations(curves, dt=0.05, goal=[0.0] * n, shift_to_goal=True)
    return TrajectoryLoss(demos, stride=1 if scheme == "euler" else 4, scheme=scheme)


def _candidates(policy: StablePolicy) -> tuple[torch.Tensor, torch.Tensor]:
    theta = policy.base.weights.detach()
    w = policy.energy_model.weights.detach()
    return torch.stack([theta, 1.1 * theta, 0.8 * theta]), torch.stack([w, 0.95 * w, 1.05 * w])


def _compare_map(policy: StablePolicy, n: int = 2) -> None:
    """One Euler step of ``h = 1`` from 400 states over the box: ``z + v(z)``, so the
    compiled map against :func:`~lsdtorch.learn.refine.velocity`, state by state."""
    thetas, weights = _candidates(policy)
    assert fused.supported(policy)
    z = (torch.rand(400, n, generator=torch.Generator().manual_seed(5), dtype=F64) * 2 - 1) * 1.8
    trajectory, states = fused.rollout(
        policy, z, torch.ones(400, 1, dtype=F64), thetas, weights, False
    )
    with torch.no_grad():
        expected = velocity(policy, z.expand(3, -1, -1), thetas, weights)
    scale = float(expected.abs().max())
    torch.testing.assert_close(trajectory[:, :, 1] - z, expected, rtol=1e-10, atol=1e-12 * scale)
    torch.testing.assert_close(states[:, 0, 0], z.expand(3, -1, -1), rtol=0.0, atol=0.0)


def _compare_rollout(policy: StablePolicy, loss: TrajectoryLoss) -> None:
    """The steps: :meth:`TrajectoryLoss.run` (compiled) against :meth:`TrajectoryLoss.rollout`
    (the modules step by step), trajectories and the states of every stage."""
    thetas, weights = _candidates(policy)
    run = loss.run(policy, thetas, weights)
    with torch.no_grad():
        expected = loss.rollout(policy, thetas, weights)
        z = expected[:, :, :-1].transpose(1, 2)  # (C, S, D, n): where each step began
        h = loss.dt.T[None, :, :, None]
        v = velocity(policy, z.reshape(3, -1, z.shape[-1]), thetas, weights).reshape(z.shape)
    scale = float(expected.abs().max())
    torch.testing.assert_close(run.trajectory, expected, rtol=1e-10, atol=1e-12 * scale)
    torch.testing.assert_close(run.states[:, :, 0], z, rtol=1e-10, atol=1e-12 * scale)
    if loss.scheme == "heun":  # the second stage: z + h v(z)
        torch.testing.assert_close(run.states[:, :, 1], z + h * v, rtol=1e-10, atol=1e-12 * scale)
    else:
        assert run.states.shape[2] == 1


@pytest.mark.parametrize("law", sorted(LAWS))
def test_compiled_map_equals_the_modules(law):
    _compare_map(_policy(**LAWS[law]))


@pytest.mark.parametrize("structure", ["diagonal", "full"])
def test_compiled_map_in_three_dimensions(structure):
    _compare_map(_policy(3, structure, seed=3, sigma=0.2, dt=0.05, max_speed=2.0, rate=0.5), 3)


@pytest.mark.parametrize("scheme", ["heun", "euler"])
@pytest.mark.parametrize("law", ["control period", "unprojected"])
def test_compiled_steps_equal_the_modules(scheme, law):
    _compare_rollout(_policy(gain=0.3, **LAWS[law]), _loss(scheme=scheme))


@pytest.mark.parametrize("law", sorted(LAWS))
@pytest.mark.parametrize("n, structure", [(2, "diagonal"), (3, "full")])
def test_the_adjoint_gradient_of_compiled_rollouts_on_every_law_branch(law, n, structure):
    """Rollouts.gradient after the compiled rollout (its states, :func:`fused.adjoint`, the
    modules' Jacobians by autograd) equals backpropagating through the modules' rollout,
    on every branch of the law."""
    policy = _policy(n, structure, gain=0.3, **LAWS[law])
    loss = _loss(n)
    thetas, weights = _candidates(policy)
    run = loss.run(policy, thetas, weights)
    theta = thetas[1].clone().requires_grad_(True)
    with torch.enable_grad():
        (expected,) = torch.autograd.grad(loss(policy, theta, weights[1]), theta)
    scale = float(expected.abs().max())
    torch.testing.assert_close(run.gradient(1), expected, rtol=1e-8, atol=1e-10 * scale)


def test_a_non_finite_base_velocity_is_pure_descent():
    """A weight of inf makes ``u`` inf or NaN: the law replaces it by 0, in both paths."""
    policy = _policy(gain=0.3, **LAWS["control period"])
    loss = _loss()
    thetas, weights = _candidates(policy)
    thetas[1, 0] = float("inf")
    run = loss.run(policy, thetas, weights)
    with torch.no_grad():
        expected = loss.rollout(policy, thetas, weights)
    assert torch.isfinite(run.trajectory).all()
    torch.testing.assert_close(run.trajectory, expected, rtol=1e-10, atol=1e-12)


def test_what_it_supports():
    policy = _policy(sigma=0.2)
    assert fused.supported(policy) and not fused.supported(policy, torch.float32)

    class Base(torch.nn.Module):
        def forward(self, z):
            return -z

    other = StablePolicy(
        policy.energy_model, Base(), goal=[0.0, 0.0], workspace=[[-1, -1], [1, 1]], sigma=0.2
    )
    assert not fused.supported(other)


def test_import_lsdtorch_imports_no_numba_and_kernels_compile_without_a_cache(tmp_path):
    """``import lsdtorch`` compiles nothing (numba is imported at the first refined fit);
    where numba finds no cache locator (a read-only install, as numba reports it), the
    kernels are compiled in memory with a warning instead of failing at import."""
    import subprocess
    import sys

    script = """
import sys, warnings
import numpy as np
import lsdtorch
assert "numba" not in sys.modules, "import lsdtorch imported numba"
import numba.core.caching as caching
caching.CacheImpl._locator_classes = []  # numba then has no writable place for its cache
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from lsdtorch.models import fused
assert [w for w in caught if "NUMBA_CACHE_DIR" in str(w.message)], [str(w.message) for w in caught]
J = np.zeros((1, 1, 1, 2, 2)); r = np.ones((1, 2, 2)); dt = np.full((1, 1), 0.1)
print(fused.adjoint(J, r, dt).shape)
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "(1, 1, 1, 2)"


def _states(n: int, count: int, seed: int = 7) -> torch.Tensor:
    """States over the box, near the goal and far out (the bounds and the escape act)."""
    g = torch.Generator().manual_seed(seed)
    z = (torch.rand(count, n, generator=g, dtype=F64) * 2 - 1) * 1.8
    z[: count // 8] *= 1e-4  # at the goal
    z[count // 8 : count // 4] *= 1e3  # far
    return z


@pytest.mark.parametrize("law", sorted(LAWS))
@pytest.mark.parametrize("n, structure", [(2, "diagonal"), (3, "full")])
def test_realtime_path_equals_the_modules(law, n, structure):
    """``policy.realtime()``: one state, (n,) and small batches through the compiled map
    give the modules' velocities (every law feature, a goal and a rotated, scaled frame)
    to 1e-12 relative; a batch beyond FAST_STATES and a gradient keep the modules."""
    from lsdtorch.models import fast
    from lsdtorch.models.frame import Frame

    policy = _policy(n, structure, **LAWS[law])
    angle = torch.tensor(0.7, dtype=F64)
    R = torch.eye(n, dtype=F64)
    R[:2, :2] = torch.stack(
        [torch.stack([angle.cos(), -angle.sin()]), torch.stack([angle.sin(), angle.cos()])]
    )
    policy.frame = Frame(torch.arange(1.0, n + 1, dtype=F64), R, length=3.0, time=0.5)
    x = policy.frame.to_data(_states(n, 64))
    with torch.no_grad():
        expected = policy(x)  # one pass of the modules (not realtime yet)
    assert policy.realtime() is policy
    scale = float(expected.abs().max())
    with torch.no_grad():
        one = torch.stack([policy(xi) for xi in x])  # (n,) inputs
        rows = torch.cat([policy(xi[None]) for xi in x])  # (1, n)
        small = torch.cat([policy(xc) for xc in x.split(fast.FAST_STATES)])
    for got in (one, rows, small):
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12 * scale)
    assert fast.usable(policy, x[:1]) and not fast.usable(policy, x[:1].requires_grad_(True))
    xg = x[:3].clone().requires_grad_(True)
    policy(xg).sum().backward()  # the modules' path: differentiable
    assert xg.grad is not None and bool(torch.isfinite(xg.grad).all())
    policy.realtime(False)
    assert not fast.usable(policy, x[:1])


def test_realtime_path_follows_changed_weights_and_goal():
    """The compiled path's snapshot of the policy is read again when a weight changes in
    place, a goal is set, or a part is replaced."""
    policy = _policy(2, sigma=0.2, dt=0.05).realtime()
    x = torch.tensor([[0.7, -0.4]], dtype=F64)

    def modules():
        policy.realtime(False)
        with torch.no_grad():
            v = policy(x)
        policy.realtime()
        return v

    with torch.no_grad():
        for change, moves in (
            (lambda: policy.energy_model.weights.mul_(1.3), True),
            (lambda: policy.base.weights.mul_(0.7), True),
            (lambda: setattr(policy, "goal", torch.tensor([0.2, 0.1], dtype=F64)), True),
            (lambda: setattr(policy, "law", copy.deepcopy(policy.law)), False),
        ):
            before = policy(x)
            change()
            after = policy(x)
            torch.testing.assert_close(after, modules(), rtol=1e-12, atol=1e-14)
            assert torch.equal(before, after) is not moves


def test_realtime_needs_numba(monkeypatch):
    import importlib.util

    from lsdtorch.exceptions import ConfigError

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "numba" else real(n, *a)
    )
    with pytest.raises(ConfigError, match="realtime: the compiled path needs numba"):
        _policy(2, sigma=0.2).realtime()


def test_realtime_path_from_threads_and_strided_inputs():
    """Threads calling one realtime policy get each state's own velocity (work arrays per
    thread), and a strided view gives what its copy gives."""
    from concurrent.futures import ThreadPoolExecutor

    policy = _policy(2, sigma=0.2, dt=0.05)
    x = _states(2, 64)
    with torch.no_grad():
        expected = policy(x)
        policy.realtime()
        with ThreadPoolExecutor(4) as pool:
            got = torch.stack(list(pool.map(lambda xi: policy(xi), x)))
        strided = policy(x.T.contiguous().T[:8])
    scale = float(expected.abs().max())
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12 * scale)
    torch.testing.assert_close(strided, expected[:8], rtol=1e-12, atol=1e-12 * scale)


@pytest.mark.parametrize("law", sorted(LAWS))
def test_rollout_map_equals_the_modules(law):
    """``fast.rollout_map``: batches up to ROLLOUT_STATES through the compiled map, larger
    ones through the modules, the modules' velocities to 1e-12 relative either way."""
    from lsdtorch.models import fast

    fused.warm_up_velocity()
    policy = _policy(2, **LAWS[law])
    rollout_map = fast.rollout_map(policy)
    assert rollout_map is not None
    x = _states(2, fast.ROLLOUT_STATES + 40)
    with torch.no_grad():
        expected = policy(x)
        got = [rollout_map(xc) for xc in (x[:1], x[:100], x[: fast.ROLLOUT_STATES], x)]
    scale = float(expected.abs().max())
    for v in got:
        torch.testing.assert_close(v, expected[: len(v)], rtol=1e-12, atol=1e-12 * scale)


@pytest.mark.parametrize("law", ["margin only", "control period", "speed bound"])
def test_compiled_rollouts_row_by_row_equal_the_batched_loop(law, monkeypatch):
    """``converge(rollout_map, method="dopri5")`` runs each row to its end in the kernel
    (``_RolloutMap.dopri5``): the batched loop's final states, arrival times and finiteness
    (the same velocities through ``forward``) to rounding, some rows arriving and some not
    within ``max_time``; the progress callback sees every row; where that kernel is not
    in the cache the batched loop runs instead."""
    from lsdtorch.check.rollout import converge
    from lsdtorch.models import fast

    fused.warm_up_velocity()
    policy = _policy(2, **LAWS[law])
    rollout_map = fast.rollout_map(policy)
    assert rollout_map is not None

    class Batched(torch.nn.Module):  # the same map, no row-by-row path
        def forward(self, x):
            return rollout_map(x)

    x0 = (torch.rand(70, 2, generator=torch.Generator().manual_seed(3), dtype=F64) * 2 - 1) * 1.5
    kw = dict(dt=0.02, max_time=2.0, tol=0.3, method="dopri5")  # some arrive, some stall
    seen: list[int] = []
    rows = converge(rollout_map, x0, policy.goal, on_done=seen.append, **kw)
    batched = converge(Batched(), x0, policy.goal, **kw)
    arrived = torch.isfinite(batched[1])
    assert 0 < int(arrived.sum()) < len(x0)  # both outcomes are exercised
    # rounding only: torch's vectorised pow and norm differ from libm's by an ulp in the
    # step control, amplified over some hundred steps by the rows that stall (measured:
    # 1.1e-9 in a final state of order 1, 1e-13 in the arrival times)
    torch.testing.assert_close(rows[0], batched[0], rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(rows[1], batched[1], rtol=1e-10, atol=1e-10)
    assert torch.equal(rows[2], batched[2])
    assert sum(seen) == len(x0)
    monkeypatch.setattr(fused, "cached", lambda kernel, args: False)
    fallback = converge(rollout_map, x0, policy.goal, **kw)
    for got, expected in zip(fallback, batched, strict=True):
        assert torch.equal(got, expected)


def test_kernels_refuse_parts_they_were_not_written_from(monkeypatch):
    """A subclass of the energy (a formula the kernels cannot see), of the controller or of
    the law, or a law with hyperparameters the kernels do not read: no compiled path
    (``supported``, ``rollout_map``, ``realtime()``'s ``usable``), so the modules' own
    velocity is what the policy returns."""
    from lsdtorch.models import Controller, DescentLaw, Energy, fast

    fused.warm_up_velocity()
    x = _states(2, 16)
    plain = _policy(2, sigma=0.2, dt=0.05)
    assert fused.supported(plain) and fast.rollout_map(plain) is not None

    class Steeper(Energy):  # twice the plain energy: a policy of its own
        def derivatives(self, x, weights=None, hessian=False):
            value, grad, H = super().derivatives(x, weights, hessian)
            return 2 * value, 2 * grad, None if H is None else 2 * H

        def forward(self, x):
            return 2 * super().forward(x)

    class OwnController(Controller):
        pass

    class OwnLaw(DescentLaw):
        pass

    steep = copy.deepcopy(plain)
    steep.energy_model = Steeper(plain.energy_model.rbf, plain.energy_model.weights.detach())
    own_ctrl, own_law = copy.deepcopy(plain), copy.deepcopy(plain)
    own_ctrl.base.__class__ = OwnController
    own_law.law.__class__ = OwnLaw
    for policy in (steep, own_ctrl, own_law):
        assert not fused.supported(policy)
        assert fast.rollout_map(policy) is None
        policy.realtime()
        assert not fast.usable(policy, x)
    with torch.no_grad():
        assert not torch.allclose(steep(x), plain(x))  # the subclass's own map is run
    monkeypatch.setattr(DescentLaw, "PARAMETERS", (*DescentLaw.PARAMETERS, "new_feature"))
    assert not fused.supported(plain) and fast.rollout_map(plain) is None


def test_rollout_map_compiles_nothing_and_keeps_what_it_does_not_cover(monkeypatch):
    """No rollout map where the kernel is not compiled (it never compiles one), for a float32
    policy or one of a structure the kernel was not compiled for (no such policy here: the
    signature check is exercised through a kernel with no signatures)."""
    from lsdtorch.models import fast

    fused.warm_up_velocity()
    policy = _policy(2, sigma=0.2, dt=0.05)
    assert fast.rollout_map(policy) is not None
    assert fast.rollout_map(copy.deepcopy(policy).float()) is None
    monkeypatch.setattr(fused, "velocity_ready", lambda: False)
    assert fast.rollout_map(copy.deepcopy(policy)) is None


def test_velocity_ready_reads_the_disk_cache_without_compiling(tmp_path):
    """A fresh process finds the kernel this one compiled in numba's on-disk cache; with an
    empty cache ``velocity_ready()`` is False and compiles nothing."""
    import os
    import subprocess
    import sys

    fused.warm_up_velocity()  # compiled or loaded here, so on disk
    probe = (
        "from lsdtorch.models import fused; r = fused.velocity_ready(); "
        "print(r, len(fused._velocities.signatures))"
    )
    for cache, expected in ((None, ["True", "1"]), (tmp_path, ["False", "0"])):
        env = dict(os.environ)
        if cache is not None:
            env["NUMBA_CACHE_DIR"] = str(cache)
        run = subprocess.run(
            [sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300
        )
        assert run.stdout.split() == expected, run.stderr


def test_the_kernels_know_the_formulas_they_embed(monkeypatch):
    """numba's cache watches only the file a kernel is defined in: ``FORMULAS_DIGEST`` holds
    the digest of ``law_terms.py`` and ``_scalar_ops.py``, which the kernels compile in, and
    a mismatch (a formula edited, the constant not) compiles in memory with a warning
    rather than loading kernels with the old formulas."""
    assert fused.formulas_digest() == fused.FORMULAS_DIGEST, (
        "law_terms.py or _scalar_ops.py changed: set lsdtorch.models.fused.FORMULAS_DIGEST "
        f"to {fused.formulas_digest()!r} (that edit also makes numba recompile the kernels)"
    )
    assert fused._formulas_cached()
    monkeypatch.setattr(fused, "FORMULAS_DIGEST", "0" * 16)
    with pytest.warns(RuntimeWarning, match="compiled in memory rather than loaded"):
        assert not fused._formulas_cached()


@pytest.mark.parametrize("law", sorted(LAWS))
def test_the_kernels_read_the_law_by_name(law):
    """The law's hyperparameters reach the kernels as :class:`LawValues` (by name), and the
    kernels run the modules' own formulas (:mod:`lsdtorch.models.law_terms`, compiled):
    the same numbers, bit for bit, on plain floats as on tensors."""
    import doctest

    from lsdtorch.models import law_terms as terms

    assert doctest.testmod(terms).failed == 0
    policy = _policy(**LAWS[law])
    p = fused._model(policy)[4]
    assert isinstance(p, terms.LawValues)
    assert p._asdict() == policy.law.values()
    S = min(p.max_speed, torch.finfo(F64).max ** 0.25)
    cases = [(0.3, 1.4, 0.4, 0.1), (1e-9, 1e-12, 0.0, 0.0), (2.0, 0.05, 1e300, 5.0)]
    cases += [(0.5, 3.0, math.inf, 1e9), (0.1, 0.8, 0.2, 2.5)]
    for zn, gn, value, a in cases:
        t = [torch.tensor([x], dtype=F64) for x in (zn, gn, value, a)]
        rho = terms.speed_asked(p, t[0], t[1], t[2])
        assert fused._speed_asked(p, zn, gn, value) == float(rho)
        scale = terms.step_scale(t[1], max(p.dt, 1e-3))
        assert fused._step_scale(gn, max(p.dt, 1e-3)) == float(scale)
        for K in (0.0, 0.7, 1e40):
            q = terms.step_speed(scale, torch.tensor([K], dtype=F64))
            qc = fused._step_speed(float(scale), K)
            assert qc == float(q)
            for wn in (0.0, 0.3, 7.0):
                w = torch.tensor([wn], dtype=F64)
                assert fused._settled(qc, a, wn, S) == bool(terms.settled(q, t[3], w, S))
                a_new, shrink = terms.speed_bounds(t[3], w, q, S)
                assert fused._speed_bounds(a, wn, qc, S) == (float(a_new), float(shrink))
