"""Baselines of the paper's comparison (Table I), as ordinary ``nn.Module`` policies.

- :class:`SEDS` / :func:`fit_seds`: Stable Estimator of Dynamical Systems
  (Khansari-Zadeh & Billard, 2011), SEDS-MSE objective, quadratic Lyapunov function
  ``V(x) = xᵀx``; stability by construction of the parameterization.
"""

from ._seds import SEDS, SEDSFitInfo, fit_seds

__all__ = [
    "SEDS",
    "SEDSFitInfo",
    "fit_seds",
]
