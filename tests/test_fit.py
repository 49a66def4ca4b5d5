"""End-to-end LSD-IQP on LASA: the guarantees the product promises."""

import warnings

import numpy as np
import pytest
import torch
from conftest import SMALL, fitted
from problems import linear_system_demos

from lsdtorch import FitConfig, NotVerifiedWarning, Workspace, converge, fit
from lsdtorch.check.grid import grid_local_minima
from lsdtorch.exceptions import ConfigError

MOTIONS = ["Angle", "Sshape", "Multi_Models_1"]


@pytest.mark.parametrize("name", MOTIONS)
def test_fit_is_verified(name):
    r = fitted(name)
    assert r.verified, r.summary()
    assert r.energy.converged and r.controller.converged
    assert r.energy.iterations >= 1 and r.controller.iterations >= 1


def _training_grid(p):
    """The training grid, in the policy's canonical frame (where V and f live)."""
    eps = p.fit_record.grid_eps / float(p.frame.length)
    return Workspace(p._region[0], p._region[1]).grid(torch.zeros(2, dtype=torch.float64), eps)


@pytest.mark.parametrize("name", MOTIONS)
def test_energy_conditions_on_the_training_grid(name, gen):
    r = fitted(name)
    p = r.policy
    V = p.energy_model
    zero = torch.zeros(1, 2, dtype=torch.float64)
    torch.testing.assert_close(
        V(zero), torch.zeros(1, dtype=torch.float64), atol=1e-9, rtol=0
    )  # eq. 2
    torch.testing.assert_close(V.grad(zero), zero, atol=1e-9, rtol=0)
    x = Workspace(p.region[0], p.region[1]).sample(5000, gen)
    x = x[(x - p.goal).norm(dim=-1) > 1e-6]
    assert (p.energy(x) > 0).all()  # eq. 3 on random states (data coordinates)
    grid = _training_grid(p)
    assert not grid_local_minima(
        V(grid.points), grid
    ).any()  # eq. 4: no spurious minimum on the grid


@pytest.mark.parametrize("name", MOTIONS)
def test_controller_descends_on_the_training_grid(name):
    r = fitted(name)
    p = r.policy
    z = _training_grid(p).points
    g = p.energy_model.grad(z)
    f = p.base(z)
    moving = g.norm(dim=-1) > 1e-6
    assert ((g * f).sum(-1)[moving] < 0).all()  # eq. 5 on every training node
    v = p.frame.velocity_to_canonical(p(p.frame.to_data(z)))  # the policy, with margin
    gn = g.norm(dim=-1)
    margin = p.sigma * gn * gn.clamp_max(p.descent_cap)  # FitConfig.descent_margin's rule
    assert ((g * v).sum(-1)[moving] <= -0.999 * margin[moving]).all()
    # and descent in data coordinates: grad_x V . xdot < 0
    x = p.frame.to_data(z)
    assert ((p.energy_grad(x) * p(x)).sum(-1)[moving] < 0).all()


@pytest.mark.parametrize("name", MOTIONS)
def test_every_rollout_reaches_the_goal(name, gen):
    """1,000 random starts in the workspace padded by 20%: all end within 1 mm, no NaN."""
    p = fitted(name).policy
    box = Workspace(p.workspace[0], p.workspace[1]).padded(0.2)
    starts = box.sample(1000, gen)
    horizon = 1000 * p.dt
    final, arrival, finite = converge(
        p, starts, p.goal, dt=horizon / 200, max_time=30 * horizon, tol=1e-3, method="rk4"
    )
    assert finite.all()
    dist = (final - p.goal).norm(dim=-1)
    assert float(dist.max()) < 1.0, f"{int((dist >= 1).sum())} starts ended farther than 1 mm"
    assert torch.isfinite(arrival).all()


def test_known_linear_system_is_learned_and_verified():
    demos = linear_system_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("error", NotVerifiedWarning)
        r = fit(
            demos,
            verbose=False,
            **{"energy.centers": 6, "controller.centers": 6, "verification.starts": 64},
        )
    assert r.verified
    xi, xi_dot = demos.stacked()
    speed = xi_dot.norm(dim=-1).mean()
    rel = float((r.policy(xi) - xi_dot).norm(dim=-1).mean() / speed)
    # The trivially feasible controller f = -grad V (W = 0, w_v = -1) is the reference:
    # the fit must do far better.  36 Gaussian gradients fit the rotation to ~15%.
    trivial = -r.policy.energy_grad(xi)
    trivial = trivial * (speed / trivial.norm(dim=-1).mean())
    rel_trivial = float((trivial - xi_dot).norm(dim=-1).mean() / speed)
    assert rel < 0.2 and rel < 0.5 * rel_trivial, (rel, rel_trivial)


def test_iteration_cap_is_reported_loudly():
    demos = linear_system_demos()
    with pytest.warns(NotVerifiedWarning, match="NOT verified"):
        r = fit(
            demos,
            verbose=False,
            **{"energy.centers": 6, "controller.centers": 6},
            max_iter=1,
            **{"verification.starts": 8},
        )
    assert not r.verified
    assert "max_iter=1" in r.controller.message or "max_iter=1" in r.energy.message


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("grid.eps", 0.0, "grid.eps: expected a positive number"),
        ("grid.eps", -1.0, "grid.eps: expected a positive number"),
        ("energy.width", 0.0, "energy.width: expected a positive number"),
        ("energy.centers", 0, "energy.centers: expected a positive integer"),
        ("controller.centers", 2.5, "controller.centers: expected a positive integer"),
        ("energy.alpha", 1.5, r"energy.alpha: expected a number in \[0, 1\]"),
        (
            "controller.structure",
            "dense",
            "controller.structure: expected one of 'diagonal', 'full'",
        ),
        ("max_iter", 0, "max_iter: expected a positive integer"),
    ],
)
def test_bad_config(field, value, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**{field: value})


def test_unknown_override_lists_fields():
    with pytest.raises(ConfigError, match="unknown FitConfig setting .epsilon."):
        fit(linear_system_demos(), epsilon=1.0)


def test_eps_too_large_for_the_workspace():
    with pytest.raises(ConfigError, match="eps: expected at most a quarter"):
        fit(linear_system_demos(), **{"grid.eps": 100.0}, verbose=False)


@pytest.mark.parametrize("name", ["Angle", "Sshape", "JShape"])
def test_the_candidate_that_stops_early_could_not_have_won(name):
    """Stage 1 keeps the candidate frame with the lowest certified objective; the second
    one stops once its objective passes the first's.  Both run to the end give the same
    choice (Angle, Sshape: the turned frame, tried first, wins; JShape: the principal one)."""
    from lsdtorch import load_lasa
    from lsdtorch.learn.energy_stage import fit_energy_stage
    from lsdtorch.learn.fit import _best_energy, _canonical_problem
    from lsdtorch.learn.frame import candidate_frames

    demos, config = load_lasa(name), FitConfig(verbose=False)
    full = []
    for frame in candidate_frames(demos, config.axes):
        problem, _ = _canonical_problem(demos, config, None, None, frame)
        _, report = fit_energy_stage(problem)
        full.append((not report.converged, report.objective, frame, report.iterations))
    _, frame, _, report = _best_energy(demos, config, None, None)
    winner = min(full, key=lambda c: c[:2])
    torch.testing.assert_close(frame.rotation, winner[2].rotation, rtol=0, atol=0)
    assert report.converged and report.iterations == winner[3]
    torch.testing.assert_close(report.objective, winner[1], rtol=1e-12, atol=0)


def test_an_infeasible_energy_stage_falls_back_to_the_verified_bowl(monkeypatch):
    """A planted contradictory pair of rows (theta_1 <= -1 and theta_1 >= 1) makes stage 1
    infeasible: the fit names the rows, falls back to the quadratic bowl and verifies it."""
    from lsdtorch.learn import energy_stage
    from lsdtorch.learn.qp import Cuts

    search = energy_stage.EnergySearch.__call__
    planted = {"done": False}

    def contradictory(self, theta):
        if planted["done"]:
            return search(self, theta)
        planted["done"] = True
        G = np.zeros((2, len(theta)))
        G[0, 1], G[1, 1] = 1.0, -1.0
        return Cuts(G, np.array([-1.0, -1.0]), "planted", 2)

    monkeypatch.setattr(energy_stage.EnergySearch, "__call__", contradictory)
    r = fit(linear_system_demos(), **SMALL)
    assert planted["done"]
    assert "2 planted rows" in r.energy.recovery and "quadratic bowl" in r.energy.recovery
    assert "RECOVERED" in r.energy.summary()
    w = r.policy.energy_model.weights
    torch.testing.assert_close(w[1:], torch.zeros_like(w[1:]), rtol=0, atol=0)
    assert r.verified, r.summary()


def test_conflicting_rows_names_the_rows_that_conflict():
    from lsdtorch.learn.qp import Cuts, conflicting_rows

    P, q = np.eye(3), np.zeros(3)
    ok = Cuts(np.array([[0.0, 0.0, 1.0]]), np.array([5.0]), "slack", 1)
    bad = Cuts(np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), np.array([-1.0, -1.0]), "pair", 2)
    out = conflicting_rows(P, q, [ok, bad])
    assert [k for k, _, _ in out] == ["pair"]
    kind, count, relaxed = out[0]
    assert count >= 1 and 0.5 < relaxed <= 2.0 + 1e-6


def test_flat_names_of_earlier_releases_warn_and_still_work(capsys):
    """Settings are named section.key; the flat names of earlier releases (eps, refine,
    grid_refine, ...) are accepted for one release with a DeprecationWarning, through every
    override path, and reach the same setting; a setting given twice is an error."""
    from lsdtorch import verify_policy
    from lsdtorch.cli import _config_overrides

    with pytest.warns(DeprecationWarning, match="'grid_refine' is now 'grid.subdivision'"):
        config = FitConfig(grid_refine=3)
    assert config.grid.subdivision == 3
    with pytest.warns(
        DeprecationWarning, match="'verify_refine' is now 'verification.subdivision'"
    ):
        assert config.verify_refine == config.verification.subdivision == 4
    with pytest.warns(DeprecationWarning, match="'refine' is now 'refinement.iterations'"):
        assert FitConfig().with_overrides({"refine": 2}).refinement.iterations == 2
    with pytest.warns(DeprecationWarning):
        assert FitConfig(eps=2.0, alpha_c=0.3) == FitConfig(
            grid={"eps": 2.0}, controller={"alpha": 0.3}
        )
    with pytest.warns(DeprecationWarning), pytest.raises(ConfigError, match="expected one name"):
        FitConfig(grid_refine=2, grid_subdivision=2)
    with (
        pytest.warns(DeprecationWarning),
        pytest.raises(ConfigError, match="grid.eps: expected it once"),
    ):
        FitConfig(eps=2.0, grid={"eps": 3.0})
    with pytest.raises(ConfigError, match="unknown FitConfig setting 'grid_refin'"):
        FitConfig().with_overrides({"grid_refin": 2})

    class Args:
        set = ["grid_refine=3", "refine=2"]
        eps, quiet = None, True

    assert _config_overrides(Args()) == {
        "grid.subdivision": 3,
        "refinement.iterations": 2,
        "verbose": False,
    }
    err = capsys.readouterr().err  # the command line says so where a user reads it
    assert "--set: FitConfig: 'refine' is now 'refinement.iterations'" in err
    assert "'grid_refine' is now 'grid.subdivision'" in err
    policy = fitted("Multi_Models_1").policy
    with pytest.warns(DeprecationWarning, match="'refine' is now 'subdivision'"):
        old = verify_policy(policy, refine=2, n_starts=0)
    new = verify_policy(policy, subdivision=2, n_starts=0)
    assert old.grid_nodes == new.grid_nodes and old.verified == new.verified
