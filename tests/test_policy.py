import copy
import math

import pytest
import torch
from conftest import fitted
from problems import LAWS, random_policy, random_rbf

from lsdtorch import Energy, StablePolicy, rollout
from lsdtorch.exceptions import ConfigError, ShapeError


class Adversary(torch.nn.Module):
    """Climbs V everywhere: u = +grad V * 10 plus a swirl."""

    def __init__(self, energy):
        super().__init__()
        self.energy = energy

    def forward(self, z):
        g = self.energy.grad(z)
        return 10 * g + torch.stack([-g[..., 1], g[..., 0]], -1)


def _policy(base=None, **kw):
    V = Energy(
        random_rbf(n=2, k=5), torch.tensor([1.0, 0.3, -0.2, 0.1, 0.4, -0.3], dtype=torch.float64)
    )
    base = base or Adversary(V)
    return StablePolicy(
        V, base, goal=[1.0, -1.0], workspace=[[-3.0, -4.0], [4.0, 3.0]], sigma=0.5, **kw
    )


def test_descent_holds_at_every_state_for_an_adversarial_base(gen):
    p = _policy()
    x = 6 * torch.rand(100_000, 2, generator=gen, dtype=torch.float64) - 3
    g = p.energy_grad(x)
    v = p(x)
    torch.testing.assert_close(
        torch.minimum((g * v).sum(-1), -p.sigma * (g * g).sum(-1)),
        (g * v).sum(-1),
        rtol=1e-9,
        atol=1e-9,
    )


def test_descent_cap_limits_the_margin_where_v_is_steep(gen):
    p = _policy(descent_cap=0.8)
    x = 6 * torch.rand(100_000, 2, generator=gen, dtype=torch.float64) - 3
    g, v = p.energy_grad(x), p(x)
    gn = g.norm(dim=-1)
    rate = -(g * v).sum(-1)
    want = p.sigma * gn * gn.clamp_max(0.8)
    # the adversary climbs V everywhere, so the projection is active: rate = margin exactly
    torch.testing.assert_close(rate, want, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(p.descent_margin(x - p.goal, g), want)
    steep = gn > 0.8
    assert steep.any() and (~steep).any()
    assert bool((want[steep] < p.sigma * gn[steep] ** 2).all())
    with pytest.raises(ConfigError, match="descent_cap"):
        _policy(descent_cap=0.0)


def test_projection_is_the_identity_where_the_base_already_descends(gen):
    p = _policy()
    p.base = torch.nn.Identity()
    z = torch.randn(500, 2, generator=gen, dtype=torch.float64)
    u = -5 * p.energy_model.grad(z)
    torch.testing.assert_close(p.stabilize(z, u), u)


def test_descent_floor_tightens_the_projection_and_vanishes_at_the_goal(gen):
    p = _policy(min_descent_speed=2.0, min_descent_radius=0.5)
    assert _policy().min_descent_speed is None  # "auto" without obstacles: off
    x = 6 * torch.rand(100_000, 2, generator=gen, dtype=torch.float64) - 3
    z = x - p.goal
    g, v = p.energy_grad(x), p(x)
    gn = g.norm(dim=-1)
    rate = -(g * v).sum(-1)  # descent rate of V along the policy
    floor = 2.0 * (z.norm(dim=-1) / 0.5).clamp_max(1.0)
    assert bool((rate >= p.sigma * gn**2 - 1e-9).all())  # the sigma condition is kept
    assert bool((rate >= floor * gn - 1e-9).all())  # speed along -grad V / |grad V| >= s(z)
    # the identity where the base already descends faster than the floor
    p.base = torch.nn.Identity()
    u = -50 * p.energy_model.grad(z)
    fast = (50 * gn >= floor) & (50 * gn**2 >= p.sigma * gn**2)
    torch.testing.assert_close(p.stabilize(z[fast], u[fast]), u[fast])
    off = copy.deepcopy(p)
    off.min_descent_speed = None
    near = p.goal + 1e-3 * torch.randn(64, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(
        p(p.goal[None]), off(p.goal[None]), rtol=0, atol=0
    )  # s(0) = 0: no change at the goal
    torch.testing.assert_close(
        p(near), off(near), rtol=0, atol=0.02
    )  # s(z) = 4 |z| near it: continuous
    with pytest.raises(Exception, match="min_descent_speed: expected a positive number"):
        _policy(min_descent_speed=0.0)


def test_stationary_point_escape_moves_along_negative_curvature():
    # V = x^2 - y^2 + 2 y^4 ... built as bowl + RBF bump at the origin offset: use a saddle of a known energy
    V = Energy(random_rbf(n=2, k=1), torch.tensor([1.0, 0.0], dtype=torch.float64))

    class Zero(torch.nn.Module):
        def forward(self, z):
            return torch.zeros_like(z)

    p = StablePolicy(
        V, Zero(), goal=[0.0, 0.0], workspace=[[-1, -1], [1, 1]], sigma=0.1, escape_speed=2.0
    )

    # place a fake stationary point: override grad to vanish at a point away from the goal
    class Saddle(Energy):
        def grad(self, x):
            return torch.stack([x[..., 0] - 0.5, -(x[..., 1])], -1)

        def derivatives(self, x, weights=None, hessian=False):  # the policy's hot path
            return super().forward(x), self.grad(x), self.hessian(x) if hessian else None

        def hessian(self, x):
            return torch.diag(torch.tensor([1.0, -1.0], dtype=x.dtype)).expand(*x.shape[:-1], 2, 2)

    p.energy_model = Saddle(V.rbf, V.weights.detach())
    v = p(torch.tensor([[0.5, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(v.abs(), torch.tensor([[0.0, 2.0]], dtype=torch.float64))


def test_goal_is_settable_and_moves_the_workspace():
    p = _policy()
    ws = p.workspace.clone()
    p.goal = torch.tensor([2.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(p.workspace, ws + torch.tensor([1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(
        p.energy(p.goal[None]), p.energy_model(torch.zeros(1, 2, dtype=torch.float64))
    )
    with pytest.raises(ShapeError, match=r"goal: expected shape \(2,\)"):
        p.goal = torch.zeros(3)


def test_saved_policy_contract(tmp_path, gen):
    p = fitted("Multi_Models_1").policy
    path = tmp_path / "policy.pt"
    torch.save(p, path)
    q = torch.load(path)  # torch's default, weights_only=True
    x = workspace_sample(p, gen)
    torch.testing.assert_close(q(x), p(x), rtol=0, atol=0)
    torch.testing.assert_close(q.energy(x), p.energy(x), rtol=0, atol=0)
    assert q(x).shape == (x.shape[0], 2) and q.energy(x).shape == (x.shape[0],)
    assert q.goal.shape == (2,) and q.workspace.shape == (2, 2)
    torch.testing.assert_close(
        q.energy(q.goal[None]), torch.zeros(1, dtype=torch.float64), atol=1e-9, rtol=0
    )
    # state_dict round trip into a fresh copy
    fresh = torch.load(path)
    with torch.no_grad():
        for t in fresh.state_dict().values():
            t.zero_()
    fresh.load_state_dict(p.state_dict())
    torch.testing.assert_close(fresh(x), p(x), rtol=0, atol=0)


def workspace_sample(p, gen, n=257):
    lo, hi = p.workspace
    return lo + (hi - lo) * torch.rand(n, 2, generator=gen, dtype=torch.float64)


def test_float32_and_back(gen):
    p = fitted("Multi_Models_1").policy
    x = workspace_sample(p, gen)
    ref = p(x)
    q = copy.deepcopy(p).to(torch.float32)
    out = q(x.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, rtol=1e-3, atol=1e-3)
    back = q.to(torch.float64)(x)  # the weights went through float32: equal to float32 precision
    assert back.dtype == torch.float64
    torch.testing.assert_close(back, ref, rtol=1e-4, atol=1e-4)


def test_batched_equals_loop_and_unbatched(gen):
    p = fitted("Multi_Models_1").policy
    x = workspace_sample(p, gen, 16)
    torch.testing.assert_close(p(x), torch.stack([p(xi) for xi in x]))
    traj = rollout(p, x[0], 0.01, 5)
    assert traj.shape == (6, 2)


def test_bad_input():
    p = _policy()
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\), got shape \(3, 4\)"):
        p(torch.zeros(3, 4, dtype=torch.float64))
    V = p.energy_model
    with pytest.raises(ShapeError, match=r"workspace: expected shape \(2, 2\)"):
        StablePolicy(V, torch.nn.Identity(), goal=[0.0, 0.0], workspace=[0, 1], sigma=1.0)
    with pytest.raises(Exception, match="sigma: expected a positive number"):
        StablePolicy(V, torch.nn.Identity(), goal=[0.0, 0.0], workspace=[[0, 0], [1, 1]], sigma=0.0)


@pytest.mark.parametrize("law", sorted(LAWS))
def test_vmap_and_vmap_jacrev_equal_eager(law):
    """``torch.func.vmap(policy)`` and ``vmap(jacrev(policy))`` (the branch-free path, the
    escape at every row) equal eager calls and autograd's Jacobian per state to 1e-12
    relative, with every part of the law acting (escape, bounds, control period)."""
    policy = random_policy(2, **LAWS[law])
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(48, 2, generator=g, dtype=torch.float64) * 2 - 1) * 1.8
    x[:4] *= 1e-5  # at the goal
    with torch.no_grad():
        eager = policy(x)
        batched = torch.func.vmap(policy)(x)
    scale = float(eager.abs().max())
    torch.testing.assert_close(batched, eager, rtol=1e-12, atol=1e-12 * scale)
    J = torch.func.vmap(torch.func.jacrev(policy))(x)
    expected = torch.stack([torch.autograd.functional.jacobian(policy, xi) for xi in x])
    assert bool(torch.isfinite(J).all())
    jscale = float(expected.abs().max())
    torch.testing.assert_close(J, expected, rtol=1e-12, atol=1e-12 * jscale)


@pytest.mark.parametrize("law", ["control period", "escape everywhere", "speed bound"])
def test_a_policy_on_the_meta_device_gives_shapes(law):
    """``policy.to("meta")``: meta states give meta velocities of the right shape (the
    branch-free path, no value read), for (n,) and batched inputs."""
    policy = random_policy(3, **LAWS[law]).to("meta")
    for shape in [(3,), (5, 3), (2, 4, 3)]:
        v = policy(torch.empty(shape, dtype=torch.float64, device="meta"))
        assert v.device.type == "meta" and v.shape == shape and v.dtype == torch.float64


def test_torch_compile_fullgraph_equals_eager_in_float64():
    """``torch.compile(policy, fullgraph=True)`` (inductor: no graph break, the
    branch-free path) gives eager's velocities to 1e-12 relative in float64, over the
    workspace grown threefold (the bounds act at its far states) -- but at the states
    where the speed along ``-grad V`` ties with the speed bound ``S``.  There the law
    gives the part across ``grad V`` a room of ``sqrt(S^2 - a^2)``, a square root at 0:
    one ulp of ``grad V`` (eager reads it from per-axis factors, the traced path from the
    general sums) moves ``v`` by up to ``sqrt(2 S * 4 ulp(S))``, ``2e-8 S`` -- the map's
    own conditioning, not the compiler's.  Those states are held to that bound and are
    counted: one in 512 on the fitted Angle."""
    policy = fitted("Angle").policy
    g = torch.Generator().manual_seed(0)
    lo, hi = policy.workspace
    x = (torch.rand(512, 2, generator=g, dtype=torch.float64) - 0.5) * 3 * (hi - lo) + policy.goal
    compiled = torch.compile(policy, fullgraph=True, dynamic=False)
    with torch.no_grad():
        eager, got = policy(x), compiled(x)
    S = float(policy.law.max_speed)
    speed = policy.frame.velocity_to_canonical(eager).norm(dim=-1)
    tie = (speed - S).abs() <= 1e-9 * S
    assert int(tie.sum()) <= 2
    scale = eager.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(
        got[~tie] / scale[~tie], eager[~tie] / scale[~tie], rtol=0, atol=1e-12
    )
    ulp = math.ulp(S)
    torch.testing.assert_close(
        policy.frame.velocity_to_canonical(got[tie]),
        policy.frame.velocity_to_canonical(eager[tie]),
        rtol=0,
        atol=math.sqrt(2 * S * 4 * ulp),
    )
