"""Boundary samples ``O`` with outward normals ``N``: where the fit asks eqs. (6)-(7).

Algorithm 2 (lines 4-6) and Algorithm 3 (lines 2-4) check the conditions on the
obstacle boundaries; the fit (and the verification) evaluate them at these samples.
"""

from __future__ import annotations

import torch

from .._validation import check_positive
from .collection import Obstacles

__all__ = ["sample_boundary"]


def sample_boundary(
    obstacles: Obstacles, spacing: float, *, include_vertices: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``O`` on every obstacle boundary with their outward normals ``N``.

    Each edge of length ``L`` is cut into ``m = ceil(L / spacing)`` equal pieces, so
    neighbouring samples are at most ``spacing`` apart. With ``include_vertices``
    (default) the samples are the vertices (with the vertex normal, the normalised
    sum of the two edge normals) and the ``m - 1`` interior cut points (edge normal).
    Without it they are the ``m`` piece midpoints, all with the edge normal: samples
    sit just off the vertices, where ``N`` is not defined.

    Parameters
    ----------
    obstacles : Obstacles
    spacing : float
        Largest distance between neighbouring samples along an edge, positive.
    include_vertices : bool

    Returns
    -------
    points : torch.Tensor, shape (M, 2)
        Float64 (the buffers' dtype), on the obstacles' device, polygon after polygon,
        counter-clockwise.
    normals : torch.Tensor, shape (M, 2)
        Outward unit normals.
    """
    check_positive(spacing, "spacing")
    a = obstacles.vertices
    b = a[obstacles.next_index]
    ab = b - a  # (E, 2)
    length = torch.linalg.vector_norm(ab, dim=-1)  # (E,)
    m = torch.ceil(length / spacing - 1e-9).clamp_min(1).long()  # (E,)
    edge = torch.repeat_interleave(torch.arange(a.shape[0], device=a.device), m)  # (M,)
    start = torch.cumsum(m, 0) - m  # (E,)
    j = torch.arange(edge.shape[0], device=a.device) - start[edge]  # (M,) piece index
    frac = j.to(a.dtype) if include_vertices else j.to(a.dtype) + 0.5
    t = frac / m[edge].to(a.dtype)  # (M,)
    pts = a[edge] + t[:, None] * ab[edge]  # (M, 2)
    nrm = obstacles.edge_normals[edge]  # (M, 2)
    if include_vertices:
        nrm = torch.where((j == 0)[:, None], obstacles.vertex_normals[edge], nrm)
    return pts, nrm
