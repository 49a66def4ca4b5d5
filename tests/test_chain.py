"""Motions that leave their goal before reaching it: a chain of stable policies."""

from __future__ import annotations

import io
import json
import warnings

import pytest
import torch
from conftest import SMALL

import lsdtorch
from lsdtorch import PolicyChain, fit, fit_chain
from lsdtorch.check.metrics import path_distance, reproduce
from lsdtorch.datasets import Demonstrations, via_indices
from lsdtorch.exceptions import ConfigError, DataError, ShapeError
from lsdtorch.learn.chain import fit_via_points

GOALS = torch.tensor([[0.0, 0.0], [0.05, 0.02], [-0.04, 0.03], [0.02, -0.03]], dtype=torch.float64)
START = torch.tensor([-0.1, 0.08], dtype=torch.float64)  # every recording starts here


def _out_and_back(goal: torch.Tensor, n_up: int = 30, n_loop: int = 60) -> torch.Tensor:
    """Up and back from ``START`` (away from the goal), then down and forward into it: the
    drawer push's shape in its y-z plane (metres, 80 Hz)."""
    s = torch.linspace(0, 1, n_up, dtype=torch.float64)[:, None]
    apex = START + torch.tensor([-0.05, 0.17], dtype=torch.float64)
    up = START + s * (apex - START)
    t = torch.linspace(0, 1, n_loop, dtype=torch.float64)[1:, None]
    corner = goal + torch.tensor([-0.2, -0.01], dtype=torch.float64)
    down = (1 - t) ** 2 * apex + 2 * t * (1 - t) * corner + t**2 * goal  # a Bezier arc
    return torch.cat([up, down])


def _demos(keep) -> Demonstrations:
    return Demonstrations(
        [_out_and_back(GOALS[k]) for k in keep], dt=0.0125, goals=GOALS[keep], smooth=None
    )


def test_via_indices_split_where_the_motion_turns_back_and_only_there():
    demos = _demos([0, 1, 2])
    indices, notes = via_indices(demos)
    assert notes == []
    for k, (i,) in enumerate(indices):  # the apex: the farthest from the goal
        x = demos.demonstration(k)
        r = (x - x[-1]).norm(dim=-1)
        assert abs(i - int(r.argmax())) <= 1, (k, i, int(r.argmax()))
    # a motion that only approaches its goal is one leg
    s = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None]
    straight = Demonstrations([(1 - s) * torch.tensor([[0.3, 0.1]])], dt=0.01)
    assert via_indices(straight) == ([[]], [])
    with pytest.raises(ConfigError, match="fraction"):
        via_indices(demos, fraction=1.5)


@pytest.mark.parametrize("kind", ["goal", "start", "linear"])
def test_via_points_form_chosen_by_held_out_demonstrations(kind):
    gen = torch.Generator().manual_seed(0)
    goals = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    starts = goals + torch.randn(6, 3, generator=gen, dtype=torch.float64)
    b = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    a = {
        "goal": torch.zeros(3, 3),
        "start": torch.eye(3),
        "linear": torch.diag(torch.tensor([0.5, -0.3, 0.2])),
    }[kind].to(torch.float64)
    vias = goals + b + (starts - goals) @ a.T
    v = fit_via_points(starts, goals, vias)
    assert v.kind == kind, v.held_out_error
    assert v.held_out_error[kind] <= min(v.held_out_error.values())
    # the chosen form reproduces the via points it was fitted to (the ridge leaves a little)
    torch.testing.assert_close(
        goals + v.offset + (starts - goals) @ v.gain.T, vias, rtol=0, atol=0.05
    )
    if kind != "linear":
        torch.testing.assert_close(v.offset, b, rtol=0, atol=1e-12)


class _Toward(torch.nn.Module):
    """Stands in for a fitted policy: ``g - x``."""

    def __init__(self, n: int = 2):
        super().__init__()
        self.register_buffer("goal", torch.zeros(n, dtype=torch.float64))

    def forward(self, x):
        return self.goal - x


def test_policy_chain_hands_over_at_the_via_point_and_ends_at_the_goal():
    via = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    chain = PolicyChain([_Toward(), _Toward()], via, torch.zeros(1, 2, 2), torch.tensor([0.05]))
    chain.goal = torch.tensor([2.0, 0.0], dtype=torch.float64)
    x0 = torch.tensor([[1.0, 0.0], [2.0, 1.02]], dtype=torch.float64)
    torch.testing.assert_close(
        chain.reset(x0), torch.tensor([[[2.0, 1.0]]] * 2, dtype=torch.float64)
    )
    # row 1 starts inside the switching ball: already on the last leg
    assert chain.leg.tolist() == [0, 1]
    path = chain.rollout(x0, dt=0.05, n_steps=400)
    d = (path[0] - torch.tensor([2.0, 1.0], dtype=torch.float64)).norm(dim=-1)
    handover = int((d < 0.05).nonzero()[0])
    assert handover > 10  # leg 0 drove it to the via point first
    # before the handover it moves on the segment towards the via point, then to the goal
    towards_via = path[0, 1 : handover + 1] - path[0, :handover]
    assert bool((towards_via[:, 1] > 0).all())
    torch.testing.assert_close(path[:, -1], chain.goal.expand(2, 2), rtol=0, atol=1e-6)
    assert chain.leg.tolist() == [1, 1]


def test_policy_chain_via_points_follow_start_and_goal():
    gain = torch.tensor([[[0.5, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    chain = PolicyChain(
        [_Toward(), _Toward()], torch.tensor([[0.0, 1.0]]), gain, torch.tensor([0.1])
    )
    chain.goal = torch.tensor([1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(
        chain.via_points(torch.tensor([3.0, 5.0], dtype=torch.float64)),
        torch.tensor([[[2.0, 2.0]]], dtype=torch.float64),
    )


def test_policy_chain_bad_input_names_the_argument():
    two = [_Toward(), _Toward()]
    with pytest.raises(ShapeError, match="via_offset: expected shape \\(1, 2\\)"):
        PolicyChain(two, torch.zeros(2, 2), torch.zeros(1, 2, 2), torch.ones(1))
    with pytest.raises(ShapeError, match="via_gain"):
        PolicyChain(two, torch.zeros(1, 2), torch.zeros(1, 2), torch.ones(1))
    with pytest.raises(ConfigError, match="switch_radius: expected positive"):
        PolicyChain(two, torch.zeros(1, 2), torch.zeros(1, 2, 2), torch.zeros(1))
    with pytest.raises(ConfigError, match="policies"):
        PolicyChain([], torch.zeros(0, 2), torch.zeros(0, 2, 2), torch.ones(0))
    with pytest.raises(ConfigError, match="goal tensor"):
        PolicyChain([torch.nn.Identity()], torch.zeros(0, 2), torch.zeros(0, 2, 2), torch.ones(0))
    chain = PolicyChain(two, torch.zeros(1, 2), torch.zeros(1, 2, 2), torch.ones(1))
    with pytest.raises(ConfigError, match="call reset"):
        chain(torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="x0: expected shape"):
        chain.reset(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ConfigError, match="dt: expected positive"):
        chain.rollout(torch.zeros(2, dtype=torch.float64), dt=-0.1, n_steps=3)


@pytest.fixture(scope="module")
def chain_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)  # an unverified leg fails here
        return fit_chain(_demos([1, 2, 3]), **SMALL)


def test_fit_chain_follows_the_approach_from_a_new_start(chain_fit):
    """Held out: the recording at the first goal (inside the others' spread).  The chain
    follows its path; one policy (whose energy can only fall towards the goal) takes a
    shortcut."""
    assert chain_fit.verified, chain_fit.summary()
    assert chain_fit.policy.legs == 2 and len(chain_fit.via) == 1
    held = _demos([0])
    chain_path = float(path_distance(reproduce(chain_fit.policy, held), held)[0])
    train = _demos([1, 2, 3])
    in_sample = path_distance(reproduce(chain_fit.policy, train), train)
    single = fit(train, **SMALL)
    single_path = float(path_distance(reproduce(single.policy, held), held)[0])
    scale = 0.25  # metres: the motion's extent
    assert chain_path < 0.1 * scale, chain_path
    assert chain_path < 0.5 * single_path, (chain_path, single_path)
    assert chain_path < 1.5 * float(in_sample.mean()) + 0.01 * scale, (chain_path, in_sample)
    rows = chain_fit.summary().splitlines()
    assert rows[0].startswith("chain of 2 leg(s): verified") and "via point 0" in rows[-1]


def test_fit_chain_saves_and_loads(chain_fit, tmp_path):
    chain = chain_fit.policy
    x0 = _out_and_back(GOALS[0])[0]
    chain.goal = GOALS[0]
    before = chain.rollout(x0, dt=0.0125, n_steps=40)
    buf = io.BytesIO()
    torch.save(chain, buf)
    buf.seek(0)
    back = torch.load(buf)  # weights_only=True: the chain's class is registered
    torch.testing.assert_close(back.rollout(x0, dt=0.0125, n_steps=40), before, rtol=0, atol=0)
    lsdtorch.save(chain, tmp_path / "chain.pt")
    again = lsdtorch.load(tmp_path / "chain.pt")
    torch.testing.assert_close(again.rollout(x0, dt=0.0125, n_steps=40), before, rtol=0, atol=0)


def test_fit_chain_bad_via_indices_get_a_clear_error():
    demos = _demos([0, 1])
    with pytest.raises(ConfigError, match="at: expected one list"):
        fit_chain(demos, at=[[10]], **SMALL)
    with pytest.raises(DataError, match=r"at\[1\]: expected increasing"):
        fit_chain(demos, at=[[10], [200]], **SMALL)
    with pytest.raises(DataError, match="the same number of via points"):
        fit_chain(demos, at=[[10], [10, 20]], **SMALL)
    with pytest.raises(ConfigError, match="switch_fraction"):
        fit_chain(demos, switch_fraction=0.0, **SMALL)


def test_chain_scores_along_each_demonstration(chain_fit):
    """``score`` on a chain: SEA from one episode per demonstration, the velocity error with
    each demonstration point on the leg the chain is on when it gets there."""
    chain, demos = chain_fit.policy, _demos([1, 2, 3])
    s = lsdtorch.score(chain, demos, dtw=False)
    assert s.sea == pytest.approx(sum(s.sea_per_demo) / 3, rel=1e-12) and s.vrmse > 0
    # the same velocities leg by leg, from the fits of the legs themselves
    x = demos.demonstration(0)
    chain.goal = demos.goals[0]
    v = chain.along(x)
    cut = chain_fit.indices[0][0]
    leg0, leg1 = chain_fit.legs[0].policy, chain_fit.legs[1].policy
    leg1.goal = demos.goals[0]
    via = chain.via_points(x[0])[0, 0]
    handover = int(((x - via).norm(dim=-1) < chain.switch_radius[0]).nonzero()[0])
    assert abs(handover - cut) <= 10
    torch.testing.assert_close(v[handover:], leg1(x[handover:]), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        v[:handover], leg0(x[:handover] - via + leg0.goal), rtol=1e-12, atol=1e-12
    )


def test_cli_trains_plots_and_verifies_a_chain(tmp_path, capsys):
    from lsdtorch.cli import main

    demos = _demos([1, 2, 3])
    npz = tmp_path / "demos.npz"
    lsdtorch.save_npz(npz, demos)
    out, js = tmp_path / "chain.pt", tmp_path / "chain.json"
    sets = [f"--set={k}={v}" for k, v in SMALL.items() if k != "verbose"]
    argv = ["train", str(npz), "--chain", "--out", str(out), "--json", str(js), "--quiet"]
    assert main([*argv, "--no-dtw", *sets]) == 0
    text = capsys.readouterr().out
    assert "chain of 2 leg(s): verified" in text and "path distance: mean" in text
    report = json.loads(js.read_text())
    assert report["legs"] == 2 and report["verified"] is True and len(report["path_distance"]) == 3
    chain = torch.load(out)
    assert isinstance(chain, PolicyChain) and chain.legs == 2
    assert main(["verify", str(out), "--quiet", "--starts", "16", "--resolution", "1"]) == 0
    text = capsys.readouterr().out
    assert "policy chain:" in text and text.count("\nverified: yes") == 2
    assert "chain verified: yes" in text
    fig = tmp_path / "f.png"
    assert main([*argv, "--plot", str(fig), "--overwrite", "--no-dtw", *sets]) == 0
    assert "figure saved to" in capsys.readouterr().out and fig.stat().st_size > 20_000


def test_fit_says_when_the_demonstrations_leave_their_goal(chain_fit):
    single = fit(_demos([1, 2]), **SMALL)
    assert any("lsdtorch.fit_chain" in n and "2 legs" in n for n in single.notes)
    assert "note: the demonstrations move away from their goal" in single.summary()
    assert all(r.notes == [] for r in chain_fit.legs)  # each leg only approaches its end


def test_a_leg_circling_its_via_point_hands_over():
    """A plant that lags circles the via point outside the switching radius: the chain
    goes on at the first step away after coming within PASSING radii, and not before."""
    from lsdtorch.models.chain import PASSING

    radius = 0.01
    chain = PolicyChain(
        [_Toward(), _Toward()], torch.tensor([[-1.0, 1.0]]), torch.zeros(1, 2, 2), [radius]
    )
    chain.goal = torch.tensor([1.0, 0.0], dtype=torch.float64)
    via = torch.tensor([0.0, 1.0], dtype=torch.float64)  # goal + offset
    a = torch.linspace(0, 6.0, 40, dtype=torch.float64)
    d = (
        2.0 * radius + 0.05 * torch.exp(-a) + 0.003 * torch.sin(3 * a) ** 2
    )  # closes in, then circles
    path = via + d[:, None] * torch.stack([torch.cos(a), torch.sin(a)], -1)
    torch.testing.assert_close(chain.reset(path[:1])[0, 0], via)
    legs = []
    for x in path[1:]:
        chain(x[None])
        legs.append(int(chain.leg[0]))
    assert bool((d > radius).all())  # never inside the switching radius
    closest = torch.cummin(d, 0).values
    expected = next(
        k for k in range(1, len(d)) if closest[k - 1] < PASSING * radius and d[k] > closest[k - 1]
    )
    assert legs.index(1) == expected - 1, (legs, expected)
    assert legs[expected - 1 :] == [1] * (len(legs) - expected + 1)


def test_figures_draw_demonstrations_at_their_own_goals(chain_fit):
    pytest.importorskip("matplotlib")
    from lsdtorch.plotting import plot_chain, plot_policy

    demos = _demos([1, 2, 3])
    ax = plot_policy(chain_fit.legs[1].policy, demos, resolution=20, legend=False, colorbar=False)
    drawn = [line.get_xydata() for line in ax.lines if line.get_label() != "goal"][::2][:3]
    for k, xy in enumerate(drawn):  # each demonstration where it was recorded
        torch.testing.assert_close(torch.as_tensor(xy), demos.demonstration(k), rtol=0, atol=1e-12)
    goal = chain_fit.policy.goal.clone()
    fig = plot_chain(chain_fit, demos, resolution=20)
    assert len(fig.axes) == 3 and "verified" in fig.axes[-1].get_title()
    torch.testing.assert_close(chain_fit.policy.goal, goal)  # left as it was


def test_export_refuses_a_chain_and_names_the_way(chain_fit, tmp_path):
    with pytest.raises(ConfigError, match="keeps each episode's leg; export its legs"):
        lsdtorch.export_policy(chain_fit.policy, tmp_path / "c.pt2")


def test_via_points_the_demonstrations_disagree_on_are_dropped():
    """Each recording turns back at a different place: no via point form predicts the
    held-out ones, so the chain does not split there (and says so)."""
    turns = torch.tensor([[-0.15, 0.0], [0.15, 0.05], [0.0, -0.1], [0.2, 0.1]], dtype=torch.float64)
    pos = []
    for k, t in enumerate(turns):  # the same motion bent by a bump of its own, 0 at both ends
        p = _out_and_back(GOALS[k])
        s = torch.linspace(0, 1, len(p), dtype=torch.float64)[:, None]
        pos.append(p + t * torch.sin(torch.pi * s))
    demos = Demonstrations(pos, dt=0.0125, goals=GOALS, smooth=None)
    assert via_indices(demos)[0][0]  # each one turns back somewhere
    result = fit_chain(demos, **SMALL)
    assert result.policy.legs == 1 and result.verified
    assert any("dropped" in n for n in result.notes), result.notes
    # indices given by the user are kept as they are
    kept = fit_chain(demos, at=via_indices(demos)[0], **SMALL)
    assert kept.policy.legs == 2
