import torch

from lsdtorch.check.cells import (
    covering_cells,
    critical_cells,
    local_lipschitz,
    spurious_minima,
)
from lsdtorch.check.grid import energy_first_expansion, grid_local_minima
from lsdtorch.check.workspace import Workspace
from lsdtorch.learn.cuts import descent_partners
from lsdtorch.models.basis import GaussianRBF
from lsdtorch.models.energy import Energy


def _grid(eps=0.5):
    ws = Workspace([-3.0, -2.0], [4.0, 3.0])
    return ws.grid(torch.zeros(2, dtype=torch.float64), eps)


def test_grid_contains_goal_as_node():
    g = _grid()
    torch.testing.assert_close(g.points[g.origin_index], torch.zeros(2, dtype=torch.float64))
    assert len(g) == g.shape[0] * g.shape[1]


def test_bowl_has_no_violation():
    g = _grid()
    v = (g.points**2).sum(-1)
    assert not grid_local_minima(v, g).any()
    assert energy_first_expansion(v, g) is None


def test_vectorised_search_agrees_with_algorithm_2(gen):
    """Algorithm 2's energy-first expansion finds a violation iff some node has no lower neighbour."""
    g = _grid(eps=1.0)
    agree = 0
    for trial in range(60):
        # random bumpy energies: a bowl plus random Gaussian dents
        c = 6 * torch.rand(4, 2, generator=gen, dtype=torch.float64) - 3
        w = 3 * torch.randn(4, generator=gen, dtype=torch.float64)
        V = Energy(
            GaussianRBF(c, 0.8 + torch.rand(4, generator=gen, dtype=torch.float64)),
            torch.cat([torch.tensor([0.3], dtype=torch.float64), w]),
        )
        v = V(g.points) - V(torch.zeros(2, dtype=torch.float64))
        fast = bool(grid_local_minima(v, g).any())
        slow = energy_first_expansion(v, g) is not None
        assert fast == slow, f"trial {trial}"
        agree += fast
    assert 5 < agree < 55  # both outcomes were exercised


def test_planted_minimum_is_found_and_partner_points_to_goal():
    g = _grid()
    v = (g.points**2).sum(-1).clone()
    target = ((g.points - torch.tensor([2.0, 1.0], dtype=torch.float64)).norm(dim=-1)).argmin()
    v[target] = -1.0  # a pit
    bad = grid_local_minima(v, g)
    assert bad.nonzero()[:, 0].tolist() == [int(target)]
    partner = descent_partners(v, g, bad.nonzero()[:, 0])
    step = g.points[partner[0]] - g.points[target]
    assert float(step.norm()) == 0.5
    assert float((g.points[partner[0]] ** 2).sum()) < float((g.points[target] ** 2).sum())


def test_infeasible_nodes_are_skipped():
    g = _grid()
    v = (g.points**2).sum(-1).clone()
    feasible = torch.ones(len(g), dtype=torch.bool)
    ring = (g.points.norm(dim=-1) - 1.0).abs() < 0.3
    feasible[ring] = False  # a wall around the goal: outside nodes have no way down
    bad = grid_local_minima(v, g, feasible)
    assert bad.any() and not bad[ring].any()


def test_local_minima_finds_a_pit_between_nodes():
    # bowl plus a narrow dent centred between grid nodes
    c = torch.tensor([[1.25, 0.75]], dtype=torch.float64)
    V = Energy(GaussianRBF(c, 0.12), torch.tensor([0.5, -0.5], dtype=torch.float64))
    g = _grid(eps=0.5)
    v = V(g.points)
    assert not grid_local_minima(
        v - V(torch.zeros(2, dtype=torch.float64)), g
    ).any()  # the grid misses it
    # the cell certificate does not
    cells, half = critical_cells(V, g.points, 0.25, depth=4)
    assert half == 0.25 / 16 and 0 < len(cells) < 40  # only the goal's and the pit's cubes remain
    spurious = spurious_minima(V, g.points, 0.5)
    assert len(spurious) == 1
    torch.testing.assert_close(spurious[0], c[0], atol=0.05, rtol=0)


def test_local_lipschitz_bounds_the_hessian(gen):
    c = torch.randn(6, 2, generator=gen, dtype=torch.float64)
    V = Energy(
        GaussianRBF(c, 0.3 + torch.rand(6, generator=gen, dtype=torch.float64)),
        torch.randn(7, generator=gen, dtype=torch.float64),
    )
    centers = 2 * torch.randn(50, 2, generator=gen, dtype=torch.float64)
    half = 0.2
    L = local_lipschitz(V, centers, half)
    x = centers[:, None, :] + half * (
        2 * torch.rand(50, 200, 2, generator=gen, dtype=torch.float64) - 1
    )
    H = torch.linalg.matrix_norm(V.hessian(x), ord=2).amax(-1)
    assert (H <= L).all()


def test_covering_cells_ball_only_keeps_every_cube_that_reaches_the_ball():
    """``ball_only`` drops exactly the cubes wholly outside the ball: every point of the ball
    lies in a kept cube (sampled), and every dropped cube's nearest point is outside it."""
    lo = torch.tensor([-0.5, -2.0], dtype=torch.float64)
    hi = torch.tensor([3.0, 0.5], dtype=torch.float64)
    full, side, k = covering_cells(lo, hi, 1.3, 0.1)
    kept, side_b, k_b = covering_cells(lo, hi, 1.3, 0.1, ball_only=True)
    assert (side_b, k_b) == (side, k) and 0 < len(kept) < len(full)
    g = torch.Generator().manual_seed(0)
    u = torch.randn(20000, 2, generator=g, dtype=torch.float64)
    pts = (
        u
        / u.norm(dim=-1, keepdim=True)
        * 1.3
        * torch.rand(20000, 1, generator=g, dtype=torch.float64).sqrt()
    )
    inside = ((pts[:, None, :] - kept[None]).abs() <= side / 2 + 1e-12).all(-1).any(-1)
    assert bool(inside.all())
    dropped = full[~((full[:, None, :] == kept[None]).all(-1).any(-1))]
    nearest = (dropped.abs() - side / 2).clamp_min(0).norm(dim=-1)  # cube's nearest point to 0
    assert bool((nearest > 1.3 - 1e-12).all())
