"""Tests of lsdtorch.robot.dependent (dependent dimensions y = h(x, g), eq. (20))."""

from __future__ import annotations

import doctest
import io

import numpy as np
import pytest
import torch

from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.experiments.pick_place import demo_path as pick_place_demo_path
from lsdtorch.robot import dependent as dependent_module
from lsdtorch.robot.dependent import DependentModel, fit_dependent

F64 = torch.float64
DEMOS = pick_place_demo_path()


@pytest.fixture
def data():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(300, 2, generator=gen, dtype=F64)
    g = torch.tensor([[0.2, 0.8], [0.7, 0.3]], dtype=F64).repeat_interleave(150, dim=0)
    y = torch.stack([torch.sin(2 * x[:, 0]) + g[:, 0], x[:, 1] * g[:, 1]], dim=-1)
    return x, g, y


def test_reproduces_smooth_targets(data):
    x, g, y = data
    h = fit_dependent(x, g, y, n_centers=80, ridge=1e-10)
    assert isinstance(h, DependentModel)
    err = (h(x, g) - y).abs().max()
    assert float(err) < 5e-3


def test_reproduces_demo_yaw():
    d = np.load(DEMOS)
    pick = [k for k in range(int(d["n_demos"])) if str(d[f"phase_{k}"]) == "pick"]
    x = np.vstack([d[f"positions_{k}"] for k in pick])
    g = np.vstack([np.broadcast_to(d[f"goal_{k}"], d[f"positions_{k}"].shape) for k in pick])
    y = np.concatenate([d[f"yaw_{k}"] for k in pick])
    h = fit_dependent(x, g, y, n_centers=100, ridge=1e-8)
    err = (h(torch.as_tensor(x), torch.as_tensor(g))[:, 0] - torch.as_tensor(y)).abs()
    assert float(err.max()) < np.radians(3)
    assert float(err.mean()) < np.radians(0.5)


def test_shapes_and_broadcast(data):
    x, g, y = data
    h = fit_dependent(x, g, y, n_centers=20)
    shared = h(x[:5], g[0])
    torch.testing.assert_close(shared, h(x[:5], g[0].expand(5, 2)))
    assert h(x[0], g[0]).shape == (2,)
    assert h(x[:6].reshape(2, 3, 2), g[0]).shape == (2, 3, 2)
    h1 = fit_dependent(x, g[0], y[:, 0], n_centers=10)  # one goal, 1-D targets
    assert h1(x[:4], g[0]).shape == (4, 1)


def test_bad_shapes(data):
    x, g, y = data
    h = fit_dependent(x, g, y, n_centers=10)
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\), got shape \(4, 3\)"):
        h(torch.zeros(4, 3, dtype=F64), g[0])
    with pytest.raises(ShapeError, match=r"g: expected shape \(2,\)"):
        h(x[:4], torch.zeros(3, dtype=F64))
    with pytest.raises(ShapeError, match="g: expected shape .* broadcasts"):
        h(x[:4], g[:3])
    with pytest.raises(ShapeError, match=r"goals: expected shape \(300, 2\)"):
        fit_dependent(x, g[:10], y)
    with pytest.raises(ShapeError, match=r"targets: expected shape \(300, m\)"):
        fit_dependent(x, g, y[:5])
    with pytest.raises(ShapeError, match=r"states: expected shape \(N, n\)"):
        fit_dependent(x[0], g, y)
    with pytest.raises(ConfigError, match="n_centers: expected at most"):
        fit_dependent(x, g, y, n_centers=1000)
    with pytest.raises(ConfigError, match="ridge"):
        fit_dependent(x, g, y, ridge=-1.0)


def test_save_load(data):
    x, g, y = data
    h = DependentModel.fit(x, g, y, n_centers=15)
    buf = io.BytesIO()
    torch.save(h, buf)
    buf.seek(0)
    h2 = torch.load(buf, weights_only=False)
    assert torch.equal(h2(x, g), h(x, g))
    h3 = DependentModel(2, 2, 15)
    h3.load_state_dict(h.state_dict())
    assert torch.equal(h3(x, g), h(x, g))
    assert h.to(torch.float32)(x.float(), g.float()).dtype == torch.float32


def test_tracking_velocity(data):
    x, g, y = data
    h = fit_dependent(x, g, y, n_centers=10)
    target = h(x[:3], g[0])
    torch.testing.assert_close(
        h.tracking_velocity(target - 1.0, x[:3], g[0], gain=2.0), 2.0 * torch.ones_like(target)
    )
    with pytest.raises(ShapeError, match="y: expected shape"):
        h.tracking_velocity(target[:, :1], x[:3], g[0])


def test_docstring_examples():
    result = doctest.testmod(dependent_module)
    assert result.attempted > 0 and result.failed == 0


def test_inputs_relative_and_offset():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(400, 2, generator=gen, dtype=F64)
    g = torch.rand(400, 2, generator=gen, dtype=F64)
    y = torch.sin(3 * (x - g)).sum(-1, keepdim=True)  # depends on x - g only
    h = fit_dependent(x, g, y, n_centers=60, ridge=1e-10, inputs="offset")
    assert h.centers.shape == (60, 2) and h.inputs == "offset"
    shift = torch.tensor([0.3, -0.2], dtype=F64)
    torch.testing.assert_close(h(x + shift, g + shift), h(x, g))  # translation invariant
    assert float((h(x, g) - y).abs().max()) < 1e-2
    hr = fit_dependent(x, g, y, n_centers=80, ridge=1e-10, inputs="relative")
    assert hr.centers.shape == (80, 4)
    assert float((hr(x, g) - y).abs().max()) < 5e-2
    buf = io.BytesIO()
    h3 = DependentModel(2, 1, 60, inputs="offset")
    h3.load_state_dict(h.state_dict())
    torch.save(h3, buf)
    buf.seek(0)
    torch.testing.assert_close(torch.load(buf, weights_only=False)(x, g), h(x, g))
    with pytest.raises(ConfigError, match="inputs: expected one of"):
        fit_dependent(x, g, y, n_centers=5, inputs="polar")
    with pytest.raises(ConfigError, match="inputs: expected one of"):
        DependentModel(2, 1, 5, inputs="polar")
