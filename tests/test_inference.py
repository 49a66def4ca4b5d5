"""Inference: the cheap step bound, the per-axis Gaussians, the small-batch path and the
policy's inputs (issue 30 parts 1-3, issue 29 part 3)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import fitted

import lsdtorch
from lsdtorch import Controller, Energy, GaussianRBF, StablePolicy, stabilize
from lsdtorch.check import rollout
from lsdtorch.exceptions import ConfigError, DataError, ShapeError
from lsdtorch.models.basis import grid_centers

F64 = torch.float64


def _exact_frobenius(energy: Energy, z: torch.Tensor) -> torch.Tensor:
    return torch.linalg.matrix_norm(energy.hessian(z))  # the general (B, n*n) path


def _planted(gen, n: int = 2, per: int = 9, width: float = 0.05) -> Energy:
    """Narrow bases (width a tenth of the spacing) with large weights of both signs:
    curvature up to about 1e6, concentrated at the centres."""
    lo, hi = -torch.ones(n, dtype=F64), torch.ones(n, dtype=F64)
    c = grid_centers(lo, hi, per)
    w = torch.cat(
        [torch.tensor([0.5], dtype=F64), 50 * torch.randn(len(c), generator=gen, dtype=F64)]
    )
    return Energy(GaussianRBF(c, width), w)


def _cell_lattice(energy: Energy, jitter: float = 0.0) -> torch.Tensor:
    """The corners of the curvature table's cells (where a state lies between cells), nudged."""
    t = energy.curvature_table()
    lo = (1 - t.offset) / t.inv_h
    N = int(t.limit) - 1
    axes = [lo[j] + torch.arange(N + 1, dtype=F64) / t.inv_h[j] for j in range(len(lo))]
    pts = torch.stack([a.reshape(-1) for a in torch.meshgrid(*axes, indexing="ij")], -1)
    return pts + jitter


# -- the cheap curvature bound ----------------------------------------------------------
def test_curvature_bound_holds_at_sampled_states_of_a_fitted_energy(gen):
    energy = fitted("Worm").policy.energy_model
    z = 1.5 * (2 * torch.rand(50_000, 2, generator=gen, dtype=F64) - 1)
    bound = energy.curvature_bound(z).squeeze(-1)
    assert bool((bound >= _exact_frobenius(energy, z)).all())


@pytest.mark.parametrize("n", [1, 2, 3])
def test_curvature_bound_holds_for_planted_high_curvature(gen, n):
    energy = _planted(gen, n=n, per={1: 40, 2: 9, 3: 5}[n])
    c = energy.rbf.centers
    near = c.repeat(20, 1) + 0.05 * torch.randn(20 * len(c), n, generator=gen, dtype=F64)
    z = torch.cat([c, near, 4 * (2 * torch.rand(5000, n, generator=gen, dtype=F64) - 1)])
    exact = _exact_frobenius(energy, z)
    assert float(exact.max()) > 1e4  # the curvature is really high there
    assert bool((energy.curvature_bound(z).squeeze(-1) >= exact).all())


@pytest.mark.parametrize("jitter", [0.0, 1e-12, -1e-12, 1e-7])
def test_curvature_bound_holds_between_cells(gen, jitter):
    """Adversarial states: on the faces and corners of the table's cells (the index rounds
    either way there), and just inside and outside the table's box."""
    energy = _planted(gen)
    z = _cell_lattice(energy, jitter)
    exact = _exact_frobenius(energy, z)
    assert bool((energy.curvature_bound(z).squeeze(-1) >= exact).all())
    assert bool(
        (
            energy.to(torch.float32).curvature_bound(z.float()).squeeze(-1).double()
            >= exact * (1 - 1e-5)
        ).all()
    )


def test_curvature_bound_beyond_the_table_and_at_any_state(gen):
    energy = _planted(gen)
    t = energy.curvature_table()
    lo, hi = (1 - t.offset) / t.inv_h, (t.limit - t.offset) / t.inv_h
    far = torch.tensor([[1e300, 0.0], [-1e150, 1e150], [0.0, -1e6]], dtype=F64)
    edge = torch.stack([lo - 1e-9, hi + 1e-9, torch.stack([lo[0], hi[1]]) + 1e-9])
    z = torch.cat([far, edge])
    bound = energy.curvature_bound(z).squeeze(-1)
    assert bool(torch.isfinite(bound).all())
    assert bool(
        (
            bound
            >= _exact_frobenius(energy, edge)
            .new_zeros(len(z))
            .index_copy(0, torch.arange(3, 6), _exact_frobenius(energy, edge))
        ).all()
    )
    nan = energy.curvature_bound(torch.tensor([[float("nan"), 0.0]], dtype=F64))
    assert bool(torch.isfinite(nan).all())  # a NaN state looks up a border cell, no error


def test_curvature_table_follows_the_weights(gen):
    """Changed weights (also in place through .data, which bumps no version) rebuild the table."""
    energy = _planted(gen)
    z = energy.rbf.centers
    energy.curvature_bound(z)
    energy.weights.data[1:] *= 10
    assert bool((energy.curvature_bound(z).squeeze(-1) >= _exact_frobenius(energy, z)).all())


# -- the same velocity, cheaper ---------------------------------------------------------
def _reference(policy: StablePolicy, x: torch.Tensor, law=None) -> torch.Tensor:
    """The full path: the general (B, K) formulas and the exact Hessian at every state
    handed to the law (no table); canonical velocities."""
    energy = policy.energy_model
    z = policy.frame.to_canonical(x)
    value, g, _ = energy.derivatives(z, weights=energy.weights)
    u = policy.base(z, energy_grad=g, weights=policy.base.weights)
    return (law or policy.law)(energy, z, u, value, g, energy.hessian(z))


@pytest.mark.parametrize("period", [1.0, 30.0, 300.0])
def test_the_cheap_bound_gives_the_exact_bound_velocity(gen, period):
    """Bitwise the velocity of the exact local bound at every state (same value, gradient
    and base velocity), at periods where the bound binds on few rows or most; and within
    1e-12 of the general formulas wherever no bound is active (where one is, the law's
    square root near its tie amplifies rounding)."""
    policy = fitted("Worm").policy
    slow = stabilize(policy.base, policy, dt=period * policy.dt)
    lo, hi = slow.workspace
    centre, size = (lo + hi) / 2, hi - lo
    x = centre + (torch.rand(20_000, 2, generator=gen, dtype=F64) - 0.5) * 3 * size
    energy, law = slow.energy_model, slow.law
    with torch.no_grad():
        z = slow.frame.to_canonical(x)
        value, g, _ = energy.derivatives(z)
        u = slow.base(z, energy_grad=g)
        cheap = law(energy, z, u, value, g, None)
        torch.testing.assert_close(
            cheap, law(energy, z, u, value, g, energy.hessian(z)), rtol=0, atol=0
        )
        torch.testing.assert_close(slow(x), slow.frame.velocity_to_data(cheap), rtol=0, atol=0)
        free = copy.deepcopy(law)
        free.dt.fill_(0.0)
        free.max_speed.fill_(math.inf)
        old = _reference(slow, x)
        inactive = (old == _reference(slow, x, free)).all(-1)
        assert int(inactive.sum()) > 300  # at period 300 the bound acts on most states (369 free)
        torch.testing.assert_close(cheap[inactive], old[inactive], rtol=0, atol=1e-12)


def test_one_step_of_dt_lowers_the_energy_of_a_planted_energy(gen):
    energy = _planted(gen)
    net = torch.nn.Sequential(torch.nn.Linear(2, 32), torch.nn.Tanh(), torch.nn.Linear(32, 2))
    policy = stabilize(net.double(), energy, sigma=0.1, max_speed=5.0, dt=0.01, frame="goal")
    x = 1.2 * (2 * torch.rand(50_000, 2, generator=gen, dtype=F64) - 1)
    x = x[x.norm(dim=-1) > 1e-3]
    with torch.no_grad():
        step = x + 0.01 * policy(x)
        assert bool((policy.energy(step) < policy.energy(x)).all())


def test_per_axis_gaussians_equal_the_general_formula(gen):
    """Grids in 2-D and 3-D (centres in any order), diagonal and full controllers; a basis
    that is no grid takes the general path."""
    for n, per in ((2, 7), (3, 4)):
        c = grid_centers(-torch.ones(n, dtype=F64), torch.ones(n, dtype=F64), per)
        c = c[torch.randperm(len(c), generator=gen)]
        rbf = GaussianRBF(c, 0.4)
        assert rbf.grid() is not None
        energy = Energy(rbf, torch.randn(len(c) + 1, generator=gen, dtype=F64))
        z = 2 * torch.randn(300, n, generator=gen, dtype=F64)
        fast, slow = energy.derivatives(z), energy.derivatives(z, weights=energy.weights)
        torch.testing.assert_close(fast[0], slow[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(fast[1], slow[1], rtol=0, atol=1e-12)
        for structure, per_basis in (("diagonal", n), ("full", n * n)):
            theta = torch.randn(len(c) * per_basis + 1, generator=gen, dtype=F64)
            ctrl = Controller(rbf, energy, structure, theta)
            torch.testing.assert_close(ctrl(z), ctrl(z, weights=ctrl.weights), rtol=0, atol=1e-12)
    scattered = GaussianRBF(torch.randn(20, 2, generator=gen, dtype=F64), 0.3)
    assert scattered.grid() is None
    assert (
        GaussianRBF(
            grid_centers(-torch.ones(2), torch.ones(2), 3).double(),
            torch.linspace(0.2, 0.4, 9, dtype=F64),
        ).grid()
        is None
    )


def test_one_state_small_batches_and_chunks_equal_one_pass(gen):
    policy = fitted("Worm").policy
    lo, hi = policy.workspace
    x = lo + (hi - lo) * torch.rand(60, 2, generator=gen, dtype=F64)
    with torch.no_grad():
        whole = policy(x)
        one = torch.stack([policy(xi) for xi in x])
        torch.testing.assert_close(one, whole, rtol=0, atol=1e-12)
        torch.testing.assert_close(
            policy(x.reshape(3, 20, 2)), whole.reshape(3, 20, 2), rtol=0, atol=1e-12
        )
        chunked = stabilize(policy.base, policy)
        chunked.chunk_size = 7
        unchunked = stabilize(policy.base, policy)
        unchunked.chunk_size = None
        torch.testing.assert_close(chunked(x), unchunked(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "4096"])
def test_a_bad_chunk_size_is_a_clear_error(bad):
    V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=F64), 1.0))
    with pytest.raises(ConfigError, match="chunk_size"):
        StablePolicy(
            V,
            torch.nn.Identity(),
            goal=[0.0, 0.0],
            workspace=[[-1, -1], [1, 1]],
            sigma=0.1,
            chunk_size=bad,
        )
    policy = StablePolicy(
        V, torch.nn.Identity(), goal=[0.0, 0.0], workspace=[[-1, -1], [1, 1]], sigma=0.1
    )
    policy.chunk_size = bad  # e.g. from a hand-edited checkpoint
    with pytest.raises(ConfigError, match="chunk_size"):
        policy(torch.zeros(3, 2, dtype=F64))


def test_a_checkpoint_loads_and_builds_its_caches_again(tmp_path, gen):
    policy = fitted("Worm").policy
    lsdtorch.save(policy, tmp_path / "p.lsd")
    again = lsdtorch.load(tmp_path / "p.lsd")
    x = policy.goal + torch.randn(100, 2, generator=gen, dtype=F64)
    with torch.no_grad():
        torch.testing.assert_close(again(x), policy(x), rtol=0, atol=0)
    assert set(again.state_dict()) == set(policy.state_dict())


# -- inputs (issue 29, part 3) ----------------------------------------------------------
@pytest.mark.parametrize("scale", [1e150, 1e300])
def test_far_states_give_finite_bounded_velocities(scale):
    policy = fitted("Worm").policy
    d = torch.tensor([[1.0, 0.0], [0.0, -1.0], [0.6, 0.8], [-0.6, 0.8]], dtype=F64)
    with torch.no_grad():
        v = policy(policy.goal + scale * d)
        assert bool(torch.isfinite(v).all())
        assert bool((v.norm(dim=-1) <= policy.max_speed * (1 + 1e-9)).all())
        assert bool(((v * d).sum(-1) < 0).all())  # towards the goal
        p32 = copy.deepcopy(policy).to(torch.float32)
        v32 = p32(p32.goal + min(scale, 1e30) * d.float())  # float32 overflows its squares at 2e19
        assert bool(torch.isfinite(v32).all())
        assert bool(((v32 * d.float()).sum(-1) < 0).all())


def test_a_rollout_from_1e300_stays_finite():
    policy = fitted("Worm").policy
    x0 = policy.goal + torch.tensor([[1e300, -1e300]], dtype=F64)
    with torch.no_grad():
        traj = rollout(policy, x0, dt=policy.dt, n_steps=200)
    assert bool(torch.isfinite(traj).all())
    with torch.no_grad():  # at the policy's bounded speed, towards the goal (1e300 is far)
        assert bool((policy(traj[0, -1]) * (x0[0] - policy.goal) / 1e300).sum() < 0)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
def test_low_precision_inputs_are_computed_in_the_policy_dtype(gen, dtype):
    policy = fitted("Worm").policy
    lo, hi = policy.workspace
    x = (lo + (hi - lo) * torch.rand(50, 2, generator=gen, dtype=F64)).to(dtype)
    with torch.no_grad():
        v = policy(x)
        want = policy(x.to(F64))  # the float64 answer at the states given
    assert v.dtype == dtype
    torch.testing.assert_close(v, want.to(dtype), rtol=0, atol=0)  # rounded once


def test_a_float64_state_into_a_float32_policy():
    policy = fitted("Worm").policy
    p32 = copy.deepcopy(policy).to(torch.float32)  # (stabilize would share the base)
    x = policy.goal + torch.tensor([[3.0, -2.0], [1.0, 1.0]], dtype=F64)
    with torch.no_grad():
        v = p32(x)
        assert v.dtype == F64
        torch.testing.assert_close(v, p32(x.float()).double(), rtol=0, atol=0)


def test_a_meta_device_input_is_a_clear_error():
    policy = fitted("Worm").policy
    with pytest.raises(DataError, match="meta"):
        policy(torch.zeros(3, 2, dtype=F64, device="meta"))


def test_a_float32_base_called_with_float64_in_stabilize(gen):
    V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=F64), 1.0))
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    policy = stabilize(net, V, sigma=0.1, max_speed=2.0)  # float32, the base's
    x = torch.randn(5, 2, generator=gen, dtype=F64)
    with torch.no_grad():
        v = policy(x)
        assert v.dtype == F64
        torch.testing.assert_close(v, policy(x.float()).double(), rtol=0, atol=0)


@pytest.mark.parametrize("shape", [(2,), (2, 3, 2), (4, 3), (4, 1)])
def test_an_exported_policy_takes_any_batch_shape_or_says_why(tmp_path, gen, shape):
    V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=F64), 1.0))
    policy = stabilize(torch.nn.Linear(2, 2).double(), V, sigma=0.1, max_speed=2.0)
    lsdtorch.export_policy(policy, tmp_path / "p.pt2")
    exported = lsdtorch.load_exported(tmp_path / "p.pt2")
    x = torch.randn(*shape, generator=gen, dtype=F64)
    if shape[-1] != 2:
        with pytest.raises(ShapeError, match=r"x: expected .*\(\.\.\., 2\)"):
            exported(x)
        return
    with torch.no_grad():
        torch.testing.assert_close(exported(x), policy(x), rtol=1e-12, atol=1e-12)
