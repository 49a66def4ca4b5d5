"""Comparing benchmark rows between runs (no side effects: spawned job workers import it)."""

from __future__ import annotations

import math


def row_numbers(row: dict) -> dict:
    """A bench row (``ShapeResult.to_dict()`` / ``asdict``) without its times, nested dicts
    too (the refinement's in ``extra``), and ``nan`` (no refined loss: the held-out
    selection kept the plain fit) as a string, equal to itself through JSON: what must be
    the same between two runs of the same fits."""

    def value(v):
        if isinstance(v, dict):
            return row_numbers(v)
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    return {
        k: value(v) for k, v in row.items() if not k.endswith("seconds") and k != "latency_ms_100k"
    }
