"""Baselines of the paper's comparison (Table I), as ordinary ``nn.Module`` policies.

- :class:`SEDS` / :func:`fit_seds`: Stable Estimator of Dynamical Systems
  (Khansari-Zadeh & Billard, 2011), SEDS-MSE objective, quadratic Lyapunov function
  ``V(x) = xᵀx``; stability by construction of the parameterization.
- :class:`CLFDM` / :func:`fit_clfdm`: control Lyapunov function-based dynamic movements
  (Khansari-Zadeh & Billard, 2014): a learned WSAQF energy (:class:`WSAQF`,
  :func:`fit_wsaqf`), a GMR velocity field, and a runtime correction that makes the
  energy decrease.
- :class:`GMR` / :func:`fit_gmr`: Gaussian mixture regression (shared by both).
"""

from ._clfdm import CLFDM, WSAQF, CLFDMFitInfo, fit_clfdm, fit_wsaqf
from ._gmm import GMR, fit_gmr
from ._seds import SEDS, SEDSFitInfo, fit_seds

__all__ = [
    "CLFDM",
    "GMR",
    "SEDS",
    "WSAQF",
    "CLFDMFitInfo",
    "SEDSFitInfo",
    "fit_clfdm",
    "fit_gmr",
    "fit_seds",
    "fit_wsaqf",
]
