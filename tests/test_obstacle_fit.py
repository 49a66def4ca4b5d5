"""Fits with obstacles (issue 4): both layouts of ``data/obstacle`` fitted once per module.

Data are in millimetres, so "converged" means within 1 mm of the goal.  Rollouts use
explicit Euler at ``dt = policy.max_step`` (half the largest Euler step the
runtime barrier covers, see ``docs/obstacles.md``); every state of every rollout is
checked against the obstacles.
"""

from __future__ import annotations

import copy
import io
import warnings
from pathlib import Path

import pytest
import torch

from lsdtorch.check.grid import energy_first_expansion, grid_local_minima
from lsdtorch.check.workspace import Workspace
from lsdtorch.datasets import load_npz
from lsdtorch.exceptions import DataError, QPSolveError
from lsdtorch.learn import FitConfig, fit, fit_energy
from lsdtorch.obstacles import Obstacles, ObstacleWarning, load_obstacles, sample_boundary

DATA = Path(__file__).resolve().parents[1] / "data" / "obstacle"
N_STARTS = 2000
TOL_MM = 1.0
MAX_TIME_S = 40.0

_FITS: dict[str, object] = {}


def _fit(tag: str):
    if tag not in _FITS:
        demos = load_npz(DATA / f"{tag}demos.npz")
        obstacles = load_obstacles(DATA / f"{tag}obstacles.json")
        with warnings.catch_warnings():
            warnings.simplefilter(
                "error", category=UserWarning
            )  # an unverified fit fails the tests
            result = fit(
                demos,
                obstacles=obstacles,
                verbose=False,
                **{"verification.starts": 0, "verification.subdivision": 2},
            )
        _FITS[tag] = (demos, obstacles, result)
    return _FITS[tag]


@pytest.fixture(scope="module", params=["", "blocked_"], ids=["c_shape", "blocked"])
def layout(request):
    return _fit(request.param)


def feasible_starts(policy, n: int, seed: int = 0) -> torch.Tensor:
    """``n`` uniform random starts in ``policy.region`` outside every obstacle."""
    gen = torch.Generator().manual_seed(seed)
    box = policy.region
    obstacles = policy.obstacles  # data coordinates
    out = []
    while sum(len(o) for o in out) < n:
        x = box[0] + torch.rand(2 * n, 2, generator=gen, dtype=torch.float64) * (box[1] - box[0])
        out.append(x[obstacles.feasible_mask(x)])
    return torch.cat(out)[:n]


@torch.no_grad()
def euler_until_converged(policy, x: torch.Tensor, dt: float, max_time: float, tol: float):
    """Euler from ``x``; returns (converged mask, entered mask, steps) -- every state checked."""
    goal, obstacles = policy.goal, policy.obstacles
    entered = obstacles.contains(x)
    done = (x - goal).norm(dim=-1) < tol
    steps = 0
    while steps < int(max_time / dt) and not done.all():
        x = x + dt * policy(x)
        steps += 1
        entered |= obstacles.contains(x)
        done |= (x - goal).norm(dim=-1) < tol
    return done, entered, steps


def test_fit_is_verified_and_reports(layout):
    _, _, result = layout
    rep = result.verification
    assert result.verified, result.summary()
    assert result.energy.converged and result.controller.converged
    assert (
        rep.boundary_samples > 0
        and rep.energy_boundary_violations == 0
        and rep.controller_boundary_violations == 0
    )
    assert any("boundary" in k for k in result.energy.cuts_by_kind), result.energy.cuts_by_kind
    print(f"\n{result.summary()}")


def test_rollouts_converge_and_never_enter(layout):
    _, _, result = layout
    policy = result.policy
    x0 = feasible_starts(policy, N_STARTS)
    assert len(x0) == N_STARTS
    done, entered, steps = euler_until_converged(policy, x0, policy.max_step, MAX_TIME_S, TOL_MM)
    print(
        f"\n{int(done.sum())}/{N_STARTS} within {TOL_MM} mm after {steps} Euler steps; {int(entered.sum())} entered an obstacle"
    )
    assert int(entered.sum()) == 0
    # every rollout, both layouts: the descent floor (policy.min_descent_speed, on by default
    # with obstacles) keeps the flow from crawling where V is nearly flat (docs/obstacles.md)
    assert bool(done.all()), (
        f"{int((~done).sum())} of {N_STARTS} rollouts not within {TOL_MM} mm, e.g. from {x0[~done][:5].tolist()}"
    )


def test_descent_floor_is_on_and_only_tightens_descent(layout):
    _, _, result = layout
    policy = result.policy
    assert policy.min_descent_speed is not None and policy.min_descent_speed > 0
    x = feasible_starts(policy, 4096, seed=2)
    z = policy.frame.to_canonical(x)  # the law works in the canonical frame
    # the continuous-time law (the step bound at policy.dt may shorten the descent where a
    # step of dt could climb: checked below)
    continuous = copy.deepcopy(policy.law)
    continuous.dt.fill_(0.0)
    E = policy.energy_model
    with torch.no_grad():
        value, g = E.value_and_grad(z)
        u = policy.base(z, energy_grad=g)
        v = continuous(E, z, u, value, g)  # before the barrier
        v_dt = policy.law(E, z, u, value, g)
    gn = g.norm(dim=-1)
    floor = policy.min_descent_speed * (z.norm(dim=-1) / policy.min_descent_radius).clamp_max(1.0)
    rate = -(g * v).sum(-1)
    margin = policy.sigma * gn * gn.clamp_max(policy.descent_cap)  # FitConfig.descent_margin
    assert bool((rate >= margin * (1 - 1e-9)).all())  # the descent condition still holds
    assert bool((rate >= floor * gn * (1 - 1e-9)).all())  # and the floor on the speed along -grad V
    # at the control period: still strict descent, and one step of dt lowers V
    assert bool(((g * v_dt).sum(-1) < 0).all())
    step = float(policy.law.dt)
    assert bool((E(z + step * v_dt) < value).all())


def test_no_spurious_minimum_on_the_feasible_grid(layout):
    demos, obstacles, result = layout
    policy, rep = result.policy, result.verification
    assert rep.grid_minima == 0 and rep.spurious_minima == []
    eps = rep.grid_eps * 2 / float(policy.frame.length)  # training spacing (verify_subdivision=2)
    grid = Workspace(*policy._region).grid(torch.zeros(2, dtype=torch.float64), eps)  # canonical
    feasible = policy.barrier.obstacles.feasible_mask(grid.points)
    values = policy.energy_model(grid.points)
    assert int(grid_local_minima(values, grid, feasible).sum()) == 0
    assert (
        energy_first_expansion(values, grid, feasible) is None
    )  # Algorithm 2's reference expansion


def test_equations_6_and_7_at_every_boundary_sample(layout):
    demos, _, result = layout
    policy = result.policy
    eps = result.verification.grid_eps * 2 / float(policy.frame.length)  # canonical
    for spacing in (
        eps / 2,
        eps / 4,
        eps / 8,
    ):  # training level 0, the verification's, training level 1
        pts, nrm = sample_boundary(policy.barrier.obstacles, spacing)  # canonical
        inside = Workspace(*policy._region).contains(pts)
        pts, nrm = pts[inside], nrm[inside]
        grad_n = (policy.energy_model.grad(pts) * nrm).sum(-1)
        f_n = (policy.base(pts) * nrm).sum(-1)
        assert (grad_n < 0).all(), (
            f"eq. (6) fails at {int((grad_n >= 0).sum())} of {len(pts)} samples (spacing {spacing:.3g})"
        )
        assert (f_n > 0).all(), (
            f"eq. (7) fails at {int((f_n <= 0).sum())} of {len(pts)} samples (spacing {spacing:.3g})"
        )


def test_saved_policy_carries_obstacles_and_moves_them_with_the_goal(layout):
    _, obstacles, result = layout
    policy = result.policy
    x = feasible_starts(policy, 64, seed=1)
    buf = io.BytesIO()
    torch.save(policy, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    assert isinstance(loaded.obstacles, Obstacles) and loaded.max_step == policy.max_step
    torch.testing.assert_close(loaded(x), policy(x), rtol=0, atol=0)
    torch.testing.assert_close(loaded.obstacles.vertices, obstacles.vertices)  # goal-relative
    offset = torch.tensor([7.0, -3.0], dtype=torch.float64)
    loaded.goal = loaded.goal + offset
    torch.testing.assert_close(loaded(x + offset), policy(x))


def test_start_inside_an_obstacle_is_pushed_out_and_said():
    _, obstacles, result = _fit("")
    policy = result.policy
    x0 = torch.tensor([[-40.0, -50.0]], dtype=torch.float64)  # inside the C's lower arm
    with pytest.raises(DataError, match="x0: expected states outside every obstacle .*got 1 of 1"):
        policy.barrier.check_outside(policy.frame.to_canonical(x0), "x0")
    with pytest.warns(ObstacleWarning, match="inside"):
        v = policy(x0)
    n = policy.obstacles.signed_distance_gradient(x0)
    assert float((v * n).sum()) > 0  # moving out


def test_goal_inside_or_on_an_obstacle_is_refused():
    demos = load_npz(DATA / "demos.npz")
    inside = Obstacles([[[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]]])
    with pytest.raises(DataError, match="goal: expected a point outside every obstacle.*inside"):
        fit_energy(demos, FitConfig(verbose=False), obstacles=inside)
    on = Obstacles([[[0.0, -5.0], [5.0, -5.0], [5.0, 5.0], [0.0, 5.0]]])
    with pytest.raises(DataError, match="goal: expected a point outside every obstacle.*on"):
        fit_energy(demos, FitConfig(verbose=False), obstacles=on)


def test_unreachable_region_is_refused():
    demos = load_npz(DATA / "demos.npz")
    # a wall right across the constraint region, below the demonstrations: cuts off the bottom
    wall = Obstacles([[[-500.0, -95.0], [500.0, -95.0], [500.0, -92.0], [-500.0, -92.0]]])
    with pytest.raises(DataError, match="cut off.*no flow can bring those states to the goal"):
        fit_energy(demos, FitConfig(verbose=False), obstacles=wall)


def test_demonstration_through_an_obstacle_is_refused():
    demos = load_npz(DATA / "demos.npz")
    block = Obstacles(
        [[[-60.0, -2.0], [-40.0, -2.0], [-40.0, 8.0], [-60.0, 8.0]]]
    )  # on the sliding path
    with pytest.raises(
        ValueError, match="demos: expected every demonstration point outside the obstacles"
    ):
        fit_energy(demos, FitConfig(verbose=False), obstacles=block)


def test_infeasible_obstacle_rows_say_so(monkeypatch):
    # The rows are homogeneous in the weights (a larger margin is met by scaling V), so a
    # structurally infeasible case is hard to build from data; make PIQP report it.
    import lsdtorch.learn.qp as qp

    solve = qp.solve_qp

    def infeasible_once_cut(P, q, G=None, h=None, *args, **kwargs):
        if G is not None:
            raise QPSolveError(
                "PIQP did not solve the QP: status Status.PIQP_PRIMAL_INFEASIBLE",
                status="infeasible",
            )
        return solve(P, q, G, h, *args, **kwargs)

    monkeypatch.setattr(qp, "solve_qp", infeasible_once_cut)
    demos = load_npz(DATA / "demos.npz")
    obstacles = load_obstacles(DATA / "obstacles.json")
    with pytest.raises(
        QPSolveError,
        match="with obstacles: the QP has no solution once the boundary rows of eq. \\(6\\)",
    ):
        fit_energy(demos, FitConfig(verbose=False), obstacles=obstacles)
