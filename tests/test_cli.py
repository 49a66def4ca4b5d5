import json
import subprocess
import sys

import torch

from lsdtorch.cli import EXIT_NOT_VERIFIED, main


def test_train_lasa_writes_policy_figure_and_report(tmp_path, capsys):
    out, fig, js = tmp_path / "p.pt", tmp_path / "f.png", tmp_path / "r.json"
    rc = main(
        [
            "train",
            "lasa:Multi_Models_1",
            "--out",
            str(out),
            "--plot",
            str(fig),
            "--json",
            str(js),
            "--quiet",
            "--no-dtw",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert (
        "SEA:" in text
        and "learning time:" in text
        and "IQP iterations:" in text
        and "verified: yes" in text
    )
    assert out.is_file() and fig.stat().st_size > 10_000
    report = json.loads(js.read_text())
    assert report["verified"] is True and report["sea"] > 0
    p = torch.load(out)  # the default weights_only=True reads it (import lsdtorch registers)
    assert p(torch.zeros(3, 2, dtype=torch.float64)).shape == (3, 2)


def test_train_reports_the_refinement(tmp_path, capsys):
    """With --set refinement.iterations=N the report says what the refinement did and how long it took."""
    out, js = tmp_path / "p.pt", tmp_path / "r.json"
    argv = ["train", "lasa:Multi_Models_1", "--out", str(out), "--json", str(js), "--quiet"]
    sets = [
        "--set",
        "refinement.iterations=2",
        "--set",
        "refinement.folds=0",
        "--set",
        "verification.starts=16",
    ]
    rc = main([*argv, "--no-dtw", *sets])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "refinement" in text.split("learning time:")[1].splitlines()[0]
    assert "refine: loss" in text
    report = json.loads(js.read_text())["refinement"]
    assert report["iterations"] == 2 and report["sea_refined"] > 0 and len(report["history"]) == 2


def test_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "p.pt"
    out.write_text("keep me")
    assert main(["train", "lasa:Line", "--out", str(out), "--quiet", "--no-dtw"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_text() == "keep me"


def test_unknown_shape_is_a_clear_error(tmp_path, capsys):
    rc = main(["train", "lasa:Nope", "--out", str(tmp_path / "p.pt"), "--quiet"])
    assert rc == 2
    assert "one of Angle" in capsys.readouterr().err


def test_console_script_runs():
    r = subprocess.run(
        [sys.executable, "-m", "lsdtorch.cli", "--version"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert r.stdout.startswith("lsdtorch ")
    assert EXIT_NOT_VERIFIED == 3


def test_warm_up_compiles_the_kernels_for_the_verification(capsys):
    """``lsdtorch warm-up`` readies the kernels, after which a verification's rollouts
    run compiled (the report says so)."""
    from lsdtorch import fit
    from lsdtorch.models import fused

    if fused.numba is None:
        import pytest

        pytest.skip("numba is not installed")
    assert main(["warm-up"]) == 0
    assert "kernels ready" in capsys.readouterr().out
    assert fused.velocity_ready()
    from conftest import SMALL
    from problems import linear_system_demos

    report = fit(linear_system_demos(), **SMALL).verification
    assert report.compiled_rollouts and report.verified, report.summary()
