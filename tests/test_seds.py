"""Tests of the SEDS baseline (``lsdtorch.baselines``)."""

from __future__ import annotations

import doctest
import io

import pytest
import torch

from lsdtorch.baselines import SEDS, fit_seds
from lsdtorch.baselines import _seds as seds_module
from lsdtorch.exceptions import ConfigError, DataError, ShapeError

DT = 0.02
N_STEPS = 200


def curved_field(x: torch.Tensor) -> torch.Tensor:
    """A stable, curved, non-linear field: ``ẋ = -x + ω(x) J x`` with a rotation in the
    first two coordinates whose rate ``ω = 4 exp(-||x||²/2)`` fades with the distance.

    It has the SEDS form ``A(x) x`` with ``A + Aᵀ = -2I``, so SEDS can represent it well, but
    no single linear system can (the rotation rate varies by a factor ~e⁴ over the data).
    """
    omega = 4.0 * torch.exp(-(x**2).sum(-1, keepdim=True) / 2)  # (..., 1)
    rot = torch.zeros_like(x)
    rot[..., 0] = -x[..., 1]
    rot[..., 1] = x[..., 0]
    return -x + omega * rot


def curved_demos(n: int, n_demos: int = 3, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """RK4 trajectories of :func:`curved_field`: positions and exact velocities,
    both ``(n_demos, N_STEPS, n)``."""
    g = torch.Generator().manual_seed(seed)
    xs = [1.5 * torch.randn(n_demos, n, generator=g, dtype=torch.float64)]
    for _ in range(N_STEPS - 1):
        x = xs[-1]
        k1 = curved_field(x)
        k2 = curved_field(x + DT / 2 * k1)
        k3 = curved_field(x + DT / 2 * k2)
        k4 = curved_field(x + DT * k3)
        xs.append(x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    pos = torch.stack(xs, 1)  # (n_demos, N_STEPS, n)
    return pos, curved_field(pos)


# L-BFGS iterations per dimension: enough to reach the tolerances below with margin.
MAX_ITER = {2: 100, 3: 200}


@pytest.fixture(scope="module", params=[2, 3], ids=["n2", "n3"])
def fitted(request):
    n = request.param
    pos, vel = curved_demos(n)
    model = fit_seds(pos, vel, n_components=4, seed=0, max_iter=MAX_ITER[n])
    return model, pos, vel


def random_states(n: int, count: int = 10_000, seed: int = 7) -> torch.Tensor:
    """Seeded states with norms log-uniform in [1e-3, 1e3] (away from the goal)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(count, n, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    r = 10.0 ** (6 * torch.rand(count, 1, generator=g, dtype=torch.float64) - 3)
    return d * r  # (count, n)


def relative_vrmse(model: SEDS, pos: torch.Tensor, vel: torch.Tensor) -> float:
    with torch.no_grad():
        err = model(pos) - vel
    return float(err.pow(2).sum(-1).mean().sqrt() / vel.pow(2).sum(-1).mean().sqrt())


# -- stability -------------------------------------------------------------------------------


def test_symmetric_part_negative_definite(fitted):
    model, _, _ = fitted
    lam = model.max_symmetric_eigenvalue()
    assert lam < 0
    # The parameterization's guaranteed bound: A_k + A_kᵀ ≼ -2 δ (vel_scale / pos_scale) I.
    bound = -2 * float(model.margin * model.vel_scale / model.pos_scale)
    assert lam <= bound * (1 - 1e-9)
    a = model.system_matrices()
    assert a.shape == (4, model.n, model.n)
    assert torch.linalg.eigvalsh(a + a.mT).max() < 0


def test_lyapunov_decreases_on_random_states(fitted):
    model, _, _ = fitted
    x = random_states(model.n)
    with torch.no_grad():
        f = model(x)
    assert torch.isfinite(f).all()
    vdot = (x * f).sum(-1)  # ½ dV/dt = xᵀ f(x)
    assert (vdot < 0).all(), f"max xᵀf(x) = {float(vdot.max())}"
    torch.testing.assert_close(model.lyapunov(x), (x**2).sum(-1))
    assert float(model.lyapunov(torch.zeros(model.n, dtype=torch.float64))) == 0.0


def test_goal_is_equilibrium(fitted):
    model, _, _ = fitted
    zero = torch.zeros(model.n, dtype=torch.float64)
    torch.testing.assert_close(model(zero), zero)
    assert model.goal.shape == (model.n,)
    torch.testing.assert_close(model.goal, zero)


def test_rollouts_converge(fitted):
    model, pos, _ = fitted
    g = torch.Generator().manual_seed(3)
    span = float(pos.abs().max())
    x = (2 * torch.rand(64, model.n, generator=g, dtype=torch.float64) - 1) * 2 * span
    v_prev = model.lyapunov(x)
    v0 = v_prev.clone()
    with torch.no_grad():
        for _ in range(1500):  # Euler, t = 30 (the data's time constant is ~1)
            x = x + 0.02 * model(x)
            v = model.lyapunov(x)
            assert (v <= v_prev).all()
            v_prev = v
    assert (v.sqrt() < 1e-3 * v0.sqrt()).all(), (
        f"max |x_T| / |x_0| = {float((v / v0).sqrt().max())}"
    )


# -- accuracy --------------------------------------------------------------------------------


def test_fits_curved_motion(fitted):
    # Relative velocity RMSE on the demonstration points. Measured: ~0.005 (n=2) and ~0.008
    # (n=3) with K=4; the best single stable linear system (K=1) gets ~0.14 and ~0.32. The
    # tolerances sit well between, so the test checks that the non-linear curvature is
    # captured, while leaving room for BLAS/threading round-off in the optimization path.
    model, pos, vel = fitted
    tol = {2: 0.03, 3: 0.05}[model.n]
    rel = relative_vrmse(model, pos, vel)
    assert rel < tol
    assert model.fit_info.loss_final <= model.fit_info.loss_init
    linear = fit_seds(pos, vel, n_components=1, seed=0, max_iter=50)
    assert relative_vrmse(linear, pos, vel) > 0.1


def test_list_input_with_unequal_lengths():
    pos, vel = curved_demos(2)
    model = fit_seds(
        [pos[0], pos[1, :150], pos[2, :90]],
        [vel[0], vel[1, :150], vel[2, :90]],
        n_components=3,
        seed=0,
        max_iter=30,
    )
    assert model.max_symmetric_eigenvalue() < 0
    assert relative_vrmse(model, pos, vel) < 0.2


# -- module behaviour ------------------------------------------------------------------------


def test_deterministic_for_fixed_seed():
    pos, vel = curved_demos(2)
    a = fit_seds(pos, vel, n_components=4, seed=5, max_iter=40)
    b = fit_seds(pos, vel, n_components=4, seed=5, max_iter=40)
    for (ka, ta), (kb, tb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb
        torch.testing.assert_close(ta, tb, rtol=0, atol=0)
    x = random_states(2, count=500)
    torch.testing.assert_close(a(x), b(x), rtol=0, atol=0)


def test_batched_shapes_and_dtype(fitted):
    model, pos, _ = fitted
    n = model.n
    out = model(pos)  # (n_demos, N_STEPS, n)
    assert out.shape == pos.shape
    loop = torch.stack([model(p) for p in pos.reshape(-1, n)])
    torch.testing.assert_close(out.reshape(-1, n), loop)
    assert model(pos[0, 0]).shape == (n,)
    assert model.responsibilities(pos).shape == (*pos.shape[:-1], 4)
    torch.testing.assert_close(
        model.responsibilities(pos).sum(-1), torch.ones(pos.shape[:-1]).double()
    )

    x32 = pos.float()
    out32 = model(x32)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32, out.float(), rtol=1e-4, atol=1e-5)
    m32 = SEDS(n, 4)
    m32.load_state_dict(model.state_dict())
    m32 = m32.to(torch.float32)
    assert m32.means.dtype == torch.float32
    torch.testing.assert_close(m32(x32), out32)


def test_goal_shift(fitted):
    model, pos, _ = fitted
    shifted = SEDS(model.n, 4)
    shifted.load_state_dict(model.state_dict())
    goal = torch.full((model.n,), 2.5, dtype=torch.float64)
    shifted.goal = goal
    torch.testing.assert_close(shifted(pos + goal), model(pos))
    torch.testing.assert_close(shifted.lyapunov(pos + goal), (pos**2).sum(-1))


def test_save_load_round_trip(fitted, tmp_path):
    model, pos, _ = fitted
    path = tmp_path / "seds.pt"
    torch.save(model, path)
    loaded = torch.load(path, weights_only=False)
    torch.testing.assert_close(loaded(pos), model(pos), rtol=0, atol=0)
    assert loaded.max_symmetric_eigenvalue() == model.max_symmetric_eigenvalue()

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    fresh = SEDS(model.n, model.n_components)
    fresh.load_state_dict(torch.load(buf))
    torch.testing.assert_close(fresh(pos), model(pos), rtol=0, atol=0)
    assert set(model.state_dict()) >= {"goal", "workspace", "pos_scale", "vel_scale", "margin"}
    assert model.workspace.shape == (2, model.n)


def test_class_docstring_example():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in finder.find(seds_module.SEDS, "SEDS", globs={}):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0
    assert result.failed == 0


# -- bad input -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_demos():
    pos, vel = curved_demos(2)
    return pos[:, :40], vel[:, :40]


def test_mismatched_demo_count(small_demos):
    pos, vel = small_demos
    with pytest.raises(ShapeError, match=r"velocities: expected 3 demonstrations.*got 2"):
        fit_seds(list(pos), list(vel[:2]))


def test_mismatched_steps(small_demos):
    pos, vel = small_demos
    with pytest.raises(
        ShapeError, match=r"velocities\[1\]: expected shape \(40, 2\).*got \(39, 2\)"
    ):
        fit_seds(list(pos), [vel[0], vel[1, :39], vel[2]])


def test_mismatched_dimension(small_demos):
    pos, vel = small_demos
    with pytest.raises(ShapeError, match=r"velocities\[0\]: expected shape \(40, 2\)"):
        fit_seds(list(pos), [torch.cat([v, v[:, :1]], 1) for v in vel])
    with pytest.raises(ShapeError, match=r"positions\[1\]: expected shape \(n_steps, 2\)"):
        fit_seds([pos[0], torch.zeros(40, 3, dtype=torch.float64)], list(vel[:2]))


def test_wrong_rank(small_demos):
    pos, vel = small_demos
    with pytest.raises(ShapeError, match=r"positions: expected a 3-D array.*got shape \(40, 2\)"):
        fit_seds(pos[0], vel[0])
    with pytest.raises(ShapeError, match=r"positions\[0\]: expected a 2-D array"):
        fit_seds([pos[0, :, 0]], [vel[0, :, 0]])


def test_non_finite(small_demos):
    pos, vel = small_demos
    bad = pos.clone()
    bad[1, 5, 0] = float("nan")
    with pytest.raises(DataError, match=r"positions\[1\]: expected finite values"):
        fit_seds(bad, vel)
    bad = vel.clone()
    bad[2, 0, 1] = float("inf")
    with pytest.raises(DataError, match=r"velocities\[2\]: expected finite values"):
        fit_seds(pos, bad)


def test_empty_and_non_numeric():
    with pytest.raises(DataError, match=r"positions: expected at least one demonstration"):
        fit_seds([], [])
    with pytest.raises(DataError, match=r"positions: expected a list"):
        fit_seds("abc", "abc")


@pytest.mark.parametrize("k", [0, -2, 1.5, True])
def test_bad_n_components(small_demos, k):
    pos, vel = small_demos
    with pytest.raises(ConfigError, match=r"n_components: expected a positive integer"):
        fit_seds(pos, vel, n_components=k)


def test_bad_options(small_demos):
    pos, vel = small_demos
    with pytest.raises(
        ConfigError, match=r"n_components: expected at most the number of points \(120\), got 500"
    ):
        fit_seds(pos, vel, n_components=500)
    with pytest.raises(ConfigError, match=r"max_iter: expected a non-negative integer"):
        fit_seds(pos, vel, max_iter=-1)
    with pytest.raises(ConfigError, match=r"seed: expected an integer"):
        fit_seds(pos, vel, seed=0.5)
    with pytest.raises(ConfigError, match=r"margin: expected a positive number"):
        fit_seds(pos, vel, margin=0.0)


def test_forward_bad_states(fitted):
    model, _, _ = fitted
    with pytest.raises(
        ShapeError, match=rf"x: expected shape \(\.\.\., {model.n}\), got shape \(5, 7\)"
    ):
        model(torch.zeros(5, 7, dtype=torch.float64))
    with pytest.raises(DataError, match=r"x: expected a floating-point torch.Tensor"):
        model(torch.zeros(5, model.n, dtype=torch.int64))
