"""Checking a policy: the certificate searches, the independent verification, rollouts, metrics.

- :mod:`~lsdtorch.check.workspace` -- :class:`Workspace` (a box) and its goal-aligned grids;
- :mod:`~lsdtorch.check.grid` -- Algorithm 2 on a grid, vectorised, and grid graphs;
- :mod:`~lsdtorch.check.cells` -- the Lipschitz cell certificate and Newton minima between
  the nodes;
- :mod:`~lsdtorch.check.near` -- the near-centre certificate: bisection where the bowl
  bound cannot clear, so its cost follows the RBF centres;
- :mod:`~lsdtorch.check.rollout` -- batched integration;
- :mod:`~lsdtorch.check.metrics` -- SEA, DTWD, velocity RMSE;
- :mod:`~lsdtorch.check.verify` -- :func:`verify_policy`;
- :mod:`~lsdtorch.check.orientation` -- :func:`certify_angle`, :func:`verify_orientation`:
  the angle round the goal within which a policy on ``SO(3)`` / ``S^m`` is certified.
"""

from .metrics import Scores, score
from .orientation import OrientationReport, certify_angle, verify_orientation
from .rollout import converge, rollout
from .verify import VerificationReport, verify_policy
from .workspace import Grid, Workspace

__all__ = [
    "Grid",
    "OrientationReport",
    "Scores",
    "VerificationReport",
    "Workspace",
    "certify_angle",
    "converge",
    "rollout",
    "score",
    "verify_orientation",
    "verify_policy",
]
