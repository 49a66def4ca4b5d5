"""The paper's experiments that need more than the library: pick-and-place at novel goals (§IV-B).

The LASA benchmark (§IV-A) is :mod:`lsdtorch.bench`; the obstacle experiment (§IV-C) is
``examples/obstacle_avoidance.py``.  :mod:`~lsdtorch.experiments.joint_space` turns the
pick demonstrations into 7-D joint-space and 6-D tool-pose demonstrations.
"""

from . import joint_space, pick_place

__all__ = ["joint_space", "pick_place"]
