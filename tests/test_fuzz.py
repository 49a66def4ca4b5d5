"""Property-based fuzzing (hypothesis) of every entry a user feeds (issue 14).

The property: an :class:`~lsdtorch.LSDError` subclass or a (verified or unverified) result,
never another exception, and no input file changed.  Issue 29 adds checkpoints: edited
config JSON and flipped or cut safetensors bytes end in a module or a ``CheckpointError``.  Small examples, tiny demonstrations.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import lsdtorch  # noqa: E402
from lsdtorch import Demonstrations, FitConfig, FitResult, LSDError, fit, load_npz  # noqa: E402
from lsdtorch.checkpoint import read_config  # noqa: E402
from lsdtorch.cli import main  # noqa: E402

FAST = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

ODD_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -1.0, 1e-300, 1e300, 0.5]),
)
ODD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 10**7),
    ODD_FLOATS,
    st.text(max_size=6),
    st.sampled_from(["false", "auto", "grid", "full", [1, 2], {"a": 1}]),
)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tiny_positions(n_steps: int = 40) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n_steps)
    return np.stack([np.cos(1.5 * t) * (1 - t), np.sin(1.5 * t) * (1 - t)], -1)[None]


@pytest.fixture(scope="module")
def tiny_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit(
            Demonstrations(_tiny_positions(), dt=0.025),
            verbose=False,
            **{"verification.starts": 0, "verification.subdivision": 1},
        )


@FAST
@given(
    arr=hnp.arrays(
        dtype=st.sampled_from([np.float64, np.float32, np.int64, np.bool_]),
        shape=hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=5),
        elements=None,
    ),
    dt=st.one_of(st.none(), ODD_FLOATS, st.just("0.1"), st.lists(ODD_FLOATS, max_size=3)),
    shift=st.booleans(),
)
def test_demonstration_arrays(arr, dt, shift):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            d = Demonstrations(arr, dt=dt, shift_to_goal=shift)
        except LSDError:
            return
    assert d.n >= 1 and all(torch.isfinite(p).all() for p in d.positions)


@FAST
@given(fields=st.dictionaries(st.sampled_from(sorted(FitConfig.__dataclass_fields__)), ODD_VALUES))
def test_configs(fields):
    try:
        c = FitConfig(**fields)
    except LSDError:
        return
    for k in ("verbose", "stability"):
        assert isinstance(getattr(c, k), bool)


@settings(max_examples=6, deadline=None, derandomize=True)
@given(
    fields=st.fixed_dictionaries(
        {},
        optional={
            "grid.eps": st.sampled_from([1e-5, 0.02, 0.1, 0.5, 2.0]),
            "grid.padding": st.sampled_from([0.0, 0.2, 3.0]),
            "stability": st.booleans(),
            "energy.centers": st.sampled_from([2, 5, 14]),
            "memory_budget": st.sampled_from([0.05, 1.0]),
        },
    )
)
def test_fits_end_in_a_result_or_a_clear_error(fields):
    demos = Demonstrations(_tiny_positions(), dt=0.025)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            r = fit(
                demos,
                verbose=False,
                **{"verification.starts": 0, "verification.subdivision": 1},
                **fields,
            )
        except LSDError:
            return
    assert isinstance(r, FitResult) and isinstance(r.verified, bool)


def _valid_npz_bytes(tmp: Path) -> bytes:
    path = tmp / "valid.npz"
    np.savez(path, positions=_tiny_positions(12), dt=0.1)
    return path.read_bytes()


@FAST
@given(
    cut=st.one_of(st.none(), st.integers(0, 2000)),
    flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=6),
)
def test_npz_bytes(tmp_path, cut, flips):
    raw = bytearray(_valid_npz_bytes(tmp_path))
    for at, b in flips:
        raw[at % len(raw)] = b
    data = bytes(raw if cut is None else raw[:cut])
    path = tmp_path / "fuzz.npz"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load_npz(path)
        except LSDError:
            pass
    assert path.read_bytes() == data


KEYS = ["positions", "velocities", "times", "dt", "goal", "positions_0", "times_0", "other"]


@FAST
@given(
    arrays=st.dictionaries(
        st.sampled_from(KEYS),
        hnp.arrays(
            dtype=st.sampled_from([np.float64, np.int32, np.bool_, np.dtype("U2")]),
            shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4),
        ),
        max_size=4,
    )
)
def test_npz_layouts(tmp_path, arrays):
    path = tmp_path / "layout.npz"
    np.savez(path, **arrays)
    before = _digest(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load_npz(path)
        except LSDError:
            pass
    assert _digest(path) == before


@FAST
@given(
    x=st.one_of(
        hnp.arrays(
            dtype=st.sampled_from([np.float64, np.float32, np.int64]),
            shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
        ).map(torch.from_numpy),
        st.lists(ODD_FLOATS, max_size=3),
        st.none(),
    )
)
def test_policy_inputs(tiny_fit, x):
    try:
        v = tiny_fit.policy(x)
    except LSDError:
        return
    assert v.shape == x.shape


@pytest.fixture
def cli_files(tmp_path):
    npz = tmp_path / "demos.npz"
    np.savez(npz, positions=_tiny_positions(), dt=0.025)
    obstacles = tmp_path / "obs.json"
    obstacles.write_text('{"polygons": [[[0.4, 0.6], [0.5, 0.6], [0.5, 0.7]]]}')
    existing = tmp_path / "existing.json"
    existing.write_text("keep")
    (tmp_path / "adir").mkdir()
    return tmp_path, npz, obstacles, existing


@FAST
@given(data=st.data())
def test_cli_arguments(cli_files, tiny_fit, monkeypatch, data):
    import lsdtorch.learn

    tmp, npz, obstacles, existing = cli_files
    monkeypatch.setattr(lsdtorch.learn, "fit", _fake(tiny_fit))
    paths = [
        str(tmp / "new.pt"),
        str(tmp / "new.json"),
        str(tmp / "fig.png"),
        str(tmp / "sub" / "x.json"),
        str(npz),
        str(obstacles),
        str(existing),
        str(tmp / "adir"),
        "/proc/nope.json",
        str(tmp / "fig.xyz"),
    ]
    demos = data.draw(st.sampled_from([str(npz), "lasa:Nope", str(tmp / "missing.npz"), "a.txt"]))
    argv = ["train", demos, "--out", data.draw(st.sampled_from(paths)), "--quiet", "--no-dtw"]
    for flag in ("--json", "--plot", "--obstacles"):
        if data.draw(st.booleans()):
            argv += [flag, data.draw(st.sampled_from(paths))]
    items = st.sampled_from(
        [
            "stability=False",
            "stability=maybe",
            "grid.eps=0.1",
            "grid.eps=x",
            "max_iter=2.5",
            "nope=1",
            "x",
        ]
    )
    for item in data.draw(st.lists(items, max_size=2)):
        argv += ["--set", item]
    if data.draw(st.booleans()):
        argv.append("--overwrite")
    inputs = {p: _digest(p) for p in (npz, obstacles)}
    keep = existing.read_text()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(argv)
    assert rc in (0, 2, 3), argv
    assert {p: _digest(p) for p in inputs} == inputs, argv  # no input changed
    if "--overwrite" not in argv:
        assert existing.read_text() == keep, argv
    for p in tmp.rglob("*"):
        assert not p.name.startswith(".") or p.suffix not in (".pt", ".json", ".png"), p


def _fake(result):
    def fake(demos, obstacles=None, **overrides):
        FitConfig(**overrides)
        return result

    return fake


@FAST
@given(
    which=st.sampled_from(["policy", "npz", "missing"]),
    resolution=st.integers(-1, 1),
    starts=st.sampled_from([-1, 0, 4]),
    samples=st.sampled_from([0, 10, 1000]),
    search=st.sampled_from([None, "grid", "adaptive"]),
)
def test_cli_verify_arguments(tmp_path, tiny_fit, which, resolution, starts, samples, search):
    path = tmp_path / "p.pt"
    torch.save(tiny_fit.policy, path)
    npz = tmp_path / "d.npz"
    np.savez(npz, positions=_tiny_positions(), dt=0.025)
    target = {"policy": path, "npz": npz, "missing": tmp_path / "none.pt"}[which]
    argv = ["verify", str(target), "--resolution", str(resolution), "--starts", str(starts)]
    argv += ["--samples", str(samples)] + (["--search", search] if search else [])
    before = {p: _digest(p) for p in (path, npz)}
    assert main(argv) in (0, 2, 3), argv
    assert {p: _digest(p) for p in before} == before


# ---- checkpoints (issue 29): a config's JSON and a safetensors file's bytes -------------------
JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(max_size=8),
        st.sampled_from(["forward", "torch.nn.modules.linear:Identity", "frame", "float64"]),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(
            st.sampled_from(["__tuple__", "__float__", "__dict__", "__dtype__", "ref", "class"]),
            inner,
            max_size=2,
        ),
    ),
    max_leaves=6,
)


def _paths(node, at=()):
    """Every place in a JSON tree: key paths to its dicts' values and its lists' items."""
    yield at
    items = (
        node.items()
        if isinstance(node, dict)
        else enumerate(node)
        if isinstance(node, list)
        else ()
    )
    for k, v in items:
        yield from _paths(v, (*at, k))


@pytest.fixture(scope="module")
def saved_config(tiny_fit, tmp_path_factory):
    import json

    path = tmp_path_factory.mktemp("ckpt") / "good.lsd"
    lsdtorch.save(tiny_fit.policy, path, format="torch")
    blob = torch.load(path, weights_only=True)
    config = json.loads(blob["lsdtorch_config"])
    return config, blob["tensors"], [p for p in _paths(config) if p]


@FAST
@given(data=st.data())
def test_checkpoint_configs(saved_config, tmp_path, data):
    import copy
    import json

    config, tensors, paths = saved_config
    config = copy.deepcopy(config)
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.sampled_from(paths))
        node = config
        try:
            for k in at[:-1]:
                node = node[k]
            node[at[-1]] = data.draw(JSON_VALUES)
        except (KeyError, IndexError, TypeError):  # an earlier edit replaced the way there
            continue
    path = tmp_path / "fuzz.lsd"
    torch.save({"lsdtorch_config": json.dumps(config), "tensors": tensors}, path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for reader in (lsdtorch.load, read_config):
            try:
                reader(path)
            except LSDError:
                pass


@pytest.fixture(scope="module")
def safetensors_bytes(tiny_fit, tmp_path_factory):
    pytest.importorskip("safetensors")
    path = tmp_path_factory.mktemp("st") / "good.safetensors"
    lsdtorch.save(tiny_fit.policy, path, format="safetensors")
    return path.read_bytes()


@FAST
@given(
    cut=st.one_of(st.none(), st.integers(0, 30_000)),
    flips=st.lists(st.tuples(st.integers(0, 30_000), st.integers(0, 255)), max_size=6),
)
def test_safetensors_bytes(safetensors_bytes, tmp_path, cut, flips):
    raw = bytearray(safetensors_bytes)
    for at, b in flips:
        raw[at % len(raw)] = b
    data = bytes(raw if cut is None else raw[:cut])
    path = tmp_path / "fuzz.safetensors"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for reader in (lsdtorch.load, read_config):
            try:
                reader(path)
            except LSDError:
                pass
    assert path.read_bytes() == data
