"""The learned models, all ``nn.Module``\\ s: bases, the energy ``V``, the controller ``f``,
and the stable policy that descends ``V`` at every state.

- :mod:`~lsdtorch.models.basis` -- the quadratic bowl and Gaussian RBFs ``phi`` (values,
  gradients, Hessians; analytic);
- :mod:`~lsdtorch.models.centers` -- RBF centres along and around the demonstrations;
- :mod:`~lsdtorch.models.energy` -- :class:`Energy`, ``V(x)`` (paper eq. 10);
- :mod:`~lsdtorch.models.controller` -- :class:`Controller`, ``f(x)`` (eq. 15);
- :mod:`~lsdtorch.models.frame` -- :class:`Frame`, data coordinates to the canonical frame;
- :mod:`~lsdtorch.models.descent` -- :class:`DescentLaw`, the runtime projection, rate,
  speed and step bounds, and the Lemma 3.2 escape;
- :mod:`~lsdtorch.models.policy` -- :class:`StablePolicy`, ``x -> xdot``: frame, base, law;
- :mod:`~lsdtorch.models.stabilize` -- :func:`stabilize`, any base policy wrapped with an energy;
- :mod:`~lsdtorch.models.rotations` -- unit quaternions, rotation vectors, the sphere's maps;
- :mod:`~lsdtorch.models.orientation` -- :class:`OrientationPolicy` (``SO(3)``),
  :class:`SpherePolicy` (``S^m``), :class:`PosePolicy` (``R^3 × S^3``): a tangent policy
  at the goal, executed on the manifold.
"""

from .basis import GaussianRBF, grid_centers, quadratic_bowl
from .chain import PolicyChain
from .controller import Controller
from .descent import DescentLaw, LawParameters
from .energy import Energy
from .frame import Frame
from .orientation import OrientationPolicy, PosePolicy, SpherePolicy
from .policy import StablePolicy
from .stabilize import stabilize

__all__ = [
    "Controller",
    "DescentLaw",
    "LawParameters",
    "Energy",
    "Frame",
    "GaussianRBF",
    "OrientationPolicy",
    "PolicyChain",
    "PosePolicy",
    "SpherePolicy",
    "StablePolicy",
    "grid_centers",
    "quadratic_bowl",
    "stabilize",
]
