"""`lsdtorch verify`: passes on a trained policy, fails loudly on a planted spurious minimum."""

import copy

import pytest
import torch
from conftest import SMALL, fitted
from problems import linear_system_demos

from lsdtorch import Energy, GaussianRBF, StablePolicy, converge, fit, verify_policy
from lsdtorch.cli import EXIT_NOT_VERIFIED, main


def _planted(policy: StablePolicy, where: torch.Tensor) -> StablePolicy:
    """The same policy with a narrow pit dug into its energy at ``where`` (data coordinates).

    The energy lives in the policy's canonical frame: the pit is 1 data unit wide there and
    deep enough (40, where V is of order 1 on the data) to hold a minimum.
    """
    V, frame = policy.energy_model, policy.frame
    centers = torch.cat([V.rbf.centers, frame.to_canonical(where)[None]])
    width = 1.0 / float(frame.length)
    widths = torch.cat([V.rbf.widths, torch.tensor([width], dtype=torch.float64)])
    weights = torch.cat([V.weights.detach(), torch.tensor([-40.0], dtype=torch.float64)])
    broken = Energy(GaussianRBF(centers, widths), weights)
    out = StablePolicy(
        broken,
        policy.base,
        workspace=policy._box,  # canonical boxes, with the policy's own frame
        region=policy._region,
        frame=copy.deepcopy(frame),
        sigma=policy.sigma,
        dt=policy.dt,
        fit_record=policy.fit_record,
    )
    return out


def test_verify_cli_passes_on_a_trained_policy(tmp_path, capsys):
    p = fitted("Multi_Models_1").policy
    torch.save(p, tmp_path / "p.pt")
    rc = main(["verify", str(tmp_path / "p.pt"), "--starts", "200"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "verified: yes" in out and "0 grid minima" in out


def test_verify_fails_on_a_planted_minimum(tmp_path, capsys):
    p = fitted("Multi_Models_1").policy
    where = torch.tensor([-10.0, 5.0], dtype=torch.float64)
    broken = _planted(p, where)
    report = verify_policy(broken, eps=p.fit_record.grid_eps, n_starts=64)
    assert not report.verified
    assert report.spurious_minima, report.summary()
    found = torch.tensor(report.spurious_minima)
    assert float((found - where).norm(dim=-1).min()) < 1.0  # it points at the pit
    # a start next to the pit is trapped (random starts rarely land in a 1 mm basin)
    near = where + torch.tensor([[0.2, -0.1]], dtype=torch.float64)
    _, arrival, _ = converge(broken, near, broken.goal, dt=0.01, max_time=20.0, tol=1.0)
    assert not bool(torch.isfinite(arrival).any())
    torch.save(broken, tmp_path / "broken.pt")
    rc = main(["verify", str(tmp_path / "broken.pt"), "--starts", "64"])
    out = capsys.readouterr().out
    assert rc == EXIT_NOT_VERIFIED
    assert "FAILED" in out and "verified: NO" in out


def test_verify_rejects_a_missing_file(tmp_path, capsys):
    assert main(["verify", str(tmp_path / "none.pt")]) == 2  # an input error (docs/robustness.md)
    assert "expected an existing file" in capsys.readouterr().err


def _trough_policy() -> StablePolicy:
    """V = |x|^2 minus a narrow trough along the diagonal x = y through the goal.

    The trough (width 0.05) is narrower than the check grid (0.1), so its nodes have no
    lower axis neighbour although V falls along the trough to the goal: discrete grid
    minima that are not minima of V.
    """
    t = torch.arange(-3.0, 3.0 + 1e-9, 0.015, dtype=torch.float64)
    centers = torch.stack([t, t], -1) / 2**0.5
    weights = torch.cat([torch.tensor([1.0]), torch.full((len(t),), -0.06)]).double()
    V = Energy(GaussianRBF(centers, 0.05), weights)
    base = FunctionModule(lambda z: -V.grad(z))
    box = torch.tensor([[-1.5, -1.5], [1.5, 1.5]], dtype=torch.float64)
    return StablePolicy(V, base, torch.zeros(2, dtype=torch.float64), box, sigma=0.01)


class FunctionModule(torch.nn.Module):
    """``z -> fn(z)`` as a module (a base policy for the hand-built energies)."""

    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, z):
        return self.fn(z)


def test_discrete_minima_without_a_minimum_of_v_are_counted_not_failed():
    policy = _trough_policy()
    report = verify_policy(policy, eps=0.1, subdivision=1, n_starts=0, search="grid")
    assert report.grid_minima > 0, report.summary()  # the trough's nodes
    assert report.grid_minima_confirmed == 0 and report.spurious_minima == [], report.summary()
    assert report.verified, report.summary()
    # a pit dug into the trough is a real minimum: found from the grid and failed
    V = policy.energy_model
    pit = torch.tensor([[0.7, 0.7]], dtype=torch.float64)
    dug = Energy(
        GaussianRBF(
            torch.cat([V.rbf.centers, pit]), torch.cat([V.rbf.widths, torch.tensor([0.05])])
        ),
        torch.cat([V.weights.detach(), torch.tensor([-2.0], dtype=torch.float64)]),
    )
    broken = StablePolicy(
        dug, FunctionModule(lambda z: -dug.grad(z)), policy.goal, policy.workspace, sigma=0.01
    )
    report = verify_policy(broken, eps=0.1, subdivision=1, n_starts=0, search="grid")
    assert report.grid_minima_confirmed >= 1 and not report.verified, report.summary()
    found = torch.tensor(report.spurious_minima)
    assert float((found - pit).norm(dim=-1).min()) < 0.05


class _Flow(torch.nn.Module):
    """Planted flows in the plane: ``"spiral"`` into the origin, ``"trap"`` (a second
    attractor at (2, 0) holding the starts right of x = 1), ``"slow"`` (the spiral at a
    thousandth of its speed) and ``"away"`` (out of the origin, capped at speed 1)."""

    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind

    def forward(self, x):
        A = torch.tensor([[-1.0, -2.0], [2.0, -1.0]], dtype=x.dtype)
        v = x @ A.T
        if self.kind == "trap":
            v = torch.where((x[:, :1] > 1.0), -(x - torch.tensor([2.0, 0.0], dtype=x.dtype)), v)
        elif self.kind == "slow":
            v = 1e-3 * v
        elif self.kind == "away":
            v = -v / (1 + v.norm(dim=-1, keepdim=True))
        return v


@pytest.mark.parametrize("kind", ["spiral", "trap", "slow", "away"])
def test_adaptive_rollouts_reach_the_verdicts_of_rk4_on_planted_flows(kind):
    """The verification's default error-controlled rollouts and its RK4 at fixed steps
    agree on which starts arrive, and when (to within a step of either), on a good flow
    and three planted failures: a second attractor, a slow arrival, a flow that leaves."""
    gen = torch.Generator().manual_seed(0)
    x0 = 4 * torch.rand(64, 2, generator=gen, dtype=torch.float64) - 2
    x0[0] = torch.tensor([1.5, 0.2], dtype=torch.float64)  # trapped in "trap"
    goal = torch.zeros(2, dtype=torch.float64)
    dt, max_time = 0.02, 40.0
    runs = {
        m: converge(_Flow(kind), x0, goal, dt=dt, max_time=max_time, tol=1e-3, method=m)
        for m in ("dopri5", "rk4")
    }
    (_, a5, f5), (_, a4, f4) = runs["dopri5"], runs["rk4"]
    torch.testing.assert_close(torch.isfinite(a5), torch.isfinite(a4), rtol=0, atol=0)
    torch.testing.assert_close(f5, f4, rtol=0, atol=0)
    arrived = torch.isfinite(a4)
    # RK4 checks every 25 steps, dopri5 after steps of at most 16 dt: both within 25 dt
    torch.testing.assert_close(a5[arrived], a4[arrived], rtol=0, atol=25 * dt)
    expected = {"spiral": 64, "slow": 0, "away": 0}
    if kind == "trap":
        assert not bool(arrived[0]) and 0 < int(arrived.sum()) < 64
    else:
        assert int(arrived.sum()) == expected[kind]


class _Decay(torch.nn.Module):
    def forward(self, x):
        return -0.5 * x


def test_adaptive_rollouts_place_arrival_inside_the_step():
    """On ``xdot = -x / 2`` a start at distance ``r`` enters the ball of radius ``tol`` at
    ``2 ln(r / tol)`` exactly; the error-controlled steps are long there (several ``dt``),
    and the Hermite interpolant of the arriving step places the time to a small fraction
    of ``dt``, not a step late."""
    gen = torch.Generator().manual_seed(1)
    x0 = torch.randn(32, 3, generator=gen, dtype=torch.float64)
    x0 = (
        x0
        / x0.norm(dim=-1, keepdim=True)
        * torch.linspace(0.5, 20, 32, dtype=torch.float64)[:, None]
    )
    goal, tol, dt = torch.zeros(3, dtype=torch.float64), 1e-3, 0.05
    _, arrival, finite = converge(
        _Decay(), x0, goal, dt=dt, max_time=60.0, tol=tol, method="dopri5"
    )
    assert bool(finite.all())
    exact = 2 * torch.log(x0.norm(dim=-1) / tol)
    torch.testing.assert_close(arrival, exact, rtol=0, atol=0.05 * dt)


def test_verification_with_adaptive_rollouts_equals_rk4_on_a_fitted_policy():
    policy = fit(linear_system_demos(), **SMALL).policy
    reports = [
        verify_policy(policy, eps=policy.fit_record.grid_eps, n_starts=8, horizon=4.0, rollouts=m)
        for m in ("dopri5", "rk4")
    ]
    assert reports[0].verified and reports[1].verified
    for key in ("converged", "padded_converged", "far_converged"):
        assert getattr(reports[0], key) == getattr(reports[1], key), key
    assert reports[0].worst_arrival == pytest.approx(reports[1].worst_arrival, rel=0.05)


def test_converge_reports_each_finished_row_once():
    """``on_done`` (a progress bar's update) is told of every row that arrives, once."""
    gen = torch.Generator().manual_seed(2)
    x0 = torch.randn(40, 2, generator=gen, dtype=torch.float64)
    x0[0] = torch.tensor([1.5, 0.2], dtype=torch.float64)  # trapped: never arrives
    for method in ("dopri5", "rk4"):
        seen: list[int] = []
        _, arrival, _ = converge(
            _Flow("trap"), x0, torch.zeros(2, dtype=torch.float64), dt=0.02, max_time=20.0,
            tol=1e-3, method=method, on_done=seen.append,
        )  # fmt: skip
        assert all(k > 0 for k in seen)
        assert sum(seen) == int(torch.isfinite(arrival).sum()) < 40


def test_verification_progress_bar_counts_checks_and_rollouts(monkeypatch):
    """``verbose=True``: one bar over the two certificate checks and every rollout."""
    import io

    from tqdm import tqdm

    import lsdtorch.check.verify as verify_module

    bars = []

    def spy(total, desc, verbose, unit="QP", leave=False):
        bar = tqdm(total=total, desc=desc, unit=unit, file=io.StringIO())  # counts, off-screen
        bars.append((bar, verbose))
        return bar

    monkeypatch.setattr(verify_module, "progress", spy)
    policy = fit(linear_system_demos(), **SMALL).policy
    rep = verify_policy(
        policy, eps=policy.fit_record.grid_eps, n_starts=8, horizon=4.0, verbose=True
    )
    bar, verbose = bars[-1]  # the fit verified too, without a bar
    assert verbose and not bars[0][1] and rep.verified
    assert bar.total == 2 + 8 + 2 * 2 and bar.n == bar.total


@pytest.mark.parametrize("failure", ["none", "spurious minimum", "slow arrival", "no descent"])
def test_compiled_rollouts_reach_the_verdicts_of_the_modules(monkeypatch, failure):
    """The verification's rollouts through the compiled map (``fast.rollout_map``) and
    through the policy's modules give the same report on a trained policy and on planted
    failures: a spurious minimum, an arrival too slow for the budget (a horizon a
    hundredth of the motion's) and a policy that does not descend (unprojected, its base
    reversed).  Arrival times agree to 1e-5 relative: the velocities differ by rounding
    (1e-15), which the step-size control carries on (1e-8 seen here), and a step accepted
    on one path and rejected on the other would move an arrival by the integration's own
    error."""
    from lsdtorch.models import fast, fused

    if fused.numba is None:
        pytest.skip("numba is not installed")
    fused.warm_up_velocity()
    p = fitted("Multi_Models_1").policy
    kwargs: dict = dict(eps=p.fit_record.grid_eps, n_starts=48)
    if failure == "spurious minimum":
        p = _planted(p, torch.tensor([-10.0, 5.0], dtype=torch.float64))
        # the two starts caught in the pit run to 20 x the horizon, in small steps: through
        # the modules 92 s at the default horizon (1000 dt, about the motion's time), 20 s
        # at a quarter of it, with the same report (46/48, 12/12, 12/12 reach the goal)
        kwargs["horizon"] = 0.25 * float(p.frame.time)
    elif failure == "slow arrival":
        kwargs["horizon"] = 0.01 * float(p.frame.time)
    elif failure == "no descent":
        p = copy.deepcopy(p)
        p.project = False
        with torch.no_grad():
            p.base.weights.neg_()
    compiled = verify_policy(p, **kwargs)
    assert compiled.compiled_rollouts
    monkeypatch.setattr(fast, "rollout_map", lambda policy: None)
    modules = verify_policy(p, **kwargs)
    assert not modules.compiled_rollouts
    assert compiled.verified == modules.verified == (failure == "none")
    assert compiled.failures() == modules.failures()
    for name in ("converged", "padded_converged", "far_converged", "non_finite"):
        assert getattr(compiled, name) == getattr(modules, name), name
    ok = torch.isfinite(modules.arrival_times)
    torch.testing.assert_close(torch.isfinite(compiled.arrival_times), ok, rtol=0, atol=0)
    torch.testing.assert_close(
        compiled.arrival_times[ok], modules.arrival_times[ok], rtol=1e-5, atol=1e-8
    )
    torch.testing.assert_close(
        torch.tensor(compiled.max_final_distance),
        torch.tensor(modules.max_final_distance),
        rtol=1e-6,
        atol=1e-9,
    )
