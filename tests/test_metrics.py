import numpy as np
import torch

from lsdtorch.check.metrics import dtw_distance, quad_areas, score, swept_error_area
from lsdtorch.datasets import Demonstrations


def t(*rows):
    return torch.tensor(rows, dtype=torch.float64)


def test_quad_area_simple_and_bow_tie():
    # unit square
    torch.testing.assert_close(quad_areas(t([0, 0]), t([1, 0]), t([1, 1]), t([0, 1])), t(1.0))
    # bow tie: a=(0,0) b=(1,1) c=(1,0) d=(0,1): edges a-b and c-d cross at (0.5, 0.5), two lobes of 1/4
    torch.testing.assert_close(quad_areas(t([0, 0]), t([1, 1]), t([1, 0]), t([0, 1])), t(0.5))
    # the other bow tie (b-c crosses d-a)
    torch.testing.assert_close(quad_areas(t([0, 0]), t([1, 0]), t([0, 1]), t([1, 1])), t(0.5))
    # degenerate (reproduction on the demonstration): zero
    torch.testing.assert_close(quad_areas(t([0, 0]), t([1, 0]), t([1, 0]), t([0, 0])), t(0.0))
    # 3-D: the unit square lifted into the plane z = x
    a, b, c, d = t([0, 0, 0]), t([1, 0, 1]), t([1, 1, 1]), t([0, 1, 0])
    torch.testing.assert_close(quad_areas(a, b, c, d), t(2**0.5))


def test_sea_of_a_parallel_offset_is_length_times_offset():
    xs = torch.linspace(-1, 0, 101, dtype=torch.float64)
    demo = torch.stack([xs, torch.zeros_like(xs)], -1)
    d = Demonstrations([demo], dt=0.01)
    rep = demo + t([0.0, 0.1]) + d.goal
    torch.testing.assert_close(swept_error_area([rep], d), torch.tensor([0.1], dtype=torch.float64))


def test_dtw_matches_a_naive_recursion(gen):
    a = torch.randn(7, 2, generator=gen, dtype=torch.float64).numpy()
    b = torch.randn(9, 2, generator=gen, dtype=torch.float64).numpy()
    cost = np.linalg.norm(a[:, None] - b[None], axis=-1)
    acc = np.full((8, 10), np.inf)
    acc[0, 0] = 0
    for i in range(1, 8):
        for j in range(1, 10):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    np.testing.assert_allclose(dtw_distance(a, b), acc[-1, -1], rtol=1e-12)
    assert dtw_distance(a, a) == 0.0


def test_exact_policy_scores_zero():
    """xdot = -x reproduces its own Euler trajectory exactly: SEA and DTWD vanish."""
    dt = 0.05  # 600 steps: the demonstration ends at the goal to 1e-13 (no translation)
    demo = torch.stack(
        [torch.tensor([2.0, 1.0], dtype=torch.float64) * (1 - dt) ** k for k in range(600)]
    )

    class Decay(torch.nn.Module):
        def forward(self, x):
            return -x

    d = Demonstrations([demo], dt=dt, goal=[0.0, 0.0])
    s = score(Decay(), d)
    assert s.sea < 1e-20 and s.dtwd < 1e-12
    assert s.vrmse < 0.02  # finite differences of the demonstration vs the exact field


def test_demonstrations_with_their_own_steps_roll_out_as_one_batch(gen):
    """reproduce() integrates equal-length demonstrations in one batch, each with its own
    time steps: the same trajectories as one rollout per demonstration."""
    import pytest

    from lsdtorch.check.metrics import reproduce
    from lsdtorch.check.rollout import rollout
    from lsdtorch.exceptions import ShapeError

    A = torch.tensor([[-1.0, 2.0], [-2.0, -1.0]], dtype=torch.float64)

    class Spiral(torch.nn.Module):
        def forward(self, x):
            return x @ A.T + 0.1 * torch.sin(x)

    demos = []
    for k in range(3):  # same length, different steps (one of them uneven)
        times = torch.cumsum(0.01 * (k + 1) * (1 + 0.5 * torch.rand(40, generator=gen)), 0)
        times = torch.cat([torch.zeros(1), times]).double()
        demos.append((torch.randn(41, 2, generator=gen, dtype=torch.float64), times))
    demos.append(
        (torch.randn(25, 2, generator=gen, dtype=torch.float64), 0.02 * torch.arange(25.0).double())
    )
    for p, _ in demos:
        p[-1] = 0.0
    d = Demonstrations([p for p, _ in demos], times=[t for _, t in demos], goal=[0.0, 0.0])
    got = reproduce(Spiral(), d)
    for k, dt in enumerate(d.dts()):
        one = rollout(Spiral(), d.positions[k][0], dt, method="euler")
        torch.testing.assert_close(got[k], one, rtol=1e-12, atol=1e-12)
    with pytest.raises(ShapeError, match="one row per start"):
        rollout(
            Spiral(), torch.zeros(2, 2, dtype=torch.float64), torch.ones(3, 5, dtype=torch.float64)
        )


class _Bowl(torch.nn.Module):
    """A planted policy whose energy is ``|x|^2`` (only ``energy`` is read)."""

    def energy(self, x):
        return (x * x).sum(-1)


def test_energy_climb_of_a_demonstration_that_first_moves_away():
    """Along a demonstration that goes out from radius 1 to 2 and then into the goal,
    ``V = |x|^2`` climbs 3 and falls 4: a climb of 3/7; straight in, none."""
    from lsdtorch.check.metrics import energy_climb

    out = torch.linspace(1.0, 2.0, 11, dtype=torch.float64)
    back = torch.linspace(2.0, 0.0, 21, dtype=torch.float64)[1:]
    r = torch.cat([out, back])
    away = torch.stack([r, torch.zeros_like(r)], -1)
    straight = torch.stack([back, torch.zeros_like(back)], -1)
    d = Demonstrations([away, straight], dt=0.1, goal=[0.0, 0.0], smooth=None)
    got = energy_climb(_Bowl(), d)
    torch.testing.assert_close(
        got, torch.tensor([3 / 7, 0.0], dtype=torch.float64), rtol=1e-12, atol=1e-12
    )


def test_energy_climb_of_a_fitted_policy_and_its_retargeted_copies():
    """The default fit's ``V`` falls along Multi_Models_1's demonstrations (measured: at
    most 4.8e-4 of its variation climbs, the tolerance 1e-3); demonstrations moved to goals
    of their own give the same climbs, the policy moved to each goal (``V`` is goal-relative)."""
    from conftest import fitted

    from lsdtorch import load_lasa
    from lsdtorch.check.metrics import energy_climb

    result = fitted("Multi_Models_1")
    demos = load_lasa("Multi_Models_1")
    climb = energy_climb(result.policy, demos)
    assert climb.shape == (demos.n_demos,)
    assert float(climb.max()) < 1e-3
    shifts = torch.arange(demos.n_demos, dtype=torch.float64)[:, None] * torch.tensor(
        [3.0, -2.0], dtype=torch.float64
    )
    goals = demos.goal + shifts
    moved = Demonstrations(
        [demos.demonstration(k) + shifts[k] for k in range(demos.n_demos)],
        times=demos.times,
        goals=goals,
        smooth=None,
    )
    goal = result.policy.goal.clone()
    torch.testing.assert_close(energy_climb(result.policy, moved), climb, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(result.policy.goal, goal, rtol=0, atol=0)  # restored


def test_scores_through_the_compiled_map_equal_the_modules(monkeypatch):
    """A StablePolicy's reproductions step through its compiled map where that is compiled
    (``fast.rollout_map``): the same reproductions, SEA and DTWD as the modules' path to
    rounding, also with a goal per demonstration (the policy re-targeted)."""
    import pytest
    from problems import random_policy

    from lsdtorch.check import metrics
    from lsdtorch.check.metrics import reproduce
    from lsdtorch.models import fast, fused

    if fused.numba is None:
        pytest.skip("numba is not installed")
    fused.warm_up_velocity()
    policy = random_policy(2, sigma=0.2, dt=0.05)
    assert fast.rollout_map(policy) is not None
    t = torch.linspace(0, 1, 80, dtype=torch.float64)[:, None]
    ends = torch.tensor([[0.0, 0.0], [0.3, -0.2], [-0.2, 0.1]], dtype=torch.float64)
    curves = [
        e + torch.tensor([1.0 - 0.4 * k, 0.5], dtype=torch.float64) * (1 - t) ** 2
        for k, e in enumerate(ends)
    ]
    for demos in (
        Demonstrations(curves[:1] * 2, dt=0.02, goal=[0.0, 0.0]),
        Demonstrations(curves, dt=0.02, goals=ends),
    ):
        compiled, scores = reproduce(policy, demos), score(policy, demos)
        with monkeypatch.context() as m:
            m.setattr(metrics.fast, "rollout_map", lambda p: None)
            modules, expected = reproduce(policy, demos), score(policy, demos)
        for a, b in zip(compiled, modules, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(
            torch.tensor([scores.sea, scores.dtwd]),
            torch.tensor([expected.sea, expected.dtwd]),
            rtol=1e-10,
            atol=1e-12,
        )
