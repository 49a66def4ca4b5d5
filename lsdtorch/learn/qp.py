"""Constraint generation (paper Algorithm 1) on PIQP through qpsolvers.

The QP in textbook form::

    minimize    1/2 theta^T P theta + q^T theta
    subject to  G theta <= h,   A theta = b,   lb <= theta <= ub

Algorithm 1 starts from the equality constraints alone and, after each solve, asks a
violation search (Algorithms 2 and 3, :mod:`lsdtorch.learn.energy_stage` and :mod:`lsdtorch.learn.controller_stage`) for *all* the rows
that the current solution breaks; they are appended and the QP is solved again
until the search finds none.  This is the only module that imports qpsolvers.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._progress import progress
from ..exceptions import QPSolveError

__all__ = [
    "ConstraintGeneration",
    "Cuts",
    "StageReport",
    "best_of",
    "conflicting_rows",
    "constraint_generation",
    "least_squares",
    "solve_qp",
]

# PIQP settings tried in turn: its defaults first, then stronger regularisation and
# more iterations (RBFs far from the data leave near-zero curvature, see DESIGN.md).
_PIQP_ATTEMPTS: tuple[dict[str, Any], ...] = (
    {"eps_abs": 1e-9, "eps_rel": 1e-10},
    {
        "eps_abs": 1e-8,
        "eps_rel": 1e-9,
        "reg_lower_limit": 1e-8,
        "max_iter": 1000,
        "preconditioner_iter": 20,
    },
)


def least_squares(
    rows: list[tuple], ridge: float, n_vars: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``sum_k w_k / N_k ||R_k theta - t_k||^2`` plus a ridge, as ``(P, q)`` of ``1/2 theta^T P theta + q^T theta``.

    Parameters
    ----------
    rows : list of (R, t, w) or (R, t, w, cols, count)
        ``R`` ``(N_k, n_vars)``, targets ``t`` ``(N_k,)``, weight ``w``; each term is a mean
        over its rows, so the weights are the paper's ``alpha`` mixtures (eqs. 14 and 19).
        A block of a sparse term: ``R`` ``(N, len(cols))`` holds only the columns
        ``cols`` (the others are zero in these rows), and the mean is over ``count`` rows
        (all blocks of the term together).
    ridge : float
        Tikhonov weight on ``theta``, relative to the median diagonal of ``P`` (robust
        to a few columns of another scale, such as the bowl's; scale-free).
    n_vars : int, optional
        The number of variables (needed when every term is a block).
    """
    if n_vars is None:
        n_vars = next(r[0].shape[1] for r in rows if len(r) == 3)
    P = np.zeros((n_vars, n_vars))
    q = np.zeros(n_vars)
    for term in rows:
        R, t, w = term[:3]
        cols, count = (term[3], term[4]) if len(term) > 3 else (None, len(R))
        if len(R) == 0 or w == 0:
            continue
        scale = 2 * w / count
        Rn = np.ascontiguousarray(R.numpy())
        gram = Rn.T @ Rn  # NumPy sees the transpose pair: a symmetric rank-k update (half the work)
        if cols is None:
            P += scale * gram
            q -= scale * (Rn.T @ t.numpy())
        else:
            idx = np.asarray(cols)
            P[np.ix_(idx, idx)] += scale * gram
            q[idx] -= scale * (Rn.T @ t.numpy())
    P = 0.5 * (P + P.T)
    P[np.diag_indices_from(P)] += ridge * float(np.median(np.diag(P)))
    return P, q


def solve_qp(P, q, G=None, h=None, A=None, b=None, lb=None, ub=None) -> np.ndarray:
    """Solve one QP with PIQP (dense backend); raise :class:`QPSolveError` unless solved.

    All arguments are float64 NumPy arrays in the textbook names above.  The problem
    is rescaled before PIQP sees it (objective to unit mean curvature, every
    constraint row to unit norm), which leaves the solution unchanged.
    """
    scale = float(np.mean(np.abs(np.diag(P)))) or 1.0
    Ps, qs = P / scale, q / scale
    if G is not None:
        rn = np.linalg.norm(G, axis=1).clip(min=1e-300)
        G, h = G / rn[:, None], h / rn
    if A is not None:
        rn = np.linalg.norm(A, axis=1).clip(min=1e-300)
        A, b = A / rn[:, None], b / rn
    import qpsolvers  # at the first QP, not at import (it brings scipy.sparse)

    problem = qpsolvers.Problem(Ps, qs, G, h, A, b, lb, ub)
    statuses = []
    for settings in _PIQP_ATTEMPTS:
        solution = qpsolvers.solve_problem(problem, solver="piqp", backend="dense", **settings)
        status = str(getattr(solution.extras.get("info"), "status", "unknown"))
        statuses.append(status)
        if solution.found and solution.x is not None and np.isfinite(solution.x).all():
            return solution.x
        if "infeasible" in status.lower():
            break
    raise QPSolveError(
        f"PIQP did not solve the QP ({P.shape[0]} variables, {0 if G is None else G.shape[0]} inequalities, "
        f"{0 if A is None else A.shape[0]} equalities): status {' then '.join(statuses)}",
        status=statuses[-1],
    )


@dataclass
class Cuts:
    """Rows ``G theta <= h`` returned by a violation search.

    Attributes
    ----------
    G : np.ndarray, shape (n_ineq, n_vars)
    h : np.ndarray, shape (n_ineq,)
    kind : str
        Which check produced them (e.g. ``"grid"``, ``"fine grid"``, ``"descent"``).
    n_violations : int
        Violations found (rows can be fewer when duplicates were dropped).
    fallback : Cuts or None
        Other rows for the same violations that a known point satisfies together with
        every other fallback (e.g. energy cuts towards the goal, which the bowl
        satisfies).  :func:`constraint_generation` swaps them in when the QP with
        these rows is infeasible.
    """

    G: np.ndarray
    h: np.ndarray
    kind: str = ""
    n_violations: int = 0
    fallback: Cuts | None = None

    @classmethod
    def none(cls, n_vars: int) -> Cuts:
        """No violation."""
        return cls(np.zeros((0, n_vars)), np.zeros(0))

    def __len__(self) -> int:
        return self.h.shape[0]

    def merge(self, other: Cuts) -> Cuts:
        """One batch of the rows of two searches (all violations per iteration)."""
        if len(other) == 0:
            return self
        if len(self) == 0:
            return other
        fallback = None
        if self.fallback is not None or other.fallback is not None:
            mine = self if self.fallback is None else self.fallback
            theirs = other if other.fallback is None else other.fallback
            fallback = mine.merge(theirs)
        return Cuts(
            np.vstack([self.G, other.G]),
            np.concatenate([self.h, other.h]),
            f"{self.kind} + {other.kind}",
            self.n_violations + other.n_violations,
            fallback,
        )


@dataclass
class StageReport:
    """What one constraint-generation stage did.

    Attributes
    ----------
    name : str
        ``"energy"`` or ``"controller"``.
    iterations : int
        QP solves (IQP iterations).
    constraints : int
        Inequality rows in the final QP.
    converged : bool
        The violation search came back empty before the iteration cap.
    qp_seconds, search_seconds, feature_seconds, total_seconds : float
        Time in PIQP, in the violation searches, building features/objective, in all.
    fallbacks : int
        Times an infeasible QP was repaired by swapping cuts for their
        :attr:`Cuts.fallback` rows.
    recovery : str
        How the stage recovered from a QP with no solution (which rows conflicted, what
        it fell back to); empty when none was needed.
    evaluations : int
        Points at which the violation searches evaluated ``V`` / ``grad V`` / ``f``
        (grid nodes and sampled states per search, cells of the certificate, Newton
        steps), summed over the iterations.
    cuts_by_kind : dict
        Rows added per kind of check.
    message : str
        Why the stage stopped.
    objective : float
        ``1/2 theta^T P theta + q^T theta`` at the last solution.
    free_objective : float
        The same at the first solution (equalities and bounds only, no cut).
    rows : Cuts or None
        Every inequality row of the final QP, ``G theta <= h`` (what the stage's solution
        satisfies and a later refinement must keep, :mod:`lsdtorch.learn.refine`).
    """

    name: str
    iterations: int = 0
    constraints: int = 0
    converged: bool = False
    qp_seconds: float = 0.0
    search_seconds: float = 0.0
    feature_seconds: float = 0.0
    total_seconds: float = 0.0
    evaluations: int = 0
    fallbacks: int = 0
    recovery: str = ""
    cuts_by_kind: dict[str, int] = field(default_factory=dict)
    message: str = ""
    objective: float = float("nan")
    free_objective: float = float("nan")
    rows: Cuts | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        """The report as JSON-ready values (``rows`` as its number of rows)."""
        out = {k: v for k, v in vars(self).items() if k != "rows"}
        out["cuts_by_kind"] = dict(self.cuts_by_kind)
        out["rows"] = 0 if self.rows is None else len(self.rows)
        return out

    def summary(self) -> str:
        """One line for logs."""
        kinds = ", ".join(f"{k}: {v}" for k, v in self.cuts_by_kind.items()) or "none"
        return (
            f"{self.name}: {self.iterations} IQP iterations, {self.constraints} constraints ({kinds}), "
            f"{int(self.evaluations)} evaluations, "
            + (f"{self.fallbacks} fallbacks, " if self.fallbacks else "")
            + (f"RECOVERED ({self.recovery}), " if self.recovery else "")
            + f"QP {self.qp_seconds:.3f} s, search {self.search_seconds:.3f} s, features {self.feature_seconds:.3f} s, "
            f"total {self.total_seconds:.3f} s, {'converged' if self.converged else 'NOT converged: ' + self.message}"
        )


def evaluation_count(stats: dict) -> int:
    """The evaluations of a search's ``stats``: its integer counts (nodes, cells, Newton
    steps), not its measures (``bowl_volume``, a float)."""
    return int(sum(v for v in stats.values() if isinstance(v, int) and not isinstance(v, bool)))


def constraint_generation(
    P: np.ndarray,
    q: np.ndarray,
    find_violations: Callable[[np.ndarray], Cuts],
    report: StageReport,
    *,
    A: np.ndarray | None = None,
    b: np.ndarray | None = None,
    lb: np.ndarray | None = None,
    ub: np.ndarray | None = None,
    max_iter: int = 50,
    verbose: bool = True,
    cuts: Sequence[Cuts] = (),
    stop_above: float | None = None,
) -> np.ndarray:
    """Algorithm 1: solve, search for violations, add them all, repeat.

    Parameters
    ----------
    P : np.ndarray, shape (n_vars, n_vars)
    q : np.ndarray, shape (n_vars,)
    find_violations : callable
        ``theta -> Cuts``; empty cuts end the loop.
    report : StageReport
        Filled in place (iterations, constraints, timings, convergence).
    A, b, lb, ub : np.ndarray, optional
        Equalities and bounds that hold from the first solve on.
    max_iter : int
        Cap on QP solves; reaching it leaves ``report.converged`` False.
    cuts : sequence of Cuts
        Rows that hold from the first solve on (a warm start: the cut set of an earlier
        run of the same search).
    stop_above : float, optional
        Give up (``report.converged`` False, no search of that solution) as soon as a
        solve's objective exceeds it: every cut only shrinks the feasible set, so the
        objective never comes back down (barring a fallback's swapped rows).

    Returns
    -------
    np.ndarray, shape (n_vars,)
        The last solution.

    :class:`ConstraintGeneration` runs the same loop one solve at a time.
    """
    run = ConstraintGeneration(
        P, q, find_violations, report, A=A, b=b, lb=lb, ub=ub, max_iter=max_iter,
        verbose=verbose, cuts=cuts,
    )  # fmt: skip
    run.to_end(stop_above)
    return run.finish()


class ConstraintGeneration:
    """Algorithm 1 one step at a time: :meth:`solve`, then :meth:`search` that solution.

    Several runs can then share one loop: :func:`best_of` advances whichever has the
    lowest objective, and drops those that can no longer win.  The arguments are those of
    :func:`constraint_generation`, and ``label`` names the run on its progress bar.

    Attributes
    ----------
    objective : float
        ``1/2 theta^T P theta + q^T theta`` at the last solution (``-inf`` before the
        first); cuts only raise it.
    done : bool
        Converged, capped, or given up.
    awaiting_search : bool
        The last solution has not been searched yet (:meth:`search` is the next step).
    """

    def __init__(
        self,
        P: np.ndarray,
        q: np.ndarray,
        find_violations: Callable[[np.ndarray], Cuts],
        report: StageReport,
        *,
        A: np.ndarray | None = None,
        b: np.ndarray | None = None,
        lb: np.ndarray | None = None,
        ub: np.ndarray | None = None,
        max_iter: int = 50,
        verbose: bool = True,
        cuts: Sequence[Cuts] = (),
        label: str = "",
    ):
        self.P, self.q, self.find_violations, self.report = P, q, find_violations, report
        self.A, self.b, self.lb, self.ub, self.max_iter = A, b, lb, ub, max_iter
        self.batches: list[Cuts] = [c for c in cuts if len(c)]
        self.theta: np.ndarray | None = None
        self.objective = -np.inf
        self.done = False
        self.awaiting_search = False  # the last solution (none yet) needs no search
        self.label = label
        self._bar_args = (
            max_iter,
            f"{report.name} IQP" + (f" ({label})" if label else ""),
            verbose,
        )
        self._bar: Any = None  # made on the first step (best_of may give a shared one first)
        self._owns_bar = True

    @property
    def bar(self):
        """This run's progress bar (:func:`progress`), made on first use."""
        if self._bar is None:
            total, desc, verbose = self._bar_args
            self._bar = progress(total, desc, verbose)
        return self._bar

    def _value(self, theta: np.ndarray) -> float:
        return float(0.5 * theta @ self.P @ theta + self.q @ theta)

    def solve(self) -> None:
        """Solve the QP with every row so far (one IQP iteration begins)."""
        assert not self.done and not self.awaiting_search, "search() the last solution first"
        t0 = time.perf_counter()
        self.theta = _solve_with_fallbacks(
            self.P, self.q, self.batches, self.report, self.A, self.b, self.lb, self.ub
        )
        self.objective = self._value(self.theta)
        if not self.batches:  # the objective with the equalities alone: the cuts' cost is above it
            self.report.free_objective = self.objective
        self.report.iterations += 1
        self.report.qp_seconds += time.perf_counter() - t0
        self.awaiting_search = True

    def search(self) -> None:
        """Search the last solution; add its violations, or end the run when there are none."""
        assert self.theta is not None and self.awaiting_search, "solve() first"
        t0 = time.perf_counter()
        found = self.find_violations(self.theta)
        self.report.search_seconds += time.perf_counter() - t0
        self.awaiting_search = False
        self.bar.update(1)
        postfix = {"run": self.label} if not self._owns_bar and self.label else {}
        self.bar.set_postfix(
            **postfix,
            constraints=sum(map(len, self.batches)),
            new=len(found),
            kind=found.kind or "-",
        )
        if len(found) == 0:
            self.report.converged = True
            self.report.message = "no violation left"
            self.done = True
            return
        self.batches.append(found)
        if self.report.iterations >= self.max_iter:
            self.report.message = f"reached max_iter={self.max_iter} QP solves with violations left"
            self.done = True

    def to_end(self, stop_above: float | None = None) -> None:
        """Solve and search until done (``stop_above``: as in :func:`constraint_generation`)."""
        try:
            while not self.done:
                self.solve()
                if stop_above is not None and self.objective > stop_above:
                    self.give_up(
                        f"stopped: the QP objective {self.objective:.6g} exceeds {stop_above:.6g}"
                    )
                else:
                    self.search()
        finally:
            self.close()

    def give_up(self, message: str) -> None:
        """End the run unconverged (its last solution unsearched)."""
        self.report.message = message
        self.done = True
        self.awaiting_search = False

    def close(self) -> None:
        """Close the progress bar (also on error); a shared one is closed by its owner."""
        if self._bar is not None and self._owns_bar:
            self._bar.close()

    def finish(self) -> np.ndarray:
        """Fill in the report's objective and rows; return the last solution."""
        self.close()
        assert self.theta is not None  # max_iter >= 1 solves
        report = self.report
        report.objective = self.objective
        report.constraints = sum(map(len, self.batches))
        n_vars = len(self.q)
        report.rows = Cuts(
            np.vstack([c.G for c in self.batches]) if self.batches else np.zeros((0, n_vars)),
            np.concatenate([c.h for c in self.batches]) if self.batches else np.zeros(0),
            "stage rows",
            report.constraints,
        )
        for c in self.batches:
            report.cuts_by_kind[c.kind] = report.cuts_by_kind.get(c.kind, 0) + len(c)
        return self.theta


def best_of(runs: Sequence[ConstraintGeneration]) -> int:
    """Run several constraint generations of the same objective scale best-first; the index
    of the winner: the converged run of lowest objective (the earliest on a tie), else the
    unconverged one of lowest objective.

    Each step goes to the unfinished run of lowest current objective.  Cuts only raise a
    run's objective, so once a converged run's objective is at or below every other run's
    current one, none of them can beat it: they are given up, unsearched.  The winner is
    the one running every run to its end would pick, for less work (barring a fallback's
    swapped rows, which can lower an objective).
    """
    assert runs, "best_of needs at least one run"
    best: int | None = None  # the converged run of lowest objective so far
    shared = None
    if len(runs) > 1:  # one bar for them all: two bars' frames would interleave
        total, _, verbose = runs[0]._bar_args
        desc = f"{runs[0].report.name} IQP ({len(runs)} candidates)"
        shared = progress(total * len(runs), desc, any(r._bar_args[2] for r in runs))
        for r in runs:
            r._bar, r._owns_bar = shared, False
    try:
        while True:
            live = [i for i, r in enumerate(runs) if not r.done]
            if best is not None:
                bar = runs[best].objective
                for i in live:
                    if (runs[i].objective, i) > (bar, best):
                        runs[i].give_up(
                            f"stopped: the QP objective {runs[i].objective:.6g} can no longer beat "
                            f"a certified {bar:.6g}"
                        )
                live = [i for i in live if not runs[i].done]
            if not live:
                break
            k = min(live, key=lambda i: (runs[i].objective, i))
            run = runs[k]
            if run.awaiting_search:
                run.search()
                if run.report.converged and (
                    best is None or (run.objective, k) < (runs[best].objective, best)
                ):
                    best = k
            else:
                run.solve()
    finally:
        for r in runs:
            r.close()
        if shared is not None:
            shared.close()
    if best is not None:
        return best
    return min(range(len(runs)), key=lambda i: (runs[i].objective, i))


def conflicting_rows(
    P: np.ndarray, q: np.ndarray, batches: Sequence[Cuts], A=None, b=None, lb=None, ub=None
) -> list[tuple[str, int, float]]:
    """Which inequality rows make a QP infeasible: ``[(kind, count, largest relaxation)]``.

    The elastic QP: every row ``g_i theta <= h_i`` (scaled to unit norm) gets a slack
    ``s_i >= 0``, ``g_i theta - s_i <= h_i``, with ``rho sum s_i`` added to the objective
    (``rho`` a thousand times the objective's gradient scale, so the slacks go only
    where no theta meets the rows); the rows with ``s_i`` above ``1e-7`` conflict, by
    kind, the kinds with the largest relaxation first.  Always feasible when the
    equalities and bounds are (``[]`` when even they are not).
    """
    G = np.vstack([c.G for c in batches])
    h = np.concatenate([c.h for c in batches])
    kinds = np.concatenate([[c.kind or "rows"] * len(c) for c in batches])
    rn = np.linalg.norm(G, axis=1).clip(min=1e-300)
    G, h = G / rn[:, None], h / rn
    n, m = P.shape[0], len(h)
    scale = float(np.mean(np.abs(np.diag(P)))) or 1.0
    rho = 1e3 * max(1.0, float(np.abs(q).max()) / scale)
    Pe = np.zeros((n + m, n + m))
    Pe[:n, :n] = P / scale
    Pe[n:, n:] = 1e-9 * np.eye(m)
    qe = np.concatenate([q / scale, np.full(m, rho)])
    Ge = np.hstack([G, -np.eye(m)])
    Ae = None if A is None else np.hstack([A, np.zeros((len(A), m))])
    lbe = np.concatenate([np.full(n, -np.inf) if lb is None else lb, np.zeros(m)])
    ube = None if ub is None else np.concatenate([ub, np.full(m, np.inf)])
    try:
        x = solve_qp(Pe, qe, Ge, h, Ae, b, lbe, ube)
    except QPSolveError:
        return []
    slack = x[n:]
    out = []
    for kind in dict.fromkeys(kinds):
        s = slack[kinds == kind]
        if (s > 1e-7).any():
            out.append((str(kind), int((s > 1e-7).sum()), float(s.max())))
    return sorted(out, key=lambda t: -t[2])


def _solve_with_fallbacks(
    P: np.ndarray, q: np.ndarray, batches: list[Cuts], report: StageReport, A, b, lb, ub
) -> np.ndarray:
    """Solve with every batch's rows; while PIQP finds that infeasible, swap in fallbacks.

    The newest batch is swapped first (its rows are the ones that just broke
    feasibility), then all the others; ``batches`` is updated in place.
    """
    while True:
        rows = [c for c in batches if len(c)]
        G = np.vstack([c.G for c in rows]) if rows else None
        h = np.concatenate([c.h for c in rows]) if rows else None
        try:
            return solve_qp(P, q, G, h, A, b, lb, ub)
        except QPSolveError as e:
            pending = [i for i, c in enumerate(batches) if c.fallback is not None]
            infeasible = "infeasible" in str(e.status).lower()
            if infeasible and not pending and rows:
                conflicts = conflicting_rows(P, q, rows, A, b, lb, ub)
                named = "; ".join(
                    f"{n} {k} rows (relaxed by up to {r:.3g})" for k, n, r in conflicts
                )
                raise QPSolveError(
                    f"{report.name} stage: {e}; the rows that conflict: {named or 'none found'}",
                    status=e.status,
                    conflicts=conflicts,
                ) from e
            if not infeasible or not pending:
                raise
            swap = pending[-1:] if pending[-1] == len(batches) - 1 else pending
            for i in swap:
                fallback = batches[i].fallback
                assert fallback is not None  # pending lists the batches that have one
                batches[i] = fallback
            report.fallbacks += 1
