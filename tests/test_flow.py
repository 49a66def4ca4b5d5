"""The energy objective's flow term J^lf (lsdtorch.learn.energy_stage.flow_rows)."""

from __future__ import annotations

import warnings

import numpy as np
import torch

from lsdtorch import FitConfig, fit, load_lasa
from lsdtorch.check.metrics import score
from lsdtorch.learn.energy_stage import energy_bases, energy_objective, flow_rows
from lsdtorch.learn.fit import _canonical_problem
from lsdtorch.learn.frame import candidate_frames
from lsdtorch.learn.problem import unit
from lsdtorch.learn.qp import least_squares
from lsdtorch.models.energy import Energy


def _problem(**settings):
    demos = load_lasa("Sshape")
    config = FitConfig(verbose=False, **settings)
    frame = next(iter(candidate_frames(demos, config.axes)))
    return _canonical_problem(demos, config, None, None, frame)[0]


def test_flow_rows_are_the_weighted_directional_slope_of_v():
    """Each row times the weights is ``-grad V(x) . v_hat(near(x))`` times the square root
    of ``exp(-d^2 / (2 r^2))``, with ``grad V`` by autograd of a random energy."""
    problem = _problem()
    energy = Energy(energy_bases(problem))
    gen = torch.Generator().manual_seed(0)
    theta = torch.rand(energy.n_vars, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        energy.weights.copy_(theta)
    R, root = flow_rows(problem, energy)
    x = problem.objective_points
    idx = problem.nearest(x)
    v, ok = unit(problem.xi_dot[idx])
    xo = x[ok].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(energy(xo).sum(), xo)
    d = (xo.detach() - problem.xi[idx[ok]]).norm(dim=-1)
    r = problem.config.energy.flow_radius * problem.length
    expected = -(g * v[ok]).sum(-1) * torch.exp(-(d**2) / (4 * r**2))
    torch.testing.assert_close(R @ theta, expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(root, torch.exp(-(d**2) / (4 * r**2)), rtol=1e-12, atol=0.0)


def test_flow_zero_is_the_papers_objective():
    """``energy.flow=0`` gives eq. (14)'s ``(P, q)`` exactly; the default in 2-D adds the
    term with weight ``1 - alpha`` (``flow = 1``); beyond 2-D it is off."""
    problem = _problem(**{"energy.flow": 0.0})
    energy = Energy(energy_bases(problem))
    P0, q0 = energy_objective(problem, energy)
    c = problem.config.energy
    u, ok = unit(problem.near_points - problem.objective_points)
    R_lp = -energy.grad_features_along(problem.objective_points[ok], u[ok])
    vhat, okd = unit(problem.xi_dot)
    R_ld = -energy.grad_features_along(problem.xi[okd], vhat[okd])
    paper = [
        (R_lp, torch.full((len(R_lp),), c.beta, dtype=torch.float64), c.alpha),
        (R_ld, torch.ones(len(R_ld), dtype=torch.float64), 1 - c.alpha),
    ]
    P, q = least_squares(paper, c.ridge)
    np.testing.assert_allclose(P0, P, rtol=1e-12, atol=0)
    np.testing.assert_allclose(q0, q, rtol=1e-12, atol=0)
    flowing = _problem()
    P1, q1 = energy_objective(flowing, energy)
    R_lf, t_lf = flow_rows(flowing, energy)
    assert flowing.config.energy.resolved_flow(2) == 1.0
    P, q = least_squares(paper + [(R_lf, t_lf, 1.0 - c.alpha)], c.ridge)
    np.testing.assert_allclose(P1, P, rtol=1e-12, atol=0)
    np.testing.assert_allclose(q1, q, rtol=1e-12, atol=0)
    assert FitConfig().energy.resolved_flow(3) == 0.0
    assert FitConfig(**{"energy.flow": 0.5}).energy.resolved_flow(3) == 0.5


def test_a_start_beside_the_demonstrations_follows_them():
    """LASA Leaf_2 without its demonstration 0: without the flow term the held-out start's
    flow cuts across to the goal (929 mm^2 of swept area); with it, it follows the
    demonstrated approach (142 mm^2).  Both verified."""
    demos = load_lasa("Leaf_2")
    train, held = demos.subset(range(1, demos.n_demos)), demos.subset([0])
    small = {"verification.starts": 16, "verbose": False}
    areas = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for flow in (0.0, 1.0):
            result = fit(train, **small, **{"energy.flow": flow})
            assert result.verified
            areas[flow] = score(result.policy, held, dtw=False).sea
    assert areas[1.0] < 0.3 * areas[0.0], areas
