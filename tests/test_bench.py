"""Tests of the LASA benchmark (``lsdtorch.bench`` and ``lsdtorch bench``).

Kept fast: two short motions, a lighter verification (fewer rollout starts, a coarser
check grid) and a short SEDS fit.  The full benchmark and its timings live in
``benchmarks/`` and docs/benchmarks.md; SEDS's own correctness (its quadratic Lyapunov
condition at the learned parameters) is tested in tests/test_seds.py.
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from rows import row_numbers

from lsdtorch.bench import METHODS, BenchResult, bench, bench_shape, per_shape_fields
from lsdtorch.cli import main
from lsdtorch.exceptions import ConfigError

SHAPES = ["Line", "Multi_Models_1"]
LIGHT = ["--set", "verification.starts=16", "--set", "verification.subdivision=2"]
LIGHT_OVERRIDES = {"verification.starts": 16, "verification.subdivision": 2}
SEDS_LIGHT = {"max_iter": 20, "subsample": 20}
CLFDM_LIGHT = {"max_iter": 30, "restarts": 1, "energy_subsample": 20, "n_asymmetric": 1}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    js, policies = d / "results.json", d / "policies"
    argv = [
        "bench",
        "lasa",
        "--shapes",
        ",".join(SHAPES),
        "--json",
        str(js),
        "--save-dir",
        str(policies),
        "--quiet",
        *LIGHT,
    ]
    rc = main(argv)
    return rc, json.loads(js.read_text()), policies


def test_cli_json_has_every_field(cli_run, capsys):
    rc, data, _ = cli_run
    assert rc == 0
    assert data["method"] == "lsd-iqp" and data["benchmark"] == "lasa" and data["complete"]
    assert [r["shape"] for r in data["shapes"]] == SHAPES
    for row in data["shapes"]:
        assert set(per_shape_fields()) <= set(row)
        assert row["error"] is None
        assert 0 < row["sea_mm2"] < 200, row  # these two motions are easy (tens of mm^2)
        assert 0 < row["dtwd"] and 0 < row["vrmse"] < 50
        assert 0 < row["train_seconds"] < 120
        assert row["energy_iterations"] >= 1 and row["controller_iterations"] >= 1
        assert row["verified"] is True, row["failures"]
        assert len(row["sea_per_demo"]) == 7
        assert row["latency_ms_100k"] > 0
        stage_sum = (
            row["energy_qp_seconds"] + row["energy_search_seconds"] + row["energy_feature_seconds"]
        )
        assert stage_sum <= row["energy_total_seconds"] * (1 + 1e-6) + 1e-3
    means = data["means"]
    assert means["n_shapes"] == 2 and means["n_verified"] == 2
    assert math.isclose(means["sea_mm2"], sum(r["sea_mm2"] for r in data["shapes"]) / 2)
    assert math.isclose(
        data["total_train_seconds"], sum(r["train_seconds"] for r in data["shapes"])
    )
    assert data["all_verified"] is True
    assert data["command"].startswith("lsdtorch bench lasa --method lsd-iqp")
    assert data["machine"]["cpu_count"] >= 1 and data["machine"]["torch"] == torch.__version__


def test_cli_saves_policies_following_the_contract(cli_run):
    _, _, policies = cli_run
    for name in SHAPES:
        policy = torch.load(policies / f"{name}.pt", weights_only=False)
        x = torch.zeros(4, 2, dtype=torch.float64)
        assert policy(x).shape == (4, 2)
        assert policy.energy(x).shape == (4,)
        assert policy.goal.shape == (2,) and policy.workspace.shape == (2, 2)


def test_deterministic_for_fixed_seed(cli_run):
    _, data, _ = cli_run
    again = bench(["Line"], overrides=LIGHT_OVERRIDES, latency=False, verbose=False)
    assert row_numbers(again.to_dict()["shapes"][0]) == row_numbers(data["shapes"][0])


def test_refined_row_carries_the_refinement(capsys):
    """A refined bench row: its SEA is the refinement's kept one, with the loss history
    and the full-resolution checks in its extras."""
    row = bench_shape(
        "Multi_Models_1",
        overrides={**LIGHT_OVERRIDES, "refinement.iterations": 2, "refinement.folds": 0},
        latency=False,
        dtw=False,
    )
    ref = row.extra["refine"]
    assert row.error is None and row.verified
    assert ref["iterations"] == 2 and len(ref["loss_history_mm2"]) == 2
    assert 1 <= len(ref["sea_checked_mm2"]) <= 3 and ref["accepted"] <= 2
    kept = ref["sea_refined_mm2"] if ref["kept"] else ref["sea_plain_mm2"]
    torch.testing.assert_close(row.sea_mm2, kept, rtol=1e-9, atol=0.0)


@pytest.mark.parametrize(
    ("method", "overrides"),
    [
        ("unconstrained", {"verification.starts": 0, "verification.subdivision": 2}),
        ("seds", SEDS_LIGHT),
        ("clf-dm", CLFDM_LIGHT),
    ],
)
def test_baselines_run_through_the_same_scoring(method, overrides):
    result = bench(["Line"], method, overrides=overrides, latency=False, dtw=False, verbose=False)
    assert isinstance(result, BenchResult)
    row = result.rows[0]
    assert row.error is None
    assert 0 < row.sea_mm2 < 1e4 and row.vrmse > 0 and row.dtwd is None
    assert row.train_seconds > 0
    if method == "seds":
        # no IQP; verified is its quadratic Lyapunov condition (tested in tests/test_seds.py)
        assert row.energy_iterations == 0 and row.controller_iterations == 0
        assert row.verified is True and row.extra["max_symmetric_eigenvalue"] < 0
    elif method == "clf-dm":
        # no IQP; verified is its certificate (tested in tests/test_clfdm.py)
        assert row.energy_iterations == 0 and row.controller_iterations == 0
        assert row.verified is True and row.extra["wsaqf_min_eigenvalue"] > 0
        assert row.extra["clfdm_energy_iterations"] > 0
    else:
        assert row.energy_iterations == 1 and row.energy_constraints == 0
        assert row.controller_constraints == 0
    assert "table" in dir(result) and "Line" in result.table()


def test_seds_is_deterministic_and_the_policy_is_saved(tmp_path):
    a = bench_shape(
        "Line", "seds", overrides=SEDS_LIGHT, latency=False, dtw=False, save_dir=tmp_path
    )
    b = bench_shape("Line", "seds", overrides=SEDS_LIGHT, latency=False, dtw=False)
    assert a.sea_mm2 == b.sea_mm2 and a.vrmse == b.vrmse
    model = torch.load(tmp_path / "Line.pt", weights_only=False)
    assert model.max_symmetric_eigenvalue() < 0


def test_unknown_shape_lists_the_valid_names(capsys):
    assert main(["bench", "lasa", "--shapes", "Line,Nope", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Nope" in err and "Angle" in err and "Multi_Models_1" in err
    with pytest.raises(ConfigError, match="unknown LASA motion"):
        bench(["Circle"], verbose=False)


def test_bad_method_and_options():
    with pytest.raises(
        ConfigError, match="method: expected one of lsd-iqp, unconstrained, seds, clf-dm"
    ):
        bench(["Line"], "fsm-ds", verbose=False)
    assert METHODS == ("lsd-iqp", "unconstrained", "seds", "clf-dm")
    with pytest.raises(ConfigError, match="jobs: expected a positive integer"):
        bench(["Line"], jobs=0, verbose=False)
    with pytest.raises(ConfigError, match="unknown FitConfig setting 'nope'"):
        bench_shape("Line", overrides={"nope": 1})
    with pytest.raises(ConfigError, match="unknown SEDS options"):
        bench_shape("Line", "seds", overrides={"grid.eps": 1.0})
    with pytest.raises(ConfigError, match="unknown CLF-DM options"):
        bench_shape("Line", "clf-dm", overrides={"subsample": 2})
    with pytest.raises(ConfigError, match="stability"):
        bench_shape("Line", "unconstrained", overrides={"stability": True})
