"""Progress bars for long work: one look for the fit, the verification and the bench."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["progress"]


def progress(total: int | None, desc: str, verbose: bool, unit: str = "QP", leave: bool = False):
    """A tqdm bar on stderr: shown when ``verbose`` and stderr is a terminal (or in a
    notebook); a log that is not one gets no ``\\r`` frames (tqdm's ``disable=None``)."""
    notebook = "notebook" in getattr(tqdm, "__module__", "")  # a widget: no frames to leak
    off = True if not verbose else (False if notebook else None)
    return tqdm(total=total, desc=desc, leave=leave, disable=off, unit=unit, file=sys.stderr)
