"""Figures: streamlines of a policy with the energy's level sets and the demonstrations.

matplotlib is imported lazily (headless ``Agg`` backend when no display is set).
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np
import torch
from torch import nn

from ._optional import require
from .datasets import Demonstrations

__all__ = ["plot_chain", "plot_policy", "save_figure"]


def _plt():
    matplotlib = require("matplotlib", "lsdtorch.plotting")
    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _has_display():
        matplotlib.use("Agg")
    return require("matplotlib.pyplot", "lsdtorch.plotting")


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def plot_policy(
    policy: nn.Module,
    demos: Demonstrations | None = None,
    *,
    ax=None,
    box: torch.Tensor | None = None,
    resolution: int = 120,
    reproductions: list[torch.Tensor] | None = None,
    dims: tuple[int, int] = (0, 1),
    energy_levels: int = 25,
    obstacles=None,
    title: str | None = None,
    units: str | None = None,
    colorbar: bool = True,
    legend: bool = True,
):
    """Streamlines of ``policy`` over a box, the energy's contours, demos and reproductions.

    Parameters
    ----------
    policy : nn.Module
        ``(B, n) -> (B, n)``; if it has ``energy`` (a :class:`StablePolicy`), its level
        sets are drawn too.
    demos : Demonstrations, optional
        Drawn in black (data coordinates), with their start points.
    ax : matplotlib Axes, optional
    box : torch.Tensor, shape (2, n), optional
        Plot region; default ``policy.region`` or ``policy.workspace``.
    resolution : int
        Grid points per axis for the field.
    reproductions : list of torch.Tensor, optional
        Trajectories ``(T, n)`` to draw in red (e.g. from :func:`lsdtorch.check.metrics.reproduce`).
    dims : (int, int)
        The two coordinates to show; for ``n > 2`` the others are held at the goal's.
    obstacles : optional
        An object with ``polygons`` (list of ``(k, 2)`` arrays) to fill in grey.
    title : str, optional
    units : str, optional
        The unit of the coordinates, in the axis labels (``"mm"`` for LASA).
    colorbar, legend : bool
        A colour bar of the energy, a legend of the drawn lines.

    Returns
    -------
    matplotlib Axes
    """
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 5))
    if box is None:
        box = getattr(policy, "region", None)
        if box is None:
            box = cast(torch.Tensor, policy.workspace)
    box = torch.as_tensor(box, dtype=torch.float64)
    i, j = dims
    goal = torch.as_tensor(getattr(policy, "goal", torch.zeros(box.shape[1])), dtype=torch.float64)
    xs = torch.linspace(float(box[0, i]), float(box[1, i]), resolution, dtype=torch.float64)
    ys = torch.linspace(float(box[0, j]), float(box[1, j]), resolution, dtype=torch.float64)
    X, Y = torch.meshgrid(xs, ys, indexing="xy")
    pts = goal.expand(X.numel(), -1).clone()
    pts[:, i], pts[:, j] = X.reshape(-1), Y.reshape(-1)
    dtype = next((b.dtype for b in policy.buffers() if b.is_floating_point()), torch.float64)
    with torch.no_grad():
        vel = policy(pts.to(dtype)).to(torch.float64)
        energy_of = cast(nn.Module | None, getattr(policy, "energy", None))
        energy = energy_of(pts.to(dtype)).to(torch.float64) if energy_of is not None else None
        at_goal = float(energy_of(goal[None].to(dtype))[0]) if energy_of is not None else None
    U = vel[:, i].reshape(X.shape).numpy()
    W = vel[:, j].reshape(X.shape).numpy()
    if energy is not None:
        E = energy.reshape(X.shape).numpy()
        # from the lowest value up: the band round the goal (the minimum) is filled too
        levels = np.quantile(E, np.linspace(0.0, 1.0, energy_levels + 1))
        if at_goal is not None:  # the goal's value, between the grid's nodes
            levels[0] = min(levels[0], at_goal)
        levels = np.unique(levels)
        filled = ax.contourf(X.numpy(), Y.numpy(), E, levels=levels, cmap="viridis", alpha=0.35)
        ax.contour(X.numpy(), Y.numpy(), E, levels=levels, colors="k", linewidths=0.3, alpha=0.5)
        if colorbar:
            ax.figure.colorbar(filled, ax=ax, label="energy V (level sets)", format="%.2g")
    speed = np.hypot(U, W)
    ax.streamplot(
        xs.numpy(),
        ys.numpy(),
        U,
        W,
        density=1.4,
        color=speed,
        cmap="Blues",
        linewidth=0.7,
        arrowsize=0.7,
    )
    if obstacles is not None:
        for poly in obstacles.polygons:
            p = np.asarray(poly.vertices if hasattr(poly, "vertices") else poly)
            ax.fill(p[:, 0], p[:, 1], color="0.55", zorder=3)
    if demos is not None:
        for k in range(demos.n_demos):
            xy = demos.demonstration(k).numpy()  # at its own goal
            ax.plot(
                xy[:, i],
                xy[:, j],
                "k-",
                lw=1.2,
                label="demonstrations" if k == 0 else None,
                zorder=4,
            )
            ax.plot(xy[0, i], xy[0, j], "ko", ms=3, zorder=4)
    if reproductions is not None:
        for k, reproduction in enumerate(reproductions):
            r = reproduction.numpy()
            ax.plot(
                r[:, i], r[:, j], "r--", lw=1.0, label="reproductions" if k == 0 else None, zorder=5
            )
    ax.plot(
        float(goal[i]), float(goal[j]), "*", color="gold", ms=12, mec="k", zorder=6, label="goal"
    )
    ax.plot([], [], "-", color=_plt_color("Blues"), lw=0.7, label="policy streamlines")
    ax.set_xlim(float(box[0, i]), float(box[1, i]))
    ax.set_ylim(float(box[0, j]), float(box[1, j]))
    ax.set_aspect("equal")
    unit = f" ({units})" if units else ""
    ax.set_xlabel(f"x{i + 1}{unit}")
    ax.set_ylabel(f"x{j + 1}{unit}")
    if legend:
        ax.legend(loc="best", fontsize="small", framealpha=0.8)
    if title:
        ax.set_title(title)
    return ax


def plot_chain(
    result,
    demos: Demonstrations,
    *,
    dims: tuple[int, int] | None = None,
    units: str | None = None,
    resolution: int = 80,
):
    """One panel per leg of a :func:`~lsdtorch.fit_chain` result, and the whole motion.

    Panel ``j`` is :func:`plot_policy` of leg ``j``'s policy (its field, its energy's
    level sets, the legs of the demonstrations it was fitted to, the via point as its
    goal); the last panel draws the demonstrations and the chain's reproductions
    (:func:`lsdtorch.check.metrics.reproduce`, one episode each), every via point marked.

    Parameters
    ----------
    result : ChainResult
    demos : Demonstrations
        The demonstrations ``result`` was fitted to.
    dims : (int, int), optional
        The two coordinates to show; default the two along which the demonstrations
        extend most (for ``n > 2`` the others are held at each panel's goal).
    units : str, optional
    resolution : int
        Grid points per axis of each field.

    Returns
    -------
    matplotlib Figure
    """
    from .check.metrics import reproduce
    from .datasets import split_legs

    plt = _plt()
    chain = result.policy
    if dims is None:
        pts = torch.cat([demos.demonstration(k) for k in range(demos.n_demos)])
        extent = pts.max(0).values - pts.min(0).values
        top = sorted(torch.argsort(extent, descending=True)[:2].tolist()) if demos.n > 1 else [0]
        dims = (top[0], top[1])
    legs = split_legs(demos, result.indices)
    fig, axes = plt.subplots(1, chain.legs + 1, figsize=(5 * (chain.legs + 1), 4.5), squeeze=False)
    for j, (leg, fitted) in enumerate(zip(legs, result.legs, strict=True)):
        status = "verified" if fitted.verified else "NOT verified"
        plot_policy(
            fitted.policy,
            leg,
            ax=axes[0, j],
            dims=dims,
            resolution=resolution,
            units=units,
            colorbar=False,
            legend=j == 0,
            title=f"leg {j + 1} of {chain.legs} ({status})",
        )
    ax = axes[0, -1]
    i, k = dims
    reps = reproduce(chain, demos)
    before = chain.goal.detach().clone()
    for d in range(demos.n_demos):
        x = demos.demonstration(d).numpy()
        ax.plot(x[:, i], x[:, k], "k-", lw=1.2, label="demonstrations" if d == 0 else None)
        ax.plot(x[0, i], x[0, k], "ko", ms=3)
        r = reps[d].numpy()
        ax.plot(r[:, i], r[:, k], "r--", lw=1.0, label="chain" if d == 0 else None)
        with torch.no_grad():
            chain.goal = demos.goals[d]
            via = chain.via_points(demos.demonstration(d)[0])[0].numpy()
        ax.plot(
            via[:, i],
            via[:, k],
            "D",
            color="orange",
            mec="k",
            ms=5,
            label="via points" if d == 0 else None,
        )
        ax.plot(
            float(demos.goals[d, i]),
            float(demos.goals[d, k]),
            "*",
            color="gold",
            mec="k",
            ms=10,
            label="goals" if d == 0 else None,
        )
    chain.goal = before
    ax.set_aspect("equal")
    unit = f" ({units})" if units else ""
    ax.set_xlabel(f"x{i + 1}{unit}")
    ax.set_ylabel(f"x{k + 1}{unit}")
    ax.legend(loc="best", fontsize="small", framealpha=0.8)
    ax.set_title("the chain: " + ("verified" if result.verified else "NOT verified"))
    fig.tight_layout()
    return fig


def _plt_color(cmap: str):
    """A representative colour of a colour map (for a legend entry)."""
    import matplotlib

    return matplotlib.colormaps[cmap](0.7)


def save_figure(ax, path: str | Path, dpi: int = 130, *, overwrite: bool = True) -> Path:
    """Save the figure of ``ax`` as ``path`` (parents created, written atomically) and close it.

    The format is the suffix's (``.png``, ``.pdf``, ``.svg``, ...); an unknown one raises
    :class:`~lsdtorch.exceptions.ConfigError`.  ``overwrite=False``: an existing ``path``
    is an :class:`~lsdtorch.exceptions.OutputError`, never replaced.
    """
    from ._files import atomic_write

    plt = _plt()
    path = Path(path)
    fmt = figure_format(path)
    fig = ax.figure
    try:
        fig.tight_layout()
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt), overwrite=overwrite)
    finally:
        plt.close(fig)
    return path


def figure_format(path: str | Path, name: str = "path") -> str:
    """The matplotlib format of a figure path's suffix; :class:`ConfigError` if it has none."""
    from .exceptions import ConfigError

    backend_bases = require("matplotlib.backend_bases", "lsdtorch.plotting")
    kinds = backend_bases.FigureCanvasBase.get_supported_filetypes()
    fmt = Path(path).suffix[1:].lower()
    if fmt not in kinds:
        raise ConfigError(
            f"{name}: expected a figure file ending in one of {', '.join('.' + k for k in sorted(kinds))}, "
            f"got {str(path)!r}"
        )
    return fmt
