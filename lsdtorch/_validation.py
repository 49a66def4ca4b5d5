"""Input checks shared by the public functions: one message format everywhere."""

from __future__ import annotations

import contextlib
import contextvars
import math
import os
from collections.abc import Sequence

import numpy as np
import torch

from .exceptions import ConfigError, DataError, ShapeError


def as_tensor(value, name: str, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """Convert ``value`` (array-like or tensor) to a floating tensor, without silent casts of kind.

    Integers and booleans are rejected: positions and velocities are real numbers.
    """
    if isinstance(value, torch.Tensor):
        t = value
    elif isinstance(value, np.ndarray | Sequence) and not isinstance(value, str):
        try:
            t = torch.as_tensor(np.asarray(value))
        except (TypeError, ValueError) as e:
            raise DataError(f"{name}: expected a numeric array, got {type(value).__name__}") from e
    else:
        raise DataError(f"{name}: expected a tensor or array, got {type(value).__name__}")
    if not (t.is_floating_point()):
        if t.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8):
            t = t.to(torch.float64)
        else:
            raise DataError(f"{name}: expected a real floating-point array, got dtype {t.dtype}")
    return t.to(dtype=dtype or t.dtype, device=device)


def check_finite(t: torch.Tensor, name: str) -> None:
    """Raise :class:`DataError` naming where ``t`` holds NaN or inf."""
    bad = ~torch.isfinite(t)
    if bad.any():
        idx = tuple(int(i) for i in bad.nonzero()[0].tolist())
        raise DataError(
            f"{name}: expected finite values, found {int(bad.sum())} NaN/inf entries "
            f"(first at index {idx})"
        )


def check_last_dim(t: torch.Tensor, name: str, n: int, *, ndim: int | None = None) -> None:
    """Raise :class:`ShapeError` unless ``t`` is ``(..., n)`` (and has ``ndim`` dims if given)."""
    if ndim is not None and t.ndim != ndim:
        shape = "(" + ", ".join(["*"] * (ndim - 1) + [str(n)]) + ")"
        raise ShapeError(
            f"{name}: expected a {ndim}-D tensor of shape {shape}, got shape {tuple(t.shape)}"
        )
    if t.ndim < 1 or t.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape (..., {n}), got shape {tuple(t.shape)}")


def check_positive(value, name: str, *, integer: bool = False, allow_zero: bool = False) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a positive (integer) number."""
    kind = "integer" if integer else "number"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name}: expected a positive {kind}, got {value!r}")
    if integer and not isinstance(value, int):
        raise ConfigError(f"{name}: expected a positive integer, got {value!r}")
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ConfigError(f"{name}: expected a {bound} {kind}, got {value!r}")


def check_fraction(value, name: str, *, open_low: bool = False, open_high: bool = False) -> None:
    """Raise :class:`ConfigError` unless ``value`` lies in [0, 1] (ends open if asked)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name}: expected a number in [0, 1], got {value!r}")
    low_ok = value > 0 if open_low else value >= 0
    high_ok = value < 1 if open_high else value <= 1
    if not (low_ok and high_ok):
        lo = "(" if open_low else "["
        hi = ")" if open_high else "]"
        raise ConfigError(f"{name}: expected a number in {lo}0, 1{hi}, got {value!r}")


def check_choice(value, name: str, choices: Sequence[str]) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``choices`` (listing them)."""
    if value not in choices:
        raise ConfigError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def check_state(x, name: str, n: int) -> None:
    """Raise unless ``x`` is a floating ``torch.Tensor`` of shape ``(..., n)`` (a policy's input).

    Non-tensors and integer/bool tensors raise :class:`DataError` (a policy computes in
    its own floating dtype; ``x.double()`` or ``torch.as_tensor(x, dtype=...)`` converts).
    """
    if not isinstance(x, torch.Tensor):
        raise DataError(
            f"{name}: expected a torch.Tensor of shape (..., {n}), got {type(x).__name__} "
            f"(convert with torch.as_tensor(x, dtype=torch.float64))"
        )
    if not x.is_floating_point():
        raise DataError(
            f"{name}: expected a floating-point tensor, got dtype {x.dtype} "
            f"(convert with x.double() or x.float())"
        )
    check_last_dim(x, name, n)


def check_integer(value, name: str, *, minimum: int = 0) -> None:
    """Raise :class:`ConfigError` unless ``value`` is an ``int`` (not a bool) ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value!r}")


def check_bool(value, name: str) -> None:
    """Raise :class:`ConfigError` unless ``value`` is ``True`` or ``False`` (no truthy strings)."""
    if not isinstance(value, bool | np.bool_):
        raise ConfigError(f"{name}: expected True or False, got {value!r}")


# --- resource guards ------------------------------------------------------------------
#: Default memory budget: this fraction of the machine's physical memory.
MEMORY_FRACTION = 0.5
_BUDGET: contextvars.ContextVar[float | None] = contextvars.ContextVar("budget", default=None)


def _physical_memory() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not POSIX: assume 8 GB
        return 8 << 30


def memory_budget() -> float:
    """Bytes one allocation of a fit or a verification may take.

    In order: the ``FitConfig.memory_budget`` of the running :func:`~lsdtorch.fit` (GB),
    the environment variable ``LSDTORCH_MEMORY_BUDGET`` (GB), else
    :data:`MEMORY_FRACTION` of the machine's physical memory.
    """
    gb = _BUDGET.get()
    if gb is None:
        env = os.environ.get("LSDTORCH_MEMORY_BUDGET")
        if env:
            try:
                gb = float(env)
            except ValueError:
                raise ConfigError(
                    f"LSDTORCH_MEMORY_BUDGET: expected a number of GB, got {env!r}"
                ) from None
            if not math.isfinite(gb) or gb <= 0:
                raise ConfigError(
                    f"LSDTORCH_MEMORY_BUDGET: expected a positive number, got {env!r}"
                )
    return gb * 1e9 if gb is not None else MEMORY_FRACTION * _physical_memory()


@contextlib.contextmanager
def budget(gb: float | None):
    """Within the block, :func:`memory_budget` is ``gb`` GB (``None``: unchanged)."""
    token = _BUDGET.set(gb) if gb is not None else None
    try:
        yield
    finally:
        if token is not None:
            _BUDGET.reset(token)


def check_memory(nbytes: float, what: str, fits: str) -> None:
    """Raise :class:`ConfigError` *before* allocating when ``nbytes`` exceed the budget.

    ``what`` says what would be allocated, ``fits`` what would fit (a coarser eps, ...).
    """
    limit = memory_budget()
    if nbytes > limit:
        raise ConfigError(
            f"{what} would take about {nbytes / 1e9:.3g} GB, over the memory budget of "
            f"{limit / 1e9:.3g} GB (FitConfig.memory_budget or LSDTORCH_MEMORY_BUDGET, in GB; "
            f"default {MEMORY_FRACTION:.0%} of this machine's memory); {fits}"
        )


#: Default work budget: grid nodes or certificate cells one search may evaluate at once.
MAX_NODES = 10_000_000


def max_nodes() -> int:
    """The work budget: ``LSDTORCH_MAX_NODES`` if set, else :data:`MAX_NODES`."""
    env = os.environ.get("LSDTORCH_MAX_NODES")
    if not env:
        return MAX_NODES
    try:
        value = int(float(env))
    except ValueError:
        raise ConfigError(f"LSDTORCH_MAX_NODES: expected a number of nodes, got {env!r}") from None
    if value < 1:
        raise ConfigError(f"LSDTORCH_MAX_NODES: expected a positive number, got {env!r}")
    return value


def check_work(count: float, what: str, fits: str) -> None:
    """Raise :class:`ConfigError` *before* a search over more than :func:`max_nodes` points."""
    limit = max_nodes()
    if count > limit:
        raise ConfigError(
            f"{what}: {count:.3g} points exceed the work budget of {limit:.3g} "
            f"(LSDTORCH_MAX_NODES; they would run for a long time); {fits}"
        )
