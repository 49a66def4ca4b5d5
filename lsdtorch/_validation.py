"""Input checks shared by the public functions: one message format everywhere."""

from __future__ import annotations

import math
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
