"""The paper's experiments that need more than the library: pick-and-place at novel goals (§IV-B).

The LASA benchmark (§IV-A) is :mod:`lsdtorch.bench`; the obstacle experiment (§IV-C) is
``examples/obstacle_avoidance.py``.
"""

from . import pick_place

__all__ = ["pick_place"]
