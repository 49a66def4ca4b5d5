"""The near-centre certificate (lsdtorch.check.near) and centres that follow the data
(lsdtorch.models.centers): soundness of every bound on sampled states, a planted minimum,
a brute-force grid, the budget guards, and a 3-D fit with data centres."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from lsdtorch._validation import budget
from lsdtorch.check.grid import grid_local_minima
from lsdtorch.check.near import (
    bowl_slope,
    directional_slope,
    goal_ball,
    near_critical_boxes,
    near_defects,
)
from lsdtorch.check.workspace import Workspace
from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.learn.config import FitConfig
from lsdtorch.models.basis import GaussianRBF
from lsdtorch.models.centers import (
    data_centers,
    farthest_point_sampling,
    local_widths,
    tube_points,
)
from lsdtorch.models.energy import Energy

D = torch.float64


def _random_energy(n: int, K: int, seed: int, scale: float = 0.4, shift: float = 0.0) -> Energy:
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(K, n, generator=g, dtype=D) + shift
    s = 0.3 + 0.4 * torch.rand(K, generator=g, dtype=D)
    w = torch.cat([torch.ones(1, dtype=D), scale * torch.randn(K, generator=g, dtype=D)])
    return Energy(GaussianRBF(c, s), w)


def _boxes(n: int, P: int, seed: int, spread: float = 3.0, size: float = 0.5):
    g = torch.Generator().manual_seed(seed)
    c = spread * (2 * torch.rand(P, n, generator=g, dtype=D) - 1)
    h = size * torch.rand(P, n, generator=g, dtype=D) + 1e-3
    return c, h


def _inside(c, h, m: int, seed: int) -> torch.Tensor:
    """``m`` uniform samples in each box (corners included): ``(P, m, n)``."""
    g = torch.Generator().manual_seed(seed)
    u = 2 * torch.rand(c.shape[0], m, c.shape[1], generator=g, dtype=D) - 1
    u[:, 0] = 1.0  # a corner
    u[:, 1] = -1.0
    return c[:, None] + h[:, None] * u


@pytest.mark.parametrize("n", [2, 3, 5])
def test_bowl_slope_bounds_every_sampled_state(n):
    energy = _random_energy(n, 12, seed=n)
    c, h = _boxes(n, 300, seed=10 + n)
    beta = bowl_slope(energy, c, h)
    z = _inside(c, h, 64, seed=20 + n)
    radial = (z * energy.grad(z)).sum(-1) / z.norm(dim=-1)  # (P, m)
    finite = torch.isfinite(beta)
    assert finite.any()
    # the bound holds at every sample (to rounding), and is sometimes positive (useful)
    assert bool((radial.min(-1).values[finite] >= beta[finite] - 1e-12).all())
    assert bool((beta > 0).any())


@pytest.mark.parametrize("n", [2, 3, 5])
def test_directional_slope_bounds_every_sampled_state(n):
    energy = _random_energy(n, 12, seed=3 * n)
    c, h = _boxes(n, 300, seed=30 + n, size=0.3)
    g = energy.grad(c)
    u = g / g.norm(dim=-1, keepdim=True)
    lower = directional_slope(energy, c, h, u)
    z = _inside(c, h, 64, seed=40 + n)
    along = (energy.grad(z) * u[:, None]).sum(-1)  # (P, m)
    assert bool((along.min(-1).values >= lower - 1e-12).all())
    assert bool((lower > 0).any())


def test_goal_ball_bounds_the_radial_slope():
    n = 3
    energy = _random_energy(n, 10, seed=5, scale=0.1, shift=2.0)  # RBFs away from the goal
    # V(0) = 0 and grad V(0) = 0 are not needed for the bound, only g0 = |grad V(0)|
    rho, mu, g0 = goal_ball(energy)
    assert rho > 0 and mu > 0
    g = torch.Generator().manual_seed(0)
    d = torch.randn(4000, n, generator=g, dtype=D)
    z = d / d.norm(dim=-1, keepdim=True) * rho * torch.rand(4000, 1, generator=g, dtype=D)
    lhs = (z * energy.grad(z)).sum(-1)
    r = z.norm(dim=-1)
    assert bool((lhs >= mu * r * r - g0 * r - 1e-12).all())


def test_a_point_far_from_every_centre_provably_has_positive_radial_slope():
    centers = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]], dtype=D)
    energy = Energy(GaussianRBF(centers, 0.3), torch.tensor([1.0, -3.0, 2.0], dtype=D))
    c = torch.tensor([[4.0, 4.0, -3.0]], dtype=D)
    h = torch.full((1, 3), 0.5, dtype=D)
    beta = bowl_slope(energy, c, h)
    # every RBF is bounded: near the bowl's own slope 2 |z| (|z| >= 6.4 - 0.5 sqrt 3)
    assert float(beta) > 2 * (float(c.norm()) - 0.5 * math.sqrt(3)) - 1e-6
    z = _inside(c, h, 256, seed=1)[0]
    assert bool(((z * energy.grad(z)).sum(-1) > 0).all())


def _planted(n: int) -> tuple[Energy, torch.Tensor]:
    """A bowl with a deep narrow pit at ``c``: a spurious minimum next to the centre."""
    c = torch.zeros(1, n, dtype=D)
    c[0, 0] = 1.0
    return Energy(GaussianRBF(c, 0.2), torch.tensor([1.0, -1.0], dtype=D)), c[0]


@pytest.mark.parametrize("n", [2, 3])
def test_a_planted_minimum_near_a_centre_is_found_and_matches_a_brute_force_grid(n):
    energy, c = _planted(n)
    lo, hi = torch.full((n,), -2.0, dtype=D), torch.full((n,), 2.0, dtype=D)
    stats: dict = {}
    minima, _ = near_defects(energy, lo, hi, 1 / 64, goal_radius=0.05, stats=stats)
    assert len(minima) == 1
    # the pit's minimum lies on the axis through the centre: z = t e_0 with
    # V'(t) = 2 t - (1 - t) exp(-(1 - t)^2 / 0.08) / 0.04 = 0, rising through 0 on
    # [0.85, 1] (V'(0.85) < 0 < V'(1) = 2), solved by bisection
    a, b = 0.85, 1.0
    for _ in range(100):
        t = 0.5 * (a + b)
        f = 2 * t - (1 - t) * math.exp(-((1 - t) ** 2) / 0.08) / 0.04
        a, b = (a, t) if f > 0 else (t, b)
    expect = torch.zeros(n, dtype=D)
    expect[0] = 0.5 * (a + b)
    torch.testing.assert_close(minima[0], expect, atol=1e-7, rtol=0)
    # brute force: the discrete minima of V on a 0.02-grid are the goal and the pit
    grid = Workspace(lo, hi).grid(torch.zeros(n, dtype=D), 0.02 if n == 2 else 0.04)
    nodes = grid.points[grid_local_minima(energy(grid.points), grid)]
    assert len(nodes) == 1
    torch.testing.assert_close(nodes[0], minima[0], atol=0.04, rtol=0)
    # the cost follows the bases: most boxes are cleared by the bowl bound, far from c
    assert stats["bowl_cleared"] > 0


def test_no_minimum_reported_for_a_pure_bowl_and_boxes_stay_few():
    n = 7
    energy = Energy(GaussianRBF(torch.ones(1, n, dtype=D), 0.5), torch.tensor([1.0, 0.0], dtype=D))
    lo, hi = torch.full((n,), -3.0, dtype=D), torch.full((n,), 3.0, dtype=D)
    stats: dict = {}
    boxes, _ = near_critical_boxes(energy, lo, hi, 0.01, goal_radius=0.01, stats=stats)
    assert len(boxes) == 0  # the goal ball takes the goal's neighbourhood
    assert stats["cells"] < 10_000  # in 7-D: the bowl and the goal ball, not 2^n splits


def test_near_search_refuses_over_the_work_and_memory_budgets():
    energy, _ = _planted(3)
    lo, hi = torch.full((3,), -2.0, dtype=D), torch.full((3,), 2.0, dtype=D)
    with pytest.raises(ConfigError, match="would test more than 50 boxes"):
        near_critical_boxes(energy, lo, hi, 1 / 64, max_boxes=50)
    with budget(1e-9), pytest.raises(ConfigError, match="memory budget"):
        near_critical_boxes(energy, lo, hi, 1 / 64)
    with pytest.raises(ConfigError, match="upper > lower"):
        near_critical_boxes(energy, hi, lo, 0.1)
    with pytest.raises(ConfigError, match="dimension 3"):
        near_critical_boxes(energy, lo[:2], hi[:2], 0.1)


def test_farthest_point_sampling_covers_at_the_spacing():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(500, 4, generator=g, dtype=D)
    idx = farthest_point_sampling(pts, 0.3)
    chosen = pts[idx]
    assert float(torch.cdist(pts, chosen).min(-1).values.max()) < 0.3
    d = torch.cdist(chosen, chosen) + torch.eye(len(chosen), dtype=D) * 10
    assert float(d.min()) >= 0.3
    with pytest.raises(ShapeError, match="points: expected shape"):
        farthest_point_sampling(torch.zeros(3, dtype=D), 0.1)
    with pytest.raises(ConfigError, match="spacing"):
        farthest_point_sampling(pts, 0.0)


def test_data_centres_grow_with_the_data_not_with_k_to_the_n():
    for n in (3, 7):
        t = torch.linspace(0, 1, 200, dtype=D)[:, None]
        line = t * torch.ones(1, n, dtype=D) / math.sqrt(n)  # length 1
        centers, widths = data_centers(line, 0.1, shell=1)
        along = 11  # 1 / 0.1 + 1
        assert along <= len(centers) <= along * (1 + 2 * n)
        assert widths.shape == (len(centers),)
        assert bool(((widths >= 0.05 - 1e-12) & (widths <= 0.2 + 1e-12)).all())
        assert float(torch.cdist(line, centers).min(-1).values.max()) < 0.1
    torch.testing.assert_close(
        local_widths(torch.tensor([[0.0, 0.0], [0.1, 0.0]], dtype=D), 0.1),
        torch.full((2,), 0.1, dtype=D),
    )
    tube = tube_points(line, 0.05)
    assert len(tube) > len(line[::10])


def test_fit_config_centre_options():
    c = FitConfig()
    assert (c.bases.resolved(2), c.resolved_certificate(2), c.energy.resolved_cap(2)) == (
        "grid",
        "cells",
        None,
    )  # the 2-D LASA default is unchanged
    assert (c.bases.resolved(3), c.resolved_certificate(3)) == ("data", "near")
    assert c.energy.resolved_cap(7) == 0.05
    assert FitConfig(**{"energy.cap": math.inf}).energy.resolved_cap(7) is None
    with pytest.raises(
        ConfigError, match="bases.placement: expected one of 'auto', 'grid', 'data'"
    ):
        FitConfig(**{"bases.placement": "kmeans"})
    with pytest.raises(ConfigError, match="grid.certificate: expected one of"):
        FitConfig(**{"grid.certificate": "none"})
    with pytest.raises(ConfigError, match="bases.spacing"):
        FitConfig(**{"bases.spacing": 0.0})
    with pytest.raises(ConfigError, match="energy.cap"):
        FitConfig(**{"energy.cap": -1.0})


def test_fit_with_data_centres_in_3d_is_verified_and_close_to_its_unconstrained_fit():
    from lsdtorch import fit
    from lsdtorch.check.metrics import score
    from lsdtorch.datasets import synthetic_demos

    demos = synthetic_demos(3, 3, 80)
    kw = {"verbose": False, "verification.starts": 16, "bases.spacing": 0.16}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(demos, **kw)
        free = fit(demos, stability=False, **kw)
    assert r.verified
    assert r.verification.certificate == "near"
    assert r.verification.bowl_cleared > 0
    assert r.policy.energy_model.n_vars - 1 < 6**3  # fewer centres than the 3-D grid
    assert score(r.policy, demos, dtw=False).sea <= 2 * score(free.policy, demos, dtw=False).sea


def test_data_feature_matrices_over_the_memory_budget_are_refused_up_front():
    from lsdtorch.learn.data_bases import check_data_features

    with budget(1e-6), pytest.raises(ConfigError, match=r"500 data centres.*bases.spacing"):
        check_data_features(7, 1000, 500, "diagonal")
    check_data_features(7, 1000, 500, "diagonal")  # fits the default budget


def test_fit_in_5d_keeps_the_weight_cap_and_verifies_on_all_of_rn():
    from lsdtorch import fit
    from lsdtorch.datasets import synthetic_demos

    demos = synthetic_demos(5, 3, 60)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(demos, verbose=False, **{"verification.starts": 16})
    assert r.verified, r.summary()
    v = r.verification
    assert v.certificate == "near" and 0 < v.bowl_volume_fraction <= 1
    assert math.isfinite(v.certified_radius) and v.certified_volume > 0
    V = r.policy.energy_model
    w = V.weights.detach()
    cap = FitConfig().energy.resolved_cap(5)
    # |w_i| <= cap s_i w_0, up to the QP solver's feasibility tolerance
    assert bool((w[1:].abs() <= cap * V.rbf.widths * w[0] + 1e-7).all())
