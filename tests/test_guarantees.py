"""The guarantees hold for every user: any units or orientation, every start, bounded arrival,
descent at the control period, recorded data (issue 12)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from conftest import SMALL, fitted
from problems import random_rbf

from lsdtorch import (
    DataError,
    DataWarning,
    Demonstrations,
    Energy,
    GaussianRBF,
    StablePolicy,
    converge,
    fit,
    load_lasa,
    stabilize,
    verify_policy,
)
from lsdtorch.check.metrics import score

F64 = torch.float64


def _short(name: str, scale: float = 1.0, angle: float = 0.0, shift=(0.0, 0.0)) -> Demonstrations:
    """Three demonstrations of a LASA motion, every 4th point, transformed."""
    d = load_lasa(name)
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=F64)
    t = torch.tensor(shift, dtype=F64)
    pos = [scale * (p[::4] + d.goal) @ R.T + t for p in d.positions[:3]]
    return Demonstrations(pos, dt=4 * float(d.dts()[0][0]))


@pytest.fixture(scope="module")
def unit_fits():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        out = {}
        for name in ("Worm", "Angle"):
            mm = _short(name)
            out[name] = {
                "mm": (mm, fit(mm, **SMALL)),
                "m": (_short(name, scale=1e-3), fit(_short(name, scale=1e-3), **SMALL)),
                "moved": (
                    _short(name, angle=math.radians(37), shift=(500.0, -20.0)),
                    fit(_short(name, angle=math.radians(37), shift=(500.0, -20.0)), **SMALL),
                ),
            }
        return out


@pytest.mark.parametrize("name", ["Worm", "Angle"])
def test_metres_millimetres_rotation_and_translation_give_the_same_policy(unit_fits, name):
    (mm, ref), (m, met), (moved, rot) = (unit_fits[name][k] for k in ("mm", "m", "moved"))
    for other in (met, rot):
        assert other.energy.iterations == ref.energy.iterations
        assert other.controller.iterations == ref.controller.iterations
        assert other.verified == ref.verified
    assert ref.verified, ref.summary()
    sea = score(ref.policy, mm, dtw=False).sea
    torch.testing.assert_close(score(met.policy, m, dtw=False).sea / 1e-6, sea, rtol=0.01, atol=0)
    torch.testing.assert_close(score(rot.policy, moved, dtw=False).sea, sea, rtol=0.01, atol=0)
    # the same field up to the transform: v_m(s x) = s v_mm(x)
    gen = torch.Generator().manual_seed(0)
    lo, hi = ref.policy.workspace
    x = lo + (hi - lo) * torch.rand(200, 2, generator=gen, dtype=F64)
    # The canonical problems agree to round-off; PIQP stops at eps_abs 1e-9 (learn/qp.py), so
    # two solves agree in the weights to about 1e-7 and in the field to about 1e-5 (relative)
    v_mm = ref.policy(x)
    atol = 1e-5 * float(v_mm.norm(dim=-1).median())
    torch.testing.assert_close(met.policy(1e-3 * x), 1e-3 * v_mm, rtol=1e-4, atol=1e-3 * atol)
    torch.testing.assert_close(
        met.policy.energy(1e-3 * x), ref.policy.energy(x), rtol=1e-4, atol=1e-6
    )


def test_the_bowl_radius_bounds_every_critical_point(gen):
    rbf = random_rbf(n=2, k=20, seed=5)
    w = torch.cat([torch.tensor([0.05], dtype=F64), torch.randn(20, generator=gen, dtype=F64)])
    V = Energy(rbf, w)
    R = V.bowl_radius()
    z = torch.randn(100_000, 2, generator=gen, dtype=F64)
    z = (
        z
        / z.norm(dim=-1, keepdim=True)
        * (R + 5 * torch.rand(100_000, 1, generator=gen, dtype=F64))
    )
    assert bool(((z * V.grad(z)).sum(-1) > 0).all())  # no critical point beyond R
    assert R < 1e3


def _planted(offset: float):
    """A bowl with one Gaussian pit at (offset, 0), a policy on the box [-1, 1]^2 around it."""
    rbf = GaussianRBF(torch.tensor([[offset, 0.0]], dtype=F64), 0.15)
    V = Energy(rbf, torch.tensor([1.0, -2.0], dtype=F64))  # deep enough for a minimum
    return StablePolicy(
        V, torch.nn.Identity(), goal=[0.0, 0.0], workspace=[[-1.0, -1.0], [1.0, 1.0]], sigma=0.1
    )


def test_a_minimum_planted_just_outside_the_workspace_is_found():
    policy = _planted(1.3)  # outside the box [-1, 1]^2: the old checks only looked inside
    report = verify_policy(policy, eps=0.1, subdivision=1, n_starts=0)
    assert not report.verified
    assert report.spurious_minima, report.summary()
    found = torch.tensor(report.spurious_minima, dtype=F64)
    assert float((found - torch.tensor([1.3, 0.0], dtype=F64)).norm(dim=-1).min()) < 0.05
    assert report.certified_radius > 1.3
    clean = _planted(1.3)
    clean.energy_model.weights.data[1] = 0.0  # the pit removed: verified on all of R^n
    # u = x climbs V; the law's descent at sigma = 0.1 brings the far starts (10x the box) in
    # at about 0.2 |z| per unit of time: a horizon of 5 (rollouts up to 100) covers them
    assert verify_policy(clean, eps=0.1, subdivision=1, n_starts=16, horizon=5.0).verified


def test_starts_far_away_and_in_the_padded_box_reach_the_goal():
    result = fitted("Worm")
    policy = result.policy
    rep = result.verification
    assert rep.far_rollouts > 0 and rep.far_converged == rep.far_rollouts, rep.summary()
    assert rep.padded_converged == rep.padded_rollouts > 0
    lo, hi = policy.workspace
    gen = torch.Generator().manual_seed(3)
    centre, size = (lo + hi) / 2, hi - lo
    padded = centre + (torch.rand(500, 2, generator=gen, dtype=F64) - 0.5) * 2.0 * size
    far = centre + (torch.rand(200, 2, generator=gen, dtype=F64) - 0.5) * 10 * size
    duration = max(float(t[-1]) for t in load_lasa("Worm").times)
    for starts in (padded, far):
        _, arrival, finite = converge(
            policy, starts, policy.goal, dt=0.01, max_time=20 * duration, tol=1.0
        )
        assert bool(finite.all()) and bool(torch.isfinite(arrival).all())


def test_far_states_keep_a_bounded_speed():
    policy = fitted("Worm").policy
    x = policy.goal + torch.tensor([[1e6, 0.0], [0.0, -1e5], [3e4, 3e4]], dtype=F64)
    speed = policy(x).norm(dim=-1)
    assert policy.max_speed is not None
    assert bool((speed <= policy.max_speed * (1 + 1e-9)).all())
    assert bool(((policy.energy_grad(x) * policy(x)).sum(-1) < 0).all())


class _Away(torch.nn.Module):
    """The adversary of the issue: u = 5 (x - x*), straight away from the goal."""

    def __init__(self, goal):
        super().__init__()
        self.register_buffer("goal", goal.clone())

    def forward(self, x):
        return 5.0 * (x - self.goal)


def _mlp():
    torch.manual_seed(0)
    return torch.nn.Sequential(
        torch.nn.Linear(2, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(),
        torch.nn.Linear(64, 2),
    ).double()  # fmt: skip


@pytest.mark.parametrize("base", ["adversary", "random MLP"])
def test_stabilize_arrives_within_three_demonstration_durations(base):
    fitted_policy = fitted("Worm").policy
    net = _Away(fitted_policy.goal) if base == "adversary" else _mlp()
    policy = stabilize(net, fitted_policy)
    duration = max(float(t[-1]) for t in load_lasa("Worm").times)
    lo, hi = fitted_policy.region
    gen = torch.Generator().manual_seed(7)
    starts = lo + (hi - lo) * torch.rand(400, 2, generator=gen, dtype=F64)
    _, arrival, finite = converge(
        policy, starts, policy.goal, dt=policy.dt, max_time=3 * duration, tol=1.0, method="euler"
    )
    assert bool(finite.all())
    late = ~torch.isfinite(arrival)
    assert not late.any(), (
        f"{int(late.sum())} of 400 starts not within 1 mm after 3 x {duration:.2f} s"
    )


def test_one_step_of_dt_lowers_the_energy_everywhere(gen):
    policy = fitted("Worm").policy
    assert policy.dt is not None
    lo, hi = policy.workspace
    centre, size = (lo + hi) / 2, hi - lo
    x = centre + (torch.rand(50_000, 2, generator=gen, dtype=F64) - 0.5) * 4 * size
    x = x[(x - policy.goal).norm(dim=-1) > 1e-3 * float(size.max())]
    step = x + policy.dt * policy(x)
    assert bool((policy.energy(step) < policy.energy(x)).all())
    # a policy with a period a hundred times longer still descends in one step
    slow = stabilize(policy.base, policy, dt=100 * policy.dt)
    step = x + slow.dt * slow(x)
    assert bool((slow.energy(step) < slow.energy(x)).all())
    assert verify_policy(slow, n_starts=0).discrete_descent_violations == 0


@pytest.mark.parametrize("period", [1.0, 30.0, 300.0])
def test_the_step_bound_skips_no_binding_row(gen, monkeypatch, period):
    """The law takes the local third-derivative bound only where the global one could change
    the velocity: value and gradient equal those of the local bound at every row (the
    branch-free path of torch.export), at periods where it binds on few or most rows."""
    import lsdtorch.models.descent as descent

    policy = fitted("Worm").policy
    slow = stabilize(policy.base, policy, dt=period * policy.dt)
    lo, hi = slow.workspace
    centre, size = (lo + hi) / 2, hi - lo
    x = centre + (torch.rand(4000, 2, generator=gen, dtype=F64) - 0.5) * 3 * size

    def velocity_and_grad():
        z = x.clone().requires_grad_(True)
        v = slow(z)
        (g,) = torch.autograd.grad((v * torch.sin(z)).sum(), z)
        return v.detach(), g

    v, g = velocity_and_grad()
    monkeypatch.setattr(descent, "_tracing", lambda: True)
    v_ref, g_ref = velocity_and_grad()
    # The eager law evaluates the local bound on the rows that need it, the traced one on
    # all: batches of other sizes round differently (the same rows in a batch of 10 and of
    # 4000 differ by 5e-13 on a fitted Worm).  A skipped binding row would scale its
    # velocity by the ratio of the two bounds, far beyond these tolerances.
    torch.testing.assert_close(v, v_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g, g_ref, rtol=1e-12, atol=1e-12)


def test_recorded_demonstrations_with_scattered_ends_train_without_flags(gen):
    d = load_lasa("Worm")
    scatter = 1.5 * torch.randn(d.n_demos, 2, generator=gen, dtype=F64)  # mm, at the ends
    ramp = [torch.linspace(0, 1, len(p), dtype=F64)[:, None] ** 4 for p in d.positions]
    pos = [p + r * e for p, r, e in zip(d.positions, ramp, scatter, strict=True)]
    with pytest.warns(DataWarning, match="end off the goal .* translated onto it"):
        recorded = Demonstrations(pos, dt=float(d.dts()[0][0]))
    torch.testing.assert_close(recorded.goal, scatter.mean(0), rtol=0, atol=1e-9)
    for p in recorded.positions:  # every demonstration now ends at the goal
        torch.testing.assert_close(p[-1], torch.zeros(2, dtype=F64), rtol=0, atol=1e-9)
    result = fit(recorded, **SMALL)
    assert result.verified, result.summary()
    far = [p + torch.tensor([50.0, 0.0], dtype=F64) * (k == 0) for k, p in enumerate(pos)]
    with pytest.raises(DataError, match="within goal_tol=.*of the data scale"):
        Demonstrations(far, dt=0.01)
