"""Tests of lsdtorch.obstacles: geometry against brute-force references, validation, I/O, data."""

from __future__ import annotations

import doctest
import importlib
import io
import json
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.path import Path as MplPath

import lsdtorch.obstacles as obstacles_module
import lsdtorch.obstacles.geometry as geometry_module
from lsdtorch.exceptions import ConfigError, DataError, ShapeError
from lsdtorch.obstacles import (
    ObstacleBarrier,
    Obstacles,
    Polygon,
    goal_reachable,
    load_obstacles,
    sample_boundary,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "obstacle"

C_SHAPE = [
    [-70, -60],
    [-10, -60],
    [-10, -10],
    [-70, -10],
    [-70, -25],
    [-30, -25],
    [-30, -45],
    [-70, -45],
]
SQUARE = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]


def star(n: int, seed: int, center=(0.0, 0.0), r=(3.0, 10.0)) -> np.ndarray:
    """A random star-shaped (so simple, usually non-convex) polygon, counter-clockwise."""
    rng = np.random.default_rng(seed)
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(*r, n)
    return np.stack([center[0] + rad * np.cos(ang), center[1] + rad * np.sin(ang)], -1)


def layouts() -> list[list[np.ndarray]]:
    """Polygon sets used by the reference comparisons."""
    return [
        [np.array(C_SHAPE, float)],
        [star(12, 0), star(7, 1, center=(25.0, 0.0))],
        [np.array(SQUARE)[::-1] * 5 + 20, star(20, 2, center=(-5.0, 20.0), r=(2.0, 8.0))],
    ]


def seg_distance_reference(x: np.ndarray, polys: list[np.ndarray]) -> np.ndarray:
    """Exact distance from points ``(B, 2)`` to the polygons' edges, a loop over edges."""
    best = np.full(len(x), np.inf)
    for p in polys:
        for i in range(len(p)):
            a, b = p[i], p[(i + 1) % len(p)]
            t = np.clip(((x - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
            best = np.minimum(best, np.linalg.norm(x - (a + t[:, None] * (b - a)), axis=1))
    return best


def random_points(polys, n=4000, seed=0) -> np.ndarray:
    allv = np.concatenate(polys)
    lo, hi = allv.min(0) - 5, allv.max(0) + 5
    return np.random.default_rng(seed).uniform(lo, hi, (n, 2))


# ---------------------------------------------------------------- geometry vs references


@pytest.mark.parametrize("case", range(3))
def test_contains_matches_matplotlib(case):
    polys = layouts()[case]
    obs = Obstacles(polys)
    x = random_points(polys, seed=case)
    ref = np.zeros(len(x), bool)
    for p in polys:
        ref |= MplPath(p).contains_points(x)
    got = obs.contains(torch.from_numpy(x)).numpy()
    clear = np.abs(seg_distance_reference(x, polys)) > 1e-6  # matplotlib is ambiguous on edges
    assert clear.sum() > 3900
    np.testing.assert_array_equal(got[clear], ref[clear])


@pytest.mark.parametrize("case", range(3))
def test_signed_distance_matches_references(case):
    polys = layouts()[case]
    obs = Obstacles(polys)
    x = random_points(polys, seed=10 + case)
    sd = obs.signed_distance(torch.from_numpy(x))
    inside = obs.contains(torch.from_numpy(x), tol=0.0)
    ref = seg_distance_reference(x, polys) * np.where(inside.numpy(), -1, 1)
    # Exact reference (float64 loop over edges): agree to round-off.
    torch.testing.assert_close(sd, torch.from_numpy(ref), rtol=0, atol=1e-10)
    # Dense boundary sampling with spacing h: an upper bound within h / 2 of the truth.
    h = 0.05
    pts, _ = sample_boundary(obs, h)
    dense = (
        torch.cdist(torch.from_numpy(x), pts, compute_mode="donot_use_mm_for_euclid_dist")
        .min(1)
        .values
    )
    assert (dense >= sd.abs() - 1e-12).all()
    torch.testing.assert_close(dense, sd.abs(), rtol=0, atol=h / 2)


def test_batched_shapes_and_dtypes():
    obs = Obstacles([C_SHAPE])
    x = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0)) * 40 - 30  # float32
    sd = obs.signed_distance(x)
    assert sd.shape == (3, 4) and sd.dtype == torch.float32
    torch.testing.assert_close(sd.reshape(-1), obs.signed_distance(x.reshape(-1, 2)))
    assert obs.contains(x).shape == (3, 4)
    pts, nrm = obs.closest_boundary_point(x)
    assert pts.shape == nrm.shape == (3, 4, 2)
    assert obs.signed_distance(torch.tensor([0.0, 0.0])).shape == ()
    assert obs.signed_distance_gradient(x).shape == (3, 4, 2)
    # Integer points are accepted (as float64), as in lsdtorch._validation.as_tensor.
    assert obs.contains([[-40, -15], [0, 0]]).tolist() == [True, False]


def test_boundary_counts_as_inside_with_tolerance():
    obs = Obstacles([SQUARE])
    on_edge = torch.tensor([[1.0, 0.0], [2.0, 2.0], [0.0, 1.3]], dtype=torch.float64)
    assert obs.contains(on_edge).all()
    assert obs.contains(on_edge, tol=0.0).all()
    just_out = torch.tensor([[1.0, -1e-4]], dtype=torch.float64)
    assert not obs.contains(just_out)
    assert obs.contains(just_out, tol=1e-3)
    assert not obs.feasible_mask(on_edge).any()
    assert obs.feasible_mask(torch.tensor([[1.0, -0.5]])).item()
    assert not obs.feasible_mask(torch.tensor([[1.0, -0.5]]), margin=1.0).item()


# ---------------------------------------------------------------- normals


@pytest.mark.parametrize("include_vertices", [True, False])
@pytest.mark.parametrize("case", range(3))
def test_boundary_normals_are_unit_and_outward(case, include_vertices):
    obs = Obstacles(layouts()[case])
    pts, nrm = sample_boundary(obs, 0.5, include_vertices=include_vertices)
    torch.testing.assert_close(nrm.norm(dim=-1), torch.ones(len(nrm), dtype=torch.float64))
    step = 1e-4
    assert (obs.signed_distance(pts + step * nrm) > 0).all()
    assert (obs.signed_distance(pts - step * nrm) < 0).all()
    # Samples lie on the boundary and are at most `spacing` apart along each edge.
    torch.testing.assert_close(
        obs.signed_distance(pts), torch.zeros(len(pts), dtype=torch.float64), rtol=0, atol=1e-12
    )
    gaps = (pts[1:] - pts[:-1]).norm(dim=-1)
    assert (gaps[gaps < 1.0] <= 0.5 + 1e-12).all()


def test_sample_boundary_vertices_and_spacing():
    obs = Obstacles([SQUARE])
    pts, nrm = sample_boundary(obs, 0.5)
    assert pts.shape == (16, 2)
    assert pts[0].tolist() == [0.0, 0.0]
    torch.testing.assert_close(nrm[0], torch.tensor([-1.0, -1.0], dtype=torch.float64) / 2**0.5)
    torch.testing.assert_close(nrm[1], torch.tensor([0.0, -1.0], dtype=torch.float64))
    pts2, _ = sample_boundary(obs, 0.5, include_vertices=False)
    torch.testing.assert_close(pts2[0], torch.tensor([0.25, 0.0], dtype=torch.float64))
    with pytest.raises(ConfigError, match="spacing"):
        sample_boundary(obs, 0.0)


def test_closest_point_normal_and_distance_gradient():
    obs = Obstacles([C_SHAPE])
    x = torch.from_numpy(random_points([np.array(C_SHAPE, float)], n=500, seed=3))
    c, n = obs.closest_boundary_point(x)
    sd = obs.signed_distance(x)
    torch.testing.assert_close((x - c).norm(dim=-1), sd.abs(), rtol=0, atol=1e-12)
    torch.testing.assert_close(
        obs.signed_distance(c), torch.zeros(len(x), dtype=torch.float64), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(len(x), dtype=torch.float64))
    g = obs.signed_distance_gradient(x)
    # The distance gradient points outward: non-negative along the boundary normal.
    assert ((g * n).sum(-1) >= -1e-12).all()
    # Closed form == autograd == central finite differences (generic points).
    xr = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(obs.signed_distance(xr).sum(), xr)
    torch.testing.assert_close(g, auto, rtol=0, atol=1e-10)
    h = 1e-6
    fd = torch.stack(
        [
            (obs.signed_distance(x + h * e) - obs.signed_distance(x - h * e)) / (2 * h)
            for e in torch.eye(2, dtype=x.dtype)
        ],
        -1,
    )
    ok = sd.abs() > 1e-3
    torch.testing.assert_close(g[ok], fd[ok], rtol=0, atol=1e-6)
    assert torch.autograd.gradcheck(obs.signed_distance, (x[:20].clone().requires_grad_(True),))
    # On the boundary the gradient falls back to the outward normal.
    pts, nrm = sample_boundary(obs, 3.0, include_vertices=False)
    torch.testing.assert_close(obs.signed_distance_gradient(pts), nrm)
    torch.testing.assert_close(obs.outward_normal(pts), nrm)


# ---------------------------------------------------------------- orientation


def test_orientation_clockwise_is_reversed_and_documented():
    ccw = Polygon(SQUARE)
    cw = Polygon(SQUARE[::-1])
    assert not ccw.was_clockwise and cw.was_clockwise
    assert cw.area == ccw.area == 4.0
    assert cw.vertices[0].tolist() == SQUARE[-1]  # first given vertex stays first
    x = torch.from_numpy(random_points([np.array(SQUARE)], n=200, seed=4))
    a, b = Obstacles([SQUARE]), Obstacles([SQUARE[::-1]])
    torch.testing.assert_close(a.signed_distance(x), b.signed_distance(x))
    torch.testing.assert_close(a.outward_normal(x), b.outward_normal(x))
    assert "counter-clockwise" in Polygon.__doc__ and "reversed" in geometry_module.__doc__


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("vertices", "error", "match"),
    [
        ([[0, 0], [1, 0]], ShapeError, r"vertices: expected at least 3 vertices, got 2"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], DataError, r"vertices 1 and 2 both at \(1, 0\)"),
        ([[0, 0], [2, 0], [2, 2], [0, 0.5], [2, 0], [1, -1]], DataError, r"vertices 1 and 4"),
        ([[0, 0], [1, 0], [1, 1], [0, 0]], DataError, r"do not repeat the first vertex"),
        ([[0, 0], [1, 1], [1, 0], [0, 1]], DataError, r"edges 0 and 2 intersect at \(0.5, 0.5\)"),
        ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], DataError, r"edges .* intersect at \(1, 0\)"),
        ([[0, 0], [2, 0], [1, 0], [1, 1]], DataError, r"overlap .* folds back"),
        ([[0, 0], [1, 1], [2, 2]], DataError, r"overlap|non-zero area"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], ShapeError, r"n > 2 dimensions are not yet supported"),
        ([[0, 0], [1, float("nan")], [0, 1]], DataError, r"vertices: expected finite values"),
        ([[0, 0], [1, float("inf")], [0, 1]], DataError, r"NaN/inf"),
        ([0, 1, 2], ShapeError, r"expected vertices of shape \(k, 2\), got shape \(3,\)"),
        ("abc", DataError, r"vertices: expected a tensor or array"),
    ],
)
def test_bad_polygons_raise(vertices, error, match):
    with pytest.raises(error, match=match):
        Polygon(vertices)


def test_bad_collections_raise():
    with pytest.raises(DataError, match=r"polygons\[1\]: edges 0 and 2 intersect"):
        Obstacles([SQUARE, [[0, 5], [1, 6], [1, 5], [0, 6]]])
    with pytest.raises(DataError, match=r"polygons\[0\]: edge .* meets polygons\[1\]"):
        Obstacles([SQUARE, [[1, 1], [3, 1], [3, 3]]])
    with pytest.raises(DataError, match=r"polygons\[1\]: lies inside polygons\[0\]"):
        Obstacles([SQUARE, [[0.5, 0.5], [1.5, 0.5], [1, 1.5]]])
    with pytest.raises(ShapeError, match="wrap it in a list"):
        Obstacles(np.array(SQUARE))
    with pytest.raises(ShapeError, match="wrap it in a list"):
        Obstacles(Polygon(SQUARE))
    with pytest.raises(ShapeError, match=r"polygons\[0\]: .*not yet supported"):
        Obstacles([[[0, 0, 0], [1, 0, 0], [0, 1, 1]]])
    obs = Obstacles([SQUARE])
    with pytest.raises(ShapeError, match=r"x: expected points of shape \(\.\.\., 2\)"):
        obs.signed_distance(torch.zeros(4, 3))
    with pytest.raises(ConfigError, match="tol"):
        obs.contains(torch.zeros(2), tol=-1.0)


# ---------------------------------------------------------------- structure, I/O


def test_json_round_trip(tmp_path):
    obs = Obstacles([C_SHAPE, star(9, 5, center=(40.0, 40.0))], units="mm", description="test")
    back = Obstacles.from_json(obs.to_json())
    torch.testing.assert_close(back.vertices, obs.vertices, rtol=0, atol=0)
    assert back.units == "mm" and back.description == "test"
    path = tmp_path / "obs.json"
    obs.to_json(path)
    loaded = load_obstacles(path)
    torch.testing.assert_close(loaded.vertices, obs.vertices, rtol=0, atol=0)
    assert json.loads(path.read_text())["polygons"][0] == [[float(a), float(b)] for a, b in C_SHAPE]
    # Clockwise input in a file is stored counter-clockwise.
    path.write_text(json.dumps({"polygons": [SQUARE[::-1]]}))
    assert not load_obstacles(path).polygons[0].was_clockwise
    with pytest.raises(DataError, match=r"unknown keys \['polygon'\]; valid keys are"):
        Obstacles.from_json('{"polygon": []}')
    with pytest.raises(DataError, match="expected key 'polygons'"):
        Obstacles.from_json("{}")
    with pytest.raises(DataError, match="expected JSON"):
        Obstacles.from_json("not json")


def test_pickle_torch_save_state_dict_and_to():
    obs = Obstacles([C_SHAPE])
    x = torch.tensor([[-40.0, -15.0], [0.0, 0.0], [-50.0, -35.0]], dtype=torch.float64)
    back = pickle.loads(pickle.dumps(obs))
    torch.testing.assert_close(back.signed_distance(x), obs.signed_distance(x))
    buf = io.BytesIO()
    torch.save(obs, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    torch.testing.assert_close(loaded.signed_distance(x), obs.signed_distance(x))
    assert {"vertices", "polygon_index", "next_index", "edge_normals", "vertex_normals"} <= set(
        obs.state_dict()
    )
    other = Obstacles([np.array(C_SHAPE) + 1.0])
    other.load_state_dict(obs.state_dict())
    torch.testing.assert_close(other.signed_distance(x), obs.signed_distance(x))
    f32 = Obstacles([C_SHAPE]).to(torch.float32)
    assert f32.vertices.dtype == torch.float32
    assert f32.signed_distance(x.float()).dtype == torch.float32
    torch.testing.assert_close(f32.signed_distance(x.float()), obs.signed_distance(x).float())


def test_translated_relative_to_bounds_and_empty():
    obs = Obstacles([SQUARE])
    moved = obs.translated([10.0, -1.0])
    torch.testing.assert_close(
        moved.bounds(), torch.tensor([[10.0, -1.0], [12.0, 1.0]], dtype=torch.float64)
    )
    rel = obs.relative_to(torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(
        rel.signed_distance(torch.zeros(2, dtype=torch.float64)),
        torch.tensor(-1.0, dtype=torch.float64),
    )
    with pytest.raises(ShapeError, match="offset"):
        obs.translated([1.0, 2.0, 3.0])
    empty = Obstacles([])
    x = torch.zeros(5, 2)
    assert not empty.contains(x).any() and empty.feasible_mask(x).all()
    assert torch.isinf(empty.signed_distance(x)).all()
    assert sample_boundary(empty, 1.0)[0].shape == (0, 2)
    assert goal_reachable(empty, [0, 0], [-1, -1], [1, 1], 0.5).all_reachable
    with pytest.raises(DataError, match="at least one polygon"):
        empty.bounds()
    with pytest.raises(DataError, match="at least one polygon"):
        empty.closest_boundary_point(x)


@pytest.mark.parametrize("module", ["geometry", "collection", "barrier"])
def test_docstring_examples_run(module):
    mod = importlib.import_module(f"lsdtorch.obstacles.{module}")
    result = doctest.testmod(mod, raise_on_error=False, verbose=False)
    assert result.attempted > 0 and result.failed == 0


# ---------------------------------------------------------------- reachability

U_THROUGH_EDGE = [[2, -6], [6, -6], [6, 6], [2, 6], [2, 12], [-2, 12], [-2, -2], [2, -2]]


def test_goal_inside_or_on_obstacle_raises():
    obs = Obstacles([C_SHAPE])
    with pytest.raises(DataError, match=r"goal: .*\(-40, -15\), which lies inside polygons\[0\]"):
        goal_reachable(obs, [-40.0, -15.0], [-100, -100], [50, 50], 3.0)
    with pytest.raises(DataError, match=r"goal: .* lies on"):
        goal_reachable(obs, [-10.0, -30.0], [-100, -100], [50, 50], 3.0)
    with pytest.raises(DataError, match="within margin"):
        goal_reachable(obs, [-5.0, -30.0], [-100, -100], [50, 50], 3.0, margin=6.0)
    with pytest.raises(DataError, match="goal: expected a point inside the workspace"):
        goal_reachable(obs, [80.0, 0.0], [-100, -100], [50, 50], 3.0)
    with pytest.raises(ShapeError, match="workspace_upper"):
        goal_reachable(obs, [0.0, 0.0], [-100, -100], [-150, 50], 3.0)
    with pytest.raises(ConfigError, match="spacing"):
        goal_reachable(obs, [0.0, 0.0], [-100, -100], [50, 50], 0.0)


def test_reachability_flags_enclosed_region():
    # A box obstacle whose walls reach past the workspace's right edge: the region
    # 6 < x <= 10, 2 < y < 10 ... is cut off (it touches the workspace boundary only).
    pocket = [[4, 1], [12, 1], [12, 3], [6, 3], [6, 7], [12, 7], [12, 9], [4, 9]]
    obs = Obstacles([pocket])
    r = goal_reachable(obs, [0.0, 0.0], [-10, -10], [10, 10], 0.5)
    pts = r.points
    enclosed = (pts[..., 0] > 6) & (pts[..., 1] > 3) & (pts[..., 1] < 7)
    assert torch.equal(r.unreachable, enclosed)
    assert not r.all_reachable and 0.9 < r.fraction < 1.0
    assert r.n_reachable == r.n_feasible - int(enclosed.sum())
    with pytest.raises(DataError, match=r"obstacles: .* cut off, e\.g\. at"):
        r.check()
    # A goal inside the cut-off region reaches only that region.
    inner = goal_reachable(obs, [8.0, 5.0], [-10, -10], [10, 10], 0.5)
    assert torch.equal(inner.reachable, enclosed)
    assert inner.fraction < 0.1


def test_reachability_thin_wall_cuts_links():
    # A 0.2-wide wall across the box between grid rows: no node lies in it, only links.
    wall = [[-20, 2.4], [20, 2.4], [20, 2.6], [-20, 2.6]]
    obs = Obstacles([wall])
    r = goal_reachable(obs, [0.0, 0.0], [-5, -5], [5, 5], 1.0)
    assert r.feasible.all()
    above = r.points[..., 1] > 2.5
    assert torch.equal(r.reachable, ~above)
    assert not r.link_y[:, 7].any() and r.link_y[:, 6].all()
    assert r.goal_index == (5, 5) and r.points[r.goal_index].tolist() == [0.0, 0.0]


def test_reachability_grid_matches_workspace_grid():
    workspace = pytest.importorskip("lsdtorch.check.workspace")
    if not hasattr(workspace, "Workspace"):
        pytest.skip("lsdtorch.check.workspace.Workspace not available")
    goal = torch.tensor([0.3, -0.2], dtype=torch.float64)
    obs = Obstacles([C_SHAPE]).relative_to(-goal)  # any obstacles: only the grid matters
    r = goal_reachable(obs, goal, [-100.0, -80.0], [40.0, 30.0], 3.0)
    grid = workspace.Workspace([-100.0, -80.0], [40.0, 30.0]).grid(goal, 3.0)
    assert tuple(r.points.shape[:2]) == grid.shape
    torch.testing.assert_close(r.points.reshape(-1, 2) - goal, grid.points, rtol=0, atol=1e-9)
    assert int(np.ravel_multi_index(r.goal_index, grid.shape)) == grid.origin_index


# ---------------------------------------------------------------- data files


def load_npz(name: str):
    with np.load(DATA / name) as z:
        keys = set(z.files)
        n = int(z["n_demos"])
        expected = (
            {"n_demos", "goal"}
            | {f"positions_{k}" for k in range(n)}
            | {f"times_{k}" for k in range(n)}
        )
        assert keys == expected
        demos = [(z[f"positions_{k}"], z[f"times_{k}"]) for k in range(n)]
        return demos, z["goal"].copy()


@pytest.mark.parametrize(
    ("demos_file", "obstacles_file", "n_polygons"),
    [("demos.npz", "obstacles.json", 1), ("blocked_demos.npz", "blocked_obstacles.json", 2)],
)
def test_data_files_satisfy_their_claims(demos_file, obstacles_file, n_polygons):
    demos, goal = load_npz(demos_file)
    obs = load_obstacles(DATA / obstacles_file)
    assert len(obs) == n_polygons and obs.units == "mm"
    assert len(demos) == 4 and goal.shape == (2,)
    for pos, t in demos:
        assert pos.ndim == 2 and pos.shape[1] == 2 and t.shape == (len(pos),)
        assert pos.dtype == t.dtype == np.float64
        assert t[0] == 0.0 and (np.diff(t) > 0).all()
        np.testing.assert_array_equal(pos[-1], goal)
        assert (obs.signed_distance(torch.from_numpy(pos)) >= 6.0).all()
        assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 6.0
    lo, hi = {
        "obstacles.json": ([-120.0, -90.0], [30.0, 40.0]),
        "blocked_obstacles.json": ([-90.0, -25.0], [90.0, 110.0]),
    }[obstacles_file]
    assert goal_reachable(obs, goal, lo, hi, 3.0).all_reachable
    # Straight lines from the starts: blocked for the blocked layout, and for the two lower
    # starts of the main layout (they face the pocket / the obstacle's underside).
    s = np.linspace(0, 1, 1001)[:, None]
    blocked = [
        bool(obs.contains(torch.from_numpy(p[0] + s * (goal - p[0]))).any()) for p, _ in demos
    ]
    assert blocked == (
        [False, True, True, False] if obstacles_file == "obstacles.json" else [True] * 4
    )


# ---------------------------------------------------------------- runtime barrier (filter)


def _barrier(max_step: float = 0.02) -> ObstacleBarrier:
    return ObstacleBarrier(Obstacles([C_SHAPE]), max_step)


def test_filter_is_identity_far_away_and_bounds_the_approach():
    bar = _barrier()
    obs = bar.obstacles
    beta = 1 / (2 * bar.max_step)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(4000, 2, generator=gen, dtype=torch.float64) * torch.tensor(
        [150.0, 130.0]
    ) - torch.tensor([120.0, 90.0])
    x = x[obs.feasible_mask(x)]
    v = torch.randn(len(x), 2, generator=gen, dtype=torch.float64) * 100
    w = bar.filter(x, v)
    d = obs.signed_distance(x)
    n = obs.signed_distance_gradient(x)
    far = d > 2 * bar.max_step * v.norm(dim=-1) + (-(n * v).sum(-1)).clamp_min(0) / beta
    torch.testing.assert_close(w[far], v[far], rtol=0, atol=0)
    assert ((n * w).sum(-1) >= -beta * d - 1e-9).all()  # approach speed <= alpha d
    assert (w.norm(dim=-1) <= beta * d * (1 + 1e-12)).all()  # step cap


def test_filter_keeps_descent_where_grad_v_points_into_the_obstacle():
    bar = _barrier()
    obs = bar.obstacles
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(4000, 2, generator=gen, dtype=torch.float64) * 150 - 100
    x = x[obs.feasible_mask(x)]
    n = obs.signed_distance_gradient(x)
    g = -n + 0.3 * torch.randn(
        len(x), 2, generator=gen, dtype=torch.float64
    )  # grad V . n < 0 (eq. 6 near the boundary)
    keep = (g * n).sum(-1) < 0
    v = -g + 2 * torch.randn(len(x), 2, generator=gen, dtype=torch.float64)
    keep &= (g * v).sum(-1) < 0
    w = bar.filter(x[keep], v[keep])
    assert ((g[keep] * w).sum(-1) < 0).all()


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_filter_stops_an_adversarial_rollout_at_the_recommended_steps(method):
    """A base velocity that drives straight into the obstacle at 500 mm/s never gets in."""
    from lsdtorch.check.rollout import rollout

    bar = _barrier(0.02)
    obs = bar.obstacles
    target = torch.tensor(
        [-40.0, -35.0], dtype=torch.float64
    )  # deep in the pocket: flows hit the arms and walls

    class Into(torch.nn.Module):
        def forward(self, x):
            return bar.filter(x, 500.0 * (target - x) / (target - x).norm(dim=-1, keepdim=True))

    gen = torch.Generator().manual_seed(2)
    x0 = torch.rand(500, 2, generator=gen, dtype=torch.float64) * 150 - torch.tensor([120.0, 90.0])
    x0 = x0[obs.feasible_mask(x0)]
    dt = bar.max_step * (1.9 if method == "euler" else 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter(
            "error", obstacles_module.ObstacleWarning
        )  # no state ever counts as inside
        path = rollout(Into(), x0, dt, 150, method=method)
    assert not obs.contains(path).any()
    # and the segments between the states stay out too
    mid = 0.5 * (path[:, 1:] + path[:, :-1])
    assert not obs.contains(mid).any()


def test_filter_is_differentiable_and_warns_inside():
    bar = _barrier()
    x = torch.tensor([[-5.0, -30.0], [-40.0, -5.0]], dtype=torch.float64, requires_grad=True)
    v = torch.tensor([[-300.0, 0.0], [0.0, -200.0]], dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda a, b: bar.filter(a, b), (x, v))
    with pytest.warns(obstacles_module.ObstacleWarning):
        w = bar.filter(
            torch.tensor([[-40.0, -50.0]], dtype=torch.float64),
            torch.zeros(1, 2, dtype=torch.float64),
        )
    assert float(w[0, 1]) > 0  # out through the pocket floor (y = -45), the nearest face
    with pytest.raises(DataError, match="x0: expected states outside every obstacle"):
        bar.check_outside(torch.tensor([[-40.0, -50.0]]), "x0")
    with pytest.raises(ConfigError, match="max_step"):
        ObstacleBarrier(Obstacles([C_SHAPE]), 0.0)
