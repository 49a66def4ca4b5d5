"""The job runner of the benchmarks (``lsdtorch._jobs.map_jobs``): local processes and Ray.

``lsdtorch bench`` and ``benchmarks/generalisation.py`` run their fits through it; the Ray
backend is checked against local processes on a local Ray instance (skipped, with the
reason, where ray is not installed: ``pip install "lsdtorch[ray]"``).  The several-method
rows and summaries of ``benchmarks/generalisation.py`` are checked on planted results.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from rows import row_numbers

from lsdtorch._jobs import BLAS_THREADS, map_jobs
from lsdtorch.bench import bench
from lsdtorch.cli import main
from lsdtorch.datasets import Demonstrations
from lsdtorch.exceptions import ConfigError, MissingDependencyError

ROOT = Path(__file__).resolve().parents[1]
SHAPES = ["Line", "Multi_Models_1"]
#: a small grid and a light verification: the code paths of the default (the refinement
#: included), little work
SMALL = {
    "energy.centers": 8,
    "controller.centers": 8,
    "verification.subdivision": 1,
    "verification.starts": 16,
}
SETUPS: list[int] = []


def _probe(x: int) -> tuple[int, int, int]:
    return x * x, torch.get_num_threads(), os.getpid()


def _blas_threads(x: int) -> dict[str, str | None]:
    return {k: os.environ.get(k) for k in BLAS_THREADS}


def _fail(x: int) -> int:
    if x == 2:
        raise ConfigError("planted failure of job 2")
    return x


def _setup() -> None:
    SETUPS.append(os.getpid())


def test_here_runs_in_order_with_its_threads_and_restores_them():
    before = torch.get_num_threads()
    SETUPS.clear()
    out = list(map_jobs(_probe, [1, 2, 3], threads=1, setup=_setup))
    assert [i for i, _ in out] == [0, 1, 2]
    assert [r[0] for _, r in out] == [1, 4, 9]
    assert {r[1] for _, r in out} == {1} and {r[2] for _, r in out} == {os.getpid()}
    assert SETUPS == [os.getpid()]  # once, before the first job
    assert torch.get_num_threads() == before


def test_processes_give_every_result_once():
    out = dict(map_jobs(_probe, list(range(5)), jobs=2, threads=1))
    assert sorted(out) == list(range(5))
    assert [out[i][0] for i in range(5)] == [0, 1, 4, 9, 16]
    assert {r[1] for r in out.values()} == {1}
    assert os.getpid() not in {r[2] for r in out.values()}  # spawned workers


def test_workers_get_the_jobs_thread_count_for_blas_and_the_caller_keeps_its_own():
    before = {k: os.environ.get(k) for k in BLAS_THREADS}
    out = dict(map_jobs(_blas_threads, [0, 1], jobs=2, threads=1))
    assert all(env == dict.fromkeys(BLAS_THREADS, "1") for env in out.values()), out
    assert {k: os.environ.get(k) for k in BLAS_THREADS} == before


def test_a_failing_job_ends_the_run_with_its_error():
    seen = []
    with pytest.raises(ConfigError, match="planted failure of job 2"):
        for _, r in map_jobs(_fail, [0, 1, 2, 3]):
            seen.append(r)
    assert seen == [0, 1]


def test_bad_arguments_are_named():
    with pytest.raises(ConfigError, match=r"backend: expected one of process, ray, got 'dask'"):
        list(map_jobs(_probe, [1], backend="dask"))
    with pytest.raises(ConfigError, match=r"jobs: expected a positive integer, got 0"):
        list(map_jobs(_probe, [1], jobs=0))
    with pytest.raises(ConfigError, match=r"threads: expected a positive integer, got 0"):
        list(map_jobs(_probe, [1], threads=0))
    with pytest.raises(ConfigError, match="backend: expected one of"):
        bench(["Line"], backend="threads", verbose=False)


def test_missing_ray_names_the_backend_and_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises
    with pytest.raises(MissingDependencyError, match=r"--backend ray") as info:
        list(map_jobs(_probe, [1], backend="ray"))
    assert 'pip install "lsdtorch[ray]"' in str(info.value) and info.value.extra == "ray"
    rc = main(["bench", "lasa", "--shapes", "Line", "--backend", "ray", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--backend ray" in err and 'pip install "lsdtorch[ray]"' in err


# -- benchmarks/generalisation.py: several methods in one run --------------------------------
def _generalisation():
    spec = importlib.util.spec_from_file_location(
        "generalisation", ROOT / "benchmarks" / "generalisation.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _planted(job: dict) -> dict:
    """A result for ``job`` whose values say which method, motion and fit it is."""
    base = {"lsd-iqp": 10.0, "seds": 100.0}[job["method"]] + {"Line": 0.0, "Angle": 1.0}[
        job["name"]
    ]
    task = job["task"]
    out = dict(verified=job["method"] == "lsd-iqp", seconds=1.0, verify_seconds=0.5, error=None)
    if task[0] == "clean":
        out.update(sea=base, path=base / 10)
    elif task[0] == "loo":
        out.update(
            sea_held_out=2 * base + task[1],
            path_held_out=base / 5,
            sea_in_sample=base,
            path_in_sample=base / 10,
            start_inside=task[1] == 1,
        )
    else:
        out["sea"] = base * (3.0 if task[2] is None else 1.2)
    return out


def test_generalisation_rows_and_summaries_per_method():
    g = _generalisation()
    overrides = {"lsd-iqp": {"refinement.iterations": 2}, "seds": {}}
    jobs = g.jobs_for(
        ["lsd-iqp", "seds"],
        ["Line", "Angle"],
        overrides,
        folds=2,
        levels=[2.0],
        smooths=[None, "auto"],
    )
    # per motion and method: the clean fit, 2 folds, 2 noisy fits; every method alike
    assert len(jobs) == 2 * 2 * 5
    assert {j["method"] for j in jobs[:5]} == {"lsd-iqp"} and jobs[0]["overrides"] == {
        "refinement.iterations": 2
    }
    assert [j["task"] for j in jobs[5:10]] == [j["task"] for j in jobs[:5]]
    results = {i: _planted(j) for i, j in enumerate(jobs)}
    rows = g.assemble(jobs, results)
    assert list(rows) == ["lsd-iqp", "seds"]
    line = rows["seds"][0]
    assert line["shape"] == "Line" and line["complete"]
    assert line["sea_clean"] == 100.0 and line["sea_held_out"] == 200.5  # folds 0 and 1
    assert line["sea_noise_2"] == 300.0 and line["sea_noise_2_auto"] == 120.0
    assert [f["held_out"] for f in line["loo"]] == [0, 1]
    s = g.summary(rows["lsd-iqp"])
    torch.testing.assert_close(s["sea_clean"], 10.5, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s["sea_held_out_ratio"], 21.5 / 10.5, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s["noise_ratio_2_auto"], 1.2, rtol=1e-12, atol=0.0)
    assert s["n_noise_within_1.5_2_auto"] == [2, 2] and s["n_noise_within_1.5_2"] == [0, 2]
    assert s["verified"] == {"clean": [2, 2], "held_out": [4, 4], "noisy": [4, 4]}
    assert g.summary(rows["seds"])["verified"]["held_out"] == [0, 4]
    assert s["learning_seconds"] == 2.0 and s["all_fits_seconds"] == 2 * 5 * 1.5
    # held out by where the start lies: fold 1 planted inside (21, 23), fold 0 outside (20, 22)
    assert [f["start_inside"] for f in line["loo"]] == [False, True]
    assert (s["n_folds_inside"], s["n_folds_outside"]) == (2, 2)
    torch.testing.assert_close(s["sea_held_out_inside"], 22.0, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s["sea_held_out_outside"], 21.0, rtol=1e-12, atol=0.0)
    # a partial run: only the finished fits, the row marked incomplete
    partial = g.assemble(jobs, {i: results[i] for i in range(3)})
    assert list(partial) == ["lsd-iqp"] and not partial["lsd-iqp"][0]["complete"]
    doc = {"results": {m: {"rows": r, "summary": g.summary(r)} for m, r in rows.items()}}
    table = g.markdown(doc)
    assert "| lsd-iqp | 2 | 10.5 |" in table and "| seds | 2 | 100.5 |" in table
    assert "2/2 / 4/4 / 4/4" in table
    assert "inside the hull of the other starts 22.0 (2 folds), outside 21.0 (2 folds)" in table
    side = g.compare_table(doc, ["sea_held_out", "sea_noise_2_auto"])
    assert "| Line | 20.5 | 200.5 | 12.0 | 120.0 |" in side and "| Angle | 22.5 |" in side


def test_a_held_out_start_is_inside_the_hull_of_the_other_starts_or_not():
    """:func:`start_inside` on planted starts (goal-relative): the centre of a square of
    starts is inside, a corner held out is outside, a point on an edge inside; in 3-D
    the centroid of three starts is inside, a start off their plane outside."""
    g = _generalisation()
    t = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)[:, None]

    def demos(starts):
        return Demonstrations(
            [torch.tensor(s, dtype=torch.float64) * (1 - t) for s in starts], dt=0.1
        )

    square = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0], [2.0, 2.0], [2.0, 1.0]]
    got = [g.start_inside(demos(square), k) for k in range(6)]
    assert got == [False, False, False, False, True, True]
    plane = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]
    centroid, above = [2 / 3, 2 / 3, 0.0], [2 / 3, 2 / 3, 0.3]
    assert g.start_inside(demos(plane + [centroid]), 3)
    assert not g.start_inside(demos(plane + [above]), 3)


def test_generalisation_reads_the_single_method_format():
    g = _generalisation()
    row = dict(shape="Line", sea_clean=20.0, sea_held_out=30.0, sea_in_sample=15.0)
    row.update(path_held_out=2.0, path_in_sample=1.0, sea_noise_2_auto=24.0, verified=True)
    row["loo"] = [dict(held_out=0, verified=True, seconds=1.0, verify_seconds=1.0)]
    old = {"method": "seds", "config": {"max_iter": 5}, "rows": [row]}
    new = g.normalise(json.loads(json.dumps(old)))
    assert new["methods"] == ["seds"] and new["config"] == {"seds": {"max_iter": 5}}
    assert new["results"]["seds"]["summary"]["sea_held_out_ratio"] == 2.0
    assert "| seds | 1 | 20.0 | 30.0 / 15.0 (2.00×)" in g.markdown(old)


def test_generalisation_set_targets_one_method():
    g = _generalisation()
    out = g.parse_overrides(
        ["verification.starts=16", "lsd-iqp:refinement.iterations=2"], ["lsd-iqp", "unconstrained"]
    )
    assert out == {
        "lsd-iqp": {"verification.starts": 16, "refinement.iterations": 2},
        "unconstrained": {"verification.starts": 16},
    }
    with pytest.raises(SystemExit, match="for seds"):
        g.parse_overrides(["verification.starts=16"], ["lsd-iqp", "seds"])
    with pytest.raises(SystemExit, match="not one of --methods"):
        g.parse_overrides(["clf-dm:max_iter=3"], ["lsd-iqp"])


# -- Ray ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip(
        "ray", reason='ray is not installed (the optional extra: pip install "lsdtorch[ray]")'
    )
    # normal priority (Ray's workers are niced to 15: starved on a busy machine)
    ray.init(
        num_cpus=1,
        include_dashboard=False,
        log_to_driver=False,
        _system_config={"worker_niceness": 0},
    )
    yield ray
    ray.shutdown()


def test_ray_gives_the_results_of_local_processes(local_ray):
    kw = dict(overrides=SMALL, latency=False, dtw=False, verbose=False, threads=1)
    on_ray = bench(SHAPES, backend="ray", jobs=2, **kw)
    local = bench(SHAPES, backend="process", jobs=2, **kw)
    assert on_ray.settings["backend"] == "ray" and local.settings["backend"] == "process"
    assert [r.shape for r in on_ray.rows] == SHAPES
    assert all(r.error is None and r.verified for r in on_ray.rows)
    for a, b in zip(on_ray.rows, local.rows, strict=True):
        assert row_numbers(asdict(a)) == row_numbers(
            asdict(b)
        )  # the same fits, bit for bit; only times differ
        assert math.isfinite(a.sea_mm2) and a.train_seconds > 0
    assert local_ray.is_initialized()  # a caller's Ray is used, not shut down
    env = dict(map_jobs(os.getenv, ["OMP_NUM_THREADS"], backend="ray", jobs=1, threads=1))
    assert env[0] == "1"  # Ray's, from the task's CPUs: BLAS as torch, one thread


def test_ray_runs_the_generalisation_jobs_as_processes_do(local_ray):
    g = _generalisation()
    # one held-out fold: the fit, its held-out and in-sample scores
    jobs = g.jobs_for(["lsd-iqp"], ["Line"], {"lsd-iqp": SMALL}, folds=1, levels=[], smooths=[])
    jobs = [j for j in jobs if j["task"] == ["loo", 0]]
    on_ray = dict(map_jobs(g.run_job, jobs, backend="ray", jobs=2, threads=1))
    here = dict(map_jobs(g.run_job, jobs, threads=1))
    strip = {"seconds", "verify_seconds"}
    for i in range(len(jobs)):
        assert {k: v for k, v in on_ray[i].items() if k not in strip} == {
            k: v for k, v in here[i].items() if k not in strip
        }
    assert on_ray[0]["error"] is None and on_ray[0]["verified"]
    assert on_ray[0]["sea_held_out"] > 0 and on_ray[0]["path_in_sample"] > 0
