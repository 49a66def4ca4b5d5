"""lsdtorch: provably convergent motion policies learned from demonstrations.

Implements LSD-IQP (Gesel and Begum, *Learning Stable Dynamics via Iterative Quadratic
Programming*): an energy with a single minimum at the goal (saddles and maxima
allowed), a controller that descends it, both fitted by constraint generation over
PIQP, and a runtime projection that makes the descent hold at every state.

Notation (used in code and docs alike)
--------------------------------------
x      state, relative to the goal (the goal is the origin), shape ``(..., n)``
ẋ      velocity, ``f(x)``
x*     the goal, in data coordinates (``policy.goal``)
V      the energy, ``V(x) = w_0 ||x||^2 + sum_i w_i phi_i(x)``  (paper eq. 10)
f      the controller, ``f(x) = sum_i W_i grad phi_i(x) + w_v grad V(x)``  (eq. 15)
phi    basis functions: a quadratic bowl and Gaussian radial basis functions
xi     demonstrations ``xi^{t,n}`` with velocities ``xi_dot^{t,n}``
eps    the grid spacing of the violation searches (Algorithms 2 and 3)

Layers (each a subpackage; imports point downwards only)
---------------------------------------------------------
models       bases, Energy, Controller, StablePolicy, stabilize  (the nn.Modules)
check        workspace and grids, the certificate searches, verify, rollouts, metrics
learn        FitConfig, the two stages by constraint generation on PIQP, fit
obstacles    polygon geometry, boundary samples, reachability, the runtime barrier
robot        serial arms (pytorch-kinematics), the joint-space policy, dependent dims
datasets, baselines, experiments, bench, cli, plotting, export  (applications)

``docs/architecture.md`` draws the data flow and says where each equation lives.

Examples
--------
>>> import lsdtorch
>>> demos = lsdtorch.load_lasa("Worm")
>>> result = lsdtorch.fit(demos, verbose=False)   # doctest: +SKIP
>>> result.verified                                # doctest: +SKIP
True
"""

__version__ = "0.1.0"

import os as _os
import sys as _sys

try:  # torch and the solvers take a second or two to import
    from .check import (
        Scores,
        VerificationReport,
        Workspace,
        converge,
        rollout,
        score,
        verify_orientation,
        verify_policy,
    )
    from .checkpoint import load, register_safe_classes, save
    from .datasets import (
        LASA_NAMES,
        Demonstrations,
        load_lasa,
        load_lasa_lifted,
        load_npz,
        save_npz,
    )
    from .exceptions import (
        CheckpointError,
        ConfigError,
        DataError,
        DataWarning,
        LSDError,
        MissingDependencyError,
        NotVerifiedWarning,
        OutputError,
        QPSolveError,
        ShapeError,
    )
    from .export import export_policy, load_exported
    from .learn import (
        ChainResult,
        FitConfig,
        FitResult,
        StageReport,
        fit,
        fit_chain,
        fit_controller,
        fit_energy,
        fit_orientation,
        fit_pose,
        fit_sphere,
    )
    from .models import (
        Controller,
        Energy,
        GaussianRBF,
        OrientationPolicy,
        PolicyChain,
        PosePolicy,
        SpherePolicy,
        StablePolicy,
        stabilize,
    )
except KeyboardInterrupt:
    # Ctrl-C while the `lsdtorch` command (or `python -m lsdtorch`) is still importing: the
    # command's own message and status, not a traceback; any other importer gets the error.
    if not (
        _os.path.basename(_sys.argv[0] if _sys.argv else "") == "lsdtorch"
        or _sys.argv[:1] == ["-m"]
    ):
        raise
    print("lsdtorch: interrupted", file=_sys.stderr)
    raise SystemExit(130) from None

register_safe_classes()  # plain torch.load(path) (weights_only=True) reads lsdtorch modules

__all__ = [
    "LASA_NAMES",
    "ChainResult",
    "CheckpointError",
    "ConfigError",
    "Controller",
    "DataError",
    "DataWarning",
    "Demonstrations",
    "Energy",
    "FitConfig",
    "FitResult",
    "GaussianRBF",
    "LSDError",
    "MissingDependencyError",
    "NotVerifiedWarning",
    "OrientationPolicy",
    "OutputError",
    "PolicyChain",
    "PosePolicy",
    "QPSolveError",
    "Scores",
    "ShapeError",
    "SpherePolicy",
    "StablePolicy",
    "StageReport",
    "VerificationReport",
    "Workspace",
    "__version__",
    "converge",
    "export_policy",
    "fit",
    "fit_chain",
    "fit_controller",
    "fit_energy",
    "fit_orientation",
    "fit_pose",
    "fit_sphere",
    "load",
    "load_exported",
    "load_lasa",
    "load_lasa_lifted",
    "load_npz",
    "rollout",
    "save",
    "save_npz",
    "score",
    "stabilize",
    "verify_orientation",
    "verify_policy",
]
