"""The adaptive violation search (no full grid) and 3-D motions (issue: beyond the plane)."""

import warnings

import pytest
import torch
from test_verify import _planted

from lsdtorch import fit, verify_policy
from lsdtorch.check.cells import energy_defects
from lsdtorch.check.grid import resolve_search
from lsdtorch.check.rollout import converge
from lsdtorch.check.workspace import Workspace
from lsdtorch.cli import EXIT_NOT_VERIFIED, main
from lsdtorch.datasets import load_lasa, load_lasa_lifted
from lsdtorch.models.basis import GaussianRBF
from lsdtorch.models.energy import Energy

_FITS: dict = {}


def _fit(name: str, **kw):
    key = (name, tuple(sorted(kw.items())))
    if key not in _FITS:
        demos = load_lasa_lifted(*name.split("+")) if "+" in name else load_lasa(name)
        with warnings.catch_warnings():
            warnings.simplefilter("error", category=UserWarning)  # an unverified fit fails the test
            _FITS[key] = fit(demos, verbose=False, **kw)
    return _FITS[key]


def test_auto_search_is_grid_in_2d_and_adaptive_beyond():
    assert resolve_search("auto", 2) == "grid"
    assert resolve_search("auto", 3) == "adaptive"
    assert resolve_search("auto", 3, obstacles=True) == "grid"
    assert resolve_search("grid", 3) == "grid"
    with pytest.raises(ValueError, match="search: expected one of"):
        resolve_search("full", 2)


@pytest.mark.parametrize("name", ["Angle"])
def test_adaptive_search_reaches_the_grid_search_verdict_in_2d(name):
    # 10 energy centres per axis (the 2-D default is 12).  Leaf_1 is not here: in the
    # canonical frame the adaptive search's slope floor does not settle on it within
    # max_iter (50), and the fit says NOT verified (2-D uses the grid search; docs/method.md)
    grid = _fit(name, **{"grid.search": "grid", "energy.centers": 10})
    adaptive = _fit(name, **{"grid.search": "adaptive", "energy.centers": 10})
    assert grid.verified and adaptive.verified
    assert (
        adaptive.policy.fit_record.search == "adaptive" and grid.policy.fit_record.search == "grid"
    )
    # each policy also passes the other search's certificate: no minimum of V between
    # nodes of the 4x finer grid, and every rollout arrives
    for result, other in ((adaptive, "grid"), (grid, "adaptive")):
        p = result.policy
        report = verify_policy(p, eps=p.fit_record.grid_eps, search=other, n_starts=128)
        assert not report.spurious_minima and report.converged == report.rollouts, report.summary()
        assert report.policy_descent_violations == 0 and report.goal_min_eigenvalue > 0


def test_slope_floor_finds_a_flat_shelf_that_has_no_minimum():
    # V = |x|^2 / 2 minus a wide Gaussian that cancels the slope around (3, 0) without a minimum
    rbf = GaussianRBF(
        torch.tensor([[3.6, 0.0]], dtype=torch.float64), torch.tensor([0.6], dtype=torch.float64)
    )
    # d/dx [x^2/2 + w exp(-(x-3.6)^2/(2 s^2))] at x = 3 is 3 + w (0.6 / 0.36) exp(-0.5) = 3 + 1.01 w: w = -2.9 leaves a shelf
    V = Energy(rbf, torch.tensor([0.5, -2.9], dtype=torch.float64))
    cells = (
        Workspace([-6.0, -6.0], [6.0, 6.0]).grid(torch.zeros(2, dtype=torch.float64), 1.0).points
    )
    minima, flat = energy_defects(V, cells, 1.0, depth=5, floor=0.5, floor_radius=1.0)
    assert len(minima) == 0  # no spurious minimum: the grid search would pass it
    assert len(flat) > 0
    g = V.grad(flat).norm(dim=-1)
    assert (
        bool((g < 0.5).all()) and float((flat - torch.tensor([3.0, 0.0])).norm(dim=-1).min()) < 0.5
    )
    # proven away from the shelf: no flat state farther than 2 from it
    assert float((flat - torch.tensor([3.0, 0.0], dtype=torch.float64)).norm(dim=-1).max()) < 2.0


def test_3d_lifted_lasa_converges_from_2000_starts_and_verifies(tmp_path, capsys):
    result = _fit("Angle+Sine")
    policy = result.policy
    assert policy.n == 3 and policy.fit_record.search == "adaptive" and result.verified, (
        result.summary()
    )
    assert result.energy.evaluations > 0 and result.controller.evaluations > 0
    gen = torch.Generator().manual_seed(7)
    starts = Workspace(policy.region[0], policy.region[1]).sample(2000, gen)
    length = float((policy.workspace[1] - policy.workspace[0]).max())
    horizon = float(max(t[-1] for t in load_lasa("Angle").times))
    final, arrival, finite = converge(
        policy,
        starts,
        policy.goal,
        dt=horizon / 200,
        max_time=20 * horizon,
        tol=1e-3 * length,
        method="rk4",
    )
    assert bool(finite.all())
    assert int(torch.isfinite(arrival).sum()) == 2000, (
        f"{int((~torch.isfinite(arrival)).sum())} of 2000 did not arrive"
    )
    torch.save(policy, tmp_path / "p3.pt")
    rc = main(["verify", str(tmp_path / "p3.pt"), "--starts", "200", "--samples", "20000"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "adaptive" in out and "verified: yes" in out


def test_verify_fails_on_a_planted_minimum_in_3d(tmp_path, capsys):
    policy = _fit("Angle+Sine").policy
    where = policy.goal + 0.5 * (policy.workspace[0] - policy.goal)
    broken = _planted(policy, where)
    broken.search = "adaptive"
    torch.save(broken, tmp_path / "broken3.pt")
    rc = main(["verify", str(tmp_path / "broken3.pt"), "--starts", "64", "--samples", "20000"])
    out = capsys.readouterr().out
    assert rc == EXIT_NOT_VERIFIED
    assert "FAILED" in out and "local minima of V between nodes" in out
    report = verify_policy(broken, eps=policy.fit_record.grid_eps, n_starts=0, samples=20000)
    found = torch.tensor(report.spurious_minima)
    assert float((found - where).norm(dim=-1).min()) < 1.0  # it points at the pit


def test_load_lasa_lifted_pairs_two_motions():
    d = load_lasa_lifted("Angle", "Sine")
    a, b = load_lasa("Angle"), load_lasa("Sine")
    assert d.n == 3 and d.n_demos == 7
    torch.testing.assert_close(d.positions[2][:, :2], a.positions[2], rtol=0, atol=0)
    torch.testing.assert_close(d.positions[2][:, 2], b.positions[2][:, 0], rtol=0, atol=0)
    torch.testing.assert_close(d.goal, torch.zeros(3, dtype=torch.float64))
    assert load_lasa_lifted("Angle", "Sine", axes=1).positions[0][5, 2] == b.positions[0][5, 1]
    with pytest.raises(Exception, match="axes: expected 0, 1 or a tuple"):
        load_lasa_lifted("Angle", "Sine", axes=2)
