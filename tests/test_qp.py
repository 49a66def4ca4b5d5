import numpy as np
import pytest

from lsdtorch.exceptions import QPSolveError
from lsdtorch.learn.qp import (
    ConstraintGeneration,
    Cuts,
    StageReport,
    best_of,
    constraint_generation,
    solve_qp,
)


def test_hand_checked_qp():
    # min (x-1)^2 + (y-2)^2  s.t. x + y <= 1  ->  (0, 1)
    P = 2 * np.eye(2)
    q = np.array([-2.0, -4.0])
    x = solve_qp(P, q, np.array([[1.0, 1.0]]), np.array([1.0]))
    np.testing.assert_allclose(x, [0.0, 1.0], atol=1e-7)


def test_infeasible_qp_raises():
    P = np.eye(2)
    q = np.zeros(2)
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    h = np.array([-1.0, -1.0])  # x <= -1 and x >= 1
    with pytest.raises(QPSolveError, match="status"):
        solve_qp(P, q, G, h)


def test_constraint_generation_adds_all_violations_at_once():
    # min ||x - (3, 3, 3)||^2 over the cube x_i <= 1, found by a separation oracle
    P = 2 * np.eye(3)
    q = -6 * np.ones(3)

    def oracle(x):
        bad = np.nonzero(x > 1 + 1e-9)[0]
        G = np.eye(3)[bad]
        return Cuts(G, np.ones(len(bad)), "box", len(bad))

    report = StageReport("toy")
    x = constraint_generation(P, q, oracle, report, verbose=False)
    np.testing.assert_allclose(x, [1, 1, 1], atol=1e-7)
    assert report.converged and report.iterations == 2 and report.constraints == 3


def test_iteration_cap_leaves_report_unconverged():
    P = np.eye(1)
    q = np.array([-10.0])
    state = {"k": 0}

    def oracle(x):  # keeps cutting a little lower each time
        state["k"] += 1
        return Cuts(np.ones((1, 1)), np.array([10.0 - state["k"]]), "creep", 1)

    report = StageReport("toy")
    constraint_generation(P, q, oracle, report, max_iter=3, verbose=False)
    assert not report.converged and "max_iter=3" in report.message


def test_stop_above_gives_up_once_the_objective_passes_the_bar():
    """The cube of the test above, one face per iteration: the objective climbs
    -27 -> -23 -> -19 -> -15 (f = ||x - 3||^2 - 27 at x = (3, 3, 3), (1, 3, 3), ...); a bar of
    -20 stops after the third solve without searching it, a bar below the optimum never."""
    P, q = 2 * np.eye(3), -6 * np.ones(3)
    searched = []

    def oracle(x):
        searched.append(x.copy())
        bad = np.nonzero(x > 1 + 1e-9)[0][:1]
        return Cuts(np.eye(3)[bad], np.ones(len(bad)), "face", len(bad))

    report = StageReport("toy")
    constraint_generation(P, q, oracle, report, verbose=False, stop_above=-20.0)
    assert not report.converged and "exceeds -20" in report.message
    assert report.iterations == 3 and len(searched) == 2
    np.testing.assert_allclose(report.objective, -19.0, atol=1e-6)
    report = StageReport("toy")
    x = constraint_generation(P, q, oracle, report, verbose=False, stop_above=-14.0)
    assert report.converged
    np.testing.assert_allclose(x, [1, 1, 1], atol=1e-7)


def _face_run(target, searched, name):
    """min ||x - target||^2 over the unit cube, one face cut per iteration (see above)."""
    t = np.asarray(target, dtype=float)

    def oracle(x):
        searched.append(name)
        bad = np.nonzero(x > 1 + 1e-9)[0][:1]
        return Cuts(np.eye(3)[bad], np.ones(len(bad)), "face", len(bad))

    return ConstraintGeneration(2 * np.eye(3), -2 * t, oracle, StageReport(name), verbose=False)


def test_best_of_picks_what_running_every_run_picks_for_less_work():
    """Two runs of the cube problem with different targets: run to the end one by one,
    the lower certified objective wins.  best_of must pick the same run, stop the loser
    as soon as its objective passes the winner's, and never search a solution of the
    loser above it."""
    targets = {"A": (3.0, 3.0, 3.0), "B": (1.5, 1.5, 1.5)}
    # exhaustive: each run to the end
    final = {}
    for name, t in targets.items():
        log: list[str] = []
        run = _face_run(t, log, name)
        run.to_end()
        run.finish()
        final[name] = (run.report.objective, len(log))
    want = min(final, key=lambda k: final[k][0])
    assert want == "A"  # f_A(1,1,1) = 3 * (4 - 9) = -15 < f_B(1,1,1) = 3 * (0.25 - 2.25) = -6
    log = []
    runs = [_face_run(targets["B"], log, "B"), _face_run(targets["A"], log, "A")]
    k = best_of(runs)
    assert runs[k].report.name == want and runs[k].report.converged
    np.testing.assert_allclose(runs[k].finish(), [1, 1, 1], atol=1e-7)
    loser = runs[1 - k]
    assert not loser.report.converged and "can no longer beat" in loser.report.message
    # B's free optimum (-6.75) is above A's certified -15: B is solved once and never searched
    assert log.count("B") == 0 and log.count("A") == final["A"][1]
    assert loser.report.iterations == 1


def test_best_of_breaks_a_tie_for_the_first_run():
    log: list[str] = []
    runs = [_face_run((3.0, 3.0, 3.0), log, "first"), _face_run((3.0, 3.0, 3.0), log, "second")]
    assert best_of(runs) == 0
    assert runs[1].done and not runs[1].report.converged


def test_infeasible_cuts_are_swapped_for_their_fallback():
    """min |x - (2, 2)|^2 with x_0 + x_1 = 1, x >= 0: a cut x_0 >= 3 breaks feasibility;
    its fallback x_0 >= 0.25 is taken instead, and the report says so."""
    P, q = 2 * np.eye(2), np.array([-4.0, -4.0])
    A, b = np.array([[1.0, 1.0]]), np.array([1.0])
    calls = []

    def find(theta):
        calls.append(theta.copy())
        if len(calls) == 1:
            fallback = Cuts(np.array([[-1.0, 0.0]]), np.array([-0.25]), "x0 (fallback)", 1)
            return Cuts(np.array([[-1.0, 0.0]]), np.array([-3.0]), "x0", 1, fallback)
        return Cuts.none(2)

    report = StageReport("toy")
    theta = constraint_generation(P, q, find, report, A=A, b=b, lb=np.zeros(2), verbose=False)
    np.testing.assert_allclose(theta, [0.5, 0.5], atol=1e-6)  # the fallback does not bind
    assert report.fallbacks == 1 and report.converged
    assert report.cuts_by_kind == {"x0 (fallback)": 1}
    with pytest.raises(QPSolveError, match="INFEASIBLE"):  # no fallback: the error stands
        constraint_generation(
            P,
            q,
            lambda th: Cuts(np.array([[-1.0, 0.0]]), np.array([-3.0]), "x0", 1),
            StageReport("toy"),
            A=A,
            b=b,
            lb=np.zeros(2),
            verbose=False,
        )
