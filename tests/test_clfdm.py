"""Tests of the CLF-DM baseline and the shared GMR (``lsdtorch.baselines``).

Quick: one LASA motion (Worm) cut to 3 demonstrations of 100 points, a small energy and
mixture. The LASA-30 accuracy and times live in docs/benchmarks.md (``--method clf-dm``).
"""

from __future__ import annotations

import doctest
import io

import numpy as np
import pytest
import torch
from torch.testing import assert_close

from lsdtorch.baselines import CLFDM, GMR, WSAQF, fit_clfdm, fit_gmr, fit_wsaqf
from lsdtorch.baselines import _clfdm as clfdm_module
from lsdtorch.baselines import _gmm as gmm_module
from lsdtorch.check.rollout import rollout
from lsdtorch.datasets import load_lasa
from lsdtorch.exceptions import ConfigError, DataError, ShapeError

STEP = 10  # every 10th of the 1000 points: 100 per demonstration


@pytest.fixture(scope="module")
def demos():
    d = load_lasa("Worm")
    pos = [p[::STEP] for p in d.positions[:3]]
    vel = [v[::STEP] for v in d.velocities[:3]]
    return d, pos, vel


@pytest.fixture(scope="module")
def policy(demos):
    _, pos, vel = demos
    return fit_clfdm(pos, vel, n_components=4, n_asymmetric=2, restarts=2, max_iter=150)


def random_states(n: int, scale: float, count: int = 5000, seed: int = 3) -> torch.Tensor:
    """Seeded goal-relative states with norms log-uniform in [1e-3, 1e2] * scale."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(count, n, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    r = 10.0 ** (5 * torch.rand(count, 1, generator=g, dtype=torch.float64) - 3)
    return d * r * scale


# -- the energy ------------------------------------------------------------------------------


def test_wsaqf_is_positive_definite_with_its_only_minimum_at_the_goal(policy):
    energy = policy.lyapunov
    assert energy.n_asymmetric == 2
    assert energy.min_eigenvalue() > 0
    # The fitted asymmetric terms are not trivial: some are active on the workspace.
    s = float(energy.pos_scale)
    e = random_states(2, s)
    value, grad = energy.value_and_gradient(e)
    assert bool((value > 0).all())
    assert float(energy(torch.zeros(1, 2, dtype=torch.float64))) == 0.0
    # eᵀ∇V > 0 away from the goal: no stationary point (so no other minimum) anywhere.
    radial = (grad * e).sum(-1)
    assert bool((radial > 0).all()), f"e.grad V <= 0 at {int((radial <= 0).sum())} states"
    # V is not the plain quadratic of P_0: the asymmetric part contributes somewhere.
    z = e / s
    quad = (z @ energy.matrices[0] * z).sum(-1)
    assert float((value - quad).max()) > 1e-3 * float(value.max())


def test_wsaqf_gradient_matches_autograd(policy):
    energy = policy.lyapunov
    e = random_states(2, float(energy.pos_scale), count=500).requires_grad_(True)
    (auto,) = torch.autograd.grad(energy(e).sum(), e)
    assert_close(energy.gradient(e.detach()), auto, rtol=1e-10, atol=1e-12)


def test_objective_gradient_is_exact():
    """The hand-written gradient of the CLF-DM objective against autograd of the same
    objective written in torch (with the scale penalty), at a random parameter vector with
    active terms."""
    g = torch.Generator().manual_seed(0)
    n, n_asym, n_pts = 2, 3, 300
    z = torch.randn(n_pts, n, generator=g, dtype=torch.float64)
    d = torch.randn(n_pts, n, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    theta = torch.randn((n_asym + 1) * n * n + n_asym * n, generator=g, dtype=torch.float64)
    theta.requires_grad_(True)
    auto_loss = clfdm_module._wsaqf_objective(theta, z, d, n_asym, 1e-3, 0.1, 0.05)
    (auto,) = torch.autograd.grad(auto_loss, theta)
    loss, grad = clfdm_module._objective_and_gradient(
        theta.detach().numpy(), z.numpy(), d.numpy(), n_asym, 1e-3, 0.1, 0.05
    )
    assert loss == pytest.approx(float(auto_loss.detach()), rel=1e-12)
    assert_close(torch.from_numpy(grad), auto, rtol=1e-9, atol=1e-14)


def test_energy_fit_lowers_the_objective_and_descends_along_the_demos(policy):
    info = policy.fit_info
    assert info.energy_loss_final < info.energy_loss_init
    assert info.energy_iterations > 0
    # V decreases along almost every demonstrated velocity (the fit's purpose).
    assert info.descent_fraction > 0.9


def test_fit_wsaqf_is_deterministic_and_scale_normalized(demos):
    _, pos, vel = demos
    a = fit_wsaqf(pos, vel, n_asymmetric=1, restarts=1, max_iter=40, seed=1)
    b = fit_wsaqf(pos, vel, n_asymmetric=1, restarts=1, max_iter=40, seed=1)
    assert torch.equal(a.matrices, b.matrices) and torch.equal(a.centers, b.centers)
    assert float(torch.diagonal(a.matrices[0]).sum()) == pytest.approx(1.0, rel=1e-12)
    assert a.fit_loss[1] <= a.fit_loss[0]


# -- the corrected policy --------------------------------------------------------------------


def test_corrected_velocity_descends_the_energy_away_from_the_goal(policy):
    s = float(policy.lyapunov.pos_scale)
    x = random_states(2, s)
    with torch.no_grad():
        v = policy(x)
        g = policy.energy_gradient(x)
        vdot = (g * v).sum(-1)
        rho = policy.rho(x)
    assert bool((rho > 0).all())
    # V̇ ≤ -ρ < 0 (equality where the correction is active), to rounding.
    assert bool((vdot <= -rho * (1 - 1e-9)).all()), f"max V̇ + ρ = {float((vdot + rho).max())}"
    # The nominal GMR field alone does not descend everywhere: the correction is doing work.
    with torch.no_grad():
        nominal_vdot = (g * policy.nominal(x)).sum(-1)
        active = policy.correction_active(x)
    assert bool((nominal_vdot >= 0).any()) and bool(active.any())
    assert_close(vdot[active], -rho[active], rtol=1e-9, atol=0.0)
    with torch.no_grad():
        assert_close(v[~active], policy.nominal(x)[~active], rtol=0, atol=0)


def test_velocity_is_zero_at_the_goal_and_vanishes_continuously(policy):
    zero = torch.zeros(1, 2, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(policy(zero), torch.zeros(1, 2, dtype=torch.float64))
        # |v| = O(|e|): the speed over the distance stays bounded as e -> 0.
        d = torch.tensor([[0.6, -0.8]], dtype=torch.float64)
        ratios = [float(policy(r * d).norm() / r) for r in (1e-2, 1e-4, 1e-6)]
    assert max(ratios) < 10 * min(ratios)


def test_rollouts_from_the_demo_starts_converge(demos, policy):
    d, pos, _ = demos
    x0 = torch.stack([p[0] for p in pos])  # (3, 2), goal-relative (goal at the origin)
    # Explicit Euler with the demonstration's own steps (the scheme the SEA uses), for 3
    # demonstration durations. (At 4x coarser steps the stiff correction can leave a
    # rollout bouncing across a level set of V instead: a discrete-time effect.)
    steps = d.dts()[0].repeat(3)  # (2997,)
    traj = rollout(policy, x0, steps, method="euler")
    start = x0.norm(dim=-1)
    end = traj[:, -1].norm(dim=-1)
    assert bool((end < 1e-2 * start).all()), f"final distances {end.tolist()}"
    with torch.no_grad():
        v = policy.energy(traj.reshape(-1, 2)).reshape(traj.shape[:2])
    # V ends near 0; explicit Euler does not make it decrease at every step (the descent
    # V̇ ≤ -ρ is a continuous-time property, tested above), so only the end is checked.
    assert float((v[:, -1] / v[:, 0]).max()) < 1e-6


def test_goal_is_settable(policy):
    goal = torch.tensor([10.0, -5.0], dtype=torch.float64)
    x = random_states(2, float(policy.lyapunov.pos_scale), count=50)
    with torch.no_grad():
        v0, e0 = policy(x), policy.energy(x)
        policy.goal = goal
        try:
            assert_close(policy(x + goal), v0, rtol=1e-12, atol=1e-12)
            assert_close(policy.energy(x + goal), e0, rtol=1e-12, atol=0)
            assert float(policy.energy(goal[None])) == 0.0
        finally:
            policy.goal = torch.zeros(2, dtype=torch.float64)


def test_state_dict_and_save_round_trip(policy, tmp_path):
    x = random_states(2, float(policy.lyapunov.pos_scale), count=200)
    path = tmp_path / "clfdm.pt"
    torch.save(policy, path)
    loaded = torch.load(path, weights_only=False)
    fresh = CLFDM(WSAQF(2, 2), GMR(2, 2, 4), speed_min=1.0, speed_length=1.0)
    fresh.load_state_dict(policy.state_dict())
    with torch.no_grad():
        assert torch.equal(loaded(x), policy(x))
        assert torch.equal(fresh(x), policy(x))
    assert loaded.dt is None
    assert loaded.workspace.shape == (2, 2)


def test_float32_inputs_are_computed_in_float32(policy):
    x = random_states(2, float(policy.lyapunov.pos_scale), count=100)
    with torch.no_grad():
        v32 = policy(x.float())
    assert v32.dtype == torch.float32
    assert_close(v32, policy(x).float(), rtol=1e-3, atol=1e-3 * float(policy(x).abs().max()))


# -- GMR -------------------------------------------------------------------------------------


def test_gmr_reproduces_a_linear_field():
    g = torch.Generator().manual_seed(5)
    a = torch.tensor([[-1.0, 2.0], [-0.5, -3.0]], dtype=torch.float64)
    x = 3.0 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    y = x @ a.T + torch.tensor([0.5, -1.0], dtype=torch.float64)
    gmr = fit_gmr(x, y, n_components=3, seed=0)
    test = 3.0 * torch.randn(200, 2, generator=g, dtype=torch.float64)
    expected = test @ a.T + torch.tensor([0.5, -1.0], dtype=torch.float64)
    # Exact up to the covariance ridge (1e-6 in normalized units).
    assert_close(gmr(test), expected, rtol=0, atol=1e-4 * float(expected.abs().max()))
    h = gmr.responsibilities(test)
    assert h.shape == (200, 3)
    assert_close(h.sum(-1), torch.ones(200, dtype=torch.float64), rtol=0, atol=1e-12)


def test_gmr_follows_a_nonlinear_curve():
    x = torch.linspace(-3, 3, 600, dtype=torch.float64)[:, None]
    y = torch.sin(x)
    gmr = fit_gmr(x, y, n_components=8, seed=0)
    err = float((gmr(x) - y).pow(2).mean().sqrt())
    assert err < 0.05, err


# -- input checks ----------------------------------------------------------------------------


def test_bad_inputs_are_named(demos):
    _, pos, vel = demos
    with pytest.raises(ShapeError, match="velocities: expected 3 demonstrations"):
        fit_clfdm(pos, vel[:2])
    with pytest.raises(ShapeError, match=r"velocities\[1\]: expected shape"):
        fit_clfdm(pos, [vel[0], vel[1][:-1], vel[2]])
    with pytest.raises(ConfigError, match="n_components: expected at most the number of points"):
        fit_clfdm(pos, vel, n_components=1000)
    with pytest.raises(ConfigError, match="n_asymmetric"):
        fit_clfdm(pos, vel, n_asymmetric=-1)
    with pytest.raises(ConfigError, match="speed"):
        fit_clfdm(pos, vel, speed=0.0)
    with pytest.raises(ConfigError, match="seed: expected an integer"):
        fit_wsaqf(pos, vel, seed=1.5)
    bad = [p.clone() for p in pos]
    bad[0][3, 1] = float("nan")
    with pytest.raises(DataError, match=r"positions\[0\]: expected finite values"):
        fit_clfdm(bad, vel)
    with pytest.raises(DataError, match="at rest"):
        fit_wsaqf(pos, [torch.zeros_like(v) for v in vel])
    with pytest.raises(ShapeError, match="outputs: expected shape"):
        fit_gmr(torch.zeros(10, 2), torch.zeros(9, 2))
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\)"):
        CLFDM(WSAQF(2), GMR(2, 2), 1.0, 1.0)(torch.zeros(4, 3))
    with pytest.raises(ShapeError, match="regressor: expected a GMR from 2 to 2"):
        CLFDM(WSAQF(2), GMR(2, 3), 1.0, 1.0)


@pytest.mark.parametrize("module", [clfdm_module, gmm_module])
def test_docstring_examples_run(module):
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = finder.find(module, module.__name__)
    assert sum(len(t.examples) for t in tests) > 0
    out = io.StringIO()
    for test in tests:
        runner.run(test, out=out.write)
    assert runner.failures == 0, out.getvalue()


def test_numpy_inputs_are_accepted(demos):
    _, pos, vel = demos
    model = fit_wsaqf(
        [np.asarray(p) for p in pos], [np.asarray(v) for v in vel], restarts=1, max_iter=5
    )
    assert model.min_eigenvalue() > 0
