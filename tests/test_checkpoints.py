"""Safe checkpoints: lsdtorch.save / lsdtorch.load, plain torch.load, refused pickles."""

import copy
import io
import pathlib
import pickle
import warnings
import zipfile

import pytest
import torch
from conftest import fitted
from problems import random_rbf
from torch import nn

import lsdtorch
from lsdtorch import CheckpointError, ConfigError, Controller, Energy, StablePolicy, stabilize
from lsdtorch.checkpoint import build, read_config
from lsdtorch.cli import EXIT_USAGE, main
from lsdtorch.obstacles import ObstacleBarrier, Obstacles
from lsdtorch.robot import PANDA_HOME, DependentModel, JointSpacePolicy, load_panda

# -- the kinds of saved objects --------------------------------------------------------------


def _energy(n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.cat([torch.ones(1), 0.3 * torch.randn(5, generator=g)]).double()
    return Energy(random_rbf(n=n, k=5, seed=seed), w)


def _controller(V, seed=1):
    c = Controller(random_rbf(n=V.n, k=4, seed=seed), V)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        c.weights.copy_(torch.randn(c.n_vars, generator=g, dtype=torch.float64))
    return c


def plain_policy():
    V = _energy()
    return StablePolicy(
        V, _controller(V), goal=[1.0, -1.0], workspace=[[-3.0, -4.0], [4.0, 3.0]], sigma=0.5,
        max_speed=3.0, rate=0.5, dt=0.05, escape_speed=0.7,
    )  # fmt: skip


def barrier_policy():
    V = _energy()
    barrier = ObstacleBarrier(
        Obstacles([[[1.5, 1.5], [2.5, 1.5], [2.5, 2.5], [1.5, 2.5]]], units="mm"),
        max_step=0.05,
        rate=3.0,
        clearance=0.01,
    )
    return StablePolicy(
        V, _controller(V), goal=[0.0, 0.0], workspace=[[-3.0, -3.0], [3.0, 3.0]], sigma=0.5,
        barrier=barrier,
    )  # fmt: skip


def mlp():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(2, 16), nn.Tanh(), nn.Linear(16, 2)).double()


def stabilized_policy():
    return stabilize(mlp(), plain_policy(), max_speed=2.0)


class MyNet(nn.Module):
    """A base network of the user's own (a class outside lsdtorch and torch.nn)."""

    def __init__(self, gain=1.5):
        super().__init__()
        self.gain = gain
        self.lin = nn.Linear(2, 2).double()

    def forward(self, x):
        return self.gain * torch.tanh(self.lin(x))


def _dependent(n, m, inputs, seed):
    h = DependentModel(n, m, 6, width=0.3, inputs=inputs)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for t in (h.centers, h.weights):
            t.copy_(0.1 * torch.randn(t.shape, generator=g, dtype=torch.float64))
    return h


def joint_policy(robot=None):
    """A planar task policy on the Panda, height and yaw from dependent models (eq. 20)."""
    V = _energy(seed=3)
    task = StablePolicy(
        V, _controller(V, seed=4), goal=[0.45, 0.05], workspace=[[0.2, -0.3], [0.7, 0.3]],
        sigma=0.5, max_speed=0.3,
    )  # fmt: skip
    return JointSpacePolicy(
        task,
        robot or load_panda(),
        position_dims=(0, 1),
        position_model=_dependent(2, 1, "offset", 5),
        yaw_model=_dependent(2, 2, "absolute", 6),
        damping=0.07,
        gain_yaw=1.5,
    )


def pick_place_policies():
    robot = load_panda()
    return {"pick": joint_policy(robot), "place": joint_policy(robot)}


def _states(kind, n=64):
    g = torch.Generator().manual_seed(7)
    if kind == "joint":
        q0 = torch.tensor(PANDA_HOME, dtype=torch.float64)
        return q0 + 0.2 * torch.randn(n, 7, generator=g, dtype=torch.float64)
    x = 6 * torch.rand(n, 2, generator=g, dtype=torch.float64) - 3
    if kind == "barrier":  # outside the obstacle
        x = x[~((x > 1.4) & (x < 2.6)).all(-1)]
    return x


KINDS = {
    "plain": (plain_policy, "plain"),
    "barrier": (barrier_policy, "barrier"),
    "stabilized": (stabilized_policy, "plain"),
    "joint": (joint_policy, "joint"),
}


def _outputs(obj, x):
    if isinstance(obj, dict):
        return torch.stack([m(x) for m in obj.values()])
    return obj(x)


def _same(a, b, x):
    torch.testing.assert_close(_outputs(a, x), _outputs(b, x), rtol=0, atol=0)


# -- the recommended format -------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("fmt", ["safetensors", "torch"])
def test_save_load_round_trip_is_exact(kind, fmt, tmp_path):
    make, states = KINDS[kind]
    obj, x = make(), _states(states)
    path = tmp_path / "p.lsd"
    lsdtorch.save(obj, path, format=fmt)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the recommended format loads without a warning
        back = lsdtorch.load(path)
    assert type(back) is type(obj)
    _same(back, obj, x)
    if kind != "joint":
        torch.testing.assert_close(back.energy(x), obj.energy(x), rtol=0, atol=0)
        torch.testing.assert_close(back.goal, obj.goal, rtol=0, atol=0)
        assert back.dt == obj.dt and back.max_speed == obj.max_speed
    # a torch-format file holds only a JSON string and tensors: weights_only reads it raw
    if fmt == "torch":
        raw = torch.load(path, weights_only=True)
        assert isinstance(raw["lsdtorch_config"], str)


def test_pick_and_place_policies_round_trip(tmp_path):
    policies = pick_place_policies()
    q = _states("joint")
    lsdtorch.save(policies, tmp_path / "pp.lsd")
    back = lsdtorch.load(tmp_path / "pp.lsd")
    assert sorted(back) == ["pick", "place"]
    _same(back, policies, q)
    # the shared robot is stored once and shared again
    assert back["pick"].robot is back["place"].robot
    out = back["pick"].rollout(q[0], dt=0.04, n_steps=5)
    ref = policies["pick"].rollout(q[0], dt=0.04, n_steps=5)
    torch.testing.assert_close(out.q, ref.q, rtol=0, atol=0)


def test_fitted_policy_round_trip_and_attributes(tmp_path):
    p = fitted("Multi_Models_1").policy
    lsdtorch.save(p, tmp_path / "p.lsd")
    q = lsdtorch.load(tmp_path / "p.lsd")
    lo, hi = p.workspace
    g = torch.Generator().manual_seed(0)
    x = lo + (hi - lo) * torch.rand(300, 2, generator=g, dtype=torch.float64)
    _same(q, p, x)
    assert q.fit_record == p.fit_record  # how it was fitted: spacing, search, certificate
    assert p.fit_record.certificate == "cells" and p.fit_record.search == "grid"  # 2-D
    for name, buf in p.law.named_buffers():  # the law's hyperparameters, dt included
        torch.testing.assert_close(getattr(q.law, name), buf, rtol=0, atol=0)
    assert q.dt == p.dt is not None
    # shared submodule: the controller's energy is the policy's energy
    assert q.base.energy is q.energy_model
    # the goal stays settable and moves the policy as the original's does
    p2, q.goal = lsdtorch.load(tmp_path / "p.lsd"), p.goal + 5.0
    p2.goal = p.goal + 5.0
    _same(q, p2, x + 5.0)


def test_config_is_json_with_versions_and_class_names(tmp_path):
    lsdtorch.save(barrier_policy(), tmp_path / "p.lsd")
    cfg = read_config(tmp_path / "p.lsd")
    assert cfg["format"] == "lsdtorch-checkpoint" and cfg["format_version"] == 1
    assert cfg["lsdtorch"] == lsdtorch.__version__ and cfg["torch"]
    root = cfg["module"]
    assert root["class"] == "lsdtorch.models.policy:StablePolicy"
    bar = root["children"]["barrier"]
    assert bar["attributes"] == {"warn_inside": True}
    assert {"_max_step", "_rate", "_clearance"} <= set(bar["tensors"])  # buffers, in the state_dict
    assert bar["children"]["obstacles"]["attributes"]["units"] == "mm"
    law = root["children"]["law"]["tensors"]
    assert law["sigma"] == {
        "kind": "buffer", "shape": [], "dtype": "float64", "requires_grad": False,
        "persistent": True,
    }  # fmt: skip


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_state_dict_into_a_module_built_from_the_config_is_exact(kind, tmp_path):
    make, states = KINDS[kind]
    obj, x = make(), _states(states)
    lsdtorch.save(obj, tmp_path / "p.lsd")
    fresh = build(read_config(tmp_path / "p.lsd"))
    assert set(fresh.state_dict()) == set(obj.state_dict())
    # zero tensors: the built module is not the saved one until its state is loaded
    if kind != "joint":  # (a zero task policy still moves the arm's held coordinates)
        assert not torch.equal(fresh.energy(x), obj.energy(x))
    fresh.load_state_dict(obj.state_dict())
    _same(fresh, obj, x)


def test_float32_policy_keeps_its_dtype(tmp_path):
    p = plain_policy().float()
    lsdtorch.save(p, tmp_path / "p.lsd")
    q = lsdtorch.load(tmp_path / "p.lsd")
    assert q.energy_model.weights.dtype == torch.float32
    x = _states("plain").float()
    _same(q, p, x)


def test_user_classes_must_be_named(tmp_path):
    p = stabilize(MyNet(), plain_policy(), max_speed=2.0)
    lsdtorch.save(p, tmp_path / "p.lsd")
    with pytest.raises(CheckpointError, match=r"MyNet.*classes=\[MyNet\]"):
        lsdtorch.load(tmp_path / "p.lsd")
    q = lsdtorch.load(tmp_path / "p.lsd", classes=[MyNet])
    assert q.base.gain == 1.5
    _same(q, p, _states("plain"))


def test_unsaveable_state_is_a_clear_error(tmp_path):
    p = plain_policy()
    p.callback = lambda x: x
    with pytest.raises(CheckpointError, match=r"StablePolicy at '<root>'\.callback.*function"):
        lsdtorch.save(p, tmp_path / "p.lsd")
    with pytest.raises(CheckpointError, match="expected an nn.Module or a non-empty dict"):
        lsdtorch.save([p], tmp_path / "p.lsd")


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="expected an existing checkpoint file"):
        lsdtorch.load(tmp_path / "missing.lsd")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(CheckpointError, match="without an lsdtorch config"):
        lsdtorch.load(tmp_path / "plain.safetensors")


def test_a_config_naming_another_class_is_refused(tmp_path):
    """A crafted config cannot make load build anything outside the allowed classes."""
    from safetensors.torch import save_file

    lsdtorch.save(plain_policy(), tmp_path / "p.lsd")
    cfg = read_config(tmp_path / "p.lsd")
    cfg["module"]["children"]["base"]["class"] = "subprocess:Popen"
    import json

    tensors = lsdtorch.checkpoint._read(pathlib.Path(tmp_path / "p.lsd"))[1]
    save_file(tensors, str(tmp_path / "evil.lsd"), metadata={"lsdtorch_config": json.dumps(cfg)})
    with pytest.raises(CheckpointError, match=r"class subprocess\.Popen"):
        lsdtorch.load(tmp_path / "evil.lsd")
    cfg = read_config(tmp_path / "p.lsd")
    cfg["module"]["attributes"]["__class__"] = "x"
    save_file(tensors, str(tmp_path / "evil.lsd"), metadata={"lsdtorch_config": json.dumps(cfg)})
    with pytest.raises(CheckpointError, match="refused attribute name '__class__'"):
        lsdtorch.load(tmp_path / "evil.lsd")


# -- plain torch.load (weights_only=True) --------------------------------------------------------


@pytest.mark.parametrize("kind", ["plain", "barrier", "joint"])
def test_plain_torch_load_reads_whole_module_files(kind, tmp_path):
    make, states = KINDS[kind]
    obj, x = make(), _states(states)
    torch.save(obj, tmp_path / "p.pt")
    back = torch.load(tmp_path / "p.pt")  # torch's default: weights_only=True
    _same(back, obj, x)


def test_plain_torch_load_reads_pick_and_place_and_a_fitted_policy(tmp_path):
    policies = pick_place_policies()
    torch.save(policies, tmp_path / "pp.pt")
    _same(torch.load(tmp_path / "pp.pt"), policies, _states("joint"))
    p = fitted("Multi_Models_1").policy
    torch.save(p, tmp_path / "p.pt")
    x = _states("plain") * 20
    _same(torch.load(tmp_path / "p.pt"), p, x)


def test_plain_torch_load_of_a_stabilized_network_needs_its_classes(tmp_path):
    p = stabilized_policy()
    torch.save(p, tmp_path / "p.pt")
    with pytest.raises(pickle.UnpicklingError, match="torch.nn.modules.container.Sequential"):
        torch.load(tmp_path / "p.pt")
    with torch.serialization.safe_globals([nn.Sequential, nn.Linear, nn.Tanh]):
        back = torch.load(tmp_path / "p.pt")
    _same(back, p, _states("plain"))


def test_only_lsdtorch_classes_are_registered():
    classes = lsdtorch.checkpoint.SAFE_CLASSES
    assert classes and all(c.__module__.startswith("lsdtorch.") for c in classes)
    assert StablePolicy in classes and JointSpacePolicy in classes
    assert nn.Linear not in torch.serialization.get_safe_globals()


# -- old pickles and files that would run code ------------------------------------------------------

MARKER = "lsdtorch-test-marker.txt"


def _write_marker(path):  # what a malicious pickle runs
    pathlib.Path(path).write_text("code ran")
    return "pwned"


class Evil:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (_write_marker, (self.path,))


def test_a_whole_module_pickle_loads_with_a_warning(tmp_path):
    p = plain_policy()
    torch.save(p, tmp_path / "old.pt")
    with pytest.warns(UserWarning, match="whole-module torch.save file"):
        back = lsdtorch.load(tmp_path / "old.pt")
    _same(back, p, _states("plain"))


def test_an_old_pickle_with_foreign_classes_needs_trusted(tmp_path):
    p = stabilize(MyNet(), plain_policy(), max_speed=2.0)
    torch.save(p, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match=r"test_checkpoints\.MyNet.*trusted=True"):
        lsdtorch.load(tmp_path / "old.pt")
    with pytest.warns(UserWarning, match="weights_only=False"):
        back = lsdtorch.load(tmp_path / "old.pt", trusted=True)
    _same(back, p, _states("plain"))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol 4")  # torch, on the bare pickle
def test_a_pickle_that_runs_code_is_refused_everywhere(tmp_path, capsys):
    marker = tmp_path / MARKER
    evil = tmp_path / "evil.pt"
    torch.save({"policy": Evil(marker)}, evil)
    legacy = tmp_path / "evil.pkl"
    legacy.write_bytes(pickle.dumps(Evil(marker)))
    for path in (evil, legacy):
        with pytest.raises(CheckpointError, match=r"_write_marker.*could run code"):
            lsdtorch.load(path)
        with pytest.raises(pickle.UnpicklingError):
            torch.load(path)
        assert main(["verify", str(path)]) == EXIT_USAGE  # an input error, no traceback
        assert "refused to unpickle" in capsys.readouterr().err
        assert not marker.exists()
    # the escape hatch does what it says (and proves the file was live)
    with pytest.warns(UserWarning, match="runs whatever code"):
        lsdtorch.load(evil, trusted=True)
    assert marker.read_text() == "code ran"


def test_verify_loads_the_recommended_format(tmp_path, capsys):
    lsdtorch.save(fitted("Multi_Models_1").policy, tmp_path / "p.lsd")
    rc = main(["verify", str(tmp_path / "p.lsd"), "--starts", "50", "--resolution", "2"])
    assert rc == 0, capsys.readouterr().out
    assert "verified: yes" in capsys.readouterr().out


def test_load_exported_refuses_an_archive_with_a_live_pickle(tmp_path):
    p = plain_policy()
    x = _states("plain")
    lsdtorch.export_policy(p, tmp_path / "p.pt2", x[:4])
    torch.testing.assert_close(lsdtorch.load_exported(tmp_path / "p.pt2")(x), p(x))
    marker = tmp_path / MARKER
    buf = io.BytesIO()
    torch.save(Evil(marker), buf)
    with (
        zipfile.ZipFile(tmp_path / "p.pt2") as src,
        zipfile.ZipFile(tmp_path / "e.pt2", "w") as dst,
    ):
        for item in src.infolist():
            data = src.read(item.filename)
            if "/sample_inputs/" in item.filename:
                data = buf.getvalue()
            dst.writestr(item, data)
    with pytest.raises(CheckpointError, match="sample_inputs.*weights-only load refuses"):
        lsdtorch.load_exported(tmp_path / "e.pt2")
    assert not marker.exists()


def test_plain_torch_load_without_lsdtorch_names_the_class(tmp_path):
    import subprocess
    import sys

    torch.save(plain_policy(), tmp_path / "p.pt")
    code = (
        "import sys, torch\n"
        "try:\n"
        f"    torch.load({str(tmp_path / 'p.pt')!r})\n"
        "except Exception as e:\n"
        "    print(type(e).__name__, 'lsdtorch.models.policy.StablePolicy' in str(e))\n"
        "print('lsdtorch' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["UnpicklingError", "True", "False"], r.stdout + r.stderr


def test_docstring_examples():
    import doctest

    from lsdtorch import checkpoint
    from lsdtorch.robot import formats

    for module in (checkpoint, formats):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_a_policy_on_any_device_saves_and_loads_there(device, tmp_path):
    p = barrier_policy().to(device)
    x = _states("barrier").to(device)
    lsdtorch.save(p, tmp_path / "p.lsd")  # tensors go to the CPU in the file
    q = lsdtorch.load(tmp_path / "p.lsd", map_location=device)
    assert q.goal.device.type == device.type and q.barrier._max_step.device.type == device.type
    _same(q, p, x)


def test_a_barrier_pickled_with_plain_attributes_still_loads(tmp_path):
    """Pickles from before max_step / rate / clearance became buffers."""
    p = barrier_policy()
    old = barrier_policy()
    b = old.barrier
    for name, value in (("max_step", 0.05), ("rate", 3.0), ("clearance", 0.01)):
        del b._buffers[f"_{name}"]
        b.__dict__[name] = value
    torch.save(old, tmp_path / "old.pt")
    back = torch.load(tmp_path / "old.pt")
    assert (back.barrier.max_step, back.barrier.rate, back.barrier.clearance) == (0.05, 3.0, 0.01)
    _same(back, p, _states("barrier"))


def test_policies_saved_with_loose_fit_attributes_still_read_their_record(tmp_path):
    """Before 24 Dec 2026 ``fit`` set ``grid_eps``, ``search`` and ``certificate`` as loose
    attributes; such a policy (pickled, or in an lsdtorch checkpoint) reads them back as its
    :class:`FitRecord`, and ``lsdtorch verify``'s defaults follow it."""
    from lsdtorch.models.policy import FitRecord, fit_record

    p = fitted("Multi_Models_1").policy
    old = copy.deepcopy(p)
    del old.fit_record  # the instance attribute; the class default is None
    assert fit_record(old) is None
    rec = p.fit_record
    vars(old).update(grid_eps=rec.grid_eps, search=rec.search, certificate=rec.certificate)
    assert fit_record(old) == rec
    lsdtorch.save(old, tmp_path / "old.lsd")
    assert fit_record(lsdtorch.load(tmp_path / "old.lsd")) == rec
    torch.save(old, tmp_path / "old.pt")
    assert fit_record(torch.load(tmp_path / "old.pt")) == rec
    with pytest.raises(ConfigError, match="fit_record.search"):
        FitRecord(1.0, "everywhere", "cells")
