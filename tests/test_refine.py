"""Trajectory-level refinement (lsdtorch.learn.refine): the loss falls, the certificate stays."""

from __future__ import annotations

import doctest
import math
import warnings

import numpy as np
import pytest
import torch
from conftest import SMALL as SMALL_FIT

import lsdtorch.learn.refine as refine_module
from lsdtorch import FitConfig, fit, load_lasa
from lsdtorch.check.metrics import reproduce, score
from lsdtorch.datasets import Demonstrations
from lsdtorch.exceptions import ConfigError, DataError, ShapeError
from lsdtorch.learn.controller_stage import ControllerSearch
from lsdtorch.learn.fit import _canonical_problem
from lsdtorch.learn.refine import TrajectoryLoss, energy_qp_step

F64 = torch.float64
#: Two demonstrations of Angle, every 10th point (100 points each), a small fit; the
#: refinement's mechanics on the demonstrations it sees (the held-out selection: below).
SMALL = {**SMALL_FIT, "refinement.stride": 5, "refinement.folds": 0}


def _short() -> Demonstrations:
    d = load_lasa("Angle")
    return Demonstrations(
        [p[::10] + d.goal for p in d.positions[:2]],
        dt=10 * float(d.dts()[0][0]),
        shift_to_goal=True,
    )


@pytest.fixture(scope="module")
def fits():
    demos = _short()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fit(demos, **SMALL)
        refined = fit(demos, **{**SMALL, "refinement.iterations": 4, "refinement.energy_steps": 1})
    return demos, plain, refined


def _problem(demos, result):
    problem, _ = _canonical_problem(demos, result.config, None, None, result.policy.frame)
    return problem


def test_refinement_lowers_the_loss_and_reports_it(fits):
    demos, plain, refined = fits
    rep = refined.refinement
    assert plain.refinement is None
    assert rep.loss_after < 0.97 * rep.loss_before, rep.summary()
    # the reported losses are the loss of the policies (data units squared), the offset
    # starts' rows included
    offset = refined.config.refinement.start_offset
    assert offset == 0.5
    loss = TrajectoryLoss(_problem(demos, refined).demos, stride=5, start_offset=offset)
    area = float(refined.policy.frame.length) ** 2
    with torch.no_grad():
        before = float(loss(plain.policy)) * area
        after = float(loss(refined.policy)) * area
    torch.testing.assert_close(before, rep.loss_before, rtol=1e-9, atol=0.0)
    torch.testing.assert_close(after, rep.loss_after, rtol=1e-9, atol=0.0)
    assert rep.iterations == 4 and rep.energy_steps == 1 and rep.rollouts > 0
    assert "refine: loss" in refined.summary()
    # the SEA it compares is the benchmark's (score), and the refined one is lower
    assert rep.kept and rep.sea_refined < rep.sea_before, rep.summary()
    sea_plain = score(plain.policy, demos, dtw=False).sea
    torch.testing.assert_close(sea_plain, rep.sea_before, rtol=1e-9, atol=0.0)
    sea_refined = score(refined.policy, demos, dtw=False).sea
    torch.testing.assert_close(sea_refined, rep.sea_refined, rtol=1e-9, atol=0.0)


def test_refinement_in_metres_equals_millimetres(fits):
    """The refinement runs in the canonical frame: the same motion in metres gives the same
    refined SEA (times 1e-6) and the same decisions, like the plain fit."""
    demos, _, refined = fits
    metres = Demonstrations(
        [1e-3 * (p + demos.goal) for p in demos.positions],
        times=demos.times,
        goal=1e-3 * demos.goal,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        met = fit(metres, **{**SMALL, "refinement.iterations": 4, "refinement.energy_steps": 1})
    a, b = refined.refinement, met.refinement
    assert met.verified and refined.verified
    assert (b.kept, b.energy_accepted, b.iterations) == (a.kept, a.energy_accepted, a.iterations)
    torch.testing.assert_close(b.sea_before / 1e-6, a.sea_before, rtol=1e-4, atol=0.0)
    torch.testing.assert_close(b.sea_refined / 1e-6, a.sea_refined, rtol=1e-2, atol=0.0)
    sea = score(met.policy, metres, dtw=False).sea
    torch.testing.assert_close(sea, b.sea_refined, rtol=1e-9, atol=0.0)


def test_a_refinement_that_raises_the_sea_keeps_the_plain_fit(fits, monkeypatch):
    """The loss is a surrogate on a coarser time grid; when the refined policy's SEA is not
    lower (here: a metric that says so), the result is the plain fit, outputs and reports."""
    demos, plain, _ = fits
    seen = []
    real = refine_module.swept_areas

    def worse(policy, problem, frame, thetas=None):
        out = real(policy, problem, frame, thetas)
        seen.extend(out)
        return [float(len(seen) - len(out) + i + 1) for i in range(len(out))]  # rising

    monkeypatch.setattr(refine_module, "swept_areas", worse)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept = fit(demos, **{**SMALL, "refinement.iterations": 2})
    rep = kept.refinement
    assert len(seen) == 1 + len(rep.sea_checked) and not rep.kept
    assert "kept the plain fit" in rep.message
    assert rep.loss_after == rep.loss_before
    x = plain.policy.goal + 20 * torch.randn(
        64, 2, generator=torch.Generator().manual_seed(0), dtype=F64
    )
    torch.testing.assert_close(kept.policy(x), plain.policy(x), rtol=0, atol=0)
    assert kept.controller.iterations == plain.controller.iterations and kept.verified


def test_the_iterate_of_lowest_full_resolution_sea_is_kept(fits, monkeypatch):
    """The SQP's best iterate at each third of its iterations is scored at full resolution;
    the lowest wins even when it is not the last (here a metric that ranks the first
    lowest): the policy is that iterate, its real SEA the recorded one."""
    demos, _, _ = fits
    seen = []
    real = refine_module.swept_areas

    def first_lowest(policy, problem, frame, thetas=None):
        out = real(policy, problem, frame, thetas)
        weights = [policy.base.weights] if thetas is None else list(thetas)
        seen.extend(zip(out, [w.detach().clone() for w in weights], strict=True))
        return [100.0, 10.0, 50.0, 70.0][len(seen) - len(out) : len(seen)]

    monkeypatch.setattr(refine_module, "swept_areas", first_lowest)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(demos, **{**SMALL, "refinement.iterations": 6})
    rep = r.refinement
    assert len(rep.sea_checked) == 3 and len(seen) == 4, rep.sea_checked
    assert rep.kept and rep.sea_refined == 10.0
    torch.testing.assert_close(r.policy.base.weights, seen[1][1], rtol=0, atol=0)
    assert not torch.equal(seen[1][1], seen[3][1])  # the last iterate was another
    torch.testing.assert_close(score(r.policy, demos, dtw=False).sea, seen[1][0], rtol=1e-9, atol=0)
    assert r.verified


def test_refinement_keeps_f0_the_stage_rows_and_the_verification(fits):
    demos, plain, refined = fits
    policy = refined.policy
    zero = torch.zeros(1, 2, dtype=F64)
    torch.testing.assert_close(policy.base(zero), torch.zeros(1, 2, dtype=F64), atol=1e-12, rtol=0)
    # at the goal (data units, through the frame: round-off of the transform only)
    torch.testing.assert_close(policy(policy.goal[None]), zero, atol=1e-9, rtol=0)
    theta = policy.base.weights.detach().numpy()
    rows = refined.controller.rows
    assert rows is not None and len(rows) > 0
    assert (rows.G @ theta <= rows.h + 1e-9 * np.abs(rows.h).max()).all()
    # every stage-2 check (not only the rows kept) is clean at the refined weights
    problem = _problem(demos, refined)
    search = ControllerSearch(
        problem, policy.base, float(policy.law.sigma), float(policy.law.descent_cap)
    )
    assert len(search(theta)) == 0
    assert plain.verified and refined.verified, refined.summary()
    assert not np.allclose(theta, plain.policy.base.weights.numpy())  # it did move


def _kept(rows, w) -> bool:
    return bool((rows.G @ w <= rows.h + 1e-8 * max(np.abs(rows.h).max(initial=0.0), 1.0)).all())


def test_energy_refinement_keeps_the_cut_set(fits):
    demos, plain, refined = fits
    w = refined.policy.energy_model.weights.detach().numpy()
    assert refined.refinement.energy_steps == 1
    assert _kept(plain.energy.rows, w) and _kept(refined.energy.rows, w)
    assert _spurious_minima(refined.policy.energy_model, _problem(demos, refined)) == 0


def _spurious_minima(energy, problem) -> int:
    """Strict local minima of V on a grid 4 times finer than eps (goal excluded): an
    independent check of the energy search."""
    eps = problem.eps / 4
    grid = problem.region.grid(problem.demos.goal, eps)
    V = energy(grid.points).reshape(*grid.shape)
    pad = torch.nn.functional.pad(V[None, None], (1, 1, 1, 1), value=float("inf"))[0, 0]
    neighbours = torch.stack(
        [
            pad[1 + i : pad.shape[0] - 1 + i, 1 + j : pad.shape[1] - 1 + j]
            for i in (-1, 0, 1)
            for j in (-1, 0, 1)
            if (i, j) != (0, 0)
        ]
    )
    minima = V < neighbours.amin(0)
    minima[[0, -1], :] = False  # a boundary node is no minimum of V on R^n
    minima[:, [0, -1]] = False
    minima = minima.reshape(-1)
    far = grid.points.norm(dim=-1) > 2 * eps
    return int((minima & far).sum())


def test_energy_step_finds_no_new_minimum_planted(fits):
    """A planted loss that wants a pit of V at a point off the demonstrations: the step
    keeps the certificate (the search's cuts), while the same QP without it makes a minimum."""
    demos, plain, _ = fits
    problem = _problem(demos, plain)
    energy = plain.policy.energy_model
    assert _spurious_minima(energy, problem) == 0
    pit = torch.tensor([[0.3, -0.35]], dtype=F64)  # canonical, inside the region
    grad = energy.value_features(pit)[0].numpy()  # lowering V(pit) lowers the loss ...
    drop = 30.0 * float(energy(pit))  # ... by drop / 2 when the model's step is taken
    new, rep = energy_qp_step(problem, energy, grad, drop, plain.energy.rows)
    assert rep.converged
    assert float(new(pit)) < float(energy(pit))  # the step moved where the loss asked
    assert _spurious_minima(new, problem) == 0
    assert len(rep.rows) > len(plain.energy.rows)  # the search cut the planted pit
    assert _kept(plain.energy.rows, new.weights.detach().numpy())
    # a second step from there keeps the first one's cut set
    pit2 = torch.tensor([[0.2, 0.2]], dtype=F64)
    grad2 = new.value_features(pit2)[0].numpy()
    newer, rep2 = energy_qp_step(problem, new, grad2, 30.0 * float(new(pit2)), rep.rows)
    assert rep2.converged and _kept(rep.rows, newer.weights.detach().numpy())
    assert _spurious_minima(newer, problem) == 0

    # more damping, a shorter step, still certified (the retries of an energy step)
    w0 = energy.weights.detach()
    short, rep4 = energy_qp_step(problem, energy, grad, drop, plain.energy.rows, damping=4.0)
    assert rep4.converged and _spurious_minima(short, problem) == 0
    assert _kept(plain.energy.rows, short.weights.detach().numpy())
    assert (short.weights.detach() - w0).norm() < (new.weights.detach() - w0).norm()

    # the planted case is a real one: without the re-run search the same QP makes a minimum
    class NoSearch:
        def __init__(self, *args):
            pass

        def __call__(self, theta):
            return refine_module.Cuts.none(len(theta))

    orig = refine_module.EnergySearch
    refine_module.EnergySearch = NoSearch
    try:
        bare, _ = energy_qp_step(problem, energy, grad, drop, plain.energy.rows)
    finally:
        refine_module.EnergySearch = orig
    assert _spurious_minima(bare, problem) > 0


def test_rollout_gradients_match_finite_differences(fits):
    demos, plain, _ = fits
    problem = _problem(demos, plain)
    tiny = Demonstrations(
        [p[:30] for p in problem.demos.positions[:1]],
        times=[problem.demos.times[0][:30]],
        goal=[0.0, 0.0],
        goal_tol=10.0,
        shift_to_goal=True,
    )
    loss = TrajectoryLoss(tiny, stride=6)
    policy = plain.policy
    theta = policy.base.weights.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda th: loss(policy, th), (theta,), eps=1e-7, atol=1e-7, rtol=1e-4
    )
    w = policy.energy_model.weights.detach().clone().requires_grad_(True)
    th = theta.detach()
    assert torch.autograd.gradcheck(
        lambda w: loss(policy, th, w), (w,), eps=1e-7, atol=1e-7, rtol=1e-4
    )


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "modules"])
@pytest.mark.parametrize("scheme", ["heun", "euler"])
def test_adjoint_gradient_equals_autograd_through_the_rollout(fits, scheme, compiled, monkeypatch):
    """Rollouts.gradient (the adjoint of the steps, the Jacobians from one batched pass
    through the modules, after a compiled rollout or the modules' own) is the gradient of
    backpropagating through every step, for any candidate of a batch, in the controller
    weights and in the energy weights."""
    if not compiled:
        from lsdtorch.models import fused

        monkeypatch.setattr(fused, "supported", lambda policy, dtype=None: False)
    demos, plain, _ = fits
    loss = TrajectoryLoss(_problem(demos, plain).demos, stride=7, scheme=scheme)
    policy = plain.policy
    theta = policy.base.weights.detach()
    w = policy.energy_model.weights.detach()
    thetas = torch.stack([theta, 1.04 * theta, 0.97 * theta])
    weights = torch.stack([w, 1.02 * w, 0.99 * w])
    run = loss.run(policy, thetas, weights)
    for k in (0, 2):
        for wrt, x in (("controller", thetas[k]), ("energy", weights[k])):
            x = x.clone().requires_grad_(True)
            with torch.enable_grad():
                if wrt == "controller":
                    value = loss(policy, x, weights[k])
                else:
                    value = loss(policy, thetas[k], x)
                (expected,) = torch.autograd.grad(value, x)
            torch.testing.assert_close(run.values[k], value.detach(), rtol=1e-12, atol=0.0)
            scale = float(expected.abs().max())
            torch.testing.assert_close(
                run.gradient(k, wrt), expected, rtol=1e-8, atol=1e-10 * scale
            )
    with pytest.raises(ConfigError, match="wrt: 'energy' needs"):
        loss.run(policy, theta).gradient(0, "energy")
    with pytest.raises(ConfigError, match="wrt: expected"):
        run.gradient(0, "both")
    with pytest.raises(ConfigError, match="k: expected a candidate 0 <= k < 3, got 3"):
        run.gradient(3)
    with pytest.raises(ShapeError, match="energy_weights: expected 1 or 3 candidates"):
        loss.run(policy, thetas, weights[:2])


def test_adjoint_gradient_in_three_dimensions():
    """The adjoint takes one backward pass per dimension: the same gradient as autograd
    through the rollout for a 3-D policy (LASA Angle lifted off its plane)."""
    d = load_lasa("Angle")
    lift = [
        torch.cat([p, 0.3 * p[:, :1] + 5 * torch.sin(p[:, 1:2] / 20)], -1) for p in d.positions[:3]
    ]
    goal = torch.cat([d.goal, torch.zeros(1, dtype=d.goal.dtype)])
    demos = Demonstrations([p + goal for p in lift], times=d.times[:3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fit(
            demos, verbose=False, **{"verification.starts": 0, "verification.subdivision": 1}
        )
    policy = plain.policy
    loss = TrajectoryLoss(_problem(demos, plain).demos, stride=25)
    theta = policy.base.weights.detach()
    run = loss.run(policy, theta)
    x = theta.clone().requires_grad_(True)
    with torch.enable_grad():
        (expected,) = torch.autograd.grad(loss(policy, x), x)
    scale = float(expected.abs().max())
    torch.testing.assert_close(run.gradient(0), expected, rtol=1e-8, atol=1e-10 * scale)


def test_loss_is_the_benchmark_sea_and_tracks_it(fits):
    """The loss measures with the benchmark's quadrilaterals, and its Heun rollout on the
    coarse grid follows the full-resolution Euler reproduction the benchmark scores."""
    demos, plain, _ = fits
    problem = _problem(demos, plain)
    policy, frame = plain.policy, plain.policy.frame
    fine = TrajectoryLoss(problem.demos, stride=1)
    zhat = torch.stack(
        [frame.to_canonical(r) for r in reproduce(policy, demos)]
    )  # the benchmark's reproductions, canonical
    from lsdtorch.check.metrics import swept_error_area

    area = float(frame.length) ** 2
    torch.testing.assert_close(
        fine.areas(zhat) * area,
        swept_error_area(reproduce(policy, demos), demos),
        rtol=1e-9,
        atol=1e-12,
    )
    full = refine_module.swept_areas(policy, problem, frame)[0]
    # the refinement's SEA (canonical, batched) is the benchmark's score
    torch.testing.assert_close(full, score(policy, demos, dtw=False).sea, rtol=1e-9, atol=0.0)
    theta = policy.base.weights.detach()
    both = refine_module.swept_areas(policy, problem, frame, torch.stack([theta, 0.9 * theta]))
    torch.testing.assert_close(both[0], full, rtol=1e-12, atol=0.0)
    assert both[1] != both[0]
    with torch.no_grad():
        coarse = float(TrajectoryLoss(problem.demos, stride=5)(policy)) * area
    assert abs(coarse - full) < 0.05 * full, (coarse, full)


def test_batched_candidates_equal_one_at_a_time(fits):
    demos, plain, _ = fits
    loss = TrajectoryLoss(_problem(demos, plain).demos, stride=10)
    policy = plain.policy
    theta = policy.base.weights.detach()
    cands = torch.stack([theta, 1.05 * theta, 0.95 * theta])
    with torch.no_grad():
        batched = loss(policy, cands)
        single = torch.stack([loss(policy, t) for t in cands])
        default = loss(policy)
    torch.testing.assert_close(batched, single, rtol=1e-12, atol=0)
    torch.testing.assert_close(default, single[0], rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("refinement.iterations", -1, "refinement.iterations: expected"),
        ("refinement.energy_steps", 1.5, "refinement.energy_steps: expected"),
        ("refinement.stride", 0, "refinement.stride: expected"),
    ],
)
def test_config_errors(field, value, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**{field: value})


def test_trajectory_loss_errors_and_doctest():
    with pytest.raises(ConfigError, match="demos: expected"):
        TrajectoryLoss([1, 2])
    with pytest.raises(ConfigError, match="scheme: expected"):
        TrajectoryLoss(Demonstrations([torch.rand(3, 2, dtype=F64)], dt=0.1), scheme="rk4")
    result = doctest.testmod(refine_module, raise_on_error=False, verbose=False)
    assert result.attempted > 0 and result.failed == 0


def test_savitzky_golay_intake_smooths_noise_and_validates():
    t = torch.linspace(0, 1, 200, dtype=F64)
    clean = torch.stack([torch.cos(3 * t), torch.sin(2 * t)], -1)
    clean = clean - clean[-1]
    noise = 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    noise[0] = noise[-1] = 0.0
    raw = Demonstrations([clean + noise], dt=0.005, goal=[0.0, 0.0], smooth=None)
    smooth = Demonstrations([clean + noise], dt=0.005, goal=[0.0, 0.0], smooth=21)
    err_raw = (raw.positions[0] - clean).norm(dim=-1).mean()
    err_smooth = (smooth.positions[0] - clean).norm(dim=-1).mean()
    assert err_smooth < 0.5 * err_raw
    torch.testing.assert_close(smooth.positions[0][[0, -1]], clean[[0, -1]], rtol=0, atol=1e-12)
    for bad in (4, 20, True, "cubic"):
        with pytest.raises(DataError, match="smooth: expected an odd window"):
            Demonstrations([clean], dt=0.005, smooth=bad)
    with pytest.raises(DataError, match="smooth: expected demonstrations of at least 301"):
        Demonstrations([clean], dt=0.005, smooth=301)


def test_a_refined_policy_that_fails_the_verification_gives_way_to_the_plain_fit(fits, monkeypatch):
    """The refinement keeps the certificate by construction, not every check of the
    verification: when the refined policy fails one and the plain fit passes, fit returns
    the plain fit, verified, and says why."""
    import importlib

    fit_module = importlib.import_module("lsdtorch.learn.fit")  # the module, not the function
    demos, plain, _ = fits
    real = fit_module.verify_policy
    seen = []

    def verify(policy, **kw):
        report = real(policy, **kw)
        seen.append(policy)
        if len(seen) == 1:  # the refined policy: make one check fail
            report.goal_min_eigenvalue = -1.0
        return report

    monkeypatch.setattr(fit_module, "verify_policy", verify)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fit(demos, **{**SMALL, "refinement.iterations": 2})
    assert len(seen) == 2 and seen[0] is not seen[1]
    assert result.verified and result.policy is seen[1]
    rep = result.refinement
    assert not rep.kept and "failed the verification" in rep.message, rep.message
    torch.testing.assert_close(
        result.policy.base.weights, plain.policy.base.weights, rtol=0.0, atol=0.0
    )
    assert "plain fit kept" in rep.summary()


def test_choose_length_never_picks_a_length_worse_than_plain_on_average():
    ratios = np.array(
        [
            [1.0, 1.0, 0.70, 0.60, 0.90, 0.30],  # held-out demonstration 0
            [1.0, 1.0, 1.02, 0.95, 0.97, 1.10],  # demonstration 1: lengths 2 and 5 raise it
        ]
    )
    # tolerance 1: lowest mean among the lengths that raise no demonstration
    assert refine_module.choose_length(ratios, 1.0) == 3
    assert refine_module.choose_length(ratios[:, :3], 1.0) == 0  # only a worse one: plain
    assert refine_module.choose_length(np.ones((2, 4)), 1.0) == 0  # ties: the shortest
    # a demonstration may lose up to the tolerance if the mean falls most (5: mean 0.70)
    assert refine_module.choose_length(ratios, 1.05) == 3  # 5 raises one by 1.1x
    assert refine_module.choose_length(ratios, 1.2) == 5
    lose_on_average = np.array([[1.0, 0.9], [1.0, 1.15]])  # one within 1.2x, mean 1.025
    assert refine_module.choose_length(lose_on_average, 1.2) == 0
    assert refine_module.choose_length(np.array([[1.0, 0.8], [1.0, 1.15]]), 1.2) == 1
    with pytest.raises(ConfigError, match="refinement.folds: expected 0 .* got 1"):
        FitConfig(**{"refinement.folds": 1})
    with pytest.raises(ConfigError, match="refinement.tolerance: expected a number >= 1, got 0.9"):
        FitConfig(**{"refinement.tolerance": 0.9})
    with pytest.raises(ConfigError, match="refinement.tolerance: expected a positive number"):
        FitConfig(**{"refinement.tolerance": math.inf})
    with pytest.raises(ConfigError, match="refinement.start_offset: expected a non-negative"):
        FitConfig(**{"refinement.start_offset": -0.5})


def test_the_loss_rolls_out_from_starts_beside_the_demonstrations():
    """``start_offset``: two more rows per demonstration, its own points from its start
    moved that fraction towards and away from the nearest other start; the rows of the
    demonstrations' own starts are the loss without offset."""
    demos = load_lasa("Angle").subset([0, 1, 4])
    plain = TrajectoryLoss(demos, stride=20)
    loss = TrajectoryLoss(demos, stride=20, start_offset=0.5)
    assert loss.xi.shape == (9,) + tuple(plain.xi.shape[1:])
    torch.testing.assert_close(loss.xi[:3], plain.xi, rtol=0.0, atol=0.0)
    torch.testing.assert_close(loss.xi[3:, 1:], plain.xi[:, 1:].repeat(2, 1, 1), rtol=0.0, atol=0.0)
    torch.testing.assert_close(loss.dt, plain.dt.repeat(3, 1), rtol=0.0, atol=0.0)
    start = plain.xi[:, 0]
    for i in range(3):
        gaps = [(float((start[j] - start[i]).norm()), j) for j in range(3) if j != i]
        near = start[min(gaps)[1]]
        torch.testing.assert_close(loss.xi[3 + i, 0], start[i] + 0.5 * (near - start[i]))
        torch.testing.assert_close(loss.xi[6 + i, 0], start[i] - 0.5 * (near - start[i]))
    # the demonstrations themselves score 0 from their own starts, not from the moved ones
    areas = loss.areas(loss.xi)
    torch.testing.assert_close(areas[:3], torch.zeros(3, dtype=F64), rtol=0.0, atol=0.0)
    single = TrajectoryLoss(demos.subset([0]), stride=20, start_offset=0.5)
    assert single.xi.shape == plain.xi[:1].shape  # one demonstration: nothing to offset by
    with pytest.raises(ConfigError, match="start_offset: expected a non-negative number"):
        TrajectoryLoss(demos, start_offset=-1.0)


def test_held_out_selection_keeps_the_held_out_sea_at_or_below_the_plain_fit():
    """Four demonstrations, two folds: whatever length is chosen has, on each held-out
    demonstration, a SEA no higher than the plain fit's -- and the chosen policy's own
    held-out SEA is what the report says."""
    d = load_lasa("Worm")
    demos = Demonstrations(
        [p[::10] + d.goal for p in d.positions[:4]],
        dt=10 * float(d.dts()[0][0]),
        shift_to_goal=True,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(demos, **{**SMALL, "refinement.iterations": 6, "refinement.folds": 2})
    rep = r.refinement
    assert len(rep.held_out) == 2
    assert [h["held_out"] for h in rep.held_out] == [[0, 2], [1, 3]]
    ratios = np.array([c for h in rep.held_out for c in h["demonstrations"]])
    assert ratios.shape == (4, 1 + 1 + 6)  # one row per held-out demonstration
    np.testing.assert_array_equal(ratios[:, 0], 1.0)
    for h in rep.held_out:  # each fold's mean SEA ratio, from its demonstrations' areas
        assert len(h["ratio"]) == 1 + 1 + 6 and len(h["demonstrations"]) == 2
    j = refine_module.choose_length(ratios, r.config.refinement.tolerance)
    assert (ratios[:, j] <= r.config.refinement.tolerance).all()
    assert j == 0 or ratios[:, j].mean() < 1.0  # never worse than the plain fit on average
    if j == 0:
        assert not rep.kept and "kept the plain fit" in rep.message
        # the best length tried, by the controller iterations (column 1 is the plain fit
        # again without energy steps), with its figures
        b = 2 + int(np.argmin(ratios[:, 2:].mean(0)))
        assert (
            f"{b - 1} controller iterations: {ratios[:, b].mean():.3f} x the plain fit's, "
            f"worst demonstration {ratios[:, b].max():.3f} x" in rep.message
        )
    else:
        assert rep.held_out_ratio == pytest.approx(ratios[:, j].mean())
        assert f"{j - 1} of 6 controller iterations" in rep.message
    assert r.verified, r.summary()


def test_the_refinement_from_offset_starts_keeps_a_new_start_on_its_path():
    """LASA Saeghe without demonstration 0, which starts beyond all the others: refined
    from the demonstrations' own starts only (``start_offset=0``) the field fits the six
    (in sample far below the plain fit) and sends the new start far off its path; with
    the offset starts (the default 0.5) the refined fit still gains in sample and stays
    near the plain fit's SEA on the held-out demonstration (measured: plain 172.6 mm²,
    offset 0.5: 181.9, offset 0: 924.5)."""
    demos = load_lasa("Saeghe")
    train, held = demos.subset(list(range(1, demos.n_demos))), demos.subset([0])

    def held_and_in_sample(**kw):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = fit(train, verbose=False, **kw)
        assert r.verified, r.summary()
        return score(r.policy, held, dtw=False).sea, score(r.policy, train, dtw=False).sea

    plain_held, plain_in = held_and_in_sample(**{"refinement.iterations": 0})
    offset_held, offset_in = held_and_in_sample()  # the default: 10 iterations, offset 0.5
    bare_held, bare_in = held_and_in_sample(
        **{"refinement.iterations": 10, "refinement.start_offset": 0.0}
    )
    assert bare_in < 0.8 * plain_in and bare_held > 2.0 * plain_held  # over-fitted
    assert offset_in < 0.8 * plain_in and offset_held < 1.1 * plain_held


def test_the_default_refines_in_the_plane_without_obstacles():
    """``refinement.iterations=None`` (the default): 10 in the plane, 0 in 3-D or with
    obstacles; a number given is kept as given; ``0`` is the fast option, the plain fit."""
    default = FitConfig().refinement
    assert default.iterations is None
    assert default.resolved_iterations(2) == 10 and default.on(2)
    assert default.resolved_iterations(3) == 0 and not default.on(3)
    assert default.resolved_iterations(2, obstacles=True) == 0
    fast = FitConfig(**{"refinement.iterations": 0}).refinement
    assert fast.resolved_iterations(2) == 0 and not fast.on(2)
    assert FitConfig(**{"refinement.iterations": 4}).refinement.resolved_iterations(3) == 4
    demos = _short()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        small = {k: v for k, v in SMALL.items() if k != "refinement.iterations"}
        refined = fit(demos, **small)
        plain = fit(demos, **{**small, "refinement.iterations": 0})
    assert refined.refinement is not None and plain.refinement is None
    assert refined.config.refinement.iterations is None  # the user's setting, as given
    assert 0 < refined.refinement.iterations <= 10  # the resolved 10 ran (no held-out folds)
    assert refined.verified and plain.verified
