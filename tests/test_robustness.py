"""Issue 14: nothing a user gives is lost, every bad input gets a clear error (a test per class)."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
import torch

from lsdtorch import (
    ConfigError,
    DataError,
    Demonstrations,
    FitConfig,
    LSDError,
    OutputError,
    ShapeError,
    Workspace,
    converge,
    fit,
    load_npz,
    verify_policy,
)
from lsdtorch._files import atomic_write, check_outputs, write_text
from lsdtorch._validation import budget, memory_budget
from lsdtorch.cli import main, parse_value
from lsdtorch.obstacles import Obstacles, ObstacleWarning, load_obstacles

LIGHT = {"verbose": False, "verification.starts": 0, "verification.subdivision": 1}


def tiny_positions(n_steps: int = 40) -> np.ndarray:
    """One 2-D demonstration (1, n_steps, 2) ending at the origin."""
    t = np.linspace(0.0, 1.0, n_steps)
    return np.stack([np.cos(1.5 * t) * (1 - t), np.sin(1.5 * t) * (1 - t)], -1)[None]


def tiny_demos() -> Demonstrations:
    return Demonstrations(tiny_positions(), dt=0.025)


@pytest.fixture(scope="module")
def tiny_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit(tiny_demos(), **LIGHT)


@pytest.fixture
def npz(tmp_path):
    path = tmp_path / "demos.npz"
    np.savez(path, positions=tiny_positions(), dt=0.025)
    return path


def _fake_fit(monkeypatch, result):
    """CLI tests: the fit itself is covered elsewhere; return the tiny one at once."""
    import lsdtorch.learn

    def fake(demos, obstacles=None, **overrides):
        FitConfig(**{k: v for k, v in overrides.items()})  # the overrides still validate
        return result

    monkeypatch.setattr(lsdtorch.learn, "fit", fake)


# ---- 1. no file is lost -----------------------------------------------------------------


@pytest.mark.parametrize("flag", ["--json", "--plot"])
def test_output_onto_the_input_is_refused(npz, tmp_path, capsys, flag):
    before = npz.read_bytes()
    argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), flag, str(npz), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "input demos" in err or "--plot" in err
    assert npz.read_bytes() == before
    assert not (tmp_path / "p.pt").exists()


def test_two_outputs_on_one_path_are_refused(npz, tmp_path, capsys):
    out = tmp_path / "p.pt"
    assert main(["train", str(npz), "--out", str(out), "--json", str(out), "--quiet"]) == 2
    assert "also the output of --out" in capsys.readouterr().err
    assert not out.exists()


def test_existing_outputs_are_refused_before_training(npz, tmp_path, monkeypatch, capsys):
    import lsdtorch.learn

    def boom(*a, **k):  # the refusal comes before any training
        raise AssertionError("trained")

    monkeypatch.setattr(lsdtorch.learn, "fit", boom)
    js = tmp_path / "r.json"
    js.write_text("keep")
    argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), "--json", str(js), "--quiet"]
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err and js.read_text() == "keep"


@pytest.mark.parametrize("target", ["/proc/lsdtorch.json", "/dev/full"])
def test_unwritable_outputs_are_refused_before_training(npz, tmp_path, monkeypatch, target):
    import lsdtorch.learn

    monkeypatch.setattr(lsdtorch.learn, "fit", lambda *a, **k: pytest.fail("trained"))
    argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), "--json", target, "--quiet"]
    assert main(argv + ["--overwrite"]) == 2


def test_bench_outputs_are_checked_up_front(tmp_path, capsys):
    js = tmp_path / "b.json"
    js.write_text("keep")
    assert main(["bench", "lasa", "--shapes", "Line", "--json", str(js), "--quiet"]) == 2
    assert js.read_text() == "keep"
    d = tmp_path / "pol"
    d.mkdir()
    (d / "Line.pt").write_text("keep")
    assert main(["bench", "lasa", "--shapes", "Line", "--save-dir", str(d), "--quiet"]) == 2
    assert (d / "Line.pt").read_text() == "keep"
    assert "exists" in capsys.readouterr().err


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "policy.pt"
    path.write_bytes(b"old policy")

    def fails(tmp):
        tmp.write_bytes(b"trunc")
        raise OSError(28, "No space left on device")

    with pytest.raises(OutputError, match="No space left"):
        atomic_write(path, fails)
    assert path.read_bytes() == b"old policy"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]  # no temporary left
    write_text(path, "new")
    assert path.read_text() == "new"


def test_check_outputs_names_the_option(tmp_path):
    src = tmp_path / "in.npz"
    src.write_bytes(b"x")
    with pytest.raises(OutputError, match="--json.*input demos"):
        check_outputs({"--json": src}, {"demos": src})
    with pytest.raises(OutputError, match="directory"):
        check_outputs({"--out": tmp_path}, {})
    got = check_outputs({"--out": tmp_path / "new" / "p.pt", "--plot": None}, {})
    assert list(got) == ["--out"]


def test_train_writes_everything_atomically(npz, tmp_path, monkeypatch, tiny_fit, capsys):
    _fake_fit(monkeypatch, tiny_fit)
    out, js = tmp_path / "p.pt", tmp_path / "sub" / "r.json"
    argv = ["train", str(npz), "--out", str(out), "--json", str(js), "--quiet", "--no-dtw"]
    assert main(argv) == (0 if tiny_fit.verified else 3)
    assert json.loads(js.read_text())["verified"] == tiny_fit.verified
    p = torch.load(out, weights_only=False)
    torch.testing.assert_close(p(torch.zeros(1, 2, dtype=torch.float64)).shape, (1, 2))
    assert main(argv) == 2  # a second run without --overwrite is refused
    assert main(argv + ["--overwrite"]) in (0, 3)


# ---- --set: typed, booleans are booleans -------------------------------------------------


@pytest.mark.parametrize(
    "text, want", [("False", False), ("false", False), ("TRUE", True), ("0", False), ("on", True)]
)
def test_set_booleans(text, want):
    assert parse_value("stability", text, "bool") is want


@pytest.mark.parametrize(
    "item, match",
    [
        ("stability=Fals", "expected a boolean"),
        ("max_iter=2.5", "expected an integer"),
        ("grid.eps=abc", "expected a number"),
        ("bogus=1", "unknown field 'bogus'"),
        ("noequals", "NAME=VALUE"),
        ("grid.eps=-1", "grid.eps: expected a positive number"),
    ],
)
def test_set_refuses_bad_values(npz, tmp_path, monkeypatch, tiny_fit, capsys, item, match):
    _fake_fit(monkeypatch, tiny_fit)
    argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), "--set", item, "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err


def test_set_stability_false_reaches_the_fit(npz, tmp_path, monkeypatch, tiny_fit):
    seen = {}
    import lsdtorch.learn

    def spy(demos, obstacles=None, **overrides):
        seen.update(overrides)
        return tiny_fit

    monkeypatch.setattr(lsdtorch.learn, "fit", spy)
    argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), "--set", "stability=False"]
    main(argv + ["--quiet", "--no-dtw"])
    assert seen["stability"] is False and seen["verbose"] is False


def test_config_booleans_are_booleans():
    with pytest.raises(ConfigError, match="stability: expected True or False, got 'false'"):
        FitConfig(stability="false")
    with pytest.raises(ConfigError, match="verbose"):
        FitConfig(verbose=1)


# ---- 5. exit codes -----------------------------------------------------------------------


def test_exit_codes(tmp_path, npz, capsys):
    assert main(["--version"]) == 0
    assert main(["train"]) == 2  # argparse usage error
    assert main(["train", "demos.txt", "--out", str(tmp_path / "p.pt")]) == 2
    assert main(["verify", str(tmp_path / "missing.pt")]) == 2
    assert main(["verify", str(npz)]) == 2  # not a torch file
    bad = tmp_path / "bad.pt"
    torch.save({"not": "a policy"}, bad)
    assert main(["verify", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "StablePolicy" in err


def test_missing_and_binary_obstacle_files(npz, tmp_path, capsys):
    binary = tmp_path / "obs.json"
    binary.write_bytes(bytes(range(256)))
    for path in (tmp_path / "missing.json", binary):
        with pytest.raises(DataError, match="cannot be read"):
            load_obstacles(path)
        argv = ["train", str(npz), "--out", str(tmp_path / "p.pt"), "--obstacles", str(path)]
        assert main(argv + ["--quiet"]) == 2
    assert "Traceback" not in capsys.readouterr().err


# ---- 2. validation at the boundary ---------------------------------------------------------


def test_npz_documented_layouts_load(tmp_path):
    p = np.concatenate([tiny_positions(), 1.2 * tiny_positions()])  # (2, 40, 2)
    t = np.linspace(0.0, 1.0, p.shape[1])
    v = np.gradient(p, t, axis=1)
    layouts = {
        "velocities": dict(positions=p, velocities=v),
        "times2d": dict(positions=p, times=np.stack([t, t])),
        "dtvec": dict(positions=p, dt=np.array([0.025, 0.025])),
        "lists": dict(positions_0=p[0], positions_1=p[1], times_0=t, times_1=t),
    }
    for name, arrays in layouts.items():
        np.savez(tmp_path / f"{name}.npz", **arrays)
        d = load_npz(tmp_path / f"{name}.npz")
        assert d.n_demos == 2 and d.n == 2, name
    d = load_npz(tmp_path / "velocities.npz")  # stamps recovered from the path
    torch.testing.assert_close(float(d.times[0][-1]), 1.0, atol=2e-3, rtol=0)


def test_npz_malformed_files_are_data_errors(tmp_path, npz):
    raw = npz.read_bytes()
    files = {
        "empty": b"",
        "text": b"positions,dt\n1,2\n",
        "truncated": raw[: len(raw) // 2],
        "corrupt": raw[:80] + b"\x00" * 60 + raw[140:],
    }
    for name, data in files.items():
        (tmp_path / f"{name}.npz").write_bytes(data)
    np.savez(tmp_path / "object.npz", positions=np.array([[1, 2], [3]], dtype=object), dt=0.1)
    np.save(tmp_path / "single.npy", tiny_positions())
    os.replace(tmp_path / "single.npy", tmp_path / "single.npz")
    np.savez(tmp_path / "strings.npz", positions=np.array(["a", "b"]), dt=0.1)
    np.savez(tmp_path / "nokeys.npz", x=np.zeros(3))
    for name in [*files, "object", "single", "strings", "nokeys"]:
        with pytest.raises(DataError, match=name if name == "nokeys" else r"\.npz"):
            load_npz(tmp_path / f"{name}.npz")


def test_converge_validates(tiny_fit):
    p = tiny_fit.policy
    x = torch.zeros(2, 2, dtype=torch.float64)
    kw = dict(max_time=1.0, tol=1e-3)
    with pytest.raises(ConfigError, match="dt: expected a positive number, got 0"):
        converge(p, x, p.goal, dt=0.0, **kw)
    with pytest.raises(ConfigError, match="dt"):
        converge(p, x, p.goal, dt=-0.1, **kw)
    with pytest.raises(ShapeError, match="x0: expected a 2-D"):
        converge(p, x[0], p.goal, dt=0.01, **kw)
    with pytest.raises(ShapeError, match="goal"):
        converge(p, x, torch.zeros(3), dt=0.01, **kw)
    with pytest.raises(DataError, match="x0: expected finite"):
        converge(p, x * float("nan"), p.goal, dt=0.01, **kw)
    with pytest.raises(ConfigError, match="steps"):
        converge(p, x, p.goal, dt=1e-9, max_time=1e3, tol=1e-3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(subdivision=0), "subdivision: expected an integer >= 1"),
        (dict(n_starts=-1), "n_starts"),
        (dict(eps="2"), "eps: expected a positive number"),
        (dict(eps=1e4), "fewer than 8 nodes"),
        (dict(samples=10, search="adaptive"), "at least 1000"),
        (dict(region=torch.zeros(3)), "region"),
        (dict(tol=-1.0), "tol"),
    ],
)
def test_verify_policy_refuses_meaningless_arguments(tiny_fit, kwargs, match):
    with pytest.raises(ConfigError if "region" not in kwargs else ShapeError, match=match):
        verify_policy(tiny_fit.policy, **kwargs)


def test_verify_policy_refuses_other_modules():
    with pytest.raises(ConfigError, match="StablePolicy.*Linear"):
        verify_policy(torch.nn.Linear(2, 2))


def test_cli_verify_refuses_zero_samples(tiny_fit, tmp_path, capsys):
    path = tmp_path / "p.pt"
    torch.save(tiny_fit.policy, path)
    assert main(["verify", str(path), "--samples", "0", "--search", "adaptive"]) == 2
    assert main(["verify", str(path), "--resolution", "0"]) == 2


def test_policy_input_types(tiny_fit):
    p = tiny_fit.policy
    with pytest.raises(DataError, match="torch.Tensor.*list"):
        p([[0.0, 0.0]])
    with pytest.raises(DataError, match="floating-point.*int64"):
        p(torch.zeros(2, 2, dtype=torch.int64))
    with pytest.raises(ShapeError):
        p(torch.zeros(2, 3, dtype=torch.float64))


def test_nan_policy_rows_are_independent(tiny_fit):
    p = tiny_fit.policy
    x = torch.tensor([[float("nan"), 0.0], [0.3, 0.1]], dtype=torch.float64)
    v = p(x)
    assert not torch.isfinite(v[0]).any()
    torch.testing.assert_close(v[1], p(x[1:])[0], rtol=1e-12, atol=1e-12)


def test_far_states_keep_a_bounded_speed(tiny_fit):
    p = tiny_fit.policy
    assert p.max_speed is not None and p.max_speed > 0
    far = torch.tensor([[1e6, 0.0], [-1e3, 1e3], [30.0, -40.0]], dtype=torch.float64)
    speed = p(far).norm(dim=-1)
    assert (speed <= p.max_speed * (1 + 1e-9)).all() and (speed > 0).all()


def test_fit_config_and_workspace_types():
    d = tiny_demos()
    with pytest.raises(ConfigError, match="config: expected a FitConfig.*dict"):
        fit(d, config={"eps": 0.1})
    with pytest.raises(ConfigError, match="workspace"):
        fit(d, workspace="box")
    with pytest.raises(ConfigError, match="obstacles"):
        fit(d, obstacles=[[0, 0], [1, 0], [1, 1]])


def test_workspace_that_excludes_the_demonstrations_is_an_error():
    with pytest.raises(DataError, match="excludes .* of 41 points"):
        fit(tiny_demos(), workspace=torch.tensor([[0.0, 0.0], [0.1, 0.1]]), **LIGHT)


def test_tensor_workspace_is_accepted():
    ws = torch.tensor([[-0.5, -0.5], [1.5, 1.5]], dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(tiny_demos(), workspace=ws, **LIGHT)
    torch.testing.assert_close(r.policy.workspace.shape, (2, 2))


def test_obstacle_outside_the_workspace_is_dropped_with_a_warning():
    far = Obstacles([[[5.0, 5.0], [6.0, 5.0], [6.0, 6.0]]])
    with pytest.warns(ObstacleWarning, match="wholly outside"):
        r = fit(tiny_demos(), obstacles=far, **LIGHT)
    assert r.policy.obstacles is None or len(r.policy.obstacles) == 0


# ---- 3. resource guards --------------------------------------------------------------------


def test_grid_over_budget_is_refused_up_front():
    ws = Workspace([-1.0, -1.0], [1.0, 1.0])
    with budget(1e-4), pytest.raises(ConfigError, match=r"eps >= .*adaptive"):
        ws.grid(torch.zeros(2), 1e-3)  # 4e6 nodes
    with pytest.raises(ConfigError, match="memory budget"):
        fit(tiny_demos(), **{"grid.eps": 2e-3}, memory_budget=0.01, **LIGHT)


def test_budget_sources(monkeypatch):
    monkeypatch.setenv("LSDTORCH_MEMORY_BUDGET", "2.5")
    assert memory_budget() == 2.5e9
    with budget(0.5):
        assert memory_budget() == 0.5e9
    monkeypatch.setenv("LSDTORCH_MEMORY_BUDGET", "lots")
    with pytest.raises(ConfigError, match="LSDTORCH_MEMORY_BUDGET"):
        memory_budget()
    with pytest.raises(ConfigError, match="memory_budget"):
        FitConfig(memory_budget=-1.0)


def test_cell_split_over_budget_is_refused():
    from lsdtorch.check.cells import _check_split

    _check_split(10, 2, 0.1, 0)  # small: fine
    with budget(1e-3), pytest.raises(ConfigError, match="cell certificate's split"):
        _check_split(10**6, 5, 0.1, 2)


def test_feature_matrices_over_budget_are_refused():
    with pytest.raises(ConfigError, match="energy stage's features"):
        fit(tiny_demos(), **{"energy.centers": 60}, memory_budget=1e-3, **LIGHT)


def test_every_error_is_an_lsd_error():
    for cls in (ConfigError, DataError, ShapeError, OutputError):
        assert issubclass(cls, LSDError)


def test_work_budget_refuses_huge_grids_in_data_units(monkeypatch):
    monkeypatch.setenv("LSDTORCH_MAX_NODES", "1000")
    ws = Workspace([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ConfigError, match=r"work budget .*eps >= 0\.06"):
        ws.grid(torch.zeros(2), 1e-2, unit=1.0)  # 4e4 nodes; 1000 fit at eps ~ 0.063
    with pytest.raises(ConfigError, match=r"eps=0\.1,"):
        ws.grid(torch.zeros(2), 1e-2, unit=10.0)  # messages in the caller's units
    ws.grid(torch.zeros(2), 0.1)  # 441 nodes: fine
