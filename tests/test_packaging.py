"""Packaging: a lean core, optional dependencies imported lazily with errors that name the
extra, and every data file the package reads declared as package data.

The clean-venv install itself (wheel -> fresh venv -> ``lsdtorch train``) is
``tools/check_install.sh`` (``make install-check``); it takes minutes, so it runs as its
own CI step rather than here.
"""

from __future__ import annotations

import fnmatch
import subprocess
import sys
from pathlib import Path

import pytest

from lsdtorch import MissingDependencyError
from lsdtorch._optional import EXTRAS

tomllib = pytest.importorskip("tomllib", reason="tomllib is Python >= 3.11")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def _name(requirement: str) -> str:
    """Distribution name of a requirement string (``"torch>=2.1,<3"`` -> ``"torch"``)."""
    for sep in "[<>=!~; ":
        requirement = requirement.split(sep, 1)[0]
    return requirement.lower()


OPTIONAL = {_name(dist) for dist, _ in EXTRAS.values()}


# -- pyproject ---------------------------------------------------------------------------------
def test_core_dependencies_are_lean():
    core = {_name(r) for r in PYPROJECT["project"]["dependencies"]}
    # numba: the refinement's compiled rollouts (lsdtorch.models.fused), part of the core fit
    assert core == {"torch", "numpy", "scipy", "qpsolvers", "piqp", "tqdm", "safetensors", "numba"}
    assert not core & OPTIONAL


def test_every_optional_import_has_its_extra():
    extras = PYPROJECT["project"]["optional-dependencies"]
    for module, (dist, extra) in EXTRAS.items():
        assert extra in extras, f"{module}: extra {extra!r} missing from pyproject.toml"
        assert _name(dist) in {_name(r) for r in extras[extra]}, (module, extra)
    everything = " ".join(extras["all"])
    for extra in ("lasa", "plots", "robot", "sim", "bench"):
        assert extra in everything, f"'all' does not include {extra!r}"


def test_licence_and_urls():
    project = PYPROJECT["project"]
    assert project["license"] == "BSD-3-Clause"  # an SPDX expression, not a table
    assert project["license-files"] == ["LICENSE"]
    assert set(project["urls"]) >= {"Homepage", "Documentation", "Source", "Issues"}
    assert any(r.startswith("setuptools>=77") for r in PYPROJECT["build-system"]["requires"])


def test_every_data_file_is_package_data():
    """Each non-Python file under lsdtorch/ matches a package-data pattern of its package."""
    patterns = PYPROJECT["tool"]["setuptools"]["package-data"]
    pkg_root = ROOT / "lsdtorch"
    data = [
        p
        for p in pkg_root.rglob("*")
        if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
    ]
    assert {p.name for p in data} >= {"panda.urdf", "pick_place_demos.npz", "py.typed"}
    for path in data:
        rel = path.relative_to(ROOT)
        covered = False
        for package, globs in patterns.items():
            base = ROOT.joinpath(*package.split("."))
            if base in path.parents:
                inner = path.relative_to(base).as_posix()
                covered |= any(fnmatch.fnmatch(inner, g) for g in globs)
        assert covered, f"{rel} is read by the package but not listed in package-data"


# -- lazy imports ------------------------------------------------------------------------------
def test_import_leaves_the_heavy_core_dependencies_to_their_first_use():
    """``import lsdtorch`` loads neither numba (the kernels), qpsolvers and PIQP (the first
    QP) nor scipy (the fit's nearest-point tree): an import close to torch's own."""
    code = (
        "import sys\n"
        "import lsdtorch\n"
        "heavy = ('numba', 'llvmlite', 'qpsolvers', 'piqp', 'scipy')\n"
        "print(sorted({m.split('.')[0] for m in sys.modules if m.split('.')[0] in heavy}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_import_pulls_in_no_optional_dependency():
    code = (
        "import sys\n"
        "import lsdtorch, lsdtorch.check, lsdtorch.learn, lsdtorch.models, lsdtorch.obstacles\n"
        "import lsdtorch.robot, lsdtorch.sim, lsdtorch.plotting, lsdtorch.cli, lsdtorch.bench\n"
        "import lsdtorch.baselines, lsdtorch.experiments.pick_place\n"
        f"tops = {sorted(EXTRAS)!r}\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in tops))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_missing_matplotlib_names_plots(monkeypatch):
    from lsdtorch import plotting

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` raises
    with pytest.raises(MissingDependencyError, match=r'pip install "lsdtorch\[plots\]"') as info:
        plotting._plt()
    assert info.value.extra == "plots"
    assert isinstance(info.value, ImportError)


def test_missing_pytorch_kinematics_names_robot(monkeypatch):
    from lsdtorch.robot import load_panda

    monkeypatch.setitem(sys.modules, "pytorch_kinematics", None)
    with pytest.raises(MissingDependencyError, match=r'pip install "lsdtorch\[robot\]"'):
        load_panda()


def test_missing_lasa_names_lasa(monkeypatch):
    import importlib.util

    from lsdtorch import load_lasa
    from lsdtorch.datasets import _lasa

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, package=None: None)
    _lasa._data_dir.cache_clear()
    try:
        with pytest.raises(MissingDependencyError, match=r'pip install "lsdtorch\[lasa\]"'):
            load_lasa("Angle")
    finally:
        _lasa._data_dir.cache_clear()


def test_cli_plot_without_matplotlib_fails_before_the_fit(monkeypatch, tmp_path, capsys):
    from lsdtorch import cli

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "a.pt"
    code = cli.main(["train", "no-such-file.npz", "--out", str(out), "--plot", "a.png"])
    assert code == 2
    err = capsys.readouterr().err
    assert 'pip install "lsdtorch[plots]"' in err
    assert "no-such-file" not in err  # failed before reading the demonstrations
    assert not out.exists()


def test_a_broken_dependency_is_not_reported_as_missing(monkeypatch, tmp_path):
    """An ImportError from inside an installed optional package is re-raised unchanged."""
    from lsdtorch import _optional

    (tmp_path / "fakeextra").mkdir()
    (tmp_path / "fakeextra" / "__init__.py").write_text("import not_there_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(_optional.EXTRAS, "fakeextra", ("fakeextra", "fake"))
    with pytest.raises(ImportError, match="not_there_xyz") as info:
        _optional.require("fakeextra", "test")
    assert not isinstance(info.value, MissingDependencyError)
    monkeypatch.setitem(sys.modules, "fakeextra", None)
    with pytest.raises(MissingDependencyError, match=r"lsdtorch\[fake\]"):
        _optional.require("fakeextra", "test")
