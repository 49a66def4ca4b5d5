"""The canonical frame: where a policy computes, whatever the units and axes of the data.

A :class:`Frame` maps a data-coordinate state ``x`` and velocity ``v`` to canonical ones,

.. math::

    z = R^T (x - x^*) / L, \\qquad \\dot z = R^T v \\, T / L ,

with the goal ``x*`` (``origin``), an orthonormal ``R`` (``rotation``: its columns are the
data's principal axes, or the identity), a length scale ``L`` and a time scale ``T``.  In
the canonical frame the demonstrations lie within the unit ball about the goal and last
about one time unit, so every default, margin and tolerance of the fit is scale-free: the
same motion given in metres, millimetres or micrometres, translated or rotated, gives the
same canonical problem and the same policy up to the transform.

The energy is a function of ``z`` (dimensionless); its data-coordinate gradient is
``grad_x V = R grad_z V / L``, and ``grad_x V . v = (grad_z V . zdot) / T``: descent in one
frame is descent in the other.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_finite
from ..exceptions import ShapeError

__all__ = ["Frame"]


class Frame(nn.Module):
    """Data coordinates ``<->`` the canonical frame (see the module docstring).

    Parameters
    ----------
    origin : array-like, shape (n,)
        The goal ``x*`` in data coordinates.
    rotation : array-like, shape (n, n), optional
        Orthonormal ``R`` (columns: the canonical axes in data coordinates); identity by default.
    length : float
        ``L > 0``, data length units per canonical unit.
    time : float
        ``T > 0``, data time units per canonical unit.

    Examples
    --------
    >>> import torch
    >>> f = Frame([1.0, 2.0], length=10.0, time=2.0)
    >>> z = f.to_canonical(torch.tensor([11.0, 2.0], dtype=torch.float64))
    >>> z.tolist(), f.velocity_to_data(torch.tensor([1.0, 0.0], dtype=torch.float64)).tolist()
    ([1.0, 0.0], [5.0, 0.0])
    """

    origin: torch.Tensor
    rotation: torch.Tensor
    length: torch.Tensor
    time: torch.Tensor

    def __init__(self, origin, rotation=None, *, length: float = 1.0, time: float = 1.0):
        super().__init__()
        o = as_tensor(origin, "origin", dtype=torch.float64).reshape(-1)
        check_finite(o, "origin")
        n = o.shape[0]
        R = (
            torch.eye(n, dtype=o.dtype)
            if rotation is None
            else as_tensor(rotation, "rotation", dtype=o.dtype)
        )
        if R.shape != (n, n):
            raise ShapeError(f"rotation: expected shape ({n}, {n}), got {tuple(R.shape)}")
        check_finite(R, "rotation")
        if not torch.allclose(R.T @ R, torch.eye(n, dtype=o.dtype), atol=1e-9, rtol=0):
            raise ShapeError("rotation: expected an orthonormal matrix (R^T R = I)")
        for name, value in (("length", length), ("time", time)):
            if not (isinstance(value, int | float) and not isinstance(value, bool)) or not (
                0 < float(value) < float("inf")
            ):
                raise ShapeError(f"{name}: expected a positive finite number, got {value!r}")
        self.register_buffer("origin", o.clone())
        self.register_buffer("rotation", R.clone())
        self.register_buffer("length", torch.tensor(float(length), dtype=o.dtype))
        self.register_buffer("time", torch.tensor(float(time), dtype=o.dtype))

    @property
    def n(self) -> int:
        """State dimension."""
        return self.origin.shape[0]

    def extra_repr(self) -> str:
        rot = "identity" if torch.equal(self.rotation, torch.eye(self.n).to(self.rotation)) else "R"
        return f"n={self.n}, rotation={rot}, length={float(self.length):.4g}, time={float(self.time):.4g}"

    # -- states ------------------------------------------------------------------------------
    def to_canonical(self, x: torch.Tensor) -> torch.Tensor:
        """``z = R^T (x - x*) / L``: ``(..., n) -> (..., n)``."""
        return ((x - self.origin.to(x.dtype)) @ self.rotation.to(x.dtype)) / self.length.to(x.dtype)

    def to_data(self, z: torch.Tensor) -> torch.Tensor:
        """``x = x* + L R z``: ``(..., n) -> (..., n)``."""
        return self.origin.to(z.dtype) + self.length.to(z.dtype) * (z @ self.rotation.to(z.dtype).T)

    def offset_to_canonical(self, d: torch.Tensor) -> torch.Tensor:
        """A displacement (no origin): ``R^T d / L``."""
        return (d @ self.rotation.to(d.dtype)) / self.length.to(d.dtype)

    def offset_to_data(self, e: torch.Tensor) -> torch.Tensor:
        """A canonical displacement to data units: ``L R e``."""
        return self.length.to(e.dtype) * (e @ self.rotation.to(e.dtype).T)

    # -- velocities ----------------------------------------------------------------------------
    def velocity_to_canonical(self, v: torch.Tensor) -> torch.Tensor:
        """``zdot = R^T v T / L``: ``(..., n) -> (..., n)``."""
        return (v @ self.rotation.to(v.dtype)) * (self.time / self.length).to(v.dtype)

    def velocity_to_data(self, w: torch.Tensor) -> torch.Tensor:
        """``v = L R zdot / T``: ``(..., n) -> (..., n)``."""
        return (w @ self.rotation.to(w.dtype).T) * (self.length / self.time).to(w.dtype)

    def gradient_to_data(self, g: torch.Tensor) -> torch.Tensor:
        """``grad_x V = R grad_z V / L`` of a function of ``z``: ``(..., n) -> (..., n)``."""
        return (g @ self.rotation.to(g.dtype).T) / self.length.to(g.dtype)

    def box_to_data(self, box: torch.Tensor) -> torch.Tensor:
        """The smallest data-coordinate box ``(2, n)`` that holds a canonical box ``(2, n)``.

        Exact (the image of the box) when ``R`` is a signed permutation, e.g. the identity.
        """
        c = 0.5 * (box[0] + box[1])
        h = 0.5 * (box[1] - box[0])
        centre = self.to_data(c)
        half = self.length.to(box.dtype) * (self.rotation.to(box.dtype).abs() @ h)
        return torch.stack([centre - half, centre + half])

    def box_to_canonical(self, box: torch.Tensor) -> torch.Tensor:
        """The smallest canonical box ``(2, n)`` that holds a data-coordinate box ``(2, n)``."""
        c = self.to_canonical(0.5 * (box[0] + box[1]))
        h = 0.5 * (box[1] - box[0])
        half = (self.rotation.to(box.dtype).abs().T @ h) / self.length.to(box.dtype)
        return torch.stack([c - half, c + half])
