"""`lsdtorch verify`: passes on a trained policy, fails loudly on a planted spurious minimum."""

import torch
from conftest import fitted

from lsdtorch import Energy, GaussianRBF, StablePolicy, verify_policy
from lsdtorch.cli import EXIT_NOT_VERIFIED, main


def _planted(policy: StablePolicy, where: torch.Tensor) -> StablePolicy:
    """The same policy with a narrow pit dug into its energy at ``where`` (data coordinates)."""
    V = policy.energy_model
    centers = torch.cat([V.rbf.centers, (where - policy.goal)[None]])
    widths = torch.cat([V.rbf.widths, torch.tensor([1.0], dtype=torch.float64)])
    weights = torch.cat([V.weights.detach(), torch.tensor([-40.0], dtype=torch.float64)])
    broken = Energy(GaussianRBF(centers, widths), weights)
    out = StablePolicy(broken, policy.base, policy.goal, policy.workspace, sigma=policy.sigma, dt=policy.dt, region=policy.region)
    out.grid_eps = policy.grid_eps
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
    report = verify_policy(broken, eps=p.grid_eps, n_starts=64)
    assert not report.verified
    assert report.spurious_minima, report.summary()
    found = torch.tensor(report.spurious_minima)
    assert float((found - where).norm(dim=-1).min()) < 1.0  # it points at the pit
    assert report.converged < report.rollouts  # some starts are trapped
    torch.save(broken, tmp_path / "broken.pt")
    rc = main(["verify", str(tmp_path / "broken.pt"), "--starts", "64"])
    out = capsys.readouterr().out
    assert rc == EXIT_NOT_VERIFIED
    assert "FAILED" in out and "verified: NO" in out


def test_verify_rejects_a_missing_file(tmp_path):
    try:
        main(["verify", str(tmp_path / "none.pt")])
    except SystemExit as e:
        assert "expected an existing file" in str(e)
    else:  # pragma: no cover
        raise AssertionError("no error")
