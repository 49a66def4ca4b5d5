"""Learning a stable policy from demonstrations: the paper's two stages by constraint generation.

- :mod:`~lsdtorch.learn.config` -- :class:`FitConfig`, every choice of a fit;
- :mod:`~lsdtorch.learn.problem` -- the shared set-up (workspace, region, grids, nearest
  demonstration points);
- :mod:`~lsdtorch.learn.energy_stage` -- stage 1, ``V`` (§III-B, Algorithm 2);
- :mod:`~lsdtorch.learn.controller_stage` -- stage 2, ``f`` (§III-C, Algorithm 3);
- :mod:`~lsdtorch.learn.cuts` -- the rows a search hands back to the QP;
- :mod:`~lsdtorch.learn.qp` -- Algorithm 1 on PIQP (the only module that imports qpsolvers);
- :mod:`~lsdtorch.learn.fit` -- :func:`fit`, both stages and the verification;
- :mod:`~lsdtorch.learn.orientation` -- :func:`fit_orientation`, :func:`fit_sphere`,
  :func:`fit_pose`: the same fit in the tangent space at the goal.
"""

from .chain import ChainResult, ViaFit, fit_chain, fit_via_points
from .config import FitConfig, centers_per_axis
from .fit import FitResult, fit, fit_controller, fit_energy
from .orientation import (
    OrientationData,
    OrientationFit,
    PoseFit,
    fit_orientation,
    fit_pose,
    fit_sphere,
    orientation_demonstrations,
    sphere_demonstrations,
)
from .qp import Cuts, StageReport, constraint_generation, solve_qp

__all__ = [
    "ChainResult",
    "Cuts",
    "FitConfig",
    "FitResult",
    "OrientationData",
    "OrientationFit",
    "PoseFit",
    "StageReport",
    "ViaFit",
    "centers_per_axis",
    "constraint_generation",
    "fit",
    "fit_chain",
    "fit_controller",
    "fit_energy",
    "fit_orientation",
    "fit_pose",
    "fit_sphere",
    "fit_via_points",
    "orientation_demonstrations",
    "solve_qp",
    "sphere_demonstrations",
]
