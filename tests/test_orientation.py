"""Orientation (SO(3)), sphere (S^m) and pose policies: maps, intake, fits, certificate, files.

Tolerances: closed forms and scipy agree to 1e-12 (float64 round-off of a few operations);
finite differences to 1e-6 (central differences, step 1e-6).
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from conftest import SMALL
from scipy.spatial.transform import Rotation

import lsdtorch
from lsdtorch.check.orientation import certify_angle, random_starts, verify_orientation
from lsdtorch.exceptions import CheckpointError, ConfigError, DataError, ShapeError
from lsdtorch.learn.orientation import (
    fit_orientation,
    fit_pose,
    fit_sphere,
    orientation_demonstrations,
)
from lsdtorch.models import Energy, GaussianRBF, StablePolicy
from lsdtorch.models.orientation import OrientationPolicy, PosePolicy, SpherePolicy
from lsdtorch.models.rotations import (
    as_quaternions,
    continuous_quaternions,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_exp,
    quaternion_log,
    quaternion_multiply,
    quaternion_to_matrix,
    so3_left_jacobian,
    so3_left_jacobian_inverse,
    sphere_exp,
    sphere_log,
    sphere_velocity,
    tangent_basis,
)

D = torch.float64
EXACT = dict(rtol=0.0, atol=1e-12)
FD = dict(rtol=0.0, atol=1e-6)


def _scipy(n, seed):
    R = Rotation.random(n, random_state=seed)
    return R, torch.from_numpy(R.as_quat())  # x-first


# -- the maps -------------------------------------------------------------------------------
def test_log_exp_against_scipy_and_closed_forms():
    R, qx = _scipy(500, 1)
    q = as_quaternions(qx, order="xyzw")
    r = quaternion_log(q)
    torch.testing.assert_close(r, torch.from_numpy(R.as_rotvec()), **EXACT)
    torch.testing.assert_close(quaternion_log(-q), r, **EXACT)  # q and -q: one rotation
    back = quaternion_exp(torch.from_numpy(R.as_rotvec()))
    torch.testing.assert_close(quaternion_angle(back, q), torch.zeros(500, dtype=D), **EXACT)
    torch.testing.assert_close(quaternion_to_matrix(q), torch.from_numpy(R.as_matrix()), **EXACT)
    # 90° about z: q = (cos 45°, 0, 0, sin 45°), r = (0, 0, π/2)
    c = math.sqrt(0.5)
    q90 = torch.tensor([c, 0, 0, c], dtype=D)
    torch.testing.assert_close(
        quaternion_log(q90), torch.tensor([0, 0, math.pi / 2], dtype=D), **EXACT
    )
    # a half-turn has angle π; small angles use the series without loss
    assert float(quaternion_log(torch.tensor([0.0, 1, 0, 0], dtype=D)).norm()) == pytest.approx(
        math.pi
    )
    halves = torch.tensor([[0.0, -1, 0, 0], [0.0, 0, 0.6, -0.8], [0.0, 0, 0, -1]], dtype=D)
    torch.testing.assert_close(
        quaternion_log(halves), quaternion_log(-halves), **EXACT
    )  # cut locus
    tiny = torch.tensor([1e-9, -2e-9, 3e-10], dtype=D)
    torch.testing.assert_close(quaternion_log(quaternion_exp(tiny)), tiny, rtol=1e-12, atol=0.0)


def test_matrix_and_product():
    R, qx = _scipy(300, 2)
    q = as_quaternions(qx, order="xyzw")
    M = torch.from_numpy(R.as_matrix())
    torch.testing.assert_close(
        quaternion_angle(matrix_to_quaternion(M), q), torch.zeros(300, dtype=D), **EXACT
    )
    half = torch.from_numpy(Rotation.from_rotvec([[math.pi, 0, 0], [0, 0, -math.pi]]).as_matrix())
    torch.testing.assert_close(
        quaternion_log(matrix_to_quaternion(half)).norm(dim=-1),
        torch.full((2,), math.pi, dtype=D),
        **EXACT,
    )
    a, b = q[:150], q[150:]
    torch.testing.assert_close(
        quaternion_to_matrix(quaternion_multiply(a, b)),
        quaternion_to_matrix(a) @ quaternion_to_matrix(b),
        **EXACT,
    )
    ident = quaternion_multiply(a, quaternion_conjugate(a))
    torch.testing.assert_close(ident, torch.tensor([1.0, 0, 0, 0], dtype=D).expand(150, 4), **EXACT)


def test_left_jacobian_is_the_angular_velocity():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(20, 3, generator=g, dtype=D)
    r = r / r.norm(dim=-1, keepdim=True) * torch.rand(20, 1, generator=g, dtype=D) * 3.0
    rd = torch.randn(20, 3, generator=g, dtype=D)
    h = 1e-6
    M = lambda v: quaternion_to_matrix(quaternion_exp(v))  # noqa: E731
    W = (M(r + h * rd) - M(r - h * rd)) / (2 * h) @ M(r).transpose(-1, -2)  # [ω]_×
    w = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    torch.testing.assert_close((so3_left_jacobian(r) @ rd[..., None])[..., 0], w, **FD)
    eye = torch.eye(3, dtype=D).expand(20, 3, 3)
    torch.testing.assert_close(so3_left_jacobian_inverse(r) @ so3_left_jacobian(r), eye, **EXACT)
    torch.testing.assert_close(
        so3_left_jacobian(torch.zeros(3, dtype=D)), torch.eye(3, dtype=D), **EXACT
    )


def test_sphere_maps():
    g = torch.Generator().manual_seed(1)
    b = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=D), dim=0)
    E = tangent_basis(b)
    torch.testing.assert_close(E.T @ E, torch.eye(2, dtype=D), **EXACT)
    torch.testing.assert_close(E.T @ b, torch.zeros(2, dtype=D), **EXACT)
    north = torch.tensor([0.0, 0, 1], dtype=D)
    torch.testing.assert_close(tangent_basis(north), torch.eye(3, dtype=D)[:, :2], **EXACT)
    u = torch.randn(50, 2, generator=g, dtype=D)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(50, 1, generator=g, dtype=D) * 3.0  # |u| < π
    p = sphere_exp(b, u @ E.T)
    torch.testing.assert_close(p.norm(dim=-1), torch.ones(50, dtype=D), **EXACT)
    torch.testing.assert_close(sphere_log(b, p) @ E, u, rtol=0, atol=1e-11)
    torch.testing.assert_close(
        torch.arccos((p @ b).clamp(-1, 1)), u.norm(dim=-1), rtol=0, atol=1e-7
    )
    vd = torch.randn(50, 2, generator=g, dtype=D) @ E.T
    h = 1e-6
    fd = (sphere_exp(b, u @ E.T + h * vd) - sphere_exp(b, u @ E.T - h * vd)) / (2 * h)
    torch.testing.assert_close(sphere_velocity(b, u @ E.T, vd), fd, **FD)
    # 90° from the north pole along x
    torch.testing.assert_close(
        sphere_exp(north, torch.tensor([math.pi / 2, 0, 0], dtype=D)),
        torch.tensor([1.0, 0, 0], dtype=D),
        **EXACT,
    )


# -- intake -----------------------------------------------------------------------------------
def test_sign_flips_repaired():
    _, qx = _scipy(1, 3)
    q0 = as_quaternions(qx, order="xyzw")[0]
    steps = quaternion_exp(
        torch.linspace(0, 1, 40, dtype=D)[:, None] * torch.tensor([0.3, -0.2, 0.5], dtype=D)
    )
    rec = quaternion_multiply(steps, q0)
    flipped = rec.clone()
    flipped[7:19] *= -1
    flipped[25] *= -1
    torch.testing.assert_close(continuous_quaternions(flipped), rec, **EXACT)
    data = orientation_demonstrations([flipped], form="wxyz", dt=0.1)
    assert data.flips == 4
    torch.testing.assert_close(data.states[0], rec, **EXACT)


def test_orders_and_forms_agree():
    R, qx = _scipy(30, 4)
    w_first = qx[:, [3, 0, 1, 2]]
    torch.testing.assert_close(
        as_quaternions(qx, order="xyzw"), as_quaternions(w_first, order="wxyz"), **EXACT
    )
    steps = torch.linspace(1, 0, 30, dtype=D)[:, None] * torch.tensor([0.4, 0.1, -0.6], dtype=D)
    from_rv = orientation_demonstrations(
        [steps], form="rotvec", dt=0.1, goal=torch.zeros(3, dtype=D)
    )
    mats = quaternion_to_matrix(quaternion_exp(steps))
    from_m = orientation_demonstrations([mats], form="matrix", dt=0.1, goal=torch.eye(3, dtype=D))
    torch.testing.assert_close(from_rv.demos.positions[0], steps, **EXACT)
    torch.testing.assert_close(from_m.demos.positions[0], steps, **EXACT)


def test_bad_inputs_named():
    q = torch.tensor([[1.0, 0, 0, 0], [1.02, 0, 0, 0]], dtype=D)
    with pytest.raises(
        DataError, match=r"orientations\[0\]: expected unit vectors .* norm 1\.02 at index \(1,\)"
    ):
        orientation_demonstrations([q], form="wxyz", dt=0.1)
    nan = torch.tensor([[1.0, 0, 0, 0], [math.nan, 0, 0, 0]], dtype=D)
    with pytest.raises(DataError, match=r"orientations\[0\]: expected finite values"):
        orientation_demonstrations([nan], form="wxyz", dt=0.1)
    with pytest.raises(
        ShapeError,
        match=r"orientations\[0\]: expected quaternions of shape \(\.\.\., 4\) \(xyzw\), got shape \(5, 3\)",
    ):
        orientation_demonstrations([torch.zeros(5, 3, dtype=D)], form="xyzw", dt=0.1)
    with pytest.raises(ConfigError, match=r"form: expected one of"):
        orientation_demonstrations([q], form="quat", dt=0.1)
    with pytest.raises(ConfigError, match=r"order: expected one of \['wxyz', 'xyzw'\], got 'wzyx'"):
        as_quaternions(q, order="wzyx")
    reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=D))
    with pytest.raises(DataError, match=r"R: expected rotation matrices .* det -1"):
        matrix_to_quaternion(reflection)
    # a recording through the cut locus: tangent coordinates would jump
    through = torch.linspace(0, math.pi, 20, dtype=D)[:, None] * torch.tensor([1.0, 0, 0], dtype=D)
    with pytest.raises(
        DataError, match=r"orientations\[0\]: expected every recorded state within π"
    ):
        orientation_demonstrations(
            [quaternion_exp(through)], form="wxyz", dt=0.1, goal=torch.tensor([1.0, 0, 0, 0])
        )


# -- fitted policies -------------------------------------------------------------------------
def _recordings(n_demos=3, n_steps=120):
    """Smooth rotation-vector paths ending at the goal (up to 110°), as w-first quaternions
    about a goal orientation."""
    s = torch.linspace(0, 1, n_steps, dtype=D)[:, None]
    starts = torch.tensor([[1.6, -0.6, 0.4], [1.2, 0.8, -0.5], [0.5, 1.4, 0.9]], dtype=D)[:n_demos]
    bend = torch.tensor([0.0, 0.5, -0.4], dtype=D)
    goal = quaternion_exp(torch.tensor([0.3, -1.0, 2.0], dtype=D))
    recs = []
    for r0 in starts:
        r = (1 - s) ** 2 * r0 + s * (1 - s) ** 2 * bend
        recs.append(quaternion_multiply(quaternion_exp(r), goal))
    return recs, goal, 0.02


_CACHE: dict[str, object] = {}


def _fitted():
    if "ori" not in _CACHE:
        recs, goal, dt = _recordings()
        with warnings.catch_warnings():
            warnings.simplefilter("error", category=UserWarning)
            _CACHE["ori"] = fit_orientation(recs, form="wxyz", dt=dt, goal=goal, **SMALL)
    return _CACHE["ori"]


def test_fitted_orientation_policy_reaches_goal_within_certified_angle():
    res = _fitted()
    assert res.verified
    assert res.certificate.angle > res.data.max_angle  # the demonstrations are covered
    rep = verify_orientation(
        res.policy, tangent=res.fit.verification, horizon=res.data.horizon, n_starts=300
    )
    assert rep.verified, rep.summary()
    assert rep.converged == 300 and rep.worst_final_angle < math.pi / 180


def test_q_and_minus_q_one_motion():
    policy = _fitted().policy
    q = random_starts(policy, 50, policy.certified_angle, seed=5)
    torch.testing.assert_close(policy(-q), policy(q), **EXACT)
    torch.testing.assert_close(policy.energy(-q), policy.energy(q), **EXACT)
    a, b = policy.step(q, 0.02), policy.step(-q, 0.02)
    torch.testing.assert_close(quaternion_angle(a, b), torch.zeros(50, dtype=D), rtol=0, atol=1e-7)


def test_angular_velocity_is_the_tangent_flow():
    """ω from forward() equals the rotation rate of q(t) = exp(r + t f(r)) ⊗ goal at t = 0."""
    policy = _fitted().policy
    q = random_starts(policy, 40, 2.5, seed=6)
    r = policy.tangent_state(q)
    f = policy.tangent(r)
    h = 1e-6
    M = lambda v: quaternion_to_matrix(policy.from_tangent(v))  # noqa: E731
    W = (M(r + h * f) - M(r - h * f)) / (2 * h) @ M(r).transpose(-1, -2)
    w = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    torch.testing.assert_close(policy(q), w, **FD)
    body = policy.body_velocity(q)
    torch.testing.assert_close((quaternion_to_matrix(q) @ body[..., None])[..., 0], w, **FD)


def test_sign_flipped_recordings_give_the_same_policy():
    recs, goal, dt = _recordings()
    flipped = [r.clone() for r in recs]
    flipped[0][30:70] *= -1
    flipped[2][::3] *= -1
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        other = fit_orientation(flipped, form="wxyz", dt=dt, goal=-goal, **SMALL)
    assert other.data.flips > 0
    policy = _fitted().policy
    q = random_starts(policy, 64, 2.5, seed=7)
    torch.testing.assert_close(other.policy(q), policy(q), **EXACT)


def test_certified_angle_of_the_bowl_and_a_planted_minimum():
    """V = |u|^2: nearly all of [0, π) certified.  A planted spurious minimum on S^2 is
    found by the tangent verification (and the rollouts from it fail)."""

    class Decay(torch.nn.Module):
        def forward(self, u):
            return -u

    bowl = Energy(GaussianRBF(torch.zeros(1, 2, dtype=D), 1.0), torch.tensor([1.0, 0.0], dtype=D))
    box = [[-4.0, -4.0], [4.0, 4.0]]
    tangent = StablePolicy(bowl, Decay(), goal=[0.0, 0.0], workspace=box, sigma=0.1, dt=0.01)
    sphere = SpherePolicy(tangent, [0.0, 0.0, 1.0])
    cert = certify_angle(sphere)
    assert 0.97 * math.pi < cert.angle <= math.pi
    # a deep well 1.5 rad from the goal: a second minimum of V
    well = Energy(
        GaussianRBF(torch.tensor([[1.5, 0.0]], dtype=D), 0.3), torch.tensor([1.0, -4.0], dtype=D)
    )
    bad = SpherePolicy(
        StablePolicy(well, Decay(), goal=[0.0, 0.0], workspace=box, sigma=0.1, dt=0.05),
        [0.0, 0.0, 1.0],
    )
    from lsdtorch.check import verify_policy

    report = verify_policy(bad.tangent, eps=0.2, subdivision=1, n_starts=16, horizon=0.5)
    assert not report.verified and report.spurious_minima
    found = torch.tensor(report.spurious_minima, dtype=D)
    assert float((found - torch.tensor([1.5, 0.0], dtype=D)).norm(dim=-1).min()) < 0.2
    m = verify_orientation(bad, max_angle=2.0, horizon=0.5, n_starts=100, tangent=report)
    assert not m.verified and m.converged < m.starts


def test_adaptive_cells_certify_as_much_as_the_uniform_grid():
    """``certify_angle`` refines its cells only where a bound is in doubt: on the bowl, a
    planted well and a fitted SO(3) policy it certifies at least the uniform finest grid's
    level and angle (here the same to 1e-12), with fewer cells."""
    from lsdtorch.check.orientation import _certify

    class Decay(torch.nn.Module):
        def forward(self, u):
            return -u

    box = [[-4.0, -4.0], [4.0, 4.0]]
    policies = []
    for centre, weights in (([0.0, 0.0], [1.0, 0.0]), ([1.5, 0.0], [1.0, -4.0])):
        energy = Energy(
            GaussianRBF(torch.tensor([centre], dtype=D), 0.3), torch.tensor(weights, dtype=D)
        )
        tangent = StablePolicy(energy, Decay(), goal=[0.0, 0.0], workspace=box, sigma=0.1)
        policies.append((SpherePolicy(tangent, [0.0, 0.0, 1.0]), 256))
    policies.append((_fitted().policy, 48))
    for policy, m in policies:
        uniform = _certify(policy, m, 0, 8192)
        adaptive = certify_angle(policy, m)
        assert adaptive.level >= uniform.level - 1e-12 and adaptive.angle >= uniform.angle - 1e-12
        torch.testing.assert_close(
            torch.tensor([adaptive.level, adaptive.angle]),
            torch.tensor([uniform.level, uniform.angle]),
            rtol=1e-12,
            atol=1e-12,
        )
        assert adaptive.cells < uniform.cells


@pytest.mark.parametrize("manifold", ["S2", "SO3"])
def test_manifold_rollouts_error_controlled_agree_with_rk4(manifold):
    """``sphere_converge``: the default error-controlled steps (renormalised every step)
    and RK4 at a fixed step reach the same verdicts, at the same times to within two of
    RK4's steps, on a fitted policy and on the planted well of the test above (starts
    round it stay there); the states stay on the sphere."""
    from lsdtorch.check.orientation import sphere_converge

    class Decay(torch.nn.Module):
        def forward(self, u):
            return -u

    if manifold == "SO3":
        policy, horizon = _fitted().policy, _fitted().data.horizon
        angle = policy.certified_angle
    else:
        well = Energy(
            GaussianRBF(torch.tensor([[1.5, 0.0]], dtype=D), 0.3),
            torch.tensor([1.0, -4.0], dtype=D),
        )
        box = [[-4.0, -4.0], [4.0, 4.0]]
        tangent = StablePolicy(well, Decay(), goal=[0.0, 0.0], workspace=box, sigma=0.1, dt=0.05)
        policy, horizon, angle = SpherePolicy(tangent, [0.0, 0.0, 1.0]), 0.5, 2.0
    x0 = random_starts(policy, 128, angle, seed=3)
    dt = horizon / 200
    runs = {
        m: sphere_converge(policy, x0, dt=dt, max_time=20 * horizon, method=m)
        for m in ("dopri5", "rk4")
    }
    (f5, a5), (f4, a4) = runs["dopri5"], runs["rk4"]
    arrived = torch.isfinite(a4)
    torch.testing.assert_close(torch.isfinite(a5), arrived, rtol=0, atol=0)
    torch.testing.assert_close(a5[arrived], a4[arrived], rtol=0, atol=2 * dt)
    assert bool((f5[arrived] < math.pi / 180).all())
    if manifold == "S2":  # the well holds the starts round it
        assert 0 < int(arrived.sum()) < 128
        torch.testing.assert_close(f5[~arrived], f4[~arrived], rtol=0, atol=1e-3)
    else:
        assert bool(arrived.all())


def test_sphere_rollouts_row_by_row_in_the_kernel_match_the_batched_loop(monkeypatch):
    """``sphere_converge`` on a sphere policy whose tangent policy the kernel runs: each row
    to its end in the kernel (renormalised every step) against the batched loop through
    the same velocities, on a policy with a spurious well (some starts arrive, some stay):
    the same verdicts and the arrival times to rounding.  The starts that stay creep
    along the slow, switching field round the well, where rounding decides their path
    (a 2e-11 difference in a stage state grows to 0.03 rad by ``max_time``): only their
    verdict is compared, and that they stay finite."""
    from problems import random_policy

    from lsdtorch.check import orientation as check_orientation
    from lsdtorch.check.orientation import sphere_converge
    from lsdtorch.models import fused

    if fused.numba is None:
        pytest.skip("numba is not installed")
    fused.warm_up_velocity()
    policy = SpherePolicy(random_policy(2, sigma=0.2, dt=0.05), [0.0, 0.0, 1.0])
    x0 = random_starts(policy, 96, 2.0, seed=4)
    kw = dict(dt=0.01, max_time=4.0, tol=0.3)  # some arrive within 0.3 rad, some stall
    rows = sphere_converge(policy, x0, **kw)
    monkeypatch.setattr(check_orientation._Ambient, "dopri5", lambda self, *a, **k: None)
    batched = sphere_converge(policy, x0, **kw)
    arrived = torch.isfinite(batched[1])
    assert 0 < int(arrived.sum()) < len(x0)
    assert torch.equal(torch.isfinite(rows[1]), arrived)
    torch.testing.assert_close(rows[1][arrived], batched[1][arrived], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(rows[0][arrived], batched[0][arrived], rtol=1e-8, atol=1e-10)
    assert bool(torch.isfinite(rows[0]).all()) and bool((rows[0][~arrived] >= 0.3).all())


def test_sphere_policy_fit():
    t = torch.linspace(0, 1, 100, dtype=D)[:, None]
    north = torch.tensor([0.0, 0.0, 1.0], dtype=D)
    paths = [
        (1 - t) ** 2 * torch.tensor(a, dtype=D) + t * (1 - t) * torch.tensor(b, dtype=D)
        for a, b in (([1.2, 0.3], [0.3, -0.4]), ([0.9, -0.6], [-0.2, 0.2]))
    ]
    pts = [sphere_exp(north, torch.cat([p, torch.zeros(100, 1, dtype=D)], -1)) for p in paths]
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        res = fit_sphere(pts, dt=0.01, goal=north, **SMALL)
    assert res.verified and res.certificate.angle > res.data.max_angle
    torch.testing.assert_close(res.data.demos.positions[0], paths[0], rtol=0, atol=1e-12)
    rep = verify_orientation(
        res.policy, tangent=res.fit.verification, horizon=res.data.horizon, n_starts=300
    )
    assert rep.verified, rep.summary()
    v = res.policy(pts[0])
    torch.testing.assert_close((v * pts[0]).sum(-1), torch.zeros(100, dtype=D), **EXACT)  # tangent


# -- files --------------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    policy = _fitted().policy
    q = random_starts(policy, 32, 2.5, seed=8)
    lsdtorch.save(policy, tmp_path / "ori.lsd")
    again = lsdtorch.load(tmp_path / "ori.lsd")
    assert isinstance(again, OrientationPolicy) and again.certified_angle == policy.certified_angle
    torch.testing.assert_close(again(q), policy(q), rtol=0, atol=0)
    torch.save(policy, tmp_path / "ori.pt")
    plain = torch.load(tmp_path / "ori.pt")  # weights_only=True, lsdtorch imported
    torch.testing.assert_close(plain(q), policy(q), rtol=0, atol=0)
    pose = PosePolicy(_fitted().fit.policy, policy, orientation_scale=1.5)  # any 3-D policy
    lsdtorch.save(pose, tmp_path / "pose.lsd")
    x = torch.cat([torch.zeros(32, 3, dtype=D) + 0.1, q], -1)
    torch.testing.assert_close(lsdtorch.load(tmp_path / "pose.lsd")(x), pose(x), rtol=0, atol=0)
    # a tampered goal is refused on load
    policy._goal.mul_(2.0)
    try:
        lsdtorch.save(policy, tmp_path / "bad.lsd")
    finally:
        policy._goal.div_(2.0)
    with pytest.raises(CheckpointError, match="a unit goal"):
        lsdtorch.load(tmp_path / "bad.lsd")


def test_cli_verify_orientation(tmp_path, capsys):
    from lsdtorch.cli import main

    lsdtorch.save(_fitted().policy, tmp_path / "ori.lsd")
    status = main(["verify", str(tmp_path / "ori.lsd"), "--starts", "100", "--resolution", "1"])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "certified angle" in out and "manifold rollouts: 100/100" in out


def test_pose_fit_arrival_scaling(tmp_path, capsys):
    recs, goal, dt = _recordings()
    s = torch.linspace(0, 1, 120, dtype=D)[:, None]
    positions = [
        (1 - s) ** 2 * torch.tensor(p, dtype=D)
        for p in ([0.3, 0.1, 0.2], [0.2, -0.3, 0.1], [-0.1, 0.3, 0.25])
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        res = fit_pose(positions, recs, form="wxyz", dt=dt, **SMALL)
    assert res.verified
    assert 0.25 <= res.orientation_scale <= 4
    x0 = torch.cat([positions[0][0], recs[0][0]])[None]
    v = res.policy(x0)
    assert v.shape == (1, 6)
    torch.testing.assert_close(
        v[:, 3:], res.orientation_scale * res.orientation.policy(recs[0][:1]), **EXACT
    )
    # the scaling shrinks the largest arrival lag
    assert max(map(abs, res.lag())) <= max(map(abs, res.lag(scaled=False))) + 1e-12
    # saved, loaded, verified by the command line (position, then orientation)
    from lsdtorch.cli import main

    lsdtorch.save(res.policy, tmp_path / "pose.lsd")
    again = lsdtorch.load(tmp_path / "pose.lsd")
    torch.testing.assert_close(again(x0), v, rtol=0, atol=0)
    status = main(
        ["verify", str(tmp_path / "pose.lsd"), "--starts", "50", "--resolution", "1", "--quiet"]
    )
    out = capsys.readouterr().out
    assert status == 0, out
    assert "pose verified: yes" in out


def test_docstring_examples():
    import doctest

    from lsdtorch.models import orientation, rotations

    for module in (orientation, rotations):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0 and (module is rotations or result.attempted > 0)


def test_docs_example_runs(tmp_path, monkeypatch, capsys):
    """The example of docs/orientation.md, as written."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "orientation.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        exec(compile(code, "docs/orientation.md", "exec"), {})
    out = capsys.readouterr().out
    assert "certified angle" in out and "500/500 within 1.00°" in out
    assert (tmp_path / "orientation.lsd").is_file()


def test_export_orientation_policy(tmp_path):
    """torch.export: the program gives the eager outputs, for q and -q."""
    policy = _fitted().policy
    q = random_starts(policy, 16, 2.5, seed=9)
    with warnings.catch_warnings():  # torch's own note on shared weights in the archive
        warnings.filterwarnings("ignore", "No complete tensor found", UserWarning)
        lsdtorch.export_policy(policy, tmp_path / "ori.pt2", example_batch=q)
        program = torch.export.load(tmp_path / "ori.pt2").module()
    other = random_starts(policy, 37, 2.5, seed=10)
    torch.testing.assert_close(program(other), policy(other), rtol=0, atol=1e-12)
    torch.testing.assert_close(program(-other), policy(other), rtol=0, atol=1e-12)


def test_goal_can_move():
    """A new goal keeps the motion's world-frame rotation vectors relative to it."""
    policy = _fitted().policy
    old = policy.goal.clone()
    q = random_starts(policy, 20, 2.5, seed=11)
    r = policy.tangent_state(q)
    w = policy(q)
    new = quaternion_exp(torch.tensor([-1.0, 0.2, 0.4], dtype=D))
    try:
        policy.goal = new
        torch.testing.assert_close(policy(policy.from_tangent(r)), w, rtol=0, atol=1e-12)
        with pytest.raises(DataError, match="goal: expected unit vectors"):
            policy.goal = 2 * new
    finally:
        policy.goal = old


def test_verify_orientation_takes_the_fits_certificate():
    """The fit's certified angle is reused (not proved again) and gives the report a
    fresh proof gives; anything else is a clear error."""
    res = _fitted()
    kwargs = dict(tangent=res.fit.verification, horizon=res.data.horizon, n_starts=50)
    again = verify_orientation(res.policy, **kwargs)
    reused = verify_orientation(res.policy, certificate=res.certificate, **kwargs)
    assert reused.certificate is res.certificate
    assert again.certificate.angle == reused.certificate.angle
    assert again.converged == reused.converged == 50
    with pytest.raises(ConfigError, match="certificate: expected a CutCertificate"):
        verify_orientation(res.policy, certificate=1.0, **kwargs)
