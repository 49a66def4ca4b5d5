"""Errors raised by lsdtorch.

Every error is an :class:`LSDError`; the ones about bad input are also
``ValueError``/``TypeError`` so generic handlers keep working.
"""

from __future__ import annotations

__all__ = [
    "CheckpointError",
    "ConfigError",
    "DataError",
    "DataWarning",
    "LSDError",
    "MissingDependencyError",
    "NotVerifiedWarning",
    "OutputError",
    "QPSolveError",
    "ShapeError",
]


class LSDError(Exception):
    """Base class of all lsdtorch errors."""


class ShapeError(LSDError, ValueError):
    """A tensor or array has the wrong rank, length or dimension."""


class DataError(LSDError, ValueError):
    """Demonstrations or other inputs are invalid (non-finite, inconsistent, ...)."""


class ConfigError(LSDError, ValueError):
    """A configuration value is out of range or unknown."""


class CheckpointError(LSDError, ValueError):
    """A checkpoint cannot be saved or loaded safely (bad file, refused pickle, unknown class)."""


class OutputError(LSDError, OSError):
    """An output file cannot be written (exists, is an input, not writable, write failed)."""


class QPSolveError(LSDError, RuntimeError):
    """The QP solver reported a status other than *solved*."""

    def __init__(self, message: str, status: str | None = None, conflicts: list | None = None):
        super().__init__(message)
        self.status = status
        #: an infeasible QP: its conflicting rows, ``[(kind, count, largest relaxation)]``
        #: (:func:`lsdtorch.learn.qp.conflicting_rows`); ``None`` when not diagnosed
        self.conflicts = conflicts


class MissingDependencyError(LSDError, ImportError):
    """An optional dependency is not installed; the message names the extra to install.

    ``extra`` is the name in ``pip install "lsdtorch[<extra>]"`` (``lasa``, ``plots``,
    ``robot``, ``sim``).
    """

    def __init__(self, message: str, extra: str | None = None):
        super().__init__(message)
        self.extra = extra


class NotVerifiedWarning(UserWarning):
    """A fitted policy failed (part of) its stability verification."""


class DataWarning(UserWarning):
    """Input data were changed to be usable (e.g. demonstrations translated onto the goal)."""
