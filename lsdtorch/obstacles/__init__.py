"""Polygonal obstacles (paper eqs. 6-7): geometry, fit-time samples, reachability, the runtime barrier.

- :mod:`~lsdtorch.obstacles.geometry` -- one simple polygon, validated;
- :mod:`~lsdtorch.obstacles.collection` -- :class:`Obstacles`, disjoint polygons with
  batched queries (signed distance, normals, containment) and JSON files;
- :mod:`~lsdtorch.obstacles.boundary` -- boundary samples ``O`` with normals ``N``, where
  the fit asks eqs. (6)-(7);
- :mod:`~lsdtorch.obstacles.reachability` -- which states can reach the goal round them;
- :mod:`~lsdtorch.obstacles.barrier` -- :class:`ObstacleBarrier`, the velocity filter a
  policy applies last so that no rollout enters an obstacle.
"""

from .barrier import ObstacleBarrier, ObstacleWarning
from .boundary import sample_boundary
from .collection import DEFAULT_TOL, Obstacles, load_obstacles
from .geometry import Polygon
from .reachability import Reachability, goal_reachable

__all__ = [
    "DEFAULT_TOL",
    "ObstacleBarrier",
    "ObstacleWarning",
    "Obstacles",
    "Polygon",
    "Reachability",
    "goal_reachable",
    "load_obstacles",
    "sample_boundary",
]
