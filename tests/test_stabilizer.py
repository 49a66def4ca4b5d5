"""The drop-in stabilizer: lsdtorch.stabilize, the branch-free escape, export and compile."""

import copy
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from problems import random_rbf

import lsdtorch
from lsdtorch import Controller, Energy, StablePolicy, export_policy, load_exported, stabilize
from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.models.basis import GaussianRBF

SIGMA = 0.5


def _energy(dtype=torch.float64):
    w = torch.tensor([1.0, 0.3, -0.2, 0.1, 0.4, -0.3], dtype=torch.float64)
    return Energy(random_rbf(n=2, k=5), w).to(dtype)


def _mlp(seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2)).to(
        dtype
    )


class UpHill(torch.nn.Module):
    """The adversary: straight up the gradient, fast, plus a swirl."""

    def __init__(self, energy):
        super().__init__()
        self.energy = copy.deepcopy(energy)

    def forward(self, z):
        g = self.energy.grad(z)
        return 25 * g + torch.stack([-g[..., 1], g[..., 0]], -1)


class SometimesNaN(torch.nn.Module):
    def forward(self, x):
        u = -x
        bad = x[..., 0] > 0.5
        return torch.where(bad[..., None], torch.full_like(u, float("nan")), u)


def _states(gen, n=1000, dtype=torch.float64):
    return 6 * torch.rand(n, 2, generator=gen, dtype=dtype) - 3


def _descent_gap(policy, x):
    g = policy.energy_grad(x)
    return (g * policy(x)).sum(-1) + policy.sigma * (g * g).sum(-1)  # <= 0 wanted


# -- the guarantee ------------------------------------------------------------------------------
@pytest.mark.parametrize("max_speed", [None, 0.7])
def test_descent_on_100k_states_for_an_up_hill_base(gen, max_speed):
    V = _energy()
    policy = stabilize(
        UpHill(V), V, sigma=SIGMA, max_speed=max_speed, goal=[1.0, -1.0], frame="goal"
    )
    x = _states(gen, 100_000) + policy.goal
    gap = _descent_gap(policy, x)
    g2 = (policy.energy_grad(x) ** 2).sum(-1)
    if max_speed is None:
        assert float(gap.max()) <= 1e-9 * float(g2.max())
    else:  # the speed bound scales v down: grad V . v < 0 still, at a reduced rate
        dot = (policy.energy_grad(x) * policy(x)).sum(-1)
        assert bool((dot < 0).all())
        assert float(policy(x).norm(dim=-1).max()) <= max_speed * (1 + 1e-12)


def test_controller_base_matches_a_direct_stable_policy(gen):
    V = _energy()
    ctrl = Controller(
        random_rbf(n=2, k=5, seed=3), V, weights=torch.randn(11, generator=gen, dtype=torch.float64)
    )
    direct = StablePolicy(V, ctrl, goal=[0.0, 0.0], workspace=[[-3, -3], [3, 3]], sigma=SIGMA)
    wrapped = stabilize(ctrl, direct)
    assert wrapped.base_frame == "goal"
    x = _states(gen, 5000)
    torch.testing.assert_close(wrapped(x), direct(x), rtol=0, atol=0)
    assert float(_descent_gap(wrapped, x).max()) <= 1e-12


def test_round_a_policy_inherits_its_target_offset(gen):
    """A base wrapped round a re-targetable policy is re-targeted alike: ``target = t``
    puts the goal at ``t + target_offset`` (robot tasks whose object moves)."""
    V = _energy()
    direct = StablePolicy(V, _mlp(), goal=[0.0, 0.0], workspace=[[-3, -3], [3, 3]], sigma=SIGMA)
    direct.target_offset = [0.0, 0.05]
    wrapped = stabilize(_mlp(1), direct)
    torch.testing.assert_close(wrapped.target_offset, direct.target_offset, rtol=0, atol=0)
    wrapped.target = [1.0, 2.0]
    torch.testing.assert_close(
        wrapped.goal, torch.tensor([1.0, 2.05], dtype=torch.float64), rtol=0, atol=1e-15
    )
    assert float(direct.goal.abs().max()) == 0.0  # the source is left as it was


def test_shapes_batched_chunked_and_unbatched(gen):
    V = _energy()
    policy = stabilize(_mlp(), V, sigma=SIGMA)
    x = _states(gen, 60).reshape(3, 20, 2)
    ref = policy(x)
    assert ref.shape == (3, 20, 2)
    torch.testing.assert_close(
        torch.stack([policy(xi) for xi in x.reshape(-1, 2)]).reshape(3, 20, 2), ref
    )
    pieces = torch.cat([policy(c) for c in x.reshape(-1, 2).split(7)]).reshape(3, 20, 2)
    policy.chunk_size = 7  # 60 states in chunks of 7: exactly the pieces, evaluated one by one
    torch.testing.assert_close(policy(x), pieces, rtol=0, atol=0)
    # and the whole batch up to rounding (a BLAS matmul may sum in another order per size)
    torch.testing.assert_close(policy(x), ref, rtol=1e-13, atol=1e-15)


# -- differentiable ------------------------------------------------------------------------------
def test_gradcheck_through_the_wrapper_input_and_base_parameters(gen):
    V = _energy()
    net = _mlp()
    policy = stabilize(net, V, sigma=SIGMA, max_speed=1.5)
    x = _states(gen, 6).requires_grad_()
    assert torch.autograd.gradcheck(policy, (x,))
    names = [k for k, _ in net.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_() for p in net.parameters())

    def run(*ps):
        return torch.func.functional_call(
            policy, {f"base.{k}": p for k, p in zip(names, ps, strict=True)}, (x.detach(),)
        )

    assert torch.autograd.gradcheck(run, params)


def test_trains_end_to_end(gen):
    V = _energy()
    net = _mlp()
    policy = stabilize(net, V, sigma=SIGMA)
    x = _states(gen, 256)
    target = -0.5 * policy.energy_grad(x).detach()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = ((policy(x) - target) ** 2).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(p.grad is not None for p in net.parameters())
    assert losses[-1] < 0.5 * losses[0]


# -- the escape (Lemma 3.2), eager / compiled / exported ----------------------------------------
def _saddle_policy():
    """V = ||x||^2 + 10 exp(-||x - (2, 0)||^2 / 2): stationary points on the x axis."""
    V = Energy(
        GaussianRBF(torch.tensor([[2.0, 0.0]], dtype=torch.float64), 1.0),
        torch.tensor([1.0, 10.0], dtype=torch.float64),
    )

    class Still(torch.nn.Module):
        def forward(self, z):
            return torch.zeros_like(z)

    policy = stabilize(Still(), V, sigma=SIGMA, escape_speed=2.0, frame="goal")
    lo, hi = 2.5, 3.0  # grad_x changes sign from + to - in between: a stationary point
    for _ in range(80):
        mid = (lo + hi) / 2
        g = V.grad(torch.tensor([mid, 0.0], dtype=torch.float64))[0]
        lo, hi = (mid, hi) if g > 0 else (lo, mid)
    xs = torch.tensor([[lo, 0.0], [1.0, 1.0]], dtype=torch.float64)
    assert float(V.grad(xs[0]).norm()) < 1e-12
    return policy, xs


def _check_escape(v, policy, xs):
    H = policy.energy_model.hessian(xs[0])
    d = v[0] / 2.0
    torch.testing.assert_close(d.norm(), torch.tensor(1.0, dtype=torch.float64))
    assert float(d @ H @ d) < 0  # V decreases along it to second order
    torch.testing.assert_close(
        v[1], policy.stabilize(xs[1:], torch.zeros(1, 2, dtype=torch.float64))[0]
    )


def test_escape_eager_compiled_and_exported(tmp_path):
    policy, xs = _saddle_policy()
    v = policy(xs)
    _check_escape(v, policy, xs)
    compiled = torch.compile(policy, backend="aot_eager", fullgraph=True)  # no graph breaks
    torch.testing.assert_close(compiled(xs), v)
    export_policy(policy, tmp_path / "saddle.pt2", xs)
    torch.testing.assert_close(load_exported(tmp_path / "saddle.pt2")(xs), v)


def test_torch_compile_runs_and_matches(gen):
    V = _energy()
    policy = stabilize(_mlp(), V, sigma=SIGMA, max_speed=2.0)
    x = _states(gen, 300)
    compiled = torch.compile(policy, backend="aot_eager", fullgraph=True)
    torch.testing.assert_close(compiled(x), policy(x))


# -- devices, dtypes, saving, exporting ----------------------------------------------------------
def test_to_float32_and_back_and_device(gen, device):
    V = _energy()
    policy = stabilize(_mlp(), V, sigma=SIGMA)
    x = _states(gen, 500)
    ref = policy(x)
    p32 = copy.deepcopy(policy).to(device=device, dtype=torch.float32)
    out = p32(x.to(device, torch.float32))
    assert out.dtype == torch.float32 and out.device.type == device.type
    torch.testing.assert_close(out.cpu().double(), ref, rtol=1e-4, atol=1e-4)
    p64 = p32.to(torch.float64).cpu()
    back = p64(x)
    assert back.dtype == torch.float64
    torch.testing.assert_close(back, ref, rtol=1e-5, atol=1e-5)
    assert float(_descent_gap(p64, x).detach().max()) <= 1e-12


def test_torch_save_of_the_whole_wrapped_policy(tmp_path, gen):
    V = _energy()
    policy = stabilize(_mlp(), V, sigma=SIGMA, max_speed=2.0, goal=[0.5, 0.5])
    torch.save(policy, tmp_path / "p.pt")
    again = torch.load(tmp_path / "p.pt", weights_only=False)
    x = _states(gen, 400)
    torch.testing.assert_close(again(x), policy(x), rtol=0, atol=0)
    torch.testing.assert_close(again.goal, policy.goal)


def test_exported_program_runs_without_lsdtorch(tmp_path, gen):
    V = _energy()
    policy = stabilize(_mlp(), V, sigma=SIGMA, max_speed=2.0, goal=[0.5, -0.5])
    x = _states(gen, 1000)
    export_policy(policy, tmp_path / "policy.pt2")
    with torch.no_grad():
        torch.save({"x": x, "want": policy(x)}, tmp_path / "io.pt")
    script = textwrap.dedent(
        """
        import sys
        sys.modules["lsdtorch"] = None  # hide the (editable) install
        try:
            import lsdtorch  # noqa: F401
        except ImportError:
            pass
        else:
            raise SystemExit("lsdtorch is importable")
        import torch
        io = torch.load("io.pt", weights_only=True)
        policy = torch.export.load("policy.pt2").module()
        for b in (1, 7, 1000):
            got = policy(io["x"][:b])
            torch.testing.assert_close(got, io["want"][:b], rtol=1e-12, atol=1e-12)
        print("ok", "lsdtorch" in sys.modules and sys.modules["lsdtorch"] is None)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "ok True"


# -- bad input ------------------------------------------------------------------------------------
def test_bad_base_and_energy():
    V = _energy()
    with pytest.raises(
        ShapeError,
        match=r"base: expected an output of shape \(2, 2\) for an input of shape \(2, 2\), got \(2, 3\)",
    ):
        stabilize(torch.nn.Linear(2, 3).double(), V, sigma=SIGMA)
    with pytest.raises(ShapeError, match=r"base: failed on a probe batch of shape \(2, 2\).*n=2"):
        stabilize(torch.nn.Linear(3, 3).double(), V, sigma=SIGMA)  # a 3-D base, a 2-D energy
    ctrl3 = Controller(random_rbf(n=3, k=4), Energy(random_rbf(n=3, k=4)))
    with pytest.raises(
        ShapeError, match=r"energy: expected dimension n=3 like the base Controller, got n=2"
    ):
        stabilize(ctrl3, V, sigma=SIGMA)
    with pytest.raises(ConfigError, match="sigma: required"):
        stabilize(_mlp(), V)
    with pytest.raises(ConfigError, match="base: expected an nn.Module"):
        stabilize(lambda x: -x, V, sigma=SIGMA)
    with pytest.raises(ConfigError, match="frame: expected one of 'goal', 'data'"):
        stabilize(_mlp(), V, sigma=SIGMA, frame="world")
    policy = stabilize(_mlp(), V, sigma=SIGMA)
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\), got shape \(4, 3\)"):
        policy(torch.zeros(4, 3, dtype=torch.float64))


def test_non_finite_base_output_falls_back_to_pure_descent(gen):
    V = _energy()
    policy = stabilize(SometimesNaN(), V, sigma=SIGMA)
    x = _states(gen, 2000)
    v = policy(x)
    assert bool(torch.isfinite(v).all())
    bad = x[:, 0] > 0.5
    torch.testing.assert_close(v[bad], -SIGMA * policy.energy_grad(x[bad]))
    torch.testing.assert_close(v[~bad], policy.stabilize(x[~bad], -x[~bad]))
    assert float(_descent_gap(policy, x).max()) <= 1e-12


def test_public_names():
    assert lsdtorch.stabilize is stabilize and lsdtorch.export_policy is export_policy


def test_the_law_travels_as_one_set_of_parameters():
    """``LawParameters`` is the descent law's one type: ``DescentLaw`` is built from it and
    gives it back, ``StablePolicy(law=...)`` is the same policy as its keywords, and
    ``stabilize`` hands a fitted policy's law on through it (the bases differ, the law is
    the source's with the caller's changes)."""
    from conftest import fitted

    from lsdtorch.models.descent import DescentLaw

    p = fitted("Multi_Models_1").policy
    params = p.law.hyperparameters()
    assert DescentLaw(params).hyperparameters() == params
    assert params.dt is not None and params.max_speed is not None  # a fitted law: both on
    same = StablePolicy(
        p.energy_model, p.base, workspace=p._box, region=p._region, frame=p.frame, law=params
    )
    for name, buf in p.law.named_buffers():
        torch.testing.assert_close(getattr(same.law, name), buf, rtol=0, atol=0)
    x = p.workspace[0] + (p.workspace[1] - p.workspace[0]) * torch.rand(
        64, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    torch.testing.assert_close(same(x), p(x), rtol=0, atol=0)
    with pytest.raises(ConfigError, match="sigma: expected it in law= or as a keyword"):
        StablePolicy(p.energy_model, p.base, workspace=p._box, frame=p.frame, law=params, sigma=1.0)
    with pytest.raises(ConfigError, match="sigma: expected the descent rate"):
        StablePolicy(p.energy_model, p.base, workspace=p._box, frame=p.frame)
    with pytest.raises(ConfigError, match="max_speed: expected a positive number"):
        params.replace(max_speed=-1.0)
    net = torch.nn.Linear(2, 2).double()
    got = stabilize(net, p, sigma=0.3).law.hyperparameters()
    # the control period goes through data time and back (1 ulp); the rate is stabilize's rule
    assert got.dt == pytest.approx(params.dt, rel=1e-14)
    assert got == params.replace(sigma=0.3, descent_cap=None, rate=got.rate, dt=got.dt)
