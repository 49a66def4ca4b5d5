"""Dependent dimensions ``y = h(x, g)`` (paper §III-D, eq. (20)).

Some task quantities (for pick and place: the gripper's yaw, or the height when the policy
is planar) are modelled as a function of the state ``x`` and the goal ``g`` instead of being
part of the state. ``h`` is a linear combination of Gaussian radial basis functions of the
concatenated, standardised input ``z = [x, g]``, plus an affine term, fitted by ridge
least squares; the robot then tracks ``y`` with a proportional law
(:meth:`DependentModel.tracking_velocity`, used by :class:`lsdtorch.robot.JointSpacePolicy`
for the yaw).

Inputs (``inputs=``): ``"absolute"`` regresses on ``z = [x, g]`` (eq. (20) as written);
``"relative"`` on ``z = [x - g, g]`` (the same information, in coordinates where a
goal-relative task is simple); ``"offset"`` on ``z = x - g`` alone, for a quantity that
depends on the goal only through the state relative to it (``h(x, g) = h(x - g)``, e.g. the
height of a pick-and-place approach). ``h`` keeps the signature ``h(x, g)`` in every case.

Angles: ``h`` is a smooth regression, so fit *unwrapped* angles (``numpy.unwrap`` along each
demonstration, with all demonstrations on the same branch) or ``(cos, sin)`` pairs
(``m = 2``) and recover the angle with ``atan2``; a target that jumps by ``2 pi`` is fitted
as a steep ramp.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_positive
from ..exceptions import ConfigError, ShapeError

__all__ = ["DependentModel", "fit_dependent"]


INPUTS = ("absolute", "relative", "offset")


class DependentModel(nn.Module):
    """``y = h(x, g)``: RBF regression on ``z = [x, g]`` (eq. (20)), or ``[x - g, g]``, ``x - g``.

    ``h(x, g) = W^T [phi(z); 1; z_s]`` with ``z_s = (z - mean) / std``,
    ``phi_j(z) = exp(-||z_s - c_j||^2 / (2 width^2))`` and the weights ``W`` from ridge least
    squares (:func:`fit_dependent`). Centres ``c_j`` and ``width`` live in the standardised
    coordinates.

    Parameters
    ----------
    n : int
        State dimension (the goal has the same dimension).
    m : int
        Number of dependent dimensions.
    n_centers : int
        Number of radial basis functions.
    width : float, optional
        Width of the bases in standardised units (1.0).
    inputs : {"absolute", "relative", "offset"}, optional
        Regression inputs ``z``: ``[x, g]`` (default), ``[x - g, g]`` or ``x - g``
        (module docstring); ``d`` below is ``2 n``, ``2 n`` or ``n``.
    dtype : torch.dtype, optional
        Floating dtype (float64).

    Attributes
    ----------
    centers : torch.Tensor, shape (n_centers, d)
        Basis centres (buffer).
    mean, std : torch.Tensor, shape (d,)
        Input standardisation (buffers).
    weights : torch.nn.Parameter, shape (n_centers + 1 + d, m)
        Output weights (not trained by gradient; ``requires_grad`` is False).

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.robot.dependent import fit_dependent
    >>> x = torch.rand(200, 2, dtype=torch.float64)
    >>> g = torch.zeros(200, 2, dtype=torch.float64)
    >>> h = fit_dependent(x, g, torch.sin(3 * x[:, :1]), n_centers=30, ridge=1e-8)
    >>> h(x[:3], g[0]).shape
    torch.Size([3, 1])
    """

    centers: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    width: torch.Tensor

    def __init__(
        self,
        n: int,
        m: int,
        n_centers: int,
        width: float = 1.0,
        *,
        inputs: str = "absolute",
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        if inputs not in INPUTS:
            raise ConfigError(f"inputs: expected one of {INPUTS}, got {inputs!r}")
        check_positive(n, "n", integer=True)
        check_positive(m, "m", integer=True)
        check_positive(n_centers, "n_centers", integer=True)
        check_positive(width, "width")
        self.n, self.m, self.n_centers, self.inputs = n, m, n_centers, inputs
        d = n if inputs == "offset" else 2 * n
        self.register_buffer("centers", torch.zeros(n_centers, d, dtype=dtype))
        self.register_buffer("mean", torch.zeros(d, dtype=dtype))
        self.register_buffer("std", torch.ones(d, dtype=dtype))
        self.register_buffer("width", torch.tensor(float(width), dtype=dtype))
        self.weights = nn.Parameter(
            torch.zeros(n_centers + 1 + d, m, dtype=dtype), requires_grad=False
        )

    def extra_repr(self) -> str:
        return f"n={self.n}, m={self.m}, n_centers={self.n_centers}, inputs={self.inputs!r}"

    def features(self, z: torch.Tensor) -> torch.Tensor:
        """Regression features of raw inputs.

        Parameters
        ----------
        z : torch.Tensor, shape (..., d)
            Regression inputs (``[x, g]``, ``[x - g, g]`` or ``x - g``, see ``inputs``).

        Returns
        -------
        features : torch.Tensor, shape (..., n_centers + 1 + d)
            ``[phi(z); 1; z_s]``.
        """
        zs = (z - self.mean) / self.std  # (..., d)
        d2 = ((zs.unsqueeze(-2) - self.centers) ** 2).sum(-1)  # (..., n_centers)
        phi = torch.exp(-0.5 * d2 / self.width**2)
        return torch.cat([phi, torch.ones_like(zs[..., :1]), zs], dim=-1)

    def _inputs(self, x, g) -> torch.Tensor:
        ref = self.centers
        x = as_tensor(x, "x", dtype=ref.dtype, device=ref.device)
        g = as_tensor(g, "g", dtype=ref.dtype, device=ref.device)
        if x.ndim < 1 or x.shape[-1] != self.n:
            raise ShapeError(f"x: expected shape (..., {self.n}), got shape {tuple(x.shape)}")
        if g.ndim < 1 or g.shape[-1] != self.n:
            raise ShapeError(
                f"g: expected shape ({self.n},) or (..., {self.n}), got shape {tuple(g.shape)}"
            )
        try:
            shape = torch.broadcast_shapes(x.shape, g.shape)
        except RuntimeError as e:
            raise ShapeError(
                f"g: expected shape ({self.n},) or one that broadcasts with x {tuple(x.shape)}, "
                f"got shape {tuple(g.shape)}"
            ) from e
        return _stack_inputs(x.expand(shape), g.expand(shape), getattr(self, "inputs", "absolute"))

    def forward(self, x, g) -> torch.Tensor:
        """Evaluate ``h(x, g)``.

        Parameters
        ----------
        x : torch.Tensor, shape (..., n)
            States.
        g : torch.Tensor, shape (n,) or (..., n)
            Goal, shared or one per state (broadcast against ``x``).

        Returns
        -------
        y : torch.Tensor, shape (..., m)
            Dependent dimensions, in the dtype of the model.

        Raises
        ------
        ShapeError
            If ``x`` or ``g`` do not end in ``n`` or do not broadcast.
        """
        return self.features(self._inputs(x, g)) @ self.weights  # (..., m)

    def tracking_velocity(self, y, x, g, gain: float = 1.0) -> torch.Tensor:
        """Proportional tracking of the dependent dimensions, ``gain (h(x, g) - y)``.

        Parameters
        ----------
        y : torch.Tensor, shape (..., m)
            Current values of the dependent dimensions.
        x : torch.Tensor, shape (..., n)
            States.
        g : torch.Tensor, shape (n,) or (..., n)
            Goal.
        gain : float, optional
            Proportional gain (1/s).

        Returns
        -------
        y_dot : torch.Tensor, shape (..., m)
        """
        check_positive(gain, "gain")
        target = self(x, g)
        y = as_tensor(y, "y", dtype=target.dtype, device=target.device)
        if y.shape != target.shape:
            raise ShapeError(f"y: expected shape {tuple(target.shape)}, got shape {tuple(y.shape)}")
        return gain * (target - y)

    @classmethod
    def fit(
        cls,
        states,
        goals,
        targets,
        *,
        n_centers: int = 50,
        width: float | None = None,
        ridge: float = 1e-6,
        seed: int = 0,
        inputs: str = "absolute",
    ) -> DependentModel:
        """Fit ``h`` by ridge least squares; see :func:`fit_dependent`."""
        return fit_dependent(
            states,
            goals,
            targets,
            n_centers=n_centers,
            width=width,
            ridge=ridge,
            seed=seed,
            inputs=inputs,
        )


def _stack_inputs(x: torch.Tensor, g: torch.Tensor, inputs: str) -> torch.Tensor:
    """Regression inputs ``(..., d)`` from states and goals of the same shape."""
    if inputs == "absolute":
        return torch.cat([x, g], dim=-1)
    if inputs == "relative":
        return torch.cat([x - g, g], dim=-1)
    return x - g


def _farthest_points(z: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Pick ``k`` rows of ``z`` spread out by farthest-point sampling (seeded first pick)."""
    rng = np.random.default_rng(seed)
    idx = [int(rng.integers(len(z)))]
    d = ((z - z[idx[0]]) ** 2).sum(-1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, ((z - z[i]) ** 2).sum(-1))
    return z[idx]


def fit_dependent(
    states,
    goals,
    targets,
    *,
    n_centers: int = 50,
    width: float | None = None,
    ridge: float = 1e-6,
    seed: int = 0,
    inputs: str = "absolute",
) -> DependentModel:
    """Fit dependent dimensions ``y = h(x, g)`` (eq. (20)) by RBF ridge regression.

    The inputs ``z = [x, g]`` are standardised per coordinate (a coordinate that is constant
    in the data keeps unit scale); ``n_centers`` centres are chosen among the samples by
    farthest-point sampling (seeded), and the weights solve
    ``(F^T F + ridge I) W = F^T Y`` with ``F`` the features ``[phi(z); 1; z_s]``.

    Parameters
    ----------
    states : array-like, shape (N, n)
        States ``x`` (e.g. all demonstration points, stacked).
    goals : array-like, shape (N, n) or (n,)
        Goal of each sample (the goal of its demonstration), or one goal for all.
    targets : array-like, shape (N, m) or (N,)
        Dependent values ``y`` (angles unwrapped, or as ``(cos, sin)``).
    n_centers : int, optional
        Number of radial basis functions (at most ``N``; 50).
    width : float, optional
        Basis width in standardised units; by default twice the mean distance from each
        centre to its nearest other centre.
    ridge : float, optional
        Ridge (Tikhonov) weight, relative to the mean diagonal of ``F^T F`` (1e-6).
    seed : int, optional
        Seed of the first centre.
    inputs : {"absolute", "relative", "offset"}, optional
        Regression inputs: ``[x, g]``, ``[x - g, g]`` or ``x - g`` (see
        :class:`DependentModel`).

    Returns
    -------
    model : DependentModel
        Float64, on the device of ``states``.

    Raises
    ------
    ShapeError
        If the arrays disagree in length or dimension.
    ConfigError
        If a hyper-parameter is out of range.
    """
    x = as_tensor(states, "states", dtype=torch.float64)
    device = x.device
    g = as_tensor(goals, "goals", dtype=torch.float64, device=device)
    y = as_tensor(targets, "targets", dtype=torch.float64, device=device)
    if x.ndim != 2:
        raise ShapeError(f"states: expected shape (N, n), got shape {tuple(x.shape)}")
    N, n = x.shape
    if g.ndim == 1 and g.shape == (n,):
        g = g.expand(N, n)
    if g.shape != (N, n):
        raise ShapeError(
            f"goals: expected shape ({N}, {n}) or ({n},) to match states, got shape {tuple(g.shape)}"
        )
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[0] != N:
        raise ShapeError(
            f"targets: expected shape ({N}, m) or ({N},) to match states, got shape {tuple(y.shape)}"
        )
    for t, name in ((x, "states"), (g, "goals"), (y, "targets")):
        check_finite(t, name)
    check_positive(n_centers, "n_centers", integer=True)
    if n_centers > N:
        raise ConfigError(
            f"n_centers: expected at most the number of samples ({N}), got {n_centers}"
        )
    if width is not None:
        check_positive(width, "width")
    check_positive(ridge, "ridge", allow_zero=True)
    if inputs not in INPUTS:
        raise ConfigError(f"inputs: expected one of {INPUTS}, got {inputs!r}")

    z = _stack_inputs(x, g, inputs)  # (N, d)
    mean = z.mean(0)
    std = z.std(0, unbiased=False)
    std = torch.where(std > 1e-12 * (1 + mean.abs()), std, torch.ones_like(std))
    zs = ((z - mean) / std).cpu().numpy()
    centers = _farthest_points(zs, n_centers, seed)  # (n_centers, d)
    if width is None:
        if n_centers > 1:
            d = np.sqrt(((centers[:, None] - centers[None]) ** 2).sum(-1))
            np.fill_diagonal(d, np.inf)
            width = 2.0 * float(d.min(1).mean())
        else:
            width = 1.0
        width = width if width > 0 else 1.0

    model = DependentModel(n, y.shape[1], n_centers, width, inputs=inputs).to(device)
    model.mean.copy_(mean)
    model.std.copy_(std)
    model.centers.copy_(torch.as_tensor(centers, dtype=torch.float64, device=device))
    F = model.features(z)  # (N, n_feat)
    A = F.T @ F  # (n_feat, n_feat)
    lam = ridge * float(torch.diagonal(A).mean()) + 1e-14
    A = A + lam * torch.eye(A.shape[0], dtype=A.dtype, device=device)
    W = torch.linalg.solve(A, F.T @ y)  # (n_feat, m)
    model.weights.data.copy_(W)
    return model
