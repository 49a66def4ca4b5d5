import warnings

import numpy as np
import pytest
import torch

from lsdtorch.datasets import LASA_NAMES, Demonstrations, load_lasa, load_npz, save_npz
from lsdtorch.exceptions import DataError, DataWarning, ShapeError


def _line(n_steps=20, offset=0.0):
    t = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    return torch.stack([1 - t, 2 * (1 - t)], -1) + offset


def test_lasa_has_30_motions_of_7_demos():
    assert len(LASA_NAMES) == 30
    d = load_lasa("Multi_Models_1")
    assert d.n_demos == 7 and d.n == 2
    assert all(p.shape == (1000, 2) for p in d.positions)
    torch.testing.assert_close(d.goal, torch.zeros(2, dtype=torch.float64))
    assert all(float(p[-1].norm()) < 1e-6 for p in d.positions)


def test_unknown_lasa_name_lists_the_valid_ones():
    with pytest.raises(DataError, match="one of Angle, BendedLine.*got 'Angel'"):
        load_lasa("Angel")


def test_velocities_from_time_stamps():
    p = _line(50)
    d = Demonstrations([p], times=[torch.linspace(0, 1, 50, dtype=torch.float64)])
    # interior central differences of a straight line at constant speed are exact
    torch.testing.assert_close(
        d.velocities[0][1:-1], torch.tensor([[-1.0, -2.0]], dtype=torch.float64).expand(48, 2)
    )


def test_goal_relative_storage_and_shift():
    p = _line(10, offset=5.0)
    d = Demonstrations([p], dt=0.1)
    torch.testing.assert_close(d.goal, torch.tensor([5.0, 5.0], dtype=torch.float64))
    torch.testing.assert_close(d.positions[0][-1], torch.zeros(2, dtype=torch.float64))
    with pytest.raises(
        DataError,
        match=r"positions\[0\]: expected every demonstration to end at the goal .* ends 7.071 away.*shift_to_goal=True",
    ):
        Demonstrations([p], dt=0.1, goal=[0.0, 0.0])
    shifted = Demonstrations([p], dt=0.1, goal=[0.0, 0.0], shift_to_goal=True)
    torch.testing.assert_close(shifted.positions[0][-1], torch.zeros(2, dtype=torch.float64))
    assert p[-1, 0] == 5.0  # the caller's array is untouched


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (
            {"positions": [torch.tensor([[float("nan"), 0.0], [0.0, 0.0]])], "dt": 0.1},
            DataError,
            r"positions\[0\]: expected finite values",
        ),
        (
            {"positions": [torch.zeros(5, 2, 2)], "dt": 0.1},
            ShapeError,
            r"positions\[0\]: expected shape \(n_steps, n\), got shape \(5, 2, 2\)",
        ),
        ({"positions": torch.zeros(5, 2), "dt": 0.1}, ShapeError, "got one 2-D array"),
        (
            {"positions": [torch.zeros(1, 2)], "dt": 0.1},
            DataError,
            "expected at least 2 points, got 1",
        ),
        (
            {"positions": [torch.ones(4, 2)], "dt": 0.1},
            DataError,
            "expected a demonstration that moves",
        ),
        (
            {"positions": [_line()], "velocities": [torch.zeros(19, 2)], "dt": 0.1},
            ShapeError,
            r"velocities\[0\]: expected shape \(20, 2\)",
        ),
        ({"positions": [_line()], "dt": 0.0}, Exception, "dt: expected a positive number, got 0.0"),
        ({"positions": [_line()], "dt": -1.0}, Exception, "dt: expected a positive number"),
        (
            {"positions": [_line(), _line()], "dt": [0.1, 0.1, 0.1]},
            ShapeError,
            "dt: expected one step or 2",
        ),
        (
            {"positions": [_line()], "times": [torch.zeros(20)]},
            DataError,
            r"times\[0\]: expected strictly increasing",
        ),
        (
            {"positions": [_line()], "times": [torch.arange(19.0)]},
            ShapeError,
            r"times\[0\]: expected 20 stamps",
        ),
        ({"positions": [_line()]}, DataError, "dt: expected a time step"),
        (
            {"positions": [_line(), torch.zeros(4, 3)], "dt": 0.1},
            ShapeError,
            r"positions\[1\]: expected shape \(n_steps, 2\)",
        ),
        (
            {"positions": [_line()], "dt": 0.1, "goal": [0.0, 0.0, 0.0]},
            ShapeError,
            r"goal: expected shape \(2,\)",
        ),
    ],
)
def test_bad_demonstrations(kwargs, error, match):
    with pytest.raises(error, match=match):
        Demonstrations(**kwargs)


def test_npz_round_trip_and_ragged(tmp_path):
    d = Demonstrations([_line(20), _line(31)], dt=[0.1, 0.05])
    save_npz(tmp_path / "d.npz", d)
    e = load_npz(tmp_path / "d.npz")
    for a, b in zip(d.positions, e.positions, strict=True):
        torch.testing.assert_close(a, b)
    np.savez(tmp_path / "eq.npz", positions=np.stack([_line(20).numpy()] * 2), dt=0.1)
    assert load_npz(tmp_path / "eq.npz").n_demos == 2
    np.savez(tmp_path / "bad.npz", positions=np.stack([_line(20).numpy()] * 2))
    with pytest.raises(DataError, match="expected one of 'velocities', 'times' or 'dt'"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(DataError, match="expected an existing .npz file"):
        load_npz(tmp_path / "missing.npz")


def _noisy_spiral(sigma, seed=0, n_steps=1000):
    t = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    clean = torch.stack([(1 - t) * torch.cos(25 * t), (1 - t) * torch.sin(25 * t)], -1) * 100
    clean = clean - clean[-1]
    g = torch.Generator().manual_seed(seed)
    noise = sigma * torch.randn(clean.shape, generator=g, dtype=torch.float64)
    noise[0] = noise[-1] = 0.0
    return clean, clean + noise


@pytest.mark.parametrize(("sigma", "seed"), [(0.5, 0), (2.0, 1), (5.0, 2)])
def test_gcv_window_recovers_the_best_position_window(sigma, seed):
    """GCV's window is (nearly) the one of least position error against the clean curve."""
    from lsdtorch.datasets._demonstrations import AUTO_WINDOWS, _savgol_one, gcv_window

    clean, noisy = _noisy_spiral(sigma, seed)

    def error(w):
        return float(((torch.from_numpy(_savgol_one(noisy.numpy(), w)) - clean) ** 2).mean())

    errors = {w: error(w) for w in AUTO_WINDOWS if w <= len(clean) - 2}
    best = min(errors, key=errors.get)
    chosen = gcv_window(noisy)
    assert errors[chosen] <= 1.1 * errors[best], (chosen, best)
    assert abs(chosen - best) <= 0.15 * best, (chosen, best)


@pytest.mark.parametrize(("sigma", "seed"), [(0.5, 0), (2.0, 1), (5.0, 2)])
def test_auto_smoothing_recovers_the_best_velocity_window(sigma, seed):
    """The intake's window is (nearly) the one of least error of the velocities (finite
    differences of the smoothed positions) against the clean curve's."""
    from lsdtorch.datasets._demonstrations import (
        AUTO_WINDOWS,
        _differences,
        _savgol_one,
        velocity_window,
    )

    clean, noisy = _noisy_spiral(sigma, seed)
    v_clean = _differences(clean.numpy())

    def error(w):
        return float(((_differences(_savgol_one(noisy.numpy(), w)) - v_clean) ** 2).mean())

    errors = {w: error(w) for w in AUTO_WINDOWS if w <= len(clean) - 2}
    best = min(errors, key=errors.get)
    chosen = velocity_window(noisy)
    assert errors[chosen] <= 1.1 * errors[best], (chosen, best)
    assert abs(chosen - best) <= 0.15 * best, (chosen, best)
    with pytest.warns(DataWarning, match=f"noise detected in 1 of 1 .*windows \\[{chosen}\\]"):
        demos = Demonstrations([noisy], dt=0.01)
    assert demos.smoothing == [chosen]
    raw = Demonstrations([noisy], dt=0.01, smooth=None)
    assert raw.smoothing == [None]
    torch.testing.assert_close(raw.positions[0], noisy - noisy[-1])


@pytest.mark.parametrize("window", [41, 141, 241])
def test_smoothing_keeps_the_ends_without_a_velocity_step(window):
    """A curve from rest to rest (as LASA's), smoothed with a wide window: both end points
    kept exactly, and no velocity spike where the kept points meet the smoothed ones (the
    end points replaced after an interp-mode filter gave up to 31% of the top speed)."""
    from lsdtorch.datasets._demonstrations import _differences

    t = torch.linspace(0, 1, 1000, dtype=torch.float64)
    s = (1 - torch.cos(torch.pi * t)) / 2
    x = torch.stack([torch.cos(3 * s), torch.sin(5 * s)], -1) * 30
    q = Demonstrations([x], dt=0.01, smooth=window).demonstration(0)
    torch.testing.assert_close(q[[0, -1]], x[[0, -1]], rtol=0, atol=1e-12)
    v, vq = _differences(x.numpy()), _differences(q.numpy())
    assert abs(vq - v).max() <= 0.1 * abs(v).max()


@pytest.mark.parametrize(("n_steps", "window"), [(7, 5), (12, 11), (30, 27), (50, 21), (300, 101)])
def test_smoother_matrix_terms_match_the_explicit_matrix(n_steps, window):
    from lsdtorch.datasets._demonstrations import (
        _differences,
        _savgol_entries,
        _savgol_one,
        _savgol_trace,
        _velocity_variance,
    )

    eye = np.eye(n_steps)
    h = np.stack([_savgol_one(eye[:, [j]], window)[:, 0] for j in range(n_steps)], 1)
    i, j = np.meshgrid(np.arange(n_steps), np.arange(n_steps), indexing="ij")
    torch.testing.assert_close(_savgol_entries(window, n_steps, i, j), h, rtol=0, atol=1e-12)
    assert _savgol_trace(window, n_steps) == pytest.approx(np.trace(h), rel=1e-12)
    dh = _differences(eye) @ h
    assert _velocity_variance(window, n_steps) == pytest.approx((dh**2).sum(), rel=1e-12)


def test_clean_data_is_not_smoothed():
    clean, _ = _noisy_spiral(0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        demos = Demonstrations([clean], dt=0.01)
    assert demos.smoothing == [None]
    torch.testing.assert_close(demos.positions[0], clean)
    d = load_lasa("Angle")
    assert d.smoothing == [None] * d.n_demos


def test_the_window_search_finds_the_least_score_with_few_scores():
    """The coarse-to-fine window search returns the exhaustive minimum of a score with one
    minimum, wherever it lies (both ends included), with a fraction of the scores, and
    only windows the demonstration takes."""
    from lsdtorch.datasets._demonstrations import AUTO_WINDOWS, _least

    for target in (5, 7, 61, 143, 250, 333, 499, 501):
        calls: list[int] = []

        def score(w, target=target, calls=calls):
            calls.append(w)
            return abs(w - target) ** 1.5 + 0.1 * w

        best = min((w for w in AUTO_WINDOWS if w <= 998), key=lambda w: (score(w), w))
        calls.clear()
        assert _least(score, AUTO_WINDOWS, 1000) == best
        assert len(set(calls)) <= 60 < len(AUTO_WINDOWS)
    taken: list[int] = []
    assert _least(lambda w: taken.append(w) or -w, AUTO_WINDOWS, 100) == 97  # widest it takes
    assert max(taken) == 97
    with pytest.raises(DataError, match="at least 7 points"):
        _least(lambda w: 0.0, AUTO_WINDOWS, 6)
