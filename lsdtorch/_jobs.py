"""Run independent jobs on local processes or on Ray: the one job runner of the benchmarks.

:func:`map_jobs` maps a picklable function over a list of jobs and yields ``(index,
result)`` as each finishes.  ``lsdtorch bench`` (:func:`lsdtorch.bench.bench`) and
``benchmarks/generalisation.py`` run their fits through it, so ``--jobs`` and ``--backend``
mean the same in both:

``backend="process"`` (the default)
    ``jobs=1``: in this process, one job after the other.  ``jobs>1``: that many ``spawn``
    processes (:class:`concurrent.futures.ProcessPoolExecutor`).
``backend="ray"``
    Ray tasks, at most ``jobs`` in flight, each asking for ``threads`` CPUs (the optional
    ``ray`` extra: ``pip install "lsdtorch[ray]"``).  An already initialised Ray
    (``ray.init(...)`` by the caller) is used as it is; otherwise Ray connects to the
    cluster at ``RAY_ADDRESS`` when that is set, or starts a local instance of ``jobs *
    threads`` CPUs, its workers at normal priority (Ray's default niceness of 15 starves
    them on a busy machine and skews their times against local processes), and shuts
    down what it started at the end.  On a cluster every node needs lsdtorch (and the
    data) installed; the function and the jobs travel pickled.

Every job runs with ``threads`` torch threads (the caller's setting where ``None``); in a
worker NumPy's BLAS gets the same count (its thread count moves the rounding of the
refinement's linear algebra in the last bits): a process through ``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` set before it starts (BLAS reads them
once, at import), a Ray task through the ``OMP_NUM_THREADS`` Ray sets to its CPUs;
``jobs=1`` runs in this process with its own.  And
``setup`` (a picklable function without arguments, e.g. compiling kernels before any
timing) runs once per worker process before its first job.  A job that raises ends the
run with that exception.  The results are the same whichever backend ran them: each job
is the same function of its arguments, with the same thread count.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import ModuleType
from typing import Any

import torch

from .exceptions import ConfigError

__all__ = ["BACKENDS", "check_backend", "check_jobs", "map_jobs"]

BACKENDS = ("process", "ray")

_done_setups: set[str] = set()  # per worker process: the setups that already ran


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else a :class:`ConfigError` naming it."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    return backend


def check_jobs(jobs: int) -> int:
    """``jobs`` if it is a positive integer, else a :class:`ConfigError` naming it."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs: expected a positive integer, got {jobs!r}")
    return jobs


def _setup_once(setup: Callable[[], None] | None) -> None:
    if setup is None:
        return
    key = f"{setup.__module__}.{setup.__qualname__}"
    if key not in _done_setups:
        setup()
        _done_setups.add(key)


#: The variables BLAS libraries read their thread count from, once, at import.
BLAS_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _blas_env(threads: int | None) -> dict[str, str]:
    """The environment that gives a new worker ``threads`` BLAS threads (``{}``: its own)."""
    return {} if threads is None else {k: str(threads) for k in BLAS_THREADS}


def _init_process(threads: int | None, setup: Callable[[], None] | None) -> None:
    if threads is not None:
        torch.set_num_threads(threads)
    _setup_once(setup)


def _run_one(
    fn: Callable[[Any], Any], job: Any, threads: int | None, setup: Callable[[], None] | None
) -> Any:
    """One job inside a worker (a Ray task): its threads, the setup once, then ``fn(job)``."""
    _init_process(threads, setup)
    return fn(job)


def _ray() -> ModuleType:
    from ._optional import require

    return require("ray", "backend='ray' (--backend ray)")


def map_jobs(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    *,
    backend: str = "process",
    jobs: int = 1,
    threads: int | None = None,
    setup: Callable[[], None] | None = None,
) -> Iterator[tuple[int, Any]]:
    """``fn`` over ``items``: yields ``(index, fn(items[index]))`` as each job finishes.

    Parameters
    ----------
    fn : callable
        A picklable (module-level) function of one job.
    items : sequence
        The jobs, each picklable.
    backend : {"process", "ray"}
        Where the jobs run (see the module docstring).
    jobs : int
        Jobs run at the same time (processes, or Ray tasks in flight).
    threads : int, optional
        Torch threads of every job (``None``: the caller's setting, in the caller's
        process; the library's default in a worker).
    setup : callable, optional
        Run once per worker process before its first job.

    Yields
    ------
    (int, object)
        The job's index in ``items`` and its result, in the order they finish (in order
        for ``jobs=1`` on processes).

    Raises
    ------
    ConfigError
        An unknown ``backend`` or a ``jobs`` that is not a positive integer.
    MissingDependencyError
        ``backend="ray"`` without ray installed (``pip install "lsdtorch[ray]"``).
    """
    check_backend(backend)
    check_jobs(jobs)
    items = list(items)
    if threads is not None and (
        isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
    ):
        raise ConfigError(f"threads: expected a positive integer, got {threads!r}")
    if backend == "ray":
        yield from _map_ray(fn, items, jobs, threads, setup)
    elif jobs == 1 or len(items) <= 1:
        yield from _map_here(fn, items, threads, setup)
    else:
        yield from _map_processes(fn, items, jobs, threads, setup)


def _map_here(
    fn: Callable[[Any], Any],
    items: list[Any],
    threads: int | None,
    setup: Callable[[], None] | None,
) -> Iterator[tuple[int, Any]]:
    _setup_once(setup)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        for i, job in enumerate(items):
            yield i, fn(job)
    finally:
        torch.set_num_threads(previous)


def _map_processes(
    fn: Callable[[Any], Any],
    items: list[Any],
    jobs: int,
    threads: int | None,
    setup: Callable[[], None] | None,
) -> Iterator[tuple[int, Any]]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with _environment(_blas_env(threads)):  # inherited by the workers it spawns
        with ProcessPoolExecutor(
            min(jobs, len(items)),
            mp_context=mp.get_context("spawn"),
            initializer=_init_process,
            initargs=(threads, setup),
        ) as pool:
            futures = {pool.submit(fn, job): i for i, job in enumerate(items)}
            try:
                for fut in as_completed(futures):
                    yield futures[fut], fut.result()
            finally:
                for fut in futures:
                    fut.cancel()


@contextmanager
def _environment(env: dict[str, str]) -> Iterator[None]:
    """``os.environ`` with ``env`` set, then put back as it was."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _map_ray(
    fn: Callable[[Any], Any],
    items: list[Any],
    jobs: int,
    threads: int | None,
    setup: Callable[[], None] | None,
) -> Iterator[tuple[int, Any]]:
    ray = _ray()
    started = False
    if not ray.is_initialized():
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)
        else:  # workers at normal priority (Ray's default niceness is 15): timed like processes
            ray.init(
                num_cpus=jobs * (threads or 1),
                include_dashboard=False,
                log_to_driver=False,
                _system_config={"worker_niceness": 0},
            )
        started = True
    try:
        task = ray.remote(num_cpus=threads or 1)(_run_one)  # Ray: OMP_NUM_THREADS = its CPUs
        fn_ref = ray.put(fn)
        pending: dict[Any, int] = {}
        queue = iter(enumerate(items))
        while True:
            while len(pending) < jobs:
                nxt = next(queue, None)
                if nxt is None:
                    break
                pending[task.remote(fn_ref, nxt[1], threads, setup)] = nxt[0]
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                yield pending.pop(ref), ray.get(ref)
    finally:
        if started:
            ray.shutdown()
